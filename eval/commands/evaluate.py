"""``vmnbench evaluate``: map AP of predicted maps against ground truth."""
from __future__ import annotations

import argparse
from pathlib import Path

from vmn.io import read_maps, write_json
from vmn.metrics import DEFAULT_THRESHOLDS, METRICS, map_ap
from vmn.types import LABELS, MAP_CLASSES

NAME = "evaluate"
HELP = "Chamfer and Fréchet map AP of predicted maps (JSON Lines) against ground-truth maps"
METRICS_SCHEMA_VERSION = 1


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--pred", required=True, type=Path, nargs="+",
                        help="predicted maps, JSON Lines (one VectorMap a line); several files (e.g. the shards "
                             "of `predict-map --shard`) are read as one")
    parser.add_argument("--gt", required=True, type=Path,
                        help="ground-truth maps: JSON Lines with the same frame ids, or a dataset folder "
                             "(what `vmnbench generate` wrote), whose --split is read")
    parser.add_argument("--split", default="test", help="with a dataset folder as --gt: the split (default: test)")
    parser.add_argument("--kind", default="synthetic", help="with a dataset folder as --gt: its kind "
                                                            "(default: synthetic)")
    parser.add_argument("--out", required=True, type=Path, help="output directory; metrics.json is written there")
    parser.add_argument("--metric", choices=METRICS + ("both",), default="both", help="distance (default: both)")
    parser.add_argument("--thresholds", type=_thresholds, default=DEFAULT_THRESHOLDS,
                        help="comma-separated thresholds in metres (default: 0.5,1.0,1.5)")
    parser.add_argument("--classes", type=_classes, default=MAP_CLASSES,
                        help="comma-separated classes (default: ped_crossing,divider,boundary)")


def run(args: argparse.Namespace, config: dict) -> int:
    preds, gts = read_maps(*args.pred), _ground_truth(args.gt, args.split, args.kind)
    for path, maps in ((" ".join(map(str, args.pred)), preds), (args.gt, gts)):
        if not maps:
            raise ValueError(f"{path}: no maps in file")
    metrics = METRICS if args.metric == "both" else (args.metric,)
    results = {name: map_ap(preds, gts, name, args.thresholds, args.classes) for name in metrics}
    write_json(args.out / "metrics.json", {"schema_version": METRICS_SCHEMA_VERSION, "map": results})
    print(format_map_table(results))
    print(f"wrote {args.out / 'metrics.json'} ({len(gts)} frames)")
    return 0


def _ground_truth(path: Path, split: str, kind: str) -> list:
    if not path.is_dir():
        return read_maps(path)
    from vmn.datasets import open_dataset

    return [frame.gt_map for frame in open_dataset(path, split, kind=kind, sensors=False)]


def format_map_table(results: dict) -> str:
    """Per-class AP table in percent, one block per metric."""
    lines = []
    for metric, result in results.items():
        thresholds = [str(t) for t in result["thresholds"]]
        header = ["class"] + [f"AP@{t}" for t in thresholds] + ["AP", "#gt", "#pred"]
        lines.append(f"{metric} AP (%)")
        lines.append(" | ".join(f"{h:>12}" for h in header))
        for label, entry in result["per_class"].items():
            cells = [label] + [_percent(entry[t]) for t in thresholds] + [_percent(entry["AP"]),
                                                                          str(entry["num_gt"]), str(entry["num_pred"])]
            lines.append(" | ".join(f"{c:>12}" for c in cells))
        lines.append(f"{'mAP':>12} | {_percent(result['mAP']):>12}")
        lines.append("")
    return "\n".join(lines).rstrip()


def _percent(value) -> str:
    return "n/a" if value is None else f"{100 * value:.1f}"


def _thresholds(text: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None
    if not values or any(not (v > 0) or v == float("inf") for v in values):
        raise argparse.ArgumentTypeError(f"thresholds must be positive finite numbers, got {text!r}")
    return values


def _classes(text: str) -> tuple[str, ...]:
    values = tuple(v.strip() for v in text.split(",") if v.strip())
    unknown = [v for v in values if v not in LABELS]
    if unknown or not values:
        raise argparse.ArgumentTypeError(f"unknown class {unknown[0] if unknown else text!r}; "
                                         f"expected some of {', '.join(LABELS)}")
    return values
