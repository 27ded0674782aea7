"""The map AP protocol's distances between polylines: Chamfer and Fréchet (README.md, "Map AP protocol").

- every polyline is resampled to ``NUM_SAMPLES`` (100) points evenly spaced along its length (by the
  callers: ``vmn.metrics.MapAP``, ``vmn.nearest_gt.nearest_ground_truth``);
- Chamfer = mean of the two directed mean nearest-point distances; Fréchet =
  discrete Fréchet distance (the paper's Algorithm 1), minimum over the two
  traversal directions;
- closed polylines (a crossing: the last point repeats the first) have no start: when
  either polyline of a pair is closed, Fréchet is also the minimum over every starting
  sample of the closed one (the 99 cyclic shifts of its resampled ring), so neither where
  a ring starts nor which way it runs changes its distance. Shifting one ring is enough
  when both are closed: a coupling of two rings pairs the other's first sample with some
  sample of this one, and cut there it is a coupling that one of these shifts tries.

A pair's distances are computed from its [n, m] table of point distances, O(n^2) per pair
([pairs, 100, 100] tables; the Fréchet dynamic programme runs over anti-diagonals, vectorized
across pairs, and only for pairs whose Hausdorff distance is within the cutoff).

A ring's starts are bounded as ``vmn.nearest_gt`` bounds a prediction's candidates: a coupling
pairs the other polyline's first and last points with the ring's start, so a start farther than
the threshold from either can never bring the pair within it, nor beat a start already computed
whose distance is below that gap. The start nearest to both ends goes first, and only the few
starts that could still do better follow it (about 3 of the 99, on 300 frames of noisy synthetic
crossings; 9 on the large-file benchmark's noisy ellipses).
"""
from __future__ import annotations

import numpy as np
import torch

METRICS = ("chamfer", "frechet")
NUM_SAMPLES = 100
_CHUNK_PAIRS = 256  # pairs per distance block: 256 x 100 x 100 float64 = 20 MB


def chamfer_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Chamfer distance between two point sets [N, 2] and [M, 2] (no resampling)."""
    return float(_chamfer(_pairwise(a[None], b[None]))[0])


def frechet_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Discrete Fréchet distance of two polylines [N, 2], [N, 2] in the given directions and
    from the given starts (``polyline_distances`` takes the protocol's minimum over them)."""
    return float(_frechet(_pairwise(a[None], b[None]))[0])


def polyline_distances(preds: np.ndarray, gts: np.ndarray, metric: str, cutoff: float = np.inf) -> np.ndarray:
    """Distances between paired resampled polylines [P, n, 2] and [P, n, 2] -> [P].

    Fréchet takes the better of the two directions of the prediction and, where either
    polyline is closed (its first and last points are equal), of every start of the
    closed one (the module docstring). A pair farther apart than ``cutoff`` gets a lower
    bound of its Fréchet distance that exceeds ``cutoff`` instead of the distance: any value
    above the cutoff serves the AP equally.
    """
    if metric not in METRICS:
        raise ValueError(f"metric: unknown metric {metric!r}; expected chamfer or frechet")
    out = np.empty(len(preds))
    for start in range(0, len(preds), _CHUNK_PAIRS):
        block = _pairwise(preds[start:start + _CHUNK_PAIRS], gts[start:start + _CHUNK_PAIRS])
        rows = slice(start, start + len(block))
        if metric == "chamfer":
            out[rows] = _chamfer(block)
            continue
        # Hausdorff, a lower bound of Fréchet from any start in either direction.
        bound = np.maximum(_nearest_of_each(block, 2).max(axis=1), _nearest_of_each(block, 1).max(axis=1))
        near = bound <= cutoff
        gt_ring, pred_ring = is_closed(gts[rows]), is_closed(preds[rows])
        linear = near & ~gt_ring & ~pred_ring
        if linear.any():
            close = block[linear]
            bound[linear] = np.minimum(_frechet(close), _frechet(close[:, ::-1, :]))
        # The closed polyline's samples are the columns that get shifted: a table with only
        # the prediction closed is transposed (Fréchet is symmetric).
        gt_shifted, pred_shifted = near & gt_ring, near & pred_ring & ~gt_ring
        if gt_shifted.any():
            bound[gt_shifted] = _ring_frechet(block[gt_shifted], cutoff)
        if pred_shifted.any():
            bound[pred_shifted] = _ring_frechet(block[pred_shifted].transpose(0, 2, 1), cutoff)
        out[rows] = bound
    return out


def check_metric(metric: str) -> None:
    if metric not in METRICS:
        raise ValueError(f"metric: unknown metric {metric!r}; expected chamfer or frechet")


