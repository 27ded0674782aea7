"""Temporal consistency of a sequence of maps: does the map flicker from frame to frame?

VectorMapNet maps every frame on its own, so two consecutive maps of one scene may disagree
about the same road. ``temporal_consistency(maps, poses, gts)`` measures how much, for any maps
with frame ids ``<scene>/<index>`` (README, "Map files") and the ego pose of every frame (world
<- ego, 4 x 4; ``Frame.ego_pose`` of a dataset, since a maps file carries no poses).

**Pairs.** A scene's frames, ordered by index (a number, else the text), form consecutive pairs
(a, b); a scene's last frame has no next frame. The pairs are consecutive among the frames given.

**One frame.** a's elements are moved into b's ego frame by ``b_from_a = inv(pose_b) @ pose_a``
(map points lie at z = 0 of their ego frame; the moved points' x, y are kept), so a world that
moves rigidly with all its poses gives the same numbers.

**The window edge.** Both frames' elements are cut to the part of the ground that both windows
see: an element is clipped to its own frame's window, moved into the other frame and clipped to
that frame's window (``vmn.geometry.clip_polyline``; a closed outline is clipped as an area, as
ground-truth crossings are), and b's parts are moved back into b's frame. What lies outside the
overlap cannot persist and is not counted. A part shorter than ``min_length`` (0.5 m) after the
cut is left out on both sides (the slivers along the overlap's edge); an element that the cut
splits into several parts counts each part.

**Matching**, per class, by the map AP rule (``vmn.metrics``): a's parts ranked by score
(ties in frame and element order); each part's nearest part of b (Chamfer distance by default,
on the protocol's 100 resampled points, ``vmn.nearest_gt.nearest_ground_truth``) is fixed first; it
is a match when that distance is within ``threshold`` (1.0 m) and that part of b is not yet
matched.

**Reported**, per class and pooled over the classes (all pairs of all scenes together):

- ``persistence``: matched parts of a / parts of a, the share of elements that persist to the
  next frame. An element in alternate frames is never matched (it has no next-frame partner),
  so a map of one steady element and one that moves between two places every frame scores 1/2.
- ``displacement``: the mean distance (m, the matching distance) between matched parts: a map
  shifted sideways by +d and -d in alternate frames, its lines parallel to the motion, scores
  2 d (while 2 d is within the threshold). The distance is the protocol's, on 100 samples per
  part, so two parts of one line whose ends differ a little (a window's cut, a jittered end) sit
  a few centimetres apart; the ground truth's own displacement shows that floor.
- ``C-AP``, with ground truth: a consistency-aware AP in the spirit of MapTracker's C-mAP
  (Chen et al., ECCV 2024). MapTracker gives predictions and ground truth track ids and, per
  threshold, turns a true positive into a false positive when its ground-truth track was matched
  before by another prediction track. Maps here carry no ids, so both tracks are built with the
  matching above: a prediction of b continues the predictions of a matched to it (its *track
  predecessors*), and a ground-truth element of b continues the ground-truth elements of a
  matched to it (its *ground-truth predecessors*; ground truth matched against ground truth).
  Per class and AP threshold t, the AP's own matching (``map_ap``: full elements, frame by
  frame) gives each true positive p of frame b its ground-truth element g. p stays a true
  positive under C-AP when g has no ground-truth predecessor (g enters the view, or b is the
  scene's first frame), or when some track predecessor of p was a true positive at t matched
  to a ground-truth predecessor of g; otherwise it counts as a false positive. The check looks
  one frame back: a detection missed in a, or carried by another track in a, costs the frame
  after it; it does not look further back as MapTracker does. Ranking, precision envelope and
  the number of ground-truth elements are the AP's, so C-AP <= AP. C-AP = AP for a static map
  (the same world elements every frame, the ego moving) whose elements stay true or false
  positives from frame to frame, as a copy of the ground truth or one offset the same way every
  frame does; a static map still loses a little where the window's move changes an element's
  standing (a line whose missing stretch leaves the view turns true positive). A class's C-AP is the mean
  over thresholds, C-mAP the mean over the classes with ground truth, as for AP; ``AP`` and
  ``mAP`` are reported beside them and equal ``map_ap``'s.

The ground truth's own persistence and displacement (``ground_truth``) are the floor a
re-extracted map reaches: the synthetic extractor simplifies every frame's lines anew.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from vmn.geometry import clip_polyline, polyline_length
from vmn.metrics import DEFAULT_THRESHOLDS, precision_envelope_ap
from vmn.nearest_gt import nearest_ground_truth
from vmn.polyline_distance import METRICS
from vmn.types import MAP_CLASSES, VectorMap

#: Metres: the matching distance of persistence, displacement and the C-AP's tracks.
DEFAULT_THRESHOLD = 1.0
#: Metres: parts shorter than this after the cut to the two windows' overlap are left out.
DEFAULT_MIN_LENGTH = 0.5


def split_frame_id(frame_id: str) -> tuple[str, int | str]:
    """``<scene>/<index>`` -> (scene, index): the index as an int when it is a number (zero-padded
    or a timestamp), else the text; a ValueError for an id without a scene part."""
    scene, slash, index = frame_id.rpartition("/")
    if not slash or not scene or not index:
        raise ValueError(f"frame_id: {frame_id!r} is not <scene>/<index>; consistency needs each frame's "
                         "scene and its place in it")
    return scene, int(index) if index.isdigit() else index


def scene_sequences(frame_ids: Sequence[str]) -> dict[str, list[str]]:
    """The frame ids of each scene in order of their index, scenes in order of first appearance."""
    scenes: dict[str, list[tuple]] = {}
    for frame_id in frame_ids:
        scene, index = split_frame_id(frame_id)
        scenes.setdefault(scene, []).append((isinstance(index, str), index, frame_id))
    # Numbers sort before text (the flag first), so an int is never compared with a str.
    return {scene: [frame_id for *_, frame_id in sorted(items)] for scene, items in scenes.items()}


def temporal_consistency(maps: Sequence[VectorMap], poses: Mapping[str, np.ndarray],
                         gts: Sequence[VectorMap] | None = None, *, threshold: float = DEFAULT_THRESHOLD,
                         metric: str = "chamfer", thresholds: Sequence[float] = DEFAULT_THRESHOLDS,
                         classes: Sequence[str] = MAP_CLASSES, min_length: float = DEFAULT_MIN_LENGTH) -> dict:
    """Persistence, displacement and (with ``gts``) C-AP of ``maps`` (the module docstring).

    Args:
        maps: one ``VectorMap`` per frame, ids ``<scene>/<index>``, ego frame.
        poses: frame id -> [4, 4] world <- ego pose, for every frame of ``maps``.
        gts: the ground truth of the same frames, for AP and C-AP (and the ground truth's own
            persistence); without it those entries are None.
        threshold: metres, the matching distance of persistence, displacement and the tracks.
        metric: ``chamfer`` or ``frechet``, for every matching.
        thresholds: metres, the AP thresholds of AP and C-AP.
        classes: the classes to report.
        min_length: metres, parts shorter than this after the cut to the overlap are left out.

    Returns:
        ``{"per_class": {cls: {"persistence", "displacement" (m), "num_parts", "num_persisting",
        "AP", "C-AP", "by_threshold": {"0.5": {"AP", "C-AP"}, ...}}}, "persistence",
        "displacement", "num_parts", "num_persisting", "mAP", "C-mAP", "ground_truth":
        {"per_class": {cls: {"persistence", "displacement", "num_parts", "num_persisting"}},
        "persistence", "displacement", "num_parts", "num_persisting"} or None, "num_scenes",
        "num_pairs", "threshold", "metric", "thresholds", "min_length"}``. A share or mean over
        nothing (no parts, no match, no ground truth of the class) is None.
    """
    settings = _Settings(threshold, metric, tuple(float(t) for t in thresholds), tuple(classes), min_length)
    maps = list(maps)
    frame_ids = _frame_ids(maps, "maps")
    if gts is not None:
        gts = list(gts)
        gt_ids = _frame_ids(gts, "gts")
        if set(gt_ids) != set(frame_ids):
            missing = sorted(set(gt_ids) ^ set(frame_ids))
            raise ValueError(f"frame ids do not match: maps and gts differ in {len(missing)} frames "
                             f"(e.g. {missing[0]!r})")
        frame_ids = gt_ids   # the AP's frame order, so that ties rank as map_ap ranks them
    transforms = _pair_transforms(frame_ids, poses)
    order = {frame_id: i for i, frame_id in enumerate(frame_ids)}
    pairs = [(order[a], order[b]) for a, b, _ in transforms]
    moves = [move for *_, move in transforms]
    by_id = {m.frame_id: m for m in maps}
    pred_maps = [by_id[frame_id] for frame_id in frame_ids]
    gt_maps = None if gts is None else [{m.frame_id: m for m in gts}[frame_id] for frame_id in frame_ids]
    per_class, gt_per_class = {}, {}
    for label in settings.classes:
        pred = _Elements.gather(pred_maps, label)
        pred_links = _persistence(pred, pred_maps, pairs, moves, settings)
        entry = pred_links.summary()
        entry.update(AP=None, **{"C-AP": None}, by_threshold=None)
        if gt_maps is not None:
            truth = _Elements.gather(gt_maps, label)
            gt_links = _persistence(truth, gt_maps, pairs, moves, settings)
            gt_per_class[label] = gt_links.summary()
            if len(truth.lines):
                entry.update(_consistency_ap(pred, truth, pred_links, gt_links, settings))
        per_class[label] = entry
    result = {"per_class": per_class, **_pooled(per_class)}
    scored = [e for e in per_class.values() if e["AP"] is not None]
    result["mAP"] = float(np.mean([e["AP"] for e in scored])) if scored else None
    result["C-mAP"] = float(np.mean([e["C-AP"] for e in scored])) if scored else None
    result["ground_truth"] = None if gt_maps is None else {"per_class": gt_per_class, **_pooled(gt_per_class)}
    result.update(num_scenes=len(scene_sequences(frame_ids)), num_pairs=len(pairs), threshold=settings.threshold,
                  metric=settings.metric, thresholds=list(settings.thresholds), min_length=settings.min_length)
    return result


@dataclass(frozen=True)
class _Settings:
    threshold: float      # m
    metric: str
    thresholds: tuple     # m, the AP thresholds
    classes: tuple
    min_length: float     # m

    def __post_init__(self):
        if self.metric not in METRICS:
            raise ValueError(f"metric: unknown metric {self.metric!r}; expected chamfer or frechet")
        if not (np.isfinite(self.threshold) and self.threshold > 0):
            raise ValueError(f"threshold: need a positive finite distance (m), got {self.threshold}")
        if not self.thresholds or any(not np.isfinite(t) or t <= 0 for t in self.thresholds):
            raise ValueError(f"thresholds: need positive finite distances (m), got {list(self.thresholds)}")
        if not (np.isfinite(self.min_length) and self.min_length >= 0):
            raise ValueError(f"min_length: need a finite length >= 0 (m), got {self.min_length}")
        if not self.classes:
            raise ValueError("classes: need at least one class")


@dataclass
class _Elements:
    """One class's elements over all frames, in frame order then map order (``map_ap``'s order).

    frame [E] int (index into the frame list), scores [E], lines E x [N, 2] ego frame, closed [E]
    bool, first [F + 1] int: the elements of frame f are first[f]:first[f + 1].
    """

    frame: np.ndarray
    scores: np.ndarray
    lines: list
    closed: np.ndarray
    first: np.ndarray

    @classmethod
    def gather(cls, maps: Sequence[VectorMap], label: str) -> "_Elements":
        frame, scores, lines, closed, counts = [], [], [], [], []
        for index, vector_map in enumerate(maps):
            elements = vector_map.of_class(label)
            counts.append(len(elements))
            for element in elements:
                frame.append(index)
                scores.append(element.score)
                lines.append(element.points)
                closed.append(element.is_closed)
        return cls(np.array(frame, dtype=np.int64), np.array(scores, dtype=np.float64), lines,
                   np.array(closed, dtype=bool), np.concatenate([[0], np.cumsum(counts)]).astype(np.int64))


@dataclass
class _Links:
    """The matching of one class's parts over all pairs: its counts and the element links it makes.

    num_parts, num_persisting: a's parts and those matched; distances [num_persisting] m;
    successors: element index in a -> set of element indices in b matched to its parts;
    predecessors: the reverse.
    """

    num_parts: int
    distances: np.ndarray
    successors: dict
    predecessors: dict

    def summary(self) -> dict:
        persisting = len(self.distances)
        return {"persistence": persisting / self.num_parts if self.num_parts else None,
                "displacement": float(self.distances.mean()) if persisting else None,
                "num_parts": self.num_parts, "num_persisting": persisting}


def _persistence(elements: _Elements, maps: Sequence[VectorMap], pairs, moves, settings: _Settings) -> _Links:
    """Cut every pair's elements to the overlap of its windows, in b's frame, and match a's parts to b's."""
    src = {"pair": [], "owner": [], "score": [], "lines": []}
    dst = {"pair": [], "owner": [], "lines": []}
    for k, ((a, b), b_from_a) in enumerate(zip(pairs, moves)):
        window_a, window_b = maps[a].window, maps[b].window
        a_from_b = np.linalg.inv(b_from_a)
        for i in range(elements.first[a], elements.first[a + 1]):
            for part in _overlap(elements.lines[i], elements.closed[i], window_a, window_b, b_from_a):
                if polyline_length(part) >= settings.min_length:
                    src["pair"].append(k)
                    src["owner"].append(i)
                    src["score"].append(elements.scores[i])
                    src["lines"].append(part)
        for j in range(elements.first[b], elements.first[b + 1]):
            for part in _overlap(elements.lines[j], elements.closed[j], window_b, window_a, a_from_b):
                part = _moved(part, b_from_a)
                if polyline_length(part) >= settings.min_length:
                    dst["pair"].append(k)
                    dst["owner"].append(j)
                    dst["lines"].append(part)
    src_pair, dst_pair = np.array(src["pair"], dtype=np.int64), np.array(dst["pair"], dtype=np.int64)
    nearest, distance = nearest_ground_truth(src_pair, src["lines"], dst_pair, dst["lines"], settings.metric,
                                             cutoff=settings.threshold)
    matched = _greedy(np.array(src["score"]), nearest, distance, settings.threshold)
    successors, predecessors, distances = {}, {}, []
    for s in np.flatnonzero(matched):
        i, j = src["owner"][s], dst["owner"][nearest[s]]
        successors.setdefault(i, set()).add(j)
        predecessors.setdefault(j, set()).add(i)
        distances.append(distance[s])
    return _Links(len(src["lines"]), np.array(distances, dtype=np.float64), successors, predecessors)


def _consistency_ap(pred: _Elements, truth: _Elements, pred_links: _Links, gt_links: _Links,
                    settings: _Settings) -> dict:
    """AP and C-AP of one class per threshold, and their means over the thresholds."""
    nearest, distance = nearest_ground_truth(pred.frame, pred.lines, truth.frame, truth.lines, settings.metric,
                                             cutoff=max(settings.thresholds))
    order = np.argsort(-pred.scores, kind="stable")
    by_threshold = {}
    for threshold in settings.thresholds:
        true_positive = _greedy(pred.scores, nearest, distance, threshold)
        consistent = true_positive.copy()
        for p in np.flatnonzero(true_positive):
            gt_before = gt_links.predecessors.get(int(nearest[p]))
            if not gt_before:
                continue
            consistent[p] = any(true_positive[q] and int(nearest[q]) in gt_before
                                for q in pred_links.predecessors.get(int(p), ()))
        by_threshold[str(threshold)] = {"AP": precision_envelope_ap(true_positive[order], len(truth.lines)),
                                        "C-AP": precision_envelope_ap(consistent[order], len(truth.lines))}
    return {"AP": float(np.mean([v["AP"] for v in by_threshold.values()])),
            "C-AP": float(np.mean([v["C-AP"] for v in by_threshold.values()])), "by_threshold": by_threshold}


def _greedy(scores: np.ndarray, nearest: np.ndarray, distance: np.ndarray, threshold: float) -> np.ndarray:
    """[P] bool: the AP rule's true positives (``vmn.metrics.average_precision``): in order of score,
    a prediction whose fixed nearest target is within ``threshold`` takes it if it is free."""
    taken = np.zeros(max(int(nearest.max(initial=-1)) + 1, 1), dtype=bool)
    out = np.zeros(len(scores), dtype=bool)
    for i in np.argsort(-np.asarray(scores), kind="stable"):
        if distance[i] <= threshold and not taken[nearest[i]]:
            taken[nearest[i]] = True
            out[i] = True
    return out


def _pooled(per_class: dict) -> dict:
    """Persistence and displacement over all classes' parts together."""
    parts = sum(e["num_parts"] for e in per_class.values())
    persisting = sum(e["num_persisting"] for e in per_class.values())
    moved = sum(e["displacement"] * e["num_persisting"] for e in per_class.values() if e["num_persisting"])
    return {"persistence": persisting / parts if parts else None,
            "displacement": moved / persisting if persisting else None,
            "num_parts": parts, "num_persisting": persisting}


