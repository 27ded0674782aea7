"""Each prediction's nearest ground truth (same frame, same class) under a map AP distance.

Per class, a prediction's nearest ground truth is found in four steps, each pruning what the next
must compute (``vmn.metrics.MapAP`` runs them on a block of predictions at a time):

1. candidates: ground truth of the same frame whose bounding box (of the resampled points, the very
   points the distances use) is within the cutoff, the largest threshold: the gap between two boxes
   bounds both distances from below, so a pair farther apart can never be a true positive. A frame
   with more than ``_TREE_MIN_GT`` ground truths of the class queries an R-tree of their boxes
   (shapely ``STRtree``) instead of testing every pair;
2. a lower bound of each candidate's distance, O(n) per pair for n = 100 samples: each sample's
   distance to the other polyline's box bounds its distance to the polyline, so the means of those
   bound Chamfer and their maxima the Hausdorff distance, hence Fréchet; a Fréchet coupling also pairs
   first with first and last with last (or, for a ring, both ends with the ring's start). A
   candidate whose bound exceeds the cutoff is dropped;
3. the candidate of least bound is computed exactly, O(n^2) per pair ([pairs, 100, 100] distance
   tables; the Fréchet dynamic programme runs over anti-diagonals, vectorized across pairs, and only
   for pairs whose Hausdorff distance is within the cutoff);
4. then only the candidates whose bound does not exceed that distance (ties kept, for the lower
   index), nor the cutoff: the others can neither be nearer nor within the threshold.

Cost, for P predictions and G ground truths: O((P + G) log(P + G)) to sort and index them by frame; box
tests against the G_f ground truths of the prediction's frame and class, at most ``_TREE_MIN_GT``, or
O(log G_f + k) for k candidates with the R-tree beyond that; O(n) per candidate for the bounds; and
O(n^2) per pair computed exactly (times the starts tried where a ring is involved). On the
large-file benchmark (``benchmarks/bench_map_ap.py --large``: 300 predictions, 15 ground truths a
frame) there are 0.43 box candidates per prediction, of which 0.13 per prediction are computed for
Chamfer and 0.04 for Fréchet (computing every candidate was 0.43 each).
Every distance within the cutoff is exact and every pruned pair lies beyond it or behind a nearer
one, so the APs are those of computing every pair, bit for bit.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from vmn.geometry import resample_polylines
from vmn.polyline_distance import NUM_SAMPLES, check_metric, is_closed, polyline_distances

_BOUND_CHUNK = 4096  # pairs per lower-bound block: 2 x 4096 x 100 x 2 float64 = 13 MB
_TREE_MIN_GT = 64  # a frame with more ground truth of a class than this finds its candidates with an R-tree


def nearest_ground_truth(pred_frames: np.ndarray, pred_lines: list[np.ndarray], gt_frames: np.ndarray,
                         gt_lines: list[np.ndarray], metric: str, cutoff: float = np.inf
                         ) -> tuple[np.ndarray, np.ndarray]:
    """For each prediction, the index of its nearest ground truth in the same frame and the distance.

    Returns ``(index [P] int, distance [P] float)``; index -1 and distance inf when the
    frame has no ground truth within ``cutoff`` (pairs further apart are not computed).
    """
    check_metric(metric)
    if len(pred_lines) == 0 or not gt_lines:
        return np.full(len(pred_lines), -1, dtype=np.int64), np.full(len(pred_lines), np.inf)
    pred_points = resample_polylines(pred_lines, NUM_SAMPLES)
    gt_points = resample_polylines(gt_lines, NUM_SAMPLES)
    return nearest_resampled(np.asarray(pred_frames, dtype=np.int64), pred_points,
                             np.asarray(gt_frames, dtype=np.int64), gt_points, (metric,), cutoff)[metric]


def _loosened(limit):
    """``limit`` plus a margin for rounding: a bound computed in floating point may come out a few
    ulps above the distance it bounds, and must not prune a pair whose distance equals the limit."""
    return limit * (1 + 1e-9) + 1e-12


def nearest_resampled(pred_frames: np.ndarray, pred_points: np.ndarray, gt_frames: np.ndarray,
                      gt_points: np.ndarray, metrics: Sequence[str], cutoff: float
                      ) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``nearest_ground_truth`` on resampled points [P, n, 2] and [G, n, 2], for each of ``metrics``:
    steps 1 to 4 of the module docstring. Ties go to the lower ground-truth index, as when every pair
    is computed; a prediction with no ground truth within ``cutoff`` gets -1 and inf."""
    num_pred = len(pred_points)
    out = {m: (np.full(num_pred, -1, dtype=np.int64), np.full(num_pred, np.inf)) for m in metrics}
    if num_pred == 0 or len(gt_points) == 0:
        return out
    pred_box, gt_box = _boxes(pred_points), _boxes(gt_points)
    pred_index, gt_index = _candidate_pairs(pred_frames, pred_box, gt_frames, gt_box, cutoff)
    if len(pred_index) == 0:
        return out
    bounds = _lower_bounds(pred_points, gt_points, pred_box, gt_box, pred_index, gt_index, metrics)
    for metric in metrics:
        bound = bounds[metric]
        keep = bound <= _loosened(cutoff)
        p, g, bound = pred_index[keep], gt_index[keep], bound[keep]
        if len(p) == 0:
            continue
        order = np.lexsort((g, bound, p))
        p, g, bound = p[order], g[order], bound[order]
        head = np.r_[True, p[1:] != p[:-1]]
        exact = np.full(len(p), np.inf)
        exact[head] = polyline_distances(pred_points[p[head]], gt_points[g[head]], metric, cutoff)
        best = np.full(num_pred, np.inf)
        best[p[head]] = exact[head]
        later = ~head & (bound <= _loosened(np.minimum(best[p], cutoff)))
        if later.any():
            exact[later] = polyline_distances(pred_points[p[later]], gt_points[g[later]], metric, cutoff)
        computed = head | later
        p, g, exact = p[computed], g[computed], exact[computed]
        # Sort by (prediction, distance, gt index): the first row of each prediction is its
        # nearest ground truth, ties going to the lower index.
        order = np.lexsort((g, exact, p))
        first = order[np.r_[True, p[order][1:] != p[order][:-1]]]
        first = first[exact[first] <= cutoff]
        nearest, distance = out[metric]
        nearest[p[first]] = g[first]
        distance[p[first]] = exact[first]
    return out