def _pairwise(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """[P, N, 2] x [P, M, 2] -> [P, N, M] Euclidean distances between the points of each pair."""
    # torch's direct (not matrix-product) mode is several times faster than numpy
    # broadcasting here and gives bit-identical float64 results.
    return torch.cdist(torch.from_numpy(np.ascontiguousarray(a)), torch.from_numpy(np.ascontiguousarray(b)),
                       compute_mode="donot_use_mm_for_euclid_dist").numpy()


def is_closed(polylines: np.ndarray) -> np.ndarray:
    """[P, n, 2] -> [P] bool: the last point repeats the first (resampling keeps both ends)."""
    return np.all(polylines[:, 0] == polylines[:, -1], axis=1)


def _ring_frechet(d: np.ndarray, cutoff: float) -> np.ndarray:
    """Fréchet distance for each pair from its [R, n, m] distance table whose columns are a
    ring's samples (column m - 1 repeats column 0): the minimum over the ring's m - 1 starts
    and both directions of the rows' polyline.

    Started at sample t, the ring's samples are columns (t, t + 1, ..., t + m - 1) mod (m - 1),
    and a coupling pairs the rows' first and last points with sample t, so
    bound[t] = max(d[0, t], d[n - 1, t]) bounds that start's distance from below (in both
    directions). The start of least bound is computed first; after it, only starts whose
    bound is below both its distance and ``cutoff`` can do better or fall within the cutoff.
    Every distance within the cutoff is exact; one beyond it is the least of the computed
    distances and the others' bounds, a lower bound beyond the cutoff.
    """
    pairs, n, m = d.shape
    bound = np.maximum(d[:, 0, :m - 1], d[:, n - 1, :m - 1])                      # [R, m - 1]
    computed = np.zeros_like(bound, dtype=bool)
    computed[np.arange(pairs), bound.argmin(axis=1)] = True
    out = np.full(pairs, np.inf)
    _min_over_starts(d, *np.nonzero(computed), out)
    later = ~computed & (bound < out[:, None]) & (bound <= cutoff)
    _min_over_starts(d, *np.nonzero(later), out)
    computed |= later
    return np.minimum(out, np.where(computed, np.inf, bound).min(axis=1))


def _min_over_starts(d: np.ndarray, pair: np.ndarray, start: np.ndarray, out: np.ndarray) -> None:
    """out[p] = min(out[p], Fréchet of pair p with its ring started at sample t, both directions)."""
    _, n, m = d.shape
    for first in range(0, len(pair), _CHUNK_PAIRS):
        p, t = pair[first:first + _CHUNK_PAIRS], start[first:first + _CHUNK_PAIRS]
        columns = (t[:, None] + np.arange(m)[None, :]) % (m - 1)                       # [C, m]
        shifted = d[p[:, None, None], np.arange(n)[None, :, None], columns[:, None, :]]
        np.minimum.at(out, p, np.minimum(_frechet(shifted), _frechet(shifted[:, ::-1, :])))


def _chamfer(d: np.ndarray) -> np.ndarray:
    return 0.5 * (_nearest_of_each(d, 2).mean(axis=1) + _nearest_of_each(d, 1).mean(axis=1))


def _nearest_of_each(d: np.ndarray, axis: int) -> np.ndarray:
    """``d.min(axis)`` of a [P, n, m] distance table, by torch: a minimum is exact, so the same
    numbers, and about 10 times faster than numpy's over a last axis of 100."""
    return torch.from_numpy(d).amin(dim=axis).numpy()


def _frechet(d: np.ndarray) -> np.ndarray:
    """Discrete Fréchet distance for each pair from its [P, N, M] distance table.

    ca[i, j] = max(min(ca[i-1, j], ca[i-1, j-1], ca[i, j-1]), d[i, j]). The cells of
    one anti-diagonal i + j = k depend only on the two anti-diagonals before it, so
    the table is first re-laid by anti-diagonal ([P, N + M - 1, N], cells outside
    the table set to inf) and each anti-diagonal is then filled for all pairs in one
    vectorized step. Row 0 of each diagonal buffer is an inf border standing for i = -1.
    """
    pairs, n, m = d.shape
    length = n + m - 1
    # diagonals[p, i + j, i] = d[p, i, j], written through a strided view of it (no index arrays).
    diagonals = np.full((pairs, length, n), np.inf)
    item = diagonals.itemsize
    np.lib.stride_tricks.as_strided(diagonals, (pairs, n, m), (length * n * item, (n + 1) * item, n * item))[...] = d
    # Three buffers in turn; column 0 of each stays inf.
    before_last, last, current = (np.full((pairs, n + 1), np.inf) for _ in range(3))
    last[:, 1:] = diagonals[:, 0]
    for k in range(1, length):
        cells = current[:, 1:]
        np.minimum(last[:, :-1], last[:, 1:], out=cells)       # ca[i-1, j], ca[i, j-1]
        np.minimum(cells, before_last[:, :-1], out=cells)      # ca[i-1, j-1]
        np.maximum(cells, diagonals[:, k], out=cells)
        before_last, last, current = last, current, before_last
    return last[:, n].copy()
