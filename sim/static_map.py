"""The static world of one scene in the suite's world frame (x east, y north, metres).

This is the sim border for geometry: highway-env draws y downward, so every
point is mirrored once here, ``(x, y) -> (x, -y)``, and headings negated.

A ``StaticMap`` holds what both the ground truth and the sensors are made from:
- ``centerlines``: every lane's centre line, in travel direction;
- ``dividers``: painted lines between two drivable surfaces (de-duplicated: where
  two lanes paint the same edge only one line survives; connector lanes inside
  junction boxes carry no paint, so no divider crosses a junction);
- ``edge_lines``: painted lines with no drivable surface beyond them (they lie on
  the boundary);
- ``crossings``: pedestrian crossings, closed rectangles across the road, on
  junction approaches and at mid-block places (highway-env has none);
- ``surfaces``: lane surface polygons and junction areas; their union is the
  drivable area, and ``boundaries`` are its outline rings;
- ``paint``: [Q, 4, 2] quads of paint on the ground (dashes with highway-env's
  3 m on / 4.33 m period pattern, solid lines, zebra bars) for the sensors;
- ``clutter``: [M, 6] roadside boxes (x, y, yaw, length, width, height).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import shapely
from highway_env.road.lane import LineType, StraightLane
from scipy.spatial import cKDTree

from sim.roads import RoadScene

SAMPLE_STEP = 1.0          # metres between lane samples
STRIPE_PERIOD = 4.33       # highway-env LaneGraphics.STRIPE_SPACING
STRIPE_LENGTH = 3.0        # highway-env LaneGraphics.STRIPE_LENGTH
LINE_WIDTH = 0.15          # painted line width (highway-env draws 0.3 m; real lines are 0.10-0.15 m)
DEDUP_DISTANCE = 0.3       # two painted edges closer than this are one line
CROSSING_WIDTH = (3.0, 4.0)
ZEBRA_BAR, ZEBRA_GAP = 0.5, 0.5
CLUTTER_KINDS = np.array([   # length, width, height: pole, bin, bush/tree, sign post
    [0.3, 0.3, 4.0], [0.7, 0.7, 1.1], [1.6, 1.6, 3.0], [0.2, 0.8, 2.2]])


@dataclass
class StaticMap:
    centerlines: list[np.ndarray] = field(default_factory=list)
    dividers: list[np.ndarray] = field(default_factory=list)
    divider_dashed: list[bool] = field(default_factory=list)
    edge_lines: list[np.ndarray] = field(default_factory=list)
    crossings: list[np.ndarray] = field(default_factory=list)
    surfaces: list[np.ndarray] = field(default_factory=list)
    boundaries: list[np.ndarray] = field(default_factory=list)
    paint: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 2)))
    clutter: np.ndarray = field(default_factory=lambda: np.zeros((0, 6)))

    def drivable(self):
        """The drivable area as one shapely geometry."""
        polygons = shapely.make_valid(shapely.polygons([shapely.linearrings(s) for s in self.surfaces]))
        return shapely.union_all(polygons).buffer(0.02).buffer(-0.02)

    # -- storage: each list of polylines becomes (concatenated points, end offsets) --
    LISTS = ("centerlines", "dividers", "edge_lines", "crossings", "surfaces", "boundaries")

    def to_arrays(self, prefix: str = "map_") -> dict[str, np.ndarray]:
        out = {}
        for name in self.LISTS:
            items = getattr(self, name)
            out[f"{prefix}{name}_points"] = (np.concatenate(items) if items else np.zeros((0, 2))).astype(np.float64)
            out[f"{prefix}{name}_ends"] = np.cumsum([len(p) for p in items]).astype(np.int64)
        out[f"{prefix}divider_dashed"] = np.array(self.divider_dashed, dtype=bool)
        out[f"{prefix}paint"] = self.paint.astype(np.float32)
        out[f"{prefix}clutter"] = self.clutter.astype(np.float32)
        return out

    @classmethod
    def from_arrays(cls, arrays, prefix: str = "map_") -> "StaticMap":
        lists = {}
        for name in cls.LISTS:
            points, ends = arrays[f"{prefix}{name}_points"], arrays[f"{prefix}{name}_ends"]
            lists[name] = np.split(points, ends[:-1]) if len(ends) else []
        return cls(**lists, divider_dashed=list(arrays[f"{prefix}divider_dashed"]),
                   paint=np.asarray(arrays[f"{prefix}paint"], np.float64),
                   clutter=np.asarray(arrays[f"{prefix}clutter"], np.float64))


def to_world(points) -> np.ndarray:
    """highway-env coordinates (y down) -> world frame (y up)."""
    points = np.array(points, dtype=np.float64)
    points[..., 1] *= -1
    return points


def build_static_map(scene: RoadScene, rng: np.random.Generator, crossings_per_km: float,
                     junction_crossing_prob: float, clutter_per_100m: float, paint: bool = True) -> StaticMap:
    """The scene's map and the clutter beside its roads. ``paint``: also the quads of its painted
    lines and zebra bars, which only rendered sensors read (drawing none changes nothing else)."""
    lanes = scene.network.lanes_list()
    indices = [(a, b, i) for a, targets in scene.network.graph.items() for b, ls in targets.items()
               for i in range(len(ls))]
    static = StaticMap()
    edges = []  # (points world, dashed, outward normal world [N, 2])
    for lane in lanes:
        s = _samples(lane)
        width = lane.width_at(0.0)
        center = to_world([lane.position(v, 0.0) for v in s])
        left = to_world([lane.position(v, -width / 2) for v in s])
        right = to_world([lane.position(v, width / 2) for v in s])
        static.centerlines.append(center)
        static.surfaces.append(np.concatenate([left, right[::-1], left[:1]]))
        for side, edge in ((0, left), (1, right)):
            kind = lane.line_types[side] if lane.line_types else LineType.NONE
            if kind != LineType.NONE:
                edges.append((edge, kind == LineType.STRIPED, edge - center))
    static.surfaces += [np.concatenate([to_world(a), to_world(a[:1])]) for a in scene.junction_areas]
    if scene.name == "intersection":  # highway-env's junction box: the hull of the lanes inside it
        inner = [static.surfaces[k] for k, (a, _, _) in enumerate(indices) if a.startswith("ir")]
        if inner:
            hull = shapely.convex_hull(shapely.MultiPoint(np.concatenate(inner)))
            static.surfaces.append(np.asarray(hull.exterior.coords))
    drivable = static.drivable()
    shapely.prepare(drivable)
    _paint_lines(static, edges, drivable)
    static.boundaries = [np.asarray(r.coords) for p in _polygons(drivable)
                         for r in [p.exterior, *p.interiors] if r.length > 1.0]
    _add_crossings(static, scene, lanes, indices, drivable, rng, crossings_per_km, junction_crossing_prob)
    if paint:
        static.paint = _paint_quads(static)
    static.clutter = _clutter(static, drivable, rng, clutter_per_100m)
    return static


def _samples(lane) -> np.ndarray:
    if isinstance(lane, StraightLane):
        n = max(int(np.ceil(lane.length / 10.0)), 1) + 1
    else:
        n = max(int(np.ceil(lane.length / SAMPLE_STEP)), 1) + 1
    return np.linspace(0.0, lane.length, n)


def _polygons(geometry) -> list:
    if geometry.geom_type == "Polygon":
        return [geometry]
    return [g for g in getattr(geometry, "geoms", []) if g.geom_type == "Polygon"]


def _densify(points: np.ndarray, step: float = 0.5) -> np.ndarray:
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.linspace(0.0, arc[-1], max(int(np.ceil(arc[-1] / step)), 1) + 1)
    return np.stack([np.interp(t, arc, points[:, 0]), np.interp(t, arc, points[:, 1])], axis=1)


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) index ranges where ``mask`` is True."""
    padded = np.concatenate([[False], mask, [False]]).astype(np.int8)
    change = np.flatnonzero(np.diff(padded))
    return list(zip(change[::2], change[1::2]))