def _boxes(points: np.ndarray) -> np.ndarray:
    """[P, n, 2] -> [P, 4]: xmin, ymin, xmax, ymax."""
    by_axis = np.ascontiguousarray(points.transpose(0, 2, 1))   # reducing a contiguous axis: 9x faster
    return np.concatenate([by_axis.min(axis=2), by_axis.max(axis=2)], axis=1)


def _candidate_pairs(pred_frames, pred_box, gt_frames, gt_box, cutoff):
    """All same-frame (prediction, ground truth) pairs whose bounding boxes are within ``cutoff``.

    The boxes are those of the resampled points, the very points the distances use,
    so the gap between two boxes is a lower bound of both distances. Where a frame has more than
    ``_TREE_MIN_GT`` ground truths, an R-tree of their boxes gives its predictions' candidates.
    """
    gt_order = np.argsort(gt_frames, kind="stable")
    sorted_frames = gt_frames[gt_order]
    first = np.searchsorted(sorted_frames, pred_frames, side="left")
    count = np.searchsorted(sorted_frames, pred_frames, side="right") - first
    treed = (count > _TREE_MIN_GT) & np.isfinite(cutoff)
    dense_count = np.where(treed, 0, count)
    pred_index = np.repeat(np.arange(len(pred_box)), dense_count)
    offsets = np.arange(dense_count.sum()) - np.repeat(np.cumsum(dense_count) - dense_count, dense_count)
    gt_index = gt_order[np.repeat(first, dense_count) + offsets]
    if treed.any():
        import shapely

        extra_pred, extra_gt = [pred_index], [gt_index]
        treed_preds = np.flatnonzero(treed)
        treed_preds = treed_preds[np.argsort(pred_frames[treed_preds], kind="stable")]
        frames = pred_frames[treed_preds]
        starts = np.flatnonzero(np.r_[True, frames[1:] != frames[:-1]])
        for preds in np.split(treed_preds, starts[1:]):
            gts = gt_order[first[preds[0]]:first[preds[0]] + count[preds[0]]]
            tree = shapely.STRtree(shapely.box(*gt_box[gts].T))
            grown = pred_box[preds] + np.array([-cutoff, -cutoff, cutoff, cutoff])
            query, found = tree.query(shapely.box(*grown.T))
            extra_pred.append(preds[query])
            extra_gt.append(gts[found])
        pred_index, gt_index = np.concatenate(extra_pred), np.concatenate(extra_gt)
    if np.isfinite(cutoff) and len(pred_index):
        a, b = pred_box[pred_index], gt_box[gt_index]
        gap = np.maximum(0.0, np.maximum(a[:, :2] - b[:, 2:], b[:, :2] - a[:, 2:]))
        keep = np.hypot(gap[:, 0], gap[:, 1]) <= cutoff
        pred_index, gt_index = pred_index[keep], gt_index[keep]
    return pred_index, gt_index


