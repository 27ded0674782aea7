"""Polyline geometry: resampling, simplification, window clipping, keypoints.

A polyline is an [N, 2] float64 array of ordered vertices in metres; a closed
polyline repeats its first vertex at the end. Functions here never modify their
input.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon, box

from vmn.types import DEFAULT_WINDOW, Window, as_points

KEYPOINT_KINDS = {"bbox": 2, "sme": 3, "extreme": 4}


def polyline_length(points: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())


def is_closed(points: np.ndarray) -> bool:
    return len(points) > 2 and bool(np.array_equal(points[0], points[-1]))


def resample_polyline(points: np.ndarray, n: int = 100) -> np.ndarray:
    """[n, 2] points evenly spaced by arc length; the first and last equal the input's."""
    return resample_polylines([points], n)[0]


def resample_polylines(polylines: Sequence[np.ndarray], n: int = 100) -> np.ndarray:
    """Resample many polylines at once: returns [len(polylines), n, 2].

    All vertices are concatenated and every polyline's arc length is laid on one
    global axis, so a single ``searchsorted`` places all n * M samples without a
    Python loop over points.
    """
    if n < 2:
        raise ValueError(f"n: need at least 2 samples, got {n}")
    if len(polylines) == 0:
        return np.zeros((0, n, 2))
    counts = np.array([len(p) for p in polylines])
    if np.any(counts < 2):
        raise ValueError("polylines: every polyline needs at least 2 points")
    vertices = np.concatenate([np.asarray(p, dtype=np.float64) for p in polylines])
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    segment = np.linalg.norm(np.diff(vertices, axis=0), axis=1)
    # Segments that join one polyline's last vertex to the next one's first are not
    # part of any polyline: give them length 1 so the global axis keeps them apart.
    is_joint = np.zeros(len(segment), dtype=bool)
    is_joint[starts[1:] - 1] = True
    segment = np.where(is_joint, 1.0, segment)
    arc = np.concatenate([[0.0], np.cumsum(segment)])
    ends = starts + counts - 1
    lengths = arc[ends] - arc[starts]
    fractions = np.linspace(0.0, 1.0, n)
    targets = arc[starts, None] + lengths[:, None] * fractions[None, :]
    index = np.searchsorted(arc, targets, side="right") - 1
    index = np.clip(index, starts[:, None], np.maximum(ends - 1, starts)[:, None])
    seg_len = arc[index + 1] - arc[index]
    t = np.divide(targets - arc[index], seg_len, out=np.zeros_like(targets), where=seg_len > 0)
    t = np.clip(t, 0.0, 1.0)[..., None]
    out = vertices[index] * (1 - t) + vertices[index + 1] * t
    out[:, 0] = vertices[starts]
    out[:, -1] = vertices[ends]
    return out


def cut_polyline(vertices: np.ndarray, max_length: float) -> list[np.ndarray]:
    """A polyline cut into the fewest pieces of equal arc length, each at most ``max_length``
    metres. ``vertices`` [N, 2 + k]: x, y, then any per-vertex values (e.g. confidences), which
    are interpolated along with the coordinates. Each piece is the interpolated point at its
    start, the vertices strictly inside it, and the one at its end, which is the next piece's
    start. A polyline no longer than ``max_length`` (or without length) is its one piece."""
    if not max_length > 0:
        raise ValueError(f"max_length: expected a positive number of metres, got {max_length}")
    vertices = np.asarray(vertices, dtype=np.float64)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(vertices[:, :2], axis=0), axis=1))])
    count = int(np.ceil(arc[-1] / max_length - 1e-9))
    if count <= 1:
        return [vertices.copy()]
    bounds = np.linspace(0.0, arc[-1], count + 1)
    cuts = np.stack([np.interp(bounds, arc, column) for column in vertices.T], axis=1)   # [count + 1, 2 + k]
    return [np.concatenate([cuts[i:i + 1], vertices[(arc > bounds[i]) & (arc < bounds[i + 1])], cuts[i + 1:i + 2]])
            for i in range(count)]


