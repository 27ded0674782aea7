"""Tiny synthetic frames for tests, smoke runs and benchmarks (no simulator needed).

A straight road along x: two boundaries, lane dividers, sometimes a pedestrian
crossing. LiDAR returns are bright on the painted lines and raised on the kerbs;
cameras look at the same ground, rendered by casting each pixel's ray onto z = 0,
so both modalities see the map.
"""
from __future__ import annotations

import numpy as np

from vmn.types import Camera, Frame, MapElement, VectorMap

PAINT = 0.25      # half-width of a painted line, metres


def _road(rng: np.random.Generator) -> list[MapElement]:
    half_width = rng.uniform(5.0, 9.0)
    bend = rng.uniform(-0.004, 0.004)
    xs = np.linspace(-30.0, 30.0, 25)
    offset = bend * xs ** 2 + rng.uniform(-2.0, 2.0)
    elements = [MapElement("boundary", np.stack([xs, offset + side * half_width], 1)) for side in (-1, 1)]
    lanes = int(rng.integers(2, 4))
    for i in range(1, lanes):
        y = -half_width + 2 * half_width * i / lanes
        elements.append(MapElement("divider", np.stack([xs, offset + y], 1)))
    if rng.random() < 0.7:
        cx = rng.uniform(-20.0, 20.0)
        cy = bend * cx ** 2 + offset[12]
        box = [[cx - 2, cy - half_width], [cx + 2, cy - half_width], [cx + 2, cy + half_width],
               [cx - 2, cy + half_width], [cx - 2, cy - half_width]]
        elements.append(MapElement("ped_crossing", np.clip(box, [-30, -15], [30, 15])))
    return [e for e in elements if np.all(np.abs(e.points[:, 1]) <= 15.0)]


def _distance_to(points: np.ndarray, polyline: np.ndarray) -> np.ndarray:
    a, b = polyline[:-1], polyline[1:]
    ab = b - a
    t = np.clip(((points[:, None] - a[None]) * ab[None]).sum(-1) / (ab ** 2).sum(-1).clip(1e-9), 0, 1)
    closest = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(points[:, None] - closest, axis=-1).min(axis=1)


def _lidar(elements, rng, n_ground: int) -> np.ndarray:
    ground = np.stack([rng.uniform(-30, 30, n_ground), rng.uniform(-15, 15, n_ground)], 1)
    painted = np.zeros(n_ground, dtype=bool)
    kerb = np.zeros(n_ground, dtype=bool)
    for e in elements:
        near = _distance_to(ground, e.points) < PAINT * 2
        (kerb if e.label == "boundary" else painted)[near] = True
    z = np.where(kerb, 0.15, 0.0) + rng.normal(0, 0.02, n_ground)
    intensity = np.where(painted | kerb, 0.9, 0.1) + rng.normal(0, 0.03, n_ground)
    return np.concatenate([ground, z[:, None], intensity[:, None]], 1).astype(np.float32)


def _camera(name: str, yaw: float, elements, size=(48, 80)) -> Camera:
    height, width = size
    focal = width / 2.0
    K = np.array([[focal, 0, width / 2], [0, focal, height / 2], [0, 0, 1.0]])
    # camera axes (x right, y down, z forward) -> ego axes (x forward, y left, z up), then yaw
    axes = np.array([[0, 0, 1.0], [-1, 0, 0], [0, -1, 0]]).T
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ axes
    pitch_down = np.deg2rad(20.0)
    cp, sp = np.cos(pitch_down), np.sin(pitch_down)
    R = R @ np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]]).T
    E = np.eye(4)
    E[:3, :3], E[:3, 3] = R, [0.0, 0.0, 1.6]
    v, u = np.mgrid[0:height, 0:width]
    rays = np.linalg.inv(K) @ np.stack([u.ravel() + 0.5, v.ravel() + 0.5, np.ones(u.size)])
    rays = R @ rays
    t = np.where(rays[2] < -1e-6, -1.6 / np.minimum(rays[2], -1e-6), np.inf)
    ground = (rays[:2] * t).T
    image = np.full((height * width, 3), 90, dtype=np.uint8)          # sky / far
    seen = np.isfinite(t) & (np.abs(ground[:, 0]) <= 30) & (np.abs(ground[:, 1]) <= 15)
    image[seen] = 60                                                   # asphalt
    for e in elements:
        mark = np.zeros(len(ground), dtype=bool)
        mark[seen] = _distance_to(ground[seen], e.points) < PAINT * 2
        image[mark] = (230, 230, 230) if e.label != "boundary" else (200, 60, 60)
    return Camera(name, image.reshape(height, width, 3), K, E)


def toy_frames(n: int, seed: int = 0, n_ground: int = 6000, cameras: bool = True) -> list[Frame]:
    """``n`` synthetic frames (ids ``toy-<seed>/<i>``), deterministic for a seed."""
    rng = np.random.default_rng(seed)
    frames = []
    for i in range(n):
        elements = _road(rng)
        cams = [_camera("CAM_FRONT", 0.0, elements), _camera("CAM_BACK", np.pi, elements)] if cameras else []
        frames.append(Frame(f"toy-{seed}/{i:06d}", float(i), cams, _lidar(elements, rng, n_ground), np.eye(4),
                            VectorMap(f"toy-{seed}/{i:06d}", elements)))
    return frames
