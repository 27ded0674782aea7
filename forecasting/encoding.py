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
- ``bev``             [B, T, C]     float16, the mapper's BEV features at T agent-frame points
                                    (``bev_tokens.py``); only for a forecaster that reads them
- ``bev_valid``       [B, T]        bool; False where a point lies outside the mapper's window
- ``bev_points``      [B, T, 2]     those points, agent frame, metres (the same for every sample
                                    until mirroring flips their y)

Per-vertex map features: x, y, the unit direction to the next vertex (dx, dy),
the vertex's score, the element's instance score, and a one-hot of its label
over ``LABELS``. Ground truth has scores 1.0; predicted maps bring their own, so
the model can learn how far to trust an element.

With ``window_sides`` each map also brings the four sides of its perception window as
elements of no class (an all-zero one-hot, scores 0): where every line stops because the
window ends, not because the road does.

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
from forecasting.transforms import apply, check_finite
from vmn.types import LABELS, VectorMap, Window

MAP_FEATURES = 6 + len(LABELS)
# Samples whose maps ``collate`` encodes at once. A batch of up to this many is encoded exactly as
# one call of ``encode_maps`` would; a larger one chunk by chunk, and since ``_resample`` lays a
# call's polylines on one arc-length axis, its last bits then follow the chunks.
MAP_CHUNK = 4096
WINDOW_SIDE_LABEL = -1   # the label index of a window side: no class, so its one-hot stays zero