def simplify_rdp(points: np.ndarray, tolerance: float = 0.2) -> np.ndarray:
    """Ramer–Douglas–Peucker simplification (shapely); endpoints, hence closure, are kept."""
    points = as_points(points)
    simplified = np.asarray(LineString(points).simplify(tolerance, preserve_topology=False).coords)
    if is_closed(points) and len(simplified) < 4:
        return points  # a ring simplified below a triangle would no longer be a ring
    return simplified


def sample_by_curvature(points: np.ndarray, angle_threshold_deg: float = 5.0,
                        step: float = 0.5) -> np.ndarray:
    """Curvature-based vertex selection (the paper's default polyline sampling).

    The polyline is densified at ``step`` metres, then a vertex is kept wherever the
    heading has turned by more than ``angle_threshold_deg`` since the last kept
    vertex; both endpoints are always kept.
    """
    points = as_points(points)
    length = polyline_length(points)
    if length == 0.0:
        return points[[0, -1]]
    dense = resample_polyline(points, max(int(np.ceil(length / step)) + 1, 2))
    direction = np.diff(dense, axis=0)
    heading = np.unwrap(np.arctan2(direction[:, 1], direction[:, 0]))
    threshold = np.deg2rad(angle_threshold_deg)
    keep = [0]
    reference = heading[0]
    for i in range(1, len(heading)):
        if abs(heading[i] - reference) > threshold:
            keep.append(i)
            reference = heading[i]
    keep.append(len(dense) - 1)
    return dense[sorted(set(keep))]


def sample_fixed_interval(points: np.ndarray, interval: float = 1.0) -> np.ndarray:
    """Vertices every ``interval`` metres along the polyline, plus its last point."""
    points = as_points(points)
    length = polyline_length(points)
    n = max(int(np.ceil(length / interval - 1e-9)) + 1, 2)
    dense = resample_polyline(points, n * 8)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
    targets = np.minimum(np.arange(n) * interval, length)
    out = np.stack([np.interp(targets, arc, dense[:, 0]), np.interp(targets, arc, dense[:, 1])], axis=1)
    out[-1] = points[-1]
    return out


def clip_polyline(points: np.ndarray, window: Window = DEFAULT_WINDOW,
                  closed_as_polygon: bool = False) -> list[np.ndarray]:
    """The parts of a polyline inside ``window``, each an [N, 2] array in the input's direction.

    A line that leaves and re-enters the window comes back as several pieces. A
    closed polyline that lies wholly inside stays closed. One that crosses the
    border is cut into open pieces (the piece through its start vertex is joined
    back together) unless ``closed_as_polygon`` is set, in which case it is clipped
    as an area and each part returns as a closed outline (for pedestrian crossings).
    """
    points = as_points(points)
    inside = window.contains(points)
    if inside.all():
        return [points.copy()]
    # Snapping to a nanometre grid spares GEOS near-coincident vertices, which it can
    # turn into pieces that poke outside the window.
    points = np.round(points, 9)
    region = box(window.xmin, window.ymin, window.xmax, window.ymax)
    closed = is_closed(points)
    if closed and closed_as_polygon:
        polygon = shapely.make_valid(Polygon(points))
        parts = _polygon_parts(polygon.intersection(region))
        return [_orient_like(np.asarray(p.exterior.coords), points) for p in parts if p.area > 1e-9]
    moved = np.r_[True, np.linalg.norm(np.diff(points, axis=0), axis=1) > 1e-9]
    if moved.sum() < 2:
        return []
    line = LineString(points[moved])  # repeated vertices make shapely's projection divide by zero
    pieces = [g for g in _line_parts(line.intersection(region)) if g.length > 1e-9]
    # Orient and order the pieces by where points a third and two thirds along them
    # project onto the input: unlike a piece's endpoints, these are never the
    # ambiguous start/end vertex of a ring.
    located = []
    for piece in pieces:
        early, late = (line.project(piece.interpolate(f, normalized=True)) for f in (1 / 3, 2 / 3))
        coords = np.asarray(piece.coords)
        located.append((min(early, late), coords if early <= late else coords[::-1].copy()))
    lower, upper = (window.xmin, window.ymin), (window.xmax, window.ymax)
    pieces = [np.clip(coords, lower, upper) for _, coords in sorted(located, key=lambda item: item[0])]
    if (closed and len(pieces) > 1 and np.array_equal(pieces[0][0], points[0])
            and np.array_equal(pieces[-1][-1], points[-1])):
        # The ring's start vertex is inside: the last piece runs on into the first.
        pieces = [np.concatenate([pieces[-1], pieces[0][1:]])] + pieces[1:-1]
    return pieces