def _paint_lines(static: StaticMap, edges, drivable) -> None:
    """De-duplicate painted lane edges, then split them into dividers and edge lines."""
    accepted: list[np.ndarray] = []
    tree = None
    for points, dashed, outward in edges:
        dense = _densify(points)
        normal = np.stack([np.interp(np.linspace(0, 1, len(dense)), np.linspace(0, 1, len(points)), outward[:, k])
                           for k in range(2)], axis=1)
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-9)
        fresh = np.ones(len(dense), dtype=bool)
        if tree is not None:
            distance, _ = tree.query(dense, distance_upper_bound=DEDUP_DISTANCE)
            fresh = ~np.isfinite(distance)
        probe = dense + 0.8 * normal
        beyond = shapely.contains_xy(drivable, probe[:, 0], probe[:, 1])
        for start, stop in _runs(fresh):
            piece, between = dense[start:stop], beyond[start:stop]
            for a, b in _runs(between):
                _keep(static.dividers, piece[a:b], static.divider_dashed, dashed)
            for a, b in _runs(~between):
                _keep(static.edge_lines, piece[a:b])
            accepted.append(piece)
        if accepted:
            tree = cKDTree(np.concatenate(accepted))


def _keep(target: list, piece: np.ndarray, flags: list | None = None, flag: bool = False) -> None:
    if len(piece) >= 2 and np.linalg.norm(piece[-1] - piece[0]) > 1.0:
        target.append(np.asarray(shapely.simplify(shapely.LineString(piece), 0.02).coords))
        if flags is not None:
            flags.append(bool(flag))


