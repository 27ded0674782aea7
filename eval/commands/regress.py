"""``vmnbench regress``: fail when a run's metrics are worse than the committed baseline."""
from __future__ import annotations

import argparse
from pathlib import Path

from eval.regress import (compare, data_note, format_table, new_baseline, read_baseline, read_run_metrics,
                          read_run_test_data, write_baseline)

NAME = "regress"
HELP = "compare a run's metrics.json with a baseline file; exit 1 on a regression"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--baseline", required=True, type=Path, help="baseline JSON (see eval/regress.py)")
    parser.add_argument("--run", required=True, type=Path, help="run directory (or its metrics.json)")
    parser.add_argument("--tolerance", type=float, default=1.0, metavar="SCALE",
                        help="multiply every tolerance in the baseline by SCALE (default: 1.0)")
    parser.add_argument("--update", action="store_true",
                        help="write the run's values as the new baseline (keeping its metrics and tolerances)")


def run(args: argparse.Namespace, config: dict) -> int:
    if not args.tolerance >= 0:
        raise ValueError(f"--tolerance: must be >= 0, got {args.tolerance}")
    current = read_run_metrics(args.run)
    if args.update:
        previous = read_baseline(args.baseline) if args.baseline.exists() else None
        baseline = new_baseline(current, previous, read_run_test_data(args.run))
        write_baseline(args.baseline, baseline)
        print(f"wrote {args.baseline} ({len(baseline['metrics'])} tracked metrics)")
        return 0
    rows = compare(read_baseline(args.baseline), current, args.tolerance)
    print(format_table(rows))
    note = data_note(args.baseline, args.run)
    if note:
        print(note)
    failed = [r for r in rows if r.status in ("REGRESSED", "MISSING")]
    improved = [r for r in rows if r.status == "improved"]
    if improved:
        print(f"{len(improved)} metric(s) improved beyond tolerance: consider --update")
    if failed:
        print(f"REGRESSION: {len(failed)} of {len(rows)} tracked metrics are worse than the baseline")
        return 1
    print(f"ok: {len(rows)} tracked metrics within tolerance")
    return 0
