"""``vmnbench regress``: fail when a run's metrics are worse than the committed baseline."""
from __future__ import annotations

import argparse
import math
from pathlib import Path

from eval.regress import (check_run_values, compare_files, data_note, format_table, new_baseline, read_baseline,
                          read_run_metrics, read_run_test_data, resolve_baseline, template_baseline,
                          write_baseline)
from eval.run_config import RunConfig

NAME = "regress"
HELP = "compare a run's metrics.json with a baseline file; exit 1 on a regression"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--baseline", required=True, type=Path,
                        help="baseline JSON (see eval/regress.py), or a folder of them named by the test split's "
                             "fingerprint: the run is compared with the one of its own test split")
    parser.add_argument("--run", required=True, type=Path, help="run directory (or its metrics.json)")
    parser.add_argument("--tolerance", type=float, default=1.0, metavar="SCALE",
                        help="multiply every tolerance in the baseline by SCALE (default: 1.0)")
    parser.add_argument("--update", action="store_true",
                        help="write the run's values as the new baseline (keeping its metrics and tolerances)")


def run(args: argparse.Namespace, config: RunConfig) -> int:
    if not (math.isfinite(args.tolerance) and args.tolerance >= 0):   # an infinite scale passes everything
        raise ValueError(f"--tolerance: must be a finite number >= 0, got {args.tolerance}")
    baseline_path = resolve_baseline(args.baseline, args.run, for_update=args.update)
    if args.update:
        current = read_run_metrics(args.run)
        template = baseline_path if baseline_path.exists() else template_baseline(args.baseline)
        previous = read_baseline(template) if template is not None else None
        baseline = new_baseline(current, previous, read_run_test_data(args.run))
        check_run_values(current, baseline["metrics"], args.run)
        write_baseline(baseline_path, baseline)
        print(f"wrote {baseline_path} ({len(baseline['metrics'])} tracked metrics)")
        return 0
    rows = compare_files(baseline_path, args.run, args.tolerance)
    print(format_table(rows))
    note = data_note(baseline_path, args.run)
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