def _overlap(points: np.ndarray, closed: bool, own, other, other_from_own: np.ndarray) -> list[np.ndarray]:
    """The parts of a polyline (own ego frame) inside both windows, in the other frame."""
    out = []
    for piece in clip_polyline(points, own, closed_as_polygon=closed):
        out.extend(clip_polyline(_moved(piece, other_from_own), other, closed_as_polygon=closed))
    return out


def _moved(points: np.ndarray, transform: np.ndarray) -> np.ndarray:
    """[N, 2] points at z = 0 mapped by a [4, 4] rigid transform -> their [N, 2] x, y."""
    return points @ transform[:2, :2].T + transform[:2, 3]


def _frame_ids(maps: Sequence[VectorMap], name: str) -> list[str]:
    ids = [m.frame_id for m in maps]
    if not ids:
        raise ValueError(f"{name}: no frames")
    if len(set(ids)) != len(ids):
        raise ValueError(f"{name}: duplicate frame ids")
    return ids


def _pair_transforms(frame_ids: Sequence[str], poses: Mapping[str, np.ndarray]) -> list[tuple]:
    """(a, b, b_from_a [4, 4]) for every consecutive pair of every scene."""
    out = []
    for sequence in scene_sequences(frame_ids).values():
        for a, b in zip(sequence[:-1], sequence[1:]):
            out.append((a, b, np.linalg.inv(_pose(poses, b)) @ _pose(poses, a)))
    return out


def _pose(poses: Mapping[str, np.ndarray], frame_id: str) -> np.ndarray:
    if frame_id not in poses:
        raise ValueError(f"poses: no ego pose for frame {frame_id!r}")
    pose = np.asarray(poses[frame_id], dtype=np.float64)
    if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
        raise ValueError(f"poses[{frame_id!r}]: expected a finite 4 x 4 world <- ego matrix, got shape {pose.shape}")
    return pose