def _add_crossings(static, scene, lanes, indices, drivable, rng, per_km, junction_prob) -> None:
    by_index = dict(zip(indices, lanes))
    junctions = [shapely.Polygon(to_world(a)) for a in scene.junction_areas]
    candidates = []
    for index in scene.approach_lanes:
        lane = by_index.get(index)
        if lane is not None and rng.random() < junction_prob:
            candidates.append((lane, lane.length - 2.5 - CROSSING_WIDTH[1] / 2))
    straight = [lane for lane in lanes if isinstance(lane, StraightLane) and lane.length > 40]
    total = sum(lane.length for lane in straight)
    for _ in range(int(rng.poisson(per_km * total / 1000.0 / max(_mean_lanes(scene), 1.0)))):
        weights = np.array([lane.length for lane in straight]) / total
        lane = straight[int(rng.choice(len(straight), p=weights))]
        candidates.append((lane, float(rng.uniform(15.0, lane.length - 15.0))))
    centres = []
    for lane, s in candidates:
        if s <= 2.0:
            continue
        width = float(rng.uniform(*CROSSING_WIDTH))
        p = to_world(lane.position(s, 0.0))
        heading = -lane.heading_at(s)
        along, across = np.array([np.cos(heading), np.sin(heading)]), np.array([-np.sin(heading), np.cos(heading)])
        extents = [_extent(p + k * along * width / 2, across, drivable) for k in (-1, 0, 1)]
        if any(e is None for e in extents):
            continue
        lo, hi = max(e[0] for e in extents), min(e[1] for e in extents)
        if hi - lo < 2.5 or max(abs(e[0] - lo) + abs(e[1] - hi) for e in extents) > 1.0:
            continue  # not a straight cross-section: on a curve or at a junction mouth
        if any(np.linalg.norm(p - c) < 12.0 for c in centres):
            continue
        ring = np.array([p + along * width / 2 + across * lo, p + along * width / 2 + across * hi,
                         p - along * width / 2 + across * hi, p - along * width / 2 + across * lo])
        polygon = shapely.Polygon(ring)
        if any(polygon.intersects(j) for j in junctions):
            continue
        centres.append(p)
        static.crossings.append(np.concatenate([ring, ring[:1]]))


