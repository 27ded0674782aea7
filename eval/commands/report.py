"""``vmnbench report``: (re)write a run's report.md from its metrics.json, or write the real-data section.

- ``--run DIR``: ``DIR/report.md`` from ``DIR/metrics.json``;
- ``--real-data AV2_ROOT --out DIR [--map-checkpoint PT]``: the real-data section on a
  folder of Argoverse 2 sensor logs (``eval/realdata.py``): ``DIR/real_data.md``,
  ``DIR/real_data.json`` and ``DIR/figures/real/``.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from eval.report import render_report
from eval.run_config import RunConfig
from vmn.io import atomic_output

NAME = "report"
HELP = ("render report.md (tables in percent, figures) from a run directory's metrics.json, or write the "
        "real-data section on Argoverse 2 logs (--real-data, which trains two forecasters: about 4-5 minutes)")

#: The top-level sections of metrics.json that the report renders (what eval/benchmark.py writes).
REPORTED = {"map", "forecasting", "gap_closure", "paired", "sensitivity", "closed_loop", "real_data"}

def add_arguments(parser: argparse.ArgumentParser) -> None:
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--run", type=Path, help="run directory holding metrics.json")
    source.add_argument("--real-data", type=Path, metavar="AV2_ROOT",
                        help="a folder of Argoverse 2 sensor logs: train a forecaster without a map and one with "
                             "the logs' map on them (about 4-5 minutes on a CPU), score both, and write the "
                             "real-data section into --out, which it requires")
    parser.add_argument("--out", type=Path, help="required with --real-data: the folder for real_data.md, "
                                                 "real_data.json and figures/real/")
    parser.add_argument("--map-checkpoint", type=Path, metavar="PT",
                        help="with --real-data: a VectorMapNet map.pt to run on the real sweeps")


def run(args: argparse.Namespace, config: RunConfig) -> int:
    if args.real_data is not None:
        return _real_data(args, config)
    if args.out is not None or args.map_checkpoint is not None:
        raise ValueError("--out and --map-checkpoint go with --real-data; --run writes RUN/report.md")
    path = args.run / "metrics.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file (is --run a vmnbench run directory?)")
    try:
        metrics = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: invalid JSON ({err})") from None
    if not isinstance(metrics, dict) or not set(metrics) & REPORTED:
        raise ValueError(f"{path}: not a vmnbench metrics file (it has none of {', '.join(sorted(REPORTED))})")
    try:
        text = render_report(metrics, args.run)
    except (KeyError, TypeError, ValueError, AttributeError, IndexError) as err:
        raise ValueError(f"{path}: does not follow the metrics schema ({type(err).__name__}: {err})") from err
    with atomic_output(args.run / "report.md") as handle:
        handle.write(text)
    print(f"wrote {args.run / 'report.md'}")
    return 0


def _real_data(args: argparse.Namespace, config: RunConfig) -> int:
    from eval.realdata import real_data_report

    if args.out is None:
        raise ValueError("--real-data needs --out DIR (where real_data.md and its figures go)")
    if args.map_checkpoint is not None and not args.map_checkpoint.is_file():
        raise FileNotFoundError(f"{args.map_checkpoint}: no such map checkpoint")
    metrics = real_data_report(args.real_data, args.out, config, args.map_checkpoint, seed=args.seed, progress=True)
    for name in ("cv", "none", "gt"):
        m = metrics["forecasting"][name]
        print(f"{name:>5}: minADE {m['minADE']:.3f}  minFDE {m['minFDE']:.3f}  MR {100 * m['MR']:.1f}%  "
              f"({m['samples']} test samples)")
    print(f"wrote {args.out / 'real_data.md'}")
    return 0
