"""Ground-truth vector map of a scene for any ego pose.

``MapExtractor`` cuts every world polyline of a ``StaticMap`` into pieces of at
most ``CHUNK`` metres once and indexes them in an STRtree. Per frame it puts the
window (a rotated rectangle in the world), queries the tree, clips the
candidates with one vectorized shapely call, merges the pieces of one element
back together, moves them to the ego frame and simplifies them with
Douglas-Peucker (``simplify_tolerance``; the paper simplifies too). Classes:

- ``ped_crossing``: crossing rectangles clipped as areas: closed outlines;
- ``divider``: painted lines between lanes (already de-duplicated in the map);
- ``boundary``: the outline of the drivable area;
- ``centerline``: lane centre lines.
"""
from __future__ import annotations

import numpy as np
import shapely

from sim.static_map import StaticMap
from vmn.types import MapElement, VectorMap, Window

CHUNK = 30.0  # metres: long lines are indexed in pieces so that clipping touches little geometry


class MapExtractor:
    def __init__(self, static: StaticMap, window: Window = Window(), simplify_tolerance: float = 0.1):
        self.window = window
        self.tolerance = simplify_tolerance
        geometries, owners, labels = [], [], []
        sources = [("divider", static.dividers), ("boundary", static.boundaries), ("centerline", static.centerlines)]
        owner = 0
        for label, lines in sources:
            for line in lines:
                for chunk in _chunks(np.asarray(line)):
                    geometries.append(shapely.LineString(chunk))
                    owners.append(owner)
                    labels.append(label)
                owner += 1
        for ring in static.crossings:
            geometries.append(shapely.Polygon(ring))
            owners.append(owner)
            labels.append("ped_crossing")
            owner += 1
        self.geometries = np.array(geometries, dtype=object)
        self.owners = np.array(owners, dtype=np.int64)
        self.labels = np.array(labels)
        self.tree = shapely.STRtree(self.geometries)
        self.corners = np.array([[window.xmin, window.ymin], [window.xmax, window.ymin],
                                 [window.xmax, window.ymax], [window.xmin, window.ymax]])

    def extract(self, ego_pose: np.ndarray, frame_id: str) -> VectorMap:
        """The ground truth in the ego frame of ``ego_pose`` (world <- ego, 4 x 4)."""
        rotation, translation = ego_pose[:2, :2], ego_pose[:2, 3]
        region = shapely.Polygon(self.corners @ rotation.T + translation)
        hits = np.sort(self.tree.query(region, predicate="intersects"))
        if len(hits) == 0:
            return VectorMap(frame_id, [], self.window)
        clipped = shapely.intersection(self.geometries[hits], region)
        elements = []
        order = {"ped_crossing": 0, "divider": 1, "boundary": 2, "centerline": 3}
        grouped: dict[int, list] = {}
        for geometry, owner in zip(clipped, self.owners[hits]):
            grouped.setdefault(int(owner), []).append(geometry)
        for owner, parts in grouped.items():
            label = str(self.labels[np.searchsorted(self.owners, owner)])
            for coords in _element_parts(label, parts, self.tolerance):
                local = (coords - translation) @ rotation
                local[:, 0] = np.clip(local[:, 0], self.window.xmin, self.window.xmax)
                local[:, 1] = np.clip(local[:, 1], self.window.ymin, self.window.ymax)
                if label == "ped_crossing":
                    local[-1] = local[0]
                if len(local) >= 2 and np.linalg.norm(np.diff(local, axis=0), axis=1).sum() > 0.5:
                    elements.append(MapElement(label, local))
        elements.sort(key=lambda e: order[e.label])
        return VectorMap(frame_id, elements, self.window)


def _chunks(line: np.ndarray) -> list[np.ndarray]:
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
    if arc[-1] <= CHUNK:
        return [line]
    cuts = np.linspace(0.0, arc[-1], int(np.ceil(arc[-1] / CHUNK)) + 1)
    pieces = []
    for a, b in zip(cuts[:-1], cuts[1:]):
        inner = line[(arc > a) & (arc < b)]
        start = [np.interp(a, arc, line[:, 0]), np.interp(a, arc, line[:, 1])]
        end = [np.interp(b, arc, line[:, 0]), np.interp(b, arc, line[:, 1])]
        pieces.append(np.vstack([start, inner, end]))
    return pieces


def _element_parts(label: str, parts: list, tolerance: float) -> list[np.ndarray]:
    if label == "ped_crossing":
        polygons = [g for p in parts for g in _flatten(p) if g.geom_type == "Polygon" and g.area > 0.05]
        return [np.asarray(shapely.simplify(g, tolerance).exterior.coords) for g in polygons]
    lines = [g for p in parts for g in _flatten(p) if g.geom_type == "LineString" and g.length > 1e-6]
    if not lines:
        return []
    merged = shapely.line_merge(shapely.MultiLineString(lines), directed=True) if len(lines) > 1 else lines[0]
    return [np.asarray(shapely.simplify(g, tolerance).coords) for g in _flatten(merged)
            if g.geom_type == "LineString"]


def _flatten(geometry) -> list:
    if geometry.is_empty:
        return []
    if hasattr(geometry, "geoms"):
        return [g for part in geometry.geoms for g in _flatten(part)]
    return [geometry]