def _line_parts(geometry) -> list[LineString]:
    if geometry.is_empty:
        return []
    if geometry.geom_type == "LineString":
        return [geometry]
    if geometry.geom_type == "MultiLineString":
        return list(geometry.geoms)
    if geometry.geom_type == "GeometryCollection":
        return [g for part in geometry.geoms for g in _line_parts(part)]
    return []


def _polygon_parts(geometry) -> list[Polygon]:
    if geometry.is_empty:
        return []
    if geometry.geom_type == "Polygon":
        return [geometry]
    if geometry.geom_type in ("MultiPolygon", "GeometryCollection"):
        return [g for part in geometry.geoms for g in _polygon_parts(part)]
    return []


def _orient_like(ring: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Give ``ring`` the winding direction of the closed polyline ``reference``."""
    if np.sign(_signed_area(ring)) != np.sign(_signed_area(reference)):
        return ring[::-1].copy()
    return ring


def _signed_area(ring: np.ndarray) -> float:
    x, y = ring[:, 0], ring[:, 1]
    return 0.5 * float(np.sum(x[:-1] * y[1:] - x[1:] * y[:-1]))


def keypoints(points: np.ndarray, kind: str = "bbox") -> np.ndarray:
    """The element keypoints of the paper's Figure 3, shape [k, 2].

    - ``bbox`` (k=2): the corners (xmin, ymin) and (xmax, ymax) of the enclosing box;
    - ``sme`` (k=3): start, arc-length middle, end;
    - ``extreme`` (k=4): the vertices with the smallest x, largest x, largest y, smallest y.
    """
    points = as_points(points)
    if kind == "bbox":
        return np.stack([points.min(axis=0), points.max(axis=0)])
    if kind == "sme":
        return resample_polyline(points, 3)
    if kind == "extreme":
        return points[[points[:, 0].argmin(), points[:, 0].argmax(), points[:, 1].argmax(), points[:, 1].argmin()]]
    raise ValueError(f"kind: unknown keypoint representation {kind!r}; expected one of {', '.join(KEYPOINT_KINDS)}")


def world_to_ego_xy(points: np.ndarray, world_from_ego: np.ndarray) -> np.ndarray:
    """[N, 2] world points -> ego frame, with the pose's planar part (x, y, yaw).

    Roll and pitch are left out: on a road they move BEV positions by millimetres
    within the perception window.
    """
    yaw = np.arctan2(world_from_ego[1, 0], world_from_ego[0, 0])
    cos, sin = np.cos(yaw), np.sin(yaw)
    shifted = np.asarray(points, dtype=np.float64) - world_from_ego[:2, 3]
    return np.stack([cos * shifted[:, 0] + sin * shifted[:, 1], -sin * shifted[:, 0] + cos * shifted[:, 1]], axis=1)


def quaternion_matrices(q: np.ndarray) -> np.ndarray:
    """[N, 4] (w, x, y, z) quaternions -> [N, 3, 3] rotation matrices (normalized first)."""
    w, x, y, z = (np.asarray(q, dtype=np.float64) / np.linalg.norm(q, axis=1, keepdims=True)).T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=-1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=-1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=-1),
    ], axis=1)


def quaternion_yaw(q: np.ndarray) -> np.ndarray:
    """[N, 4] (w, x, y, z) quaternions -> [N] rotation about z (radians)."""
    w, x, y, z = np.asarray(q, dtype=np.float64).T
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
