"""Samples -> padded tensors the model reads (the forecaster's map encoding lives here).

A batch is a dict of tensors (B samples, H history steps, N neighbours, F future
steps, P polylines, V vertices per polyline):

- ``history``         [B, H, 4]     x, y, cos(heading), sin(heading), agent frame, metres
- ``history_valid``   [B, H]        bool
- ``neighbors``       [B, N, H, 4]  like ``history``
- ``neighbors_valid`` [B, N, H]     bool; a padded neighbour is invalid at every step
- ``map``             [B, P, V, MAP_FEATURES] per-vertex features (below); absent without a map
- ``map_valid``       [B, P]        bool
- ``future``          [B, F, 2]     ground truth, when the samples have it

Per-vertex map features: x, y, the unit direction to the next vertex (dx, dy),
the vertex's score, the element's instance score, and a one-hot of its label
over ``LABELS``. Ground truth has scores 1.0; predicted maps bring their own, so
the model can learn how far to trust an element.

Each element is resampled to V vertices evenly spaced by arc length, and the P
elements nearest to the agent are kept (distance from the agent to the element's
segments, not to its vertices: a long lane drawn with two points passes right by
the agent although both its vertices are far away).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from forecasting.samples import ForecastSample
from vmn.types import LABELS, VectorMap

MAP_FEATURES = 6 + len(LABELS)


def encode_history(states: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """[..., H, 3] x, y, heading -> [..., H, 4] x, y, cos, sin; invalid steps all zero."""
    out = np.concatenate([states[..., :2], np.cos(states[..., 2:3]), np.sin(states[..., 2:3])], axis=-1)
    return np.where(valid[..., None], out, 0.0)


def resample_with_scores(points: np.ndarray, scores: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """n vertices evenly spaced by arc length, and the per-vertex scores interpolated there."""
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    if arc[-1] <= 0:
        return np.repeat(points[:1], n, axis=0), np.full(n, scores[0])
    targets = np.linspace(0.0, arc[-1], n)
    xy = np.stack([np.interp(targets, arc, points[:, 0]), np.interp(targets, arc, points[:, 1])], axis=1)
    return xy, np.interp(targets, arc, scores)


def distance_to_origin(points: np.ndarray) -> float:
    """Distance from (0, 0) to the polyline ``points`` [N, 2] (its segments; one point is a point)."""
    if len(points) == 1:
        return float(np.hypot(*points[0]))
    start, step = points[:-1], np.diff(points, axis=0)
    length2 = np.maximum((step ** 2).sum(axis=1), 1e-12)
    along = np.clip(-(start * step).sum(axis=1) / length2, 0.0, 1.0)
    closest = start + along[:, None] * step
    return float(np.min(np.hypot(closest[:, 0], closest[:, 1])))


def encode_map(vector_map: VectorMap, max_polylines: int, points_per_polyline: int) -> tuple[np.ndarray, np.ndarray]:
    """A map (already in the agent frame) -> ([P, V, MAP_FEATURES], valid [P])."""
    features = np.zeros((max_polylines, points_per_polyline, MAP_FEATURES), dtype=np.float32)
    valid = np.zeros(max_polylines, dtype=bool)
    elements = vector_map.elements
    if not elements:
        return features, valid
    distance = [distance_to_origin(e.points) for e in elements]
    for slot, index in enumerate(np.argsort(distance, kind="stable")[:max_polylines]):
        element = elements[index]
        scores = element.point_scores if element.point_scores is not None else np.ones(len(element.points))
        xy, vertex_scores = resample_with_scores(element.points, scores, points_per_polyline)
        step = np.diff(xy, axis=0, append=xy[-1:] + (xy[-1:] - xy[-2:-1]))
        direction = step / np.maximum(np.linalg.norm(step, axis=1, keepdims=True), 1e-9)
        features[slot, :, 0:2] = xy
        features[slot, :, 2:4] = direction
        features[slot, :, 4] = vertex_scores
        features[slot, :, 5] = element.score
        features[slot, :, 6 + LABELS.index(element.label)] = 1.0
        valid[slot] = True
    return features, valid


def collate(samples: Sequence[ForecastSample], max_neighbors: int, max_polylines: int,
            points_per_polyline: int, with_future: bool = True) -> dict[str, torch.Tensor]:
    """Stack samples into one batch (see the module docstring)."""
    if len(samples) == 0:
        raise ValueError("collate: no samples")
    has_map = {s.map is not None for s in samples}
    if len(has_map) > 1:
        raise ValueError("collate: some samples have a map and some do not; use one map source per batch")
    b, h = len(samples), samples[0].history.shape[0]
    neighbors = np.zeros((b, max_neighbors, h, 4), dtype=np.float32)
    neighbors_valid = np.zeros((b, max_neighbors, h), dtype=bool)
    for i, s in enumerate(samples):
        n = min(len(s.neighbors), max_neighbors)
        neighbors[i, :n] = encode_history(s.neighbors[:n], s.neighbors_valid[:n])
        neighbors_valid[i, :n] = s.neighbors_valid[:n]
    batch = {
        "history": torch.from_numpy(np.stack([encode_history(s.history, s.history_valid) for s in samples])
                                    .astype(np.float32)),
        "history_valid": torch.from_numpy(np.stack([s.history_valid for s in samples])),
        "neighbors": torch.from_numpy(neighbors),
        "neighbors_valid": torch.from_numpy(neighbors_valid),
    }
    if has_map == {True}:
        encoded = [encode_map(s.map, max_polylines, points_per_polyline) for s in samples]
        batch["map"] = torch.from_numpy(np.stack([e[0] for e in encoded]))
        batch["map_valid"] = torch.from_numpy(np.stack([e[1] for e in encoded]))
    if with_future:
        batch["future"] = torch.from_numpy(np.stack([s.future for s in samples]).astype(np.float32))
    return batch


def index_batch(batch: dict[str, torch.Tensor], index: torch.Tensor) -> dict[str, torch.Tensor]:
    return {key: value[index] for key, value in batch.items()}


# The features that change sign when a sample is mirrored across its agent's heading (y -> -y):
# y and sin(heading) of histories, y and the direction's dy of map vertices, y of the future.
MIRRORED_COLUMNS = {"history": (1, 3), "neighbors": (1, 3), "map": (1, 3), "future": (1,)}


def mirrored(batch: dict[str, torch.Tensor], flip: torch.Tensor) -> dict[str, torch.Tensor]:
    """``batch`` with the samples where ``flip`` [B] is True mirrored left to right.

    A mirrored sample is as plausible as the original for the model: the same motion on
    the mirrored road, with traffic on the other side, so training on both teaches
    the map's geometry rather than which side of the agent things tend to be.
    """
    out = dict(batch)
    for key, columns in MIRRORED_COLUMNS.items():
        if key not in batch:
            continue
        sign = torch.ones(batch[key].shape[-1], dtype=batch[key].dtype)
        sign[list(columns)] = -1.0
        where = flip.view(-1, *[1] * (batch[key].dim() - 1))
        out[key] = torch.where(where, batch[key] * sign, batch[key])
    return out
