"""What the sensors see: a ground raster around the ego and 3D boxes.

``GroundRaster`` rasterizes the scene's ground, world-axis aligned, centred on
the ego, with one class per cell: ``OFF_ROAD`` (raised by ``CURB_HEIGHT``: the
verge / sidewalk), ``CURB`` (a ``CURB_WIDTH`` kerb-stone strip, as high, just
outside the drivable area), ``ASPHALT`` and ``PAINT`` (lines, zebra bars).
Polygons are filled with pygame (a highway-env dependency). ``ray_box`` intersects many rays
with one oriented box (slab method), vectorized over rays.

A box is ``(x, y, z0, yaw, length, width, height)`` in the sensor's frame.
"""
from __future__ import annotations

import numpy as np

from sim.static_map import StaticMap

OFF_ROAD, ASPHALT, PAINT, CURB = 0, 1, 2, 3
OUTSIDE = 255          # beyond the raster
CURB_HEIGHT = 0.15     # metres: the drivable area is this much below the verge
CURB_WIDTH = 0.25      # metres of kerb stone beyond the drivable area's outline


class SceneGeometry:
    """Per-scene arrays for fast per-frame raster selection."""

    def __init__(self, static: StaticMap):
        self.surfaces = static.surfaces
        self.surface_boxes = _boxes(static.surfaces)
        self.boundaries = static.boundaries
        self.boundary_boxes = _boxes(static.boundaries)
        self.paint = static.paint
        self.paint_centres = static.paint.mean(axis=1) if len(static.paint) else np.zeros((0, 2))
        self.clutter = static.clutter


class GroundRaster:
    """Ground classes in a (2 extent / resolution)^2 grid around ``centre`` (world frame)."""

    def __init__(self, geometry: SceneGeometry, centre: np.ndarray, extent: float, resolution: float):
        import os
        os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
        import pygame

        self.resolution = resolution
        self.size = int(round(2 * extent / resolution))
        self.origin = np.asarray(centre[:2], dtype=np.float64) - extent
        surface = pygame.Surface((self.size, self.size), depth=8)
        surface.fill(OFF_ROAD)
        lo, hi = self.origin, self.origin + 2 * extent
        # Kerbs: the outline drawn twice CURB_WIDTH wide, then the road surfaces cover its inner half.
        kerb_pixels = max(int(round(2 * CURB_WIDTH / resolution)), 1)
        for k in _overlapping(geometry.boundary_boxes, lo, hi):
            pygame.draw.lines(surface, CURB, True, self._pixels(geometry.boundaries[k]), kerb_pixels)
        for k in _overlapping(geometry.surface_boxes, lo, hi):
            pygame.draw.polygon(surface, ASPHALT, self._pixels(geometry.surfaces[k]))
        if len(geometry.paint):
            near = np.all(np.abs(geometry.paint_centres - centre[:2]) < extent + 2.0, axis=1)
            for quad in geometry.paint[near]:
                pygame.draw.polygon(surface, PAINT, self._pixels(quad))
        self.grid = pygame.surfarray.array2d(surface).astype(np.uint8)  # [x cell, y cell]

    def _pixels(self, points: np.ndarray) -> list:
        return ((points - self.origin) / self.resolution).tolist()

    def lookup(self, xy: np.ndarray) -> np.ndarray:
        """Classes at world points [..., 2]; ``OUTSIDE`` beyond the raster."""
        index = np.floor((xy - self.origin) / self.resolution).astype(np.int64)
        inside = np.all((index >= 0) & (index < self.size), axis=-1)
        out = np.full(xy.shape[:-1], OUTSIDE, dtype=np.uint8)
        out[inside] = self.grid[index[inside][:, 0], index[inside][:, 1]]
        return out


def raised(classes: np.ndarray) -> np.ndarray:
    """Cells at ``CURB_HEIGHT`` (verge and kerb) rather than road level."""
    return (classes == OFF_ROAD) | (classes == CURB)


def _boxes(polylines) -> np.ndarray:
    if not polylines:
        return np.zeros((0, 4))
    return np.array([np.concatenate([p.min(axis=0), p.max(axis=0)]) for p in polylines])


def _overlapping(boxes: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return np.flatnonzero(np.all(boxes[:, :2] <= hi, axis=1) & np.all(boxes[:, 2:] >= lo, axis=1))


def ray_box(origin: np.ndarray, directions: np.ndarray, box: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance along each ray to an oriented box (inf on a miss) and the axis of the face hit.

    Args:
        origin: [3] ray origin. directions: [R, 3] (need not be unit).
        box: [7] x, y, z0, yaw, length, width, height in the same frame.
    Returns:
        t [R] (inf where missed), face [R] (0: front/back, 1: sides, 2: top/bottom).
    """
    x, y, z0, yaw, length, width, height = box
    c, s = np.cos(yaw), np.sin(yaw)
    ox, oy = origin[0] - x, origin[1] - y
    local_origin = np.array([c * ox + s * oy, -s * ox + c * oy, origin[2] - z0])
    d = directions
    local_dir = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]], axis=1)
    lower = np.array([-length / 2, -width / 2, 0.0])
    upper = np.array([length / 2, width / 2, height])
    with np.errstate(divide="ignore", invalid="ignore"):
        inverse = 1.0 / local_dir
        t1 = (lower - local_origin) * inverse
        t2 = (upper - local_origin) * inverse
    t_near = np.where(np.isnan(t1), -np.inf, np.minimum(t1, t2))
    t_far = np.where(np.isnan(t2), np.inf, np.maximum(t1, t2))
    enter = t_near.max(axis=1)
    leave = t_far.min(axis=1)
    hit = (leave >= enter) & (enter > 0)
    return np.where(hit, enter, np.inf), t_near.argmax(axis=1)


def to_local_boxes(boxes_world: np.ndarray, ego_pose: np.ndarray) -> np.ndarray:
    """World boxes [M, 7] (x, y, z0, yaw, l, w, h) -> the ego frame of ``ego_pose``."""
    if len(boxes_world) == 0:
        return np.zeros((0, 7))
    rotation, translation = ego_pose[:2, :2], ego_pose[:2, 3]
    yaw = np.arctan2(rotation[1, 0], rotation[0, 0])
    out = boxes_world.copy()
    out[:, :2] = (boxes_world[:, :2] - translation) @ rotation
    out[:, 3] = boxes_world[:, 3] - yaw
    return out


def world_hash(xy: np.ndarray, cell: float = 0.25) -> np.ndarray:
    """A deterministic texture value in [0, 1) per world cell: the same ground looks the same in every frame."""
    ix = np.floor(xy[..., 0] / cell)
    iy = np.floor(xy[..., 1] / cell)
    value = np.sin(ix * 12.9898 + iy * 78.233) * 43758.5453
    return value - np.floor(value)
