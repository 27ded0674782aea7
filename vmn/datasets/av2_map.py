"""Argoverse 2 map archives (``log_map_archive_*.json``) as vector maps.

A sensor log keeps its archive in ``map/``, a motion-forecasting scenario folder beside its
``scenario_*.parquet``. Only json is needed; with ``reader="av2"`` the archive is parsed by the
``av2`` package instead, and both readers give identical maps (tested).

Map conversion (after the rules MapTR and StreamMapNet use for Argoverse 2):
- ``ped_crossing``: edge1 followed by reversed edge2, closed;
- ``divider``: the painted lane-segment boundaries, connected into whole lines as
  StreamMapNet's and MapTR's Argoverse 2 extractors do (``_connect_dividers``):
  1. a boundary counts when its mark type is painted (not NONE or UNKNOWN);
  2. repeated pieces are dropped: a boundary shared by two neighbouring lane segments
     is stored by both (reversed when the lanes run in opposite directions) and is kept
     once (same points at centimetre resolution, in either order);
  3. pieces that lie on the drivable area's outline are dropped (those are road edges);
  4. a piece whose end lies within ``JOIN_TOLERANCE`` (0.1 m) of another's start is
     joined to it, and joined lines are joined again, so that a line painted along
     several lane segments becomes one divider. A boundary shared by lanes of opposite
     directions (kept once in step 2) has no direction of its own and may be joined
     by either end. At a fork or merge, where more than two piece ends meet, the pair
     that turns least is joined and the others start or end there. Pieces are not
     joined where the line would turn back by more than ``MAX_JOIN_TURN`` (90 degrees):
     those are two lines that touch at a point, as at a painted median's tip. A chain
     that comes back to its own start is closed. Mark types are not compared (a solid
     line that becomes dashed stays one divider). In the sample, joined ends coincide
     exactly, the nearest end-to-start gap that is not a junction is 0.28 m, and
     junctions turn by at most 34 degrees or by at least 129 (turning back).
     StreamMapNet joins any two ends within 0.1 m; MapTR merges lines where exactly
     two meet (shapely ``linemerge``); neither compares angles. The sample's three
     sweeps give 4 / 4 / 5 dividers (7 / 7 / 16 with each piece its own divider);
- ``boundary``: the outline (exterior and holes) of the union of drivable areas;
- ``centerline``: the midline of each lane segment.

Elements are moved into the ego frame with the ego's planar pose (x, y, yaw; roll
and pitch change BEV positions by millimetres at 30 m) and clipped to the window.

The sensor logs' frames and tracks are read in ``vmn/datasets/av2.py``.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import shapely
from shapely.geometry import Polygon

from vmn.geometry import clip_polyline, resample_polyline, world_to_ego_xy
from vmn.types import DEFAULT_WINDOW, LABELS, MAP_CLASSES, MapElement, VectorMap, Window

UNPAINTED = ("NONE", "UNKNOWN")
ROAD_EDGE_TOLERANCE = 0.5  # m: a painted line this close to the drivable outline is a road edge
JOIN_TOLERANCE = 0.1  # m: a divider piece ending this close to another's start continues into it
MAX_JOIN_TURN = np.pi / 2  # rad: divider pieces meeting at a sharper angle are two lines, not one
CENTERLINE_SAMPLES = 20


@dataclass
class CityMap:
    """A log's map in the city frame: polylines as [N, 2] arrays, plus the drivable area."""

    ped_crossing: list[np.ndarray]
    divider: list[np.ndarray]
    boundary: list[np.ndarray]
    centerline: list[np.ndarray]
    drivable_area: shapely.Geometry

    def elements(self, label: str) -> list[np.ndarray]:
        return getattr(self, label)


def find_map_archive(folder: str | Path) -> Path:
    folder = Path(folder)
    found = sorted(folder.glob("log_map_archive_*.json")) + sorted(folder.glob("map/log_map_archive_*.json"))
    if not found:
        raise FileNotFoundError(f"{folder}: no log_map_archive_*.json (looked in the folder and in map/)")
    return found[0]