def encode_history(states: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """[..., H, 3] x, y, heading -> [..., H, 4] x, y, cos, sin; invalid steps all zero."""
    out = np.concatenate([states[..., :2], np.cos(states[..., 2:3]), np.sin(states[..., 2:3])], axis=-1)
    return np.where(valid[..., None], out, 0.0)


def _flatten(maps: Sequence[VectorMap], window_sides: bool = False) -> dict[str, np.ndarray]:
    """Every element of every map in flat arrays: points [N, 2] with per-point element ids and
    scores, and per element its map index, start offset, instance score and label index (and
    with ``window_sides`` each map's window sides after all of them)."""
    elements = [element for vector_map in maps for element in vector_map.elements]
    e = len(elements)
    owner = np.repeat(np.arange(len(maps)), [len(vector_map.elements) for vector_map in maps])
    points = [element.points for element in elements]
    counts = np.fromiter(map(len, points), dtype=np.int64, count=e)
    start = np.zeros(e, dtype=np.int64)
    np.cumsum(counts[:-1], out=start[1:])
    point_scores = np.ones(int(counts.sum()))
    for i in [i for i, element in enumerate(elements) if element.point_scores is not None]:
        point_scores[start[i]:start[i] + counts[i]] = elements[i].point_scores
    label_index = {label: i for i, label in enumerate(LABELS)}
    flat = {"points": np.concatenate(points) if elements else np.zeros((0, 2)),
            "point_scores": point_scores, "element_of_point": np.repeat(np.arange(e), counts),
            "start": start, "count": counts, "owner": owner,
            "score": np.fromiter((element.score for element in elements), dtype=np.float64, count=e),
            "label": np.fromiter((label_index[element.label] for element in elements), dtype=np.int64, count=e)}
    return _with_window_sides(flat, maps) if window_sides else flat


def window_side_segments(window: Window) -> np.ndarray:
    """The four sides of ``window`` -> [4, 2, 2]: each a segment from one corner to the next."""
    corners = np.array([[window.xmin, window.ymin], [window.xmax, window.ymin],
                        [window.xmax, window.ymax], [window.xmin, window.ymax]])
    return np.stack([corners, np.roll(corners, -1, axis=0)], axis=1)


def _with_window_sides(flat: dict[str, np.ndarray], maps: Sequence[VectorMap]) -> dict[str, np.ndarray]:
    """``flat`` with each map's window sides appended as elements (label ``WINDOW_SIDE_LABEL``,
    scores 0). They follow all the maps' own elements; ``_encode_flat`` orders by map anyway."""
    if not maps:
        return flat
    sides = np.concatenate([window_side_segments(vector_map.window) for vector_map in maps])   # [4M, 2, 2]
    first_point, first_element = len(flat["points"]), len(flat["count"])
    n = len(sides)
    return {"points": np.concatenate([flat["points"], sides.reshape(-1, 2)]),
            "point_scores": np.concatenate([flat["point_scores"], np.zeros(2 * n)]),
            "element_of_point": np.concatenate([flat["element_of_point"], first_element + np.repeat(np.arange(n), 2)]),
            "start": np.concatenate([flat["start"], first_point + 2 * np.arange(n)]),
            "count": np.concatenate([flat["count"], np.full(n, 2, dtype=np.int64)]),
            "owner": np.concatenate([flat["owner"], np.repeat(np.arange(len(maps)), 4)]),
            "score": np.concatenate([flat["score"], np.zeros(n)]),
            "label": np.concatenate([flat["label"], np.full(n, WINDOW_SIDE_LABEL, dtype=np.int64)])}


def _flatten_in_agent_frames(samples: Sequence[ForecastSample], window_sides: bool = False) -> dict[str, np.ndarray]:
    """``_flatten([s.map for s in samples], window_sides)``, to the bit, without building each agent-frame map:
    each frame's ego map (shared by its samples) is flattened once, and its points are moved
    into each sample's agent frame in one product (``apply`` on them all gives each point the
    bits it gets element by element)."""
    flat_of: dict[int, dict[str, np.ndarray]] = {}
    parts = []
    for sample in samples:
        check_finite(sample.agent_from_ego)
        flat = flat_of.get(id(sample.ego_map))
        if flat is None:
            flat = flat_of[id(sample.ego_map)] = _flatten([sample.ego_map], window_sides)
        parts.append(flat)
    elements = np.fromiter((len(part["count"]) for part in parts), dtype=np.int64, count=len(parts))   # [B]
    points = np.fromiter((len(part["points"]) for part in parts), dtype=np.int64, count=len(parts))    # [B]
    point_offset = np.repeat(np.cumsum(points) - points, elements)     # [E] where each map's points begin
    moved = [apply(sample.agent_from_ego, part["points"]) for sample, part in zip(samples, parts)]
    return {"points": np.concatenate(moved) if len(moved) else np.zeros((0, 2)),
            "point_scores": np.concatenate([part["point_scores"] for part in parts]),
            "element_of_point": np.repeat(np.arange(int(elements.sum())), np.concatenate(
                [part["count"] for part in parts])),
            "start": np.concatenate([part["start"] for part in parts]) + point_offset,
            "count": np.concatenate([part["count"] for part in parts]),
            "owner": np.repeat(np.arange(len(parts)), elements),
            "score": np.concatenate([part["score"] for part in parts]),
            "label": np.concatenate([part["label"] for part in parts])}


def distances_to_origin(points: np.ndarray, element_of_point: np.ndarray, start: np.ndarray) -> np.ndarray:
    """Per element, the distance from (0, 0) to its polyline (its segments; one point is a point).

    points [N, 2] of all elements one after another, element_of_point [N], start [E] -> [E].
    """
    distance = np.hypot(points[:, 0], points[:, 1])
    same = element_of_point[1:] == element_of_point[:-1]          # segment i -> i + 1 inside one element
    begin, step = points[:-1][same], np.diff(points, axis=0)[same]
    along = np.clip(-(begin * step).sum(axis=1) / np.maximum((step ** 2).sum(axis=1), 1e-12), 0.0, 1.0)
    closest = begin + along[:, None] * step
    segment_first = np.flatnonzero(same)
    distance[segment_first] = np.minimum(distance[segment_first], np.hypot(closest[:, 0], closest[:, 1]))
    return np.minimum.reduceat(distance, start) if len(start) else np.zeros(0)


def _resample(flat: dict[str, np.ndarray], chosen: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The ``chosen`` elements resampled to n vertices evenly spaced by arc length -> ([C, n, 2], scores [C, n]).

    All polylines are laid end to end on one arc-length axis, one metre apart, so that a
    single ``np.interp`` per coordinate resamples them all. A polyline of zero length
    becomes n copies of its first point.
    """
    points, element_of_point, start = flat["points"], flat["element_of_point"], flat["start"]
    segment = np.linalg.norm(np.diff(points, axis=0), axis=1)
    segment[element_of_point[1:] != element_of_point[:-1]] = 0.0
    arc = np.concatenate([[0.0], np.cumsum(segment)])
    length = arc[start + flat["count"] - 1] - arc[start]                                     # [E]
    element_offset = np.cumsum(np.concatenate([[0.0], length[:-1] + 1.0]))                  # [E]
    axis = arc - arc[start][element_of_point] + element_offset[element_of_point]            # increasing
    targets = element_offset[chosen, None] + np.linspace(0.0, 1.0, n) * length[chosen, None]  # [C, n]
    xy = np.stack([np.interp(targets, axis, points[:, 0]), np.interp(targets, axis, points[:, 1])], axis=-1)
    scores = np.interp(targets, axis, flat["point_scores"])
    degenerate = length[chosen] <= 0
    first = start[chosen[degenerate]]
    xy[degenerate] = points[first][:, None]
    scores[degenerate] = flat["point_scores"][first][:, None]
    return xy, scores


def encode_maps(maps: Sequence[VectorMap], max_polylines: int, points_per_polyline: int,
                forward_classes: Sequence[str] = ()) -> tuple[np.ndarray, np.ndarray]:
    """Maps (each already in its agent's frame) -> ([B, P, V, MAP_FEATURES], valid [B, P]).

    Each map keeps its P elements nearest to the origin (ties in element order), nearest first.
    Elements of ``forward_classes`` whose last vertex lies behind their first (smaller x, the
    agent's heading being +x) are reversed, so that they run the way the agent drives.
    """
    return _encode_flat(_flatten(maps), len(maps), max_polylines, points_per_polyline, forward_classes)


def _encode_flat(flat: dict[str, np.ndarray], b: int, max_polylines: int, points_per_polyline: int,
                 forward_classes: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """``encode_maps`` of the ``b`` maps whose elements ``flat`` holds (``_flatten``)."""
    p, v = max_polylines, points_per_polyline
    features = np.zeros((b, p, v, MAP_FEATURES), dtype=np.float32)
    valid = np.zeros((b, p), dtype=bool)
    if len(flat["count"]) == 0:
        return features, valid
    distance = distances_to_origin(flat["points"], flat["element_of_point"], flat["start"])
    order = np.lexsort((distance, flat["owner"]))                   # by map, then nearest; stable
    owner = flat["owner"][order]
    rank = np.arange(len(order)) - np.searchsorted(owner, owner)    # position within its map
    keep = rank < p
    chosen, owner, rank = order[keep], owner[keep], rank[keep]
    xy, vertex_scores = _resample(flat, chosen, v)                  # [C, V, 2], [C, V]
    if len(forward_classes):
        turned = np.isin(flat["label"][chosen], [LABELS.index(label) for label in forward_classes])
        backward = turned & (xy[:, -1, 0] < xy[:, 0, 0])             # [C]
        xy[backward], vertex_scores[backward] = xy[backward, ::-1], vertex_scores[backward, ::-1]
    step = np.concatenate([np.diff(xy, axis=1), xy[:, -1:] - xy[:, -2:-1]], axis=1)
    direction = step / np.maximum(np.linalg.norm(step, axis=-1, keepdims=True), 1e-9)
    # The chosen elements' features side by side, then into their slots in one scatter.
    chosen_features = np.zeros((len(chosen), v, MAP_FEATURES), dtype=np.float32)
    chosen_features[:, :, 0:2] = xy
    chosen_features[:, :, 2:4] = direction
    chosen_features[:, :, 4] = vertex_scores
    chosen_features[:, :, 5] = flat["score"][chosen, None]
    classed = flat["label"][chosen] != WINDOW_SIDE_LABEL                                 # [C]
    chosen_features[np.flatnonzero(classed), :, 6 + flat["label"][chosen[classed]]] = 1.0
    slot = owner * p + rank
    features.reshape(b * p, v, MAP_FEATURES)[slot] = chosen_features
    valid.reshape(b * p)[slot] = True
    return features, valid


def collate(samples: Sequence[ForecastSample], max_neighbors: int, max_polylines: int,
            points_per_polyline: int, with_future: bool = True,
            forward_classes: Sequence[str] = (), bev_points: np.ndarray | None = None,
            window_sides: bool = False) -> dict[str, torch.Tensor]:
    """Stack samples into one batch (see the module docstring; ``forward_classes`` as in
    ``encode_maps``; ``window_sides``: each map's window sides, drawn in its ego frame and moved
    into the agent's like its elements, join them).

    ``bev_points`` [T, 2]: the points the samples' BEV features were read at; given, every sample
    must carry them (``bev_tokens.with_bev``)."""
    if len(samples) == 0:
        raise ValueError("collate: no samples")
    has_map = {s.ego_map is not None for s in samples}
    if len(has_map) > 1:
        raise ValueError("collate: some samples have a map and some do not; use one map source per batch")
    b, h = len(samples), samples[0].history.shape[0]
    neighbors = np.zeros((b, max_neighbors, h, 3))
    neighbors_valid = np.zeros((b, max_neighbors, h), dtype=bool)
    for i, s in enumerate(samples):
        n = min(len(s.neighbors), max_neighbors)
        neighbors[i, :n] = s.neighbors[:n]
        neighbors_valid[i, :n] = s.neighbors_valid[:n]
    history_valid = np.stack([s.history_valid for s in samples])
    batch = {
        "history": torch.from_numpy(encode_history(np.stack([s.history for s in samples]), history_valid)
                                    .astype(np.float32)),
        "history_valid": torch.from_numpy(history_valid),
        "neighbors": torch.from_numpy(encode_history(neighbors, neighbors_valid).astype(np.float32)),
        "neighbors_valid": torch.from_numpy(neighbors_valid),
    }
    if has_map == {True}:
        features = np.zeros((b, max_polylines, points_per_polyline, MAP_FEATURES), dtype=np.float32)
        valid = np.zeros((b, max_polylines), dtype=bool)
        # A chunk at a time: a training split's half a million agent-frame maps at once do not
        # fit in memory.
        for first in range(0, b, MAP_CHUNK):
            chunk = samples[first:first + MAP_CHUNK]
            features[first:first + len(chunk)], valid[first:first + len(chunk)] = _encode_flat(
                _flatten_in_agent_frames(chunk, window_sides), len(chunk), max_polylines, points_per_polyline,
                forward_classes)
        batch["map"], batch["map_valid"] = torch.from_numpy(features), torch.from_numpy(valid)
    if bev_points is not None:
        if any(s.bev is None or len(s.bev) != len(bev_points) for s in samples):
            raise ValueError(f"collate: every sample needs BEV features at the forecaster's {len(bev_points)} points")
        batch["bev"] = torch.from_numpy(np.stack([s.bev for s in samples]))
        batch["bev_valid"] = torch.from_numpy(np.stack([s.bev_valid for s in samples]))
        batch["bev_points"] = torch.from_numpy(np.broadcast_to(bev_points.astype(np.float32),
                                                               (b, *bev_points.shape)).copy())
    if with_future:
        batch["future"] = torch.from_numpy(np.stack([s.future for s in samples]).astype(np.float32))
    return batch


def index_batch(batch: dict[str, torch.Tensor], index: torch.Tensor) -> dict[str, torch.Tensor]:
    return {key: value[index] for key, value in batch.items()}


# The features that change sign when a sample is mirrored across its agent's heading (y -> -y):
# y and sin(heading) of histories, y and the direction's dy of map vertices, y of the future, y of
# the points the BEV features were read at (``mirrored`` masks the features themselves).
MIRRORED_COLUMNS = {"history": (1, 3), "neighbors": (1, 3), "map": (1, 3), "future": (1,), "bev_points": (1,)}


def mirrored(batch: dict[str, torch.Tensor], flip: torch.Tensor) -> dict[str, torch.Tensor]:
    """``batch`` with the samples where ``flip`` [B] is True mirrored left to right.

    A mirrored sample is as plausible as the original for the model: the same motion on
    the mirrored road, with traffic on the other side, so training on both teaches
    the map's geometry rather than which side of the agent things tend to be.
    """
    out = dict(batch)
    if "bev_valid" in batch:
        # A CNN's channels are not mirror-symmetric (one answers to a line turning left, another
        # to one turning right), so a mirrored sample would read features of the unmirrored road:
        # it reads none, and the BEV attention learns from unmirrored samples only.
        out["bev_valid"] = batch["bev_valid"] & ~flip.view(-1, 1)
    for key, columns in MIRRORED_COLUMNS.items():
        if key not in batch:
            continue
        sign = torch.ones(batch[key].shape[-1], dtype=batch[key].dtype, device=batch[key].device)
        sign[list(columns)] = -1.0
        where = flip.view(-1, *[1] * (batch[key].dim() - 1))
        out[key] = torch.where(where, batch[key] * sign, batch[key])
    return out