def _lower_bounds(pred_points: np.ndarray, gt_points: np.ndarray, pred_box: np.ndarray, gt_box: np.ndarray,
                  pred_index: np.ndarray, gt_index: np.ndarray, metrics: Sequence[str]) -> dict[str, np.ndarray]:
    """For each pair, a lower bound of its distance in each metric, O(n) per pair (module docstring, step 2)."""
    out = {m: np.empty(len(pred_index)) for m in metrics}
    for start in range(0, len(pred_index), _BOUND_CHUNK):
        p, g = pred_index[start:start + _BOUND_CHUNK], gt_index[start:start + _BOUND_CHUNK]
        a, b = pred_points[p], gt_points[g]
        to_gt_box, to_pred_box = _to_box(a, gt_box[g]), _to_box(b, pred_box[p])
        rows = slice(start, start + len(p))
        if "chamfer" in out:
            out["chamfer"][rows] = 0.5 * (to_gt_box.mean(axis=1) + to_pred_box.mean(axis=1))
        if "frechet" in out:
            out["frechet"][rows] = np.maximum(np.maximum(to_gt_box.max(axis=1), to_pred_box.max(axis=1)),
                                              _frechet_end_bound(a, b))
    return out


def _to_box(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """[C, n, 2] points, [C, 4] boxes -> [C, n]: each point's distance to its pair's box."""
    low, high = boxes[:, None, :2], boxes[:, None, 2:]
    gap = np.maximum(np.maximum(low - points, points - high), 0.0)
    return np.hypot(gap[..., 0], gap[..., 1])


def _frechet_end_bound(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[C, n, 2] x [C, m, 2] -> [C]: a lower bound of ``polyline_distances(a, b, "frechet")`` from the
    ends alone. A coupling pairs first with first and last with last (in one of the two directions
    of ``a``); where a polyline is closed it pairs the other's first and last points with the ring's
    start, whichever sample that is (``vmn.polyline_distance._ring_frechet``)."""
    a_ring, b_ring = is_closed(a), is_closed(b)
    ends = np.minimum(np.maximum(_norm(a[:, 0] - b[:, 0]), _norm(a[:, -1] - b[:, -1])),
                      np.maximum(_norm(a[:, 0] - b[:, -1]), _norm(a[:, -1] - b[:, 0])))
    if b_ring.any():   # the ground truth's ring is shifted (also when both are closed)
        r, o = b[b_ring, :-1], a[b_ring]
        ends[b_ring] = np.maximum(_norm(o[:, None, 0] - r), _norm(o[:, None, -1] - r)).min(axis=1)
    only_a = a_ring & ~b_ring
    if only_a.any():
        r, o = a[only_a, :-1], b[only_a]
        ends[only_a] = np.maximum(_norm(o[:, None, 0] - r), _norm(o[:, None, -1] - r)).min(axis=1)
    return ends


def _norm(v: np.ndarray) -> np.ndarray:
    return np.hypot(v[..., 0], v[..., 1])