def load_city_map(archive: str | Path, reader: str = "plain") -> CityMap:
    """Parse a ``log_map_archive_*.json`` with the plain JSON reader or with ``av2``."""
    archive = Path(archive)
    if reader == "plain":
        raw = _read_archive_plain(archive)
    elif reader == "av2":
        raw = _read_archive_av2(archive)
    else:
        raise ValueError(f"reader: expected 'plain' or 'av2', got {reader!r}")
    return _build_city_map(*raw)


def _read_archive_plain(archive: Path):
    try:
        data = json.loads(archive.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"{archive}: cannot read map archive ({err})") from None

    def xy(points):
        return np.array([[p["x"], p["y"]] for p in points], dtype=np.float64)

    crossings = [(xy(c["edge1"]), xy(c["edge2"])) for c in data["pedestrian_crossings"].values()]
    lanes = [(xy(s["left_lane_boundary"]), s["left_lane_mark_type"], xy(s["right_lane_boundary"]),
              s["right_lane_mark_type"]) for s in data["lane_segments"].values()]
    areas = [xy(a["area_boundary"]) for a in data["drivable_areas"].values()]
    return crossings, lanes, areas


def _read_archive_av2(archive: Path):
    try:
        from av2.map.map_api import ArgoverseStaticMap
    except ImportError as err:
        raise ImportError("reader='av2' needs the av2 package: pip install 'vmnbench[av2]'") from err
    static_map = ArgoverseStaticMap.from_json(archive)
    crossings = [(c.edge1.xyz[:, :2], c.edge2.xyz[:, :2]) for c in static_map.vector_pedestrian_crossings.values()]
    lanes = [(s.left_lane_boundary.xyz[:, :2], s.left_mark_type.value, s.right_lane_boundary.xyz[:, :2],
              s.right_mark_type.value) for s in static_map.vector_lane_segments.values()]
    areas = [a.xyz[:, :2] for a in static_map.vector_drivable_areas.values()]
    return crossings, lanes, areas


def _build_city_map(crossings, lanes, areas) -> CityMap:
    ped_crossing = [np.vstack([edge1, edge2[::-1], edge1[:1]]) for edge1, edge2 in crossings]
    drivable = shapely.union_all([shapely.make_valid(Polygon(a)) for a in areas if len(a) >= 3])
    polygons = [g for g in getattr(drivable, "geoms", [drivable]) if g.geom_type == "Polygon"]
    boundary = [np.asarray(ring.coords) for p in polygons for ring in [p.exterior, *p.interiors]]
    outline = shapely.MultiLineString([shapely.LineString(b) for b in boundary]) if boundary else None
    pieces, two_way, seen = [], [], {}
    for left, left_mark, right, right_mark in lanes:
        for line, mark in ((left, left_mark), (right, right_mark)):
            if mark in UNPAINTED or len(line) < 2:
                continue
            key, forward = _geometry_key(line), _rounded(line)
            if key in seen:
                # A repeat; stored the other way round, the kept piece bounds lanes of both directions.
                kept, kept_forward = seen[key]
                if kept is not None and forward != kept_forward:
                    two_way[kept] = True
                continue
            if outline is not None and _lies_on(line, outline):
                seen[key] = (None, forward)
                continue
            seen[key] = (len(pieces), forward)
            pieces.append(line)
            two_way.append(False)
    divider = _connect_dividers(pieces, two_way)
    centerline = [_midline(left, right) for left, _, right, _ in lanes if len(left) >= 2 and len(right) >= 2]
    return CityMap(ped_crossing, divider, boundary, centerline, drivable)


def _rounded(line: np.ndarray) -> tuple:
    return tuple(map(tuple, np.round(line, 2)))


def _geometry_key(line: np.ndarray) -> tuple:
    """The same key for a polyline and its reverse, at centimetre resolution."""
    forward = _rounded(line)
    return min(forward, forward[::-1])


