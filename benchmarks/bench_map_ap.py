"""Speed of ``map_ap`` against a per-pair evaluation written the way the official code does it.

    .venv/bin/python benchmarks/bench_map_ap.py [--frames 1000] [--baseline-frames 50] [--seed 0]

Builds frames with ~15 ground-truth elements (5 per class) and ~30 predictions
(noisy copies, some misses, false positives), times ``vmn.metrics.map_ap`` with both
metrics on all frames, then times both implementations on the first
``--baseline-frames`` frames (the baseline's Python-loop Fréchet takes seconds per
frame) and checks that every AP they report is identical.
"""
from __future__ import annotations

import argparse
import platform
import time

import numpy as np

from vmn.metrics import map_ap
from vmn.metrics_reference import map_ap_reference
from vmn.types import MAP_CLASSES, MapElement, VectorMap

GT_PER_CLASS = 5
PRED_PER_CLASS = 10


def make_frames(num_frames: int, seed: int) -> tuple[list[VectorMap], list[VectorMap]]:
    rng = np.random.default_rng(seed)
    preds, gts = [], []
    for f in range(num_frames):
        gt_elements, pred_elements = [], []
        for label in MAP_CLASSES:
            for _ in range(GT_PER_CLASS):
                start = rng.uniform([-28, -14], [10, 14])
                steps = rng.uniform([2, -1.5], [6, 1.5], size=(rng.integers(2, 8), 2))
                points = np.clip(start + np.cumsum(steps, axis=0), [-30, -15], [30, 15])
                gt_elements.append(MapElement(label, np.vstack([start, points])))
            copies = [e for e in gt_elements[-GT_PER_CLASS:] if rng.random() < 0.85]
            for element in copies:
                noise = rng.normal(0, rng.choice([0.1, 0.3, 0.8]), size=element.points.shape)
                pred_elements.append(MapElement(label, element.points + noise, score=rng.random()))
            for _ in range(PRED_PER_CLASS - len(copies)):
                start = rng.uniform([-28, -14], [20, 14])
                pred_elements.append(MapElement(label, np.stack([start, start + rng.uniform([3, -2], [10, 2])]),
                                                score=rng.random() * 0.7))
        gts.append(VectorMap(f"bench-{f // 40:04d}/{f:06d}", gt_elements))
        preds.append(VectorMap(gts[-1].frame_id, pred_elements))
    return preds, gts


def timed(function, *args):
    start = time.perf_counter()
    result = function(*args)
    return result, time.perf_counter() - start


def evaluate_both(implementation, preds, gts):
    return {metric: implementation(preds, gts, metric) for metric in ("chamfer", "frechet")}


def same_numbers(fast: dict, slow: dict) -> bool:
    for metric in fast:
        for label, entry in slow[metric]["per_class"].items():
            for key, value in entry.items():
                if fast[metric]["per_class"][label][key] != value:
                    return False
    return True


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=1000)
    parser.add_argument("--baseline-frames", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    preds, gts = make_frames(args.frames, args.seed)
    num_pred = sum(len(m.elements) for m in preds)
    num_gt = sum(len(m.elements) for m in gts)
    print(f"{args.frames} frames, {num_pred} predictions, {num_gt} ground-truth elements; "
          f"{platform.processor() or platform.machine()}, python {platform.python_version()}")
    full, full_time = timed(evaluate_both, map_ap, preds, gts)
    print(f"map_ap (chamfer + frechet), all frames: {full_time:.2f} s "
          f"(chamfer mAP {full['chamfer']['mAP']:.4f}, frechet mAP {full['frechet']['mAP']:.4f})")
    n = min(args.baseline_frames, args.frames)
    subset = preds[:n], gts[:n]
    fast, fast_time = timed(evaluate_both, map_ap, *subset)
    slow, slow_time = timed(evaluate_both, map_ap_reference, *subset)
    print(f"first {n} frames: map_ap {fast_time:.3f} s, per-pair baseline {slow_time:.1f} s, "
          f"ratio {slow_time / fast_time:.0f}x, identical numbers: {same_numbers(fast, slow)}")
    print(f"baseline extrapolated to {args.frames} frames: {slow_time * args.frames / n:.0f} s "
          f"({slow_time * args.frames / n / full_time:.0f}x the measured map_ap time)")


if __name__ == "__main__":
    main()