def _mean_lanes(scene) -> float:
    counts = [len(ls) for targets in scene.network.graph.values() for ls in targets.values()]
    return float(np.mean(counts)) if counts else 1.0


def _extent(point, across, drivable, reach: float = 30.0, step: float = 0.1):
    """The drivable interval [lo, hi] along ``across`` through ``point``, or None."""
    t = np.arange(-reach, reach + step / 2, step)
    probe = point + t[:, None] * across
    inside = shapely.contains_xy(drivable, probe[:, 0], probe[:, 1])
    middle = len(t) // 2
    if not inside[middle]:
        return None
    lo = middle
    while lo > 0 and inside[lo - 1]:
        lo -= 1
    hi = middle
    while hi < len(t) - 1 and inside[hi + 1]:
        hi += 1
    if lo == 0 or hi == len(t) - 1:
        return None
    return float(t[lo]), float(t[hi])


def _line_quads(points: np.ndarray, dashed: bool) -> list[np.ndarray]:
    dense = _densify(points, 0.5)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
    on = (arc % STRIPE_PERIOD) < STRIPE_LENGTH if dashed else np.ones(len(dense), dtype=bool)
    quads = []
    for i in range(len(dense) - 1):
        if not (on[i] and on[i + 1]):
            continue
        d = dense[i + 1] - dense[i]
        n = np.array([-d[1], d[0]]) / max(np.linalg.norm(d), 1e-9) * LINE_WIDTH / 2
        quads.append(np.array([dense[i] + n, dense[i + 1] + n, dense[i + 1] - n, dense[i] - n]))
    return quads


def _paint_quads(static: StaticMap) -> np.ndarray:
    quads = []
    for line, dashed in zip(static.dividers, static.divider_dashed):
        quads += _line_quads(line, dashed)
    for line in static.edge_lines:
        quads += _line_quads(line, False)
    for ring in static.crossings:
        a, b, c, _ = ring[:4]  # a->b across the road, b->c along it
        across = b - a
        span = np.linalg.norm(across)
        unit = across / span
        along = c - b
        for t in np.arange(ZEBRA_GAP / 2, span - ZEBRA_BAR, ZEBRA_BAR + ZEBRA_GAP):
            p0 = a + unit * t + along * 0.05
            quads.append(np.array([p0, p0 + unit * ZEBRA_BAR, p0 + unit * ZEBRA_BAR + along * 0.9,
                                   p0 + along * 0.9]))
    return np.array(quads) if quads else np.zeros((0, 4, 2))


def _clutter(static: StaticMap, drivable, rng, per_100m: float) -> np.ndarray:
    boxes = []
    for ring in static.boundaries:
        dense = _densify(ring, 1.0)
        if len(dense) < 3:
            continue
        count = int(rng.poisson(per_100m * (len(dense) - 1) / 100.0))
        for k in rng.integers(0, len(dense) - 1, size=count):
            d = dense[k + 1] - dense[k]
            normal = np.array([-d[1], d[0]]) / max(np.linalg.norm(d), 1e-9)
            kind = CLUTTER_KINDS[int(rng.integers(0, len(CLUTTER_KINDS)))]
            offset = float(rng.uniform(1.0, 6.0)) + kind[0]
            for sign in (1.0, -1.0):
                centre = dense[k] + sign * normal * offset
                if drivable.distance(shapely.Point(centre)) > kind[:2].max() + 0.5:
                    yaw = float(np.arctan2(d[1], d[0]))
                    boxes.append([centre[0], centre[1], yaw, *kind])
                    break
    return np.array(boxes, dtype=np.float64) if boxes else np.zeros((0, 6))