def _connect_dividers(pieces: list[np.ndarray], two_way: list[bool],
                      tolerance: float = JOIN_TOLERANCE) -> list[np.ndarray]:
    """Join divider pieces into whole lines (rule 4 of the module docstring).

    ``two_way[i]``: piece ``i`` may be joined by either end (a boundary between lanes of
    opposite directions); the others join only end to start. Every piece is used once; a
    joined line keeps one point where two pieces meet and runs the way its lowest-index
    one-way piece does (its lowest-index piece when all are two-way).
    """
    from scipy.spatial import cKDTree

    ends = [(i, side) for i in range(len(pieces)) for side in (0, 1)]  # side 0: start, 1: end
    if not ends:
        return []
    points = np.array([pieces[i][0] if side == 0 else pieces[i][-1] for i, side in ends])
    candidates = []
    for a, b in sorted(cKDTree(points).query_pairs(tolerance)):
        (i, side_i), (j, side_j) = ends[a], ends[b]
        if i != j and (side_i != side_j or two_way[i] or two_way[j]):
            turn = _turn(pieces[i], side_i, pieces[j], side_j)
            if turn <= MAX_JOIN_TURN:
                candidates.append((turn, a, b))
    link = {}  # (piece, side) -> the (piece, side) it is joined to
    for _, a, b in sorted(candidates):
        if ends[a] not in link and ends[b] not in link:
            link[ends[a]], link[ends[b]] = ends[b], ends[a]
    joined, used = [], set()
    # Open chains are walked from a free end; what is left after them are loops.
    walks = [end for end in ends if end not in link] + [(i, 0) for i in range(len(pieces))]
    for i, side in walks:
        if i in used:
            continue
        chain, closed = [], False   # chain: (piece index, walked forwards)
        while True:
            used.add(i)
            chain.append((i, side == 0))
            nxt = link.get((i, 1 - side))
            if nxt is None or nxt[0] in used:
                closed = nxt is not None
                break
            i, side = nxt
        parts = [pieces[k] if forwards else pieces[k][::-1] for k, forwards in chain]
        line = np.vstack([parts[0]] + [part[1:] for part in parts[1:]])
        if closed:
            line[-1] = line[0]
        one_way = [(k, forwards) for k, forwards in chain if not two_way[k]] or chain
        if not min(one_way)[1]:
            line = line[::-1].copy()
        joined.append(line)
    return joined


def _turn(first: np.ndarray, side_first: int, second: np.ndarray, side_second: int) -> float:
    """The angle (radians) a line turns by where it leaves ``first`` at its ``side_first``
    end (0 start, 1 end) and goes on into ``second`` from its ``side_second`` end."""
    into = first if side_first == 1 else first[::-1]
    out = second if side_second == 0 else second[::-1]
    a, b = _direction(into[::-1]), _direction(out)  # a: backwards from the junction
    return float(np.arccos(np.clip(-a @ b, -1.0, 1.0)))


def _direction(line: np.ndarray) -> np.ndarray:
    """Unit direction from a polyline's first point to its next distinct point."""
    steps = line[1:] - line[0]
    lengths = np.hypot(steps[:, 0], steps[:, 1])
    far = np.flatnonzero(lengths > 1e-6)
    return steps[far[0]] / lengths[far[0]] if len(far) else np.zeros(2)


def _lies_on(line: np.ndarray, outline) -> bool:
    samples = shapely.points(resample_polyline(line, 10))
    return float(np.mean(shapely.distance(samples, outline))) < ROAD_EDGE_TOLERANCE


def _midline(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    return 0.5 * (resample_polyline(left, CENTERLINE_SAMPLES) + resample_polyline(right, CENTERLINE_SAMPLES))


def map_at_pose(city_map: CityMap, city_from_ego: np.ndarray, frame_id: str, window: Window = DEFAULT_WINDOW,
                classes=MAP_CLASSES) -> VectorMap:
    """The ``VectorMap`` an ego at ``city_from_ego`` (4 x 4) sees inside ``window``."""
    unknown = [c for c in classes if c not in LABELS]
    if unknown:
        raise ValueError(f"classes: unknown label {unknown[0]!r}")
    reach = np.hypot(max(abs(window.xmin), abs(window.xmax)), max(abs(window.ymin), abs(window.ymax)))
    centre = city_from_ego[:2, 3]
    elements = []
    for label in classes:
        for line in city_map.elements(label):
            # Cheap rejection: a polyline whose box is out of reach cannot touch the window.
            gap = np.maximum(0.0, np.maximum(line.min(axis=0) - centre, centre - line.max(axis=0)))
            if np.hypot(*gap) > reach:
                continue
            local = world_to_ego_xy(line, city_from_ego)
            for piece in clip_polyline(local, window, closed_as_polygon=(label == "ped_crossing")):
                elements.append(MapElement(label, piece))
    return VectorMap(frame_id, elements, window)
