"""The lanes the planner can drive in, read from the map under test in the ego frame
(x forward, y left): each lane's centre line and half width (its corridor), the lane the ego
is on, and the drivable area the corridors cover.

A map's own ``centerline`` elements are its lanes. Without them (the mapper's classes are
``ped_crossing``, ``divider`` and ``boundary``), lanes are found at the ego's cross-section
(x = 0): two neighbouring lines a lane width apart there bound a lane, whose centre runs
midway between them. This is not ``vmn.lanes.derive_lane_centres``, which finds every lane of
a map by casting rays from stations along each line, for the forecaster: the planner needs
only the lanes through the ego's cross-section, joins lines that a map cuts into pieces so
that a centre does not stop at each cut, and keeps each lane's width for its corridor.
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import shapely

from sim.closedloop.paths import arc_length, extended
from vmn.geometry import resample_polyline
from vmn.lanes import LINE_CLASSES
from vmn.types import VectorMap

if TYPE_CHECKING:
    from sim.closedloop.planner import PlannerConfig

MIN_LANE_LENGTH = 1.0   # m: a shorter centre line is a fragment, not a lane
MIN_LANE_AHEAD = 5.0    # m of the ego's lane ahead of it for the lane to be followed


def lane_centerlines(vector_map: VectorMap | None, cfg: PlannerConfig) -> list[np.ndarray]:
    """Lane centre lines in the ego frame, each ordered forward (increasing x on average)."""
    return [centre for centre, _ in lane_corridors(vector_map, cfg)]


def lane_corridors(vector_map: VectorMap | None, cfg: PlannerConfig) -> list[tuple[np.ndarray, float]]:
    """``(centre line, half width)`` of each lane: the half width is half the gap between the
    two lines bounding the lane at the ego (at most ``cfg.drivable_half_width``, which is also
    what a map's own ``centerline`` elements get), so a 3 m lane is not taken for a 4 m one."""
    if vector_map is None:
        return []
    elements = [e for e in vector_map.elements if e.score >= cfg.min_element_score]
    corridors = [(e.points, cfg.drivable_half_width) for e in elements if e.label == "centerline"]
    if not corridors:
        corridors = _centres_between_lines([e.points for e in elements if e.label in LINE_CLASSES], cfg)
    return [(_pointing_forward(line), min(half, cfg.drivable_half_width)) for line, half in corridors
            if len(line) >= 2 and arc_length(line) > MIN_LANE_LENGTH]


def ego_lane(centerlines: list[np.ndarray], cfg: PlannerConfig) -> np.ndarray | None:
    """The lane the ego drives on, from the point nearest the ego on and resampled every metre:
    of the centre lines (each continued by the lines that follow it) within
    ``cfg.max_lane_distance`` of the ego and pointing its way, the nearest; None when there is
    no such lane, or it ends within ``MIN_LANE_AHEAD`` of the ego."""
    best, best_distance = None, cfg.max_lane_distance
    for first in range(len(centerlines)):
        dense = _chained(first, centerlines, cfg)
        nearest = int(np.argmin(np.hypot(dense[:, 0], dense[:, 1])))
        if nearest == len(dense) - 1:
            continue
        tangent = dense[nearest + 1] - dense[nearest]
        aligned = tangent[0] / (np.linalg.norm(tangent) + 1e-9) > 0.7
        distance = float(np.hypot(*dense[nearest]))
        if aligned and distance < best_distance:
            best, best_distance = dense[nearest:], distance
    return best if best is not None and arc_length(best) > MIN_LANE_AHEAD else None


def drivable_area(corridors: list[tuple[np.ndarray, float]], cfg: PlannerConfig):
    """The union of the corridors (each centre buffered by its half width), continued straight
    ``cfg.path_length`` metres past each centre's end as the reference path is; prepared for
    the many point queries of scoring."""
    area = shapely.union_all([shapely.LineString(extended(centre, arc_length(centre) + cfg.path_length))
                              .buffer(half, cap_style="flat") for centre, half in corridors])
    shapely.prepare(area)
    return area


def _pointing_forward(line: np.ndarray) -> np.ndarray:
    """``line`` ordered the way the ego drives: by its direction where it passes closest to the
    ego, not by its end points, which a hairpin or roundabout brings back behind the start."""
    nearest = int(np.argmin(np.hypot(line[:, 0], line[:, 1])))
    tangent = line[min(nearest + 1, len(line) - 1)] - line[max(nearest - 1, 0)]
    return line if tangent[0] >= 0 else line[::-1]


def _centres_between_lines(lines: list[np.ndarray], cfg: PlannerConfig) -> list[tuple[np.ndarray, float]]:
    """Lane centres (with half the lane's width) from the lines that cross the ego's
    cross-section (x = 0): two neighbouring lines a lane width apart bound a lane, whose centre
    runs midway between them, each point of one line paired with its nearest point on the
    other (so the centre follows curves). Of a line that folds back on itself (``_piece_through``)
    only the piece that crosses x = 0 where the pair does bounds the lane."""
    lines = _joined(lines, cfg.successor_gap, cfg.max_join_turn)
    crossings = sorted((y, k) for k, line in enumerate(lines) for y in _crossings_at(line, 0.0))
    centres = []
    for (y_a, a), (y_b, b) in zip(crossings[:-1], crossings[1:]):
        if a != b and cfg.min_lane_width <= y_b - y_a <= cfg.max_lane_width:
            centre = _midline(_piece_through(lines[a], y_a, cfg.max_join_turn),
                              _piece_through(lines[b], y_b, cfg.max_join_turn), y_a, cfg)
            if centre is not None:
                centres.append((centre, (y_b - y_a) / 2))
    return centres


def _joined(lines: list[np.ndarray], gap: float, max_turn: float) -> list[np.ndarray]:
    """Lines whose ends meet (within ``gap``) and continue each other (turning by at most
    ``max_turn`` rad) joined into one: maps cut a divider or boundary where a lane segment
    ends (highway-env's straight and curved pieces), and a lane centre derived from the pieces
    would stop at each cut. Where several lines meet at one point (the tip of an on-ramp's
    gore: the road edge, the ramp's edge and the dashed line that follows), the straightest
    continuation is joined; the ramp's edge, which turns back, is not."""
    lines = [np.asarray(line, dtype=np.float64) for line in lines if len(line) >= 2]
    while (join := _straightest_join(lines, gap, max_turn)) is not None:
        i, j, line = join
        lines[i] = line
        del lines[j]
    return lines


def _straightest_join(lines: list[np.ndarray], gap: float, max_turn: float
                      ) -> tuple[int, int, np.ndarray] | None:
    """The pair (i, j) where an end of line i meets an end of line j with the smallest turn
    (at most ``max_turn``), and the two as one line; None when no ends meet so."""
    best, best_cos = None, np.cos(max_turn)
    for i, a in enumerate(lines):
        for j, b in enumerate(lines):
            if i == j:
                continue
            for first, second in ((a, b), (a, b[::-1]), (a[::-1], b), (a[::-1], b[::-1])):
                if np.hypot(*(first[-1] - second[0])) >= gap:
                    continue
                cos = _cos_between(first[-1] - first[-2], second[1] - second[0])
                if cos >= best_cos:
                    best, best_cos = (i, j, np.vstack([first, second[1:]])), cos
    return best


def _cos_between(u: np.ndarray, v: np.ndarray) -> float:
    return float(np.dot(u, v) / (np.linalg.norm(u) * np.linalg.norm(v) + 1e-12))


def _piece_through(line: np.ndarray, y: float, max_turn: float) -> np.ndarray:
    """The piece of ``line`` that crosses x = 0 at ``y``, between the vertices nearest it either
    side where the line folds back (turns by more than ``max_turn`` rad at one vertex), fold
    vertices included; the whole line when it does not fold. Boundaries are the outline of the
    drivable area, cut by the map's window, so one line can bound several lanes: the edge of a
    road that an on-ramp joins runs out to the gore's tip, turns there and comes back along the
    ramp's edge; where a road starts inside the window, its two edges and the line across its
    start are one line. A lane beside one piece is bounded by that piece alone: taken whole,
    the line led the lane's centre round the gore's tip and back along the ramp (proc_road,
    episode seed 737399), or from the road's start to its other edge (merge, at its start)."""
    distinct = line[np.r_[True, np.hypot(*np.diff(line, axis=0).T) > 1e-6]]
    if len(distinct) < 3:
        return line
    line = distinct
    x0, x1 = line[:-1, 0], line[1:, 0]
    hit = np.flatnonzero((np.minimum(x0, x1) <= 0.0) & (np.maximum(x0, x1) > 0.0))
    if not len(hit):
        return line
    t = -x0[hit] / (x1[hit] - x0[hit])
    segment = int(hit[np.argmin(np.abs(line[hit, 1] + t * (line[hit + 1, 1] - line[hit, 1]) - y))])
    steps = np.diff(line, axis=0)
    cos = np.einsum("ij,ij->i", steps[:-1], steps[1:]) / (np.linalg.norm(steps[:-1], axis=1)
                                                          * np.linalg.norm(steps[1:], axis=1))
    folds = np.flatnonzero(cos < np.cos(max_turn)) + 1          # vertex indices
    start = max([0, *folds[folds <= segment]])
    stop = min([len(line) - 1, *folds[folds > segment]])
    return line[start:stop + 1]


def _midline(line_a: np.ndarray, line_b: np.ndarray, y_a: float, cfg: PlannerConfig) -> np.ndarray | None:
    """Midpoints between ``line_a`` (sampled every ``station_spacing`` m, forward of x = 0 and a
    little behind, from where it crosses x = 0 at ``y_a``) and its nearest points on ``line_b``,
    while they stay a lane width apart."""
    a, b = shapely.LineString(line_a), shapely.LineString(line_b)
    # The crossing itself: a line can cross x = 0 more than once (a hairpin).
    at_ego = a.project(shapely.Point(0.0, y_a))
    ahead = a.interpolate(min(at_ego + 1.0, a.length))
    forward = shapely.get_x(ahead) >= shapely.get_x(a.interpolate(at_ego))
    stations = np.arange(at_ego - 10.0, a.length, cfg.station_spacing) if forward else \
        np.arange(at_ego + 10.0, 0.0, -cfg.station_spacing)
    stations = stations[(stations >= 0.0) & (stations <= a.length)]
    points_a = shapely.line_interpolate_point(a, stations)
    points_b = shapely.line_interpolate_point(b, shapely.line_locate_point(b, points_a))
    gap = shapely.distance(points_a, points_b)
    inside = (gap >= 0.8 * cfg.min_lane_width) & (gap <= 1.2 * cfg.max_lane_width)
    if not inside.any():
        return None
    # The first unbroken run of stations a lane width apart.
    first = int(np.argmax(inside))
    stop = None if inside[first:].all() else first + int(np.argmin(inside[first:]))
    xy_a = shapely.get_coordinates(points_a[first:stop])
    xy_b = shapely.get_coordinates(points_b[first:stop])
    centre = 0.5 * (xy_a + xy_b)
    return centre if len(centre) >= 3 else None


def _crossings_at(line: np.ndarray, x: float) -> list[float]:
    """The y of each point where ``line`` crosses the vertical line at ``x``."""
    x0, x1 = line[:-1, 0], line[1:, 0]
    hit = (np.minimum(x0, x1) <= x) & (np.maximum(x0, x1) > x)
    t = (x - x0[hit]) / (x1[hit] - x0[hit])
    return list(line[:-1, 1][hit] + t * (line[1:, 1][hit] - line[:-1, 1][hit]))


def _chained(first: int, centerlines: list[np.ndarray], cfg: PlannerConfig) -> np.ndarray:
    """Centre line ``first`` followed by the lines that continue it (starting within
    ``cfg.successor_gap`` of its end), resampled every metre: a map cuts a lane into segments
    (highway-env's lanes end where a curve starts), the ego drives across the joins."""
    chain, used = [centerlines[first]], {first}
    while sum(arc_length(c) for c in chain) < cfg.path_length:
        end = chain[-1][-1]
        following = [k for k, c in enumerate(centerlines)
                     if k not in used and np.hypot(*(c[0] - end)) < cfg.successor_gap]
        if not following:
            break
        used.add(following[0])
        chain.append(centerlines[following[0]])
    line = np.vstack(chain)
    line = line[np.r_[True, np.hypot(*np.diff(line, axis=0).T) > 1e-6]]
    return resample_polyline(line, max(int(np.ceil(arc_length(line))) + 1, 2))
