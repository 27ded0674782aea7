"""``vmnbench evaluate``: map AP of predicted maps against ground truth."""
from __future__ import annotations

import argparse
from pathlib import Path

from eval.report import band_label
from eval.run_config import RunConfig
from vmn.consistency import DEFAULT_THRESHOLD, temporal_consistency
from vmn.io import iter_map_arrays, read_maps, write_json
from vmn.metrics import DEFAULT_THRESHOLDS, MapAP
from vmn.polyline_distance import METRICS
from vmn.range_ap import map_ap_by_range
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
    parser.add_argument("--consistency", action="store_true",
                        help="also score the predicted maps' temporal consistency over consecutive frames of "
                             "each scene (persistence, displacement, C-AP: vmn/consistency.py) into metrics.json's "
                             "'consistency'; it needs the frames' ego poses, so --gt must be a dataset folder")
    parser.add_argument("--by-range", action="store_true",
                        help="also score the elements centred within and beyond 15 m of the ego apart "
                             "(vmn/range_ap.py) into metrics.json's 'map_by_range'; the maps are then held in memory")
    parser.add_argument("--consistency-threshold", type=_threshold, default=DEFAULT_THRESHOLD,
                        help="with --consistency: the matching distance between consecutive frames' elements, "
                             f"metres (default: {DEFAULT_THRESHOLD})")


def run(args: argparse.Namespace, config: RunConfig) -> int:
    if args.consistency and not args.gt.is_dir():
        raise ValueError(f"--consistency needs the frames' ego poses, which a maps file lacks: give --gt the "
                         f"dataset folder (and --split) instead of {args.gt}")
    gts, poses = _ground_truth(args.gt, args.split, args.kind, whole=args.by_range)
    if not gts:
        raise ValueError(f"{args.gt}: no maps in file")
    metrics = METRICS if args.metric == "both" else (args.metric,)
    preds, results = _score(args, gts, metrics)
    out = {"schema_version": METRICS_SCHEMA_VERSION, "map": results}
    if args.consistency:
        # One distance for the matching: Chamfer unless --metric names Fréchet alone.
        out["consistency"] = temporal_consistency(preds, poses, gts, threshold=args.consistency_threshold,
                                                  metric=metrics[0], thresholds=args.thresholds,
                                                  classes=args.classes)
    if args.by_range:
        out["map_by_range"] = map_ap_by_range(preds, gts, metrics, args.classes, thresholds=args.thresholds)
    write_json(args.out / "metrics.json", out)
    print(format_map_table(results))
    if args.by_range:
        print()
        print(format_range_table(out["map_by_range"]))
    if args.consistency:
        print()
        print(format_consistency_table(out["consistency"]))
    print(f"wrote {args.out / 'metrics.json'} ({len(gts)} frames)")
    return 0


def _score(args: argparse.Namespace, gts: list, metrics: tuple[str, ...]) -> tuple[list | None, dict]:
    """Map AP of ``--pred`` for each metric, and the predicted maps where ``--consistency`` needs them.

    Without ``--consistency`` the predictions are read and scored a block of frames at a time and
    then dropped (``MapAP``), so a file of any size is scored in memory that holds one block and about
    50 bytes a prediction, not the file, and in time that grows as its number of elements. With it,
    the consistency needs every predicted map, and they are held. Progress bars go to stderr on a
    terminal.
    """
    preds = None
    with MapAP(gts, metrics, args.thresholds, args.classes, progress=None) as scorer:
        if args.consistency or args.by_range:
            preds = read_maps(*args.pred, progress=None)
            scorer.add_all(preds)
            count = len(preds)
        else:
            count = 0
            for frame in iter_map_arrays(*args.pred, progress=None, desc="read predictions"):
                scorer.add(frame)
                count += 1
        if not count:
            raise ValueError(f"{' '.join(map(str, args.pred))}: no maps in file")
        return preds, scorer.results()


def _ground_truth(path: Path, split: str, kind: str, whole: bool = False) -> tuple[list, dict | None]:
    """The ground-truth maps and, from a dataset folder, each frame's ego pose by frame id. From a
    file they are compact arrays, unless ``whole`` asks for ``VectorMap`` objects."""
    if not path.is_dir():
        return (read_maps(path) if whole else list(iter_map_arrays(path))), None
    from vmn.datasets import open_dataset

    frames = list(open_dataset(path, split, kind=kind, sensors=False))
    return [frame.gt_map for frame in frames], {frame.frame_id: frame.ego_pose for frame in frames}


def format_consistency_table(result: dict) -> str:
    """Per-class persistence (%), displacement (m), AP and C-AP (%), with the ground truth's own
    persistence beside them."""
    truth = result["ground_truth"]["per_class"] if result["ground_truth"] else {}
    lines = [f"temporal consistency ({result['metric']}, matched within {result['threshold']} m; "
             f"{result['num_pairs']} consecutive pairs in {result['num_scenes']} scenes)"]
    header = ["class", "persist %", "displ. m", "AP", "C-AP", "#parts", "gt persist %"]
    lines.append(" | ".join(f"{h:>12}" for h in header))
    rows = [(label, entry, truth.get(label)) for label, entry in result["per_class"].items()]
    rows.append(("all", {**result, "AP": result["mAP"], "C-AP": result["C-mAP"]}, result["ground_truth"]))
    for label, entry, gt_entry in rows:
        cells = [label, _percent(entry["persistence"]), _metres(entry["displacement"]), _percent(entry["AP"]),
                 _percent(entry["C-AP"]), str(entry["num_parts"]),
                 _percent(gt_entry["persistence"]) if gt_entry else "n/a"]
        lines.append(" | ".join(f"{c:>12}" for c in cells))
    return "\n".join(lines)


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


def format_range_table(bands: list[dict]) -> str:
    """mAP (%) per band of distance from the ego, one column per metric."""
    metrics = [key for key in bands[0] if key not in ("from_m", "to_m")]
    lines = ["map AP by range (%): elements centred in each band of distance from the ego",
             " | ".join(f"{h:>12}" for h in ["centre", *(f"{m} mAP" for m in metrics)])]
    for band in bands:
        lines.append(" | ".join(f"{c:>12}" for c in [band_label(band), *(_percent(band[m]["mAP"]) for m in metrics)]))
    return "\n".join(lines)


def _percent(value) -> str:
    return "n/a" if value is None else f"{100 * value:.1f}"


def _metres(value) -> str:
    return "n/a" if value is None else f"{value:.3f}"


def _threshold(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a distance in metres, got {text!r}") from None
    if not (0 < value < float("inf")):
        raise argparse.ArgumentTypeError(f"the threshold must be a positive finite distance, got {text!r}")
    return value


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
