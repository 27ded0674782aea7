"""``vmnbench report``: (re)write a run's report.md from its metrics.json."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from eval.report import render_report
from vmn.io import atomic_output

NAME = "report"
HELP = "render report.md (tables in percent, figures) from a run directory's metrics.json"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--run", required=True, type=Path, help="run directory holding metrics.json")


def run(args: argparse.Namespace, config: dict) -> int:
    path = args.run / "metrics.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file (is --run a vmnbench run directory?)")
    try:
        metrics = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path}: invalid JSON ({err.msg})") from None
    with atomic_output(args.run / "report.md") as handle:
        handle.write(render_report(metrics, args.run))
    print(f"wrote {args.run / 'report.md'}")
    return 0
