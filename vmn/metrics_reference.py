"""A per-pair map AP written the way the official VectorMapNet evaluation does it.

Slow on purpose: a Python loop over prediction/ground-truth pairs, scipy ``cdist``
per pair, a Python-loop Fréchet, shapely ``interpolate`` per resampled point. It
is the baseline of ``benchmarks/bench_map_ap.py`` and the oracle that tests hold
``vmn.metrics.map_ap`` to; it follows the same protocol (README.md, "Map AP protocol"), including
counting predictions in frames without ground truth as false positives, comparing a
closed polyline's Fréchet distance from each of its starts, and reporting the false
positives of classes without ground truth.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.distance import cdist
from shapely.geometry import LineString

from vmn.metrics import precision_envelope_ap, unscored_warnings
from vmn.polyline_distance import NUM_SAMPLES
from vmn.types import MAP_CLASSES


def resample_loop(points: np.ndarray, n: int = NUM_SAMPLES) -> np.ndarray:
    line = LineString(points)
    distances = np.linspace(0, line.length, n)
    out = np.array([line.interpolate(d).coords[0] for d in distances])
    out[0], out[-1] = points[0], points[-1]
    return out


def frechet_loop(a: np.ndarray, b: np.ndarray) -> float:
    d = cdist(a, b)
    n, m = d.shape
    ca = [[0.0] * m for _ in range(n)]
    for i in range(n):
        for j in range(m):
            if i == 0 and j == 0:
                ca[i][j] = d[0, 0]
            elif i == 0:
                ca[i][j] = max(ca[0][j - 1], d[0, j])
            elif j == 0:
                ca[i][j] = max(ca[i - 1][0], d[i, 0])
            else:
                ca[i][j] = max(min(ca[i - 1][j], ca[i - 1][j - 1], ca[i][j - 1]), d[i, j])
    return ca[n - 1][m - 1]


def frechet_over_starts_loop(pred: np.ndarray, gt: np.ndarray) -> float:
    """Fréchet over both directions of ``pred`` and, if either is closed, every start of
    that one (the closed ground truth's, when both are)."""
    if np.array_equal(gt[0], gt[-1]):
        rings, other = gt, pred
    elif np.array_equal(pred[0], pred[-1]):
        rings, other = pred, gt
    else:
        return min(frechet_loop(pred, gt), frechet_loop(pred[::-1], gt))
    best = np.inf
    for start in range(len(rings) - 1):
        ring = np.vstack([rings[start:-1], rings[:start + 1]])
        best = min(best, frechet_loop(other, ring), frechet_loop(other[::-1], ring))
    return best


def chamfer_loop(a: np.ndarray, b: np.ndarray) -> float:
    d = cdist(a, b)
    return 0.5 * (d.min(axis=1).mean() + d.min(axis=0).mean())


def map_ap_reference(preds, gts, metric="chamfer", thresholds=(0.5, 1.0, 1.5), classes=MAP_CLASSES) -> dict:
    gt_by_id = {m.frame_id: m for m in gts}
    per_class, unscored = {}, {}
    for label in classes:
        records, num_gt, gt_offset = [], 0, {}
        for frame_id, gt_map in gt_by_id.items():
            gt_offset[frame_id] = num_gt
            num_gt += len(gt_map.of_class(label))
        for pred_map in preds:
            gt_lines = [resample_loop(e.points) for e in gt_by_id[pred_map.frame_id].of_class(label)]
            for element in pred_map.of_class(label):
                pred_line = resample_loop(element.points)
                best, best_index = np.inf, -1
                for j, gt_line in enumerate(gt_lines):
                    if metric == "chamfer":
                        dist = chamfer_loop(pred_line, gt_line)
                    else:
                        dist = frechet_over_starts_loop(pred_line, gt_line)
                    if dist < best:
                        best, best_index = dist, j
                global_index = gt_offset[pred_map.frame_id] + best_index if best_index >= 0 else -1
                records.append((element.score, best, global_index))
        entry = {}
        order = sorted(range(len(records)), key=lambda i: -records[i][0])
        for threshold in thresholds:
            taken, true_positive = set(), []
            for i in order:
                _, dist, index = records[i]
                hit = dist <= threshold and index not in taken
                if hit:
                    taken.add(index)
                true_positive.append(hit)
            entry[str(float(threshold))] = (precision_envelope_ap(np.array(true_positive, dtype=bool), num_gt)
                                            if num_gt else None)
        entry["AP"] = float(np.mean([entry[str(float(t))] for t in thresholds])) if num_gt else None
        per_class[label] = entry
        if not num_gt and records:
            unscored[label] = {"false_positives": len(records)}
    scored = [v["AP"] for v in per_class.values() if v["AP"] is not None]
    return {"per_class": per_class, "mAP": float(np.mean(scored)) if scored else None,
            "unscored_classes": unscored, "warnings": unscored_warnings(unscored)}
