"""A spinning LiDAR on the ego roof.

Model (vectorized over all beams x azimuths):
- ``lidar_beams`` elevation angles evenly spread over [fov_down, fov_up], ``lidar_azimuths``
  columns over 360 degrees with a random phase per sweep; origin at
  (0, 0, ``lidar_height``) in the ego frame.
- The ground is a plane at z = 0 for the drivable area and z = ``CURB_HEIGHT``
  beyond it (kerb stone and verge / sidewalk). A ray that descends through the curb height over
  asphalt and meets the verge hits the curb face (found by bisection), so curbs
  show as a short vertical wall along the boundary.
- Vehicles, pedestrians and roadside clutter are oriented boxes; the nearest hit
  along a ray wins (occlusion).
- Intensity: paint high (~0.85), asphalt low (~0.08), verge medium (~0.35), kerb
  (top and face) 0.25, vehicles 0.3-0.5, pedestrians 0.2, clutter 0.3; +-0.04 uniform noise.
- Range noise N(0, ``lidar_range_noise``), returns dropped with probability
  ``lidar_dropout``, and beyond ``lidar_max_range`` or the ground raster.
Output: [N, 4] float32 x, y, z, intensity in the ego frame.
"""
from __future__ import annotations

import numpy as np

from sim.config import SensorConfig
from sim.raster import ASPHALT, CURB, CURB_HEIGHT, OFF_ROAD, OUTSIDE, PAINT, GroundRaster, raised, ray_box

INTENSITY = {ASPHALT: 0.08, PAINT: 0.85, OFF_ROAD: 0.35}
CURB_INTENSITY = 0.25
BOX_INTENSITY = {"vehicle": 0.4, "pedestrian": 0.2, "clutter": 0.3}
BISECTIONS = 6


def scan(raster: GroundRaster, ego_pose: np.ndarray, boxes: np.ndarray, box_intensity: np.ndarray,
         cfg: SensorConfig, rng: np.random.Generator) -> np.ndarray:
    """One sweep. ``boxes`` [M, 7] are in the ego frame; ``box_intensity`` [M]."""
    phase = rng.uniform(0, 2 * np.pi / cfg.lidar_azimuths)
    elevation = np.deg2rad(np.linspace(cfg.lidar_fov_down_deg, cfg.lidar_fov_up_deg, cfg.lidar_beams))
    azimuth = np.arange(cfg.lidar_azimuths) * 2 * np.pi / cfg.lidar_azimuths + phase
    ce = np.cos(elevation)[:, None]
    d = np.stack([ce * np.cos(azimuth), ce * np.sin(azimuth),
                  np.broadcast_to(np.sin(elevation)[:, None], ce.shape[:1] + azimuth.shape)], axis=-1).reshape(-1, 3)
    origin = np.array([0.0, 0.0, cfg.lidar_height])
    rotation, translation = ego_pose[:2, :2], ego_pose[:2, 3]

    def ground_class(t):
        xy = origin[:2] + d[:, :2] * t[:, None]
        return raster.lookup(xy @ rotation.T + translation)

    down = d[:, 2] < -1e-6
    with np.errstate(divide="ignore"):
        t_road = np.where(down, origin[2] / -d[:, 2], np.inf)
        t_verge = np.where(down, (origin[2] - CURB_HEIGHT) / -d[:, 2], np.inf)
    finite = np.isfinite(t_road)
    t_road_safe, t_verge_safe = np.where(finite, t_road, 0.0), np.where(finite, t_verge, 0.0)
    at_verge = ground_class(t_verge_safe)
    at_road = ground_class(t_road_safe)
    t_ground = np.full(len(d), np.inf)
    intensity = np.zeros(len(d))
    verge = finite & raised(at_verge)
    t_ground[verge] = t_verge[verge]
    intensity[verge] = np.where(at_verge[verge] == CURB, CURB_INTENSITY, INTENSITY[OFF_ROAD])
    road = finite & ~verge & (at_verge != OUTSIDE) & ((at_road == ASPHALT) | (at_road == PAINT))
    t_ground[road] = t_road[road]
    intensity[road] = np.where(at_road[road] == PAINT, INTENSITY[PAINT], INTENSITY[ASPHALT])
    curb = finite & ~verge & ~road & (at_verge != OUTSIDE) & raised(at_road)
    if curb.any():  # bisect for where the ray meets the verge edge
        lo, hi = t_verge[curb], t_road[curb]
        dc = d[curb]
        for _ in range(BISECTIONS):
            mid = (lo + hi) / 2
            xy = origin[:2] + dc[:, :2] * mid[:, None]
            off = raised(raster.lookup(xy @ rotation.T + translation))
            hi, lo = np.where(off, mid, hi), np.where(off, lo, mid)
        t_ground[curb] = (lo + hi) / 2
        intensity[curb] = CURB_INTENSITY

    t_hit, hit_intensity = t_ground, intensity
    if len(boxes):
        t_hit, hit_intensity = _boxes(origin, d, azimuth, cfg, boxes, box_intensity, t_hit, hit_intensity)
    keep = np.isfinite(t_hit) & (t_hit < cfg.lidar_max_range)
    keep &= rng.random(len(d)) >= cfg.lidar_dropout
    t = t_hit[keep] + rng.normal(0.0, cfg.lidar_range_noise, int(keep.sum()))
    points = origin + d[keep] * t[:, None]
    noisy_intensity = np.clip(hit_intensity[keep] + rng.uniform(-0.04, 0.04, len(t)), 0.0, 1.0)
    return np.concatenate([points, noisy_intensity[:, None]], axis=1).astype(np.float32)


def _boxes(origin, d, azimuth, cfg, boxes, box_intensity, t_hit, hit_intensity):
    """Nearest box hits; each box is tested only on the azimuth columns it spans."""
    beams, columns = cfg.lidar_beams, cfg.lidar_azimuths
    t_hit, hit_intensity = t_hit.copy(), hit_intensity.copy()
    step = 2 * np.pi / columns
    for box, value in zip(boxes, box_intensity):
        distance = np.hypot(box[0], box[1])
        if distance > cfg.lidar_max_range + 10:
            continue
        c, s = np.cos(box[3]), np.sin(box[3])
        local_x, local_y = -(c * box[0] + s * box[1]), s * box[0] - c * box[1]
        if abs(local_x) <= box[4] / 2 and abs(local_y) <= box[5] / 2:  # the sensor is inside the footprint
            continue
        radius = np.hypot(box[4], box[5]) / 2
        if distance <= radius:  # too close to bound its azimuth span: test every column
            cols = np.arange(columns)
        else:
            centre = np.arctan2(box[1], box[0])
            half = np.arcsin(radius / distance)
            first = int(np.floor((centre - half - azimuth[0]) / step))
            last = int(np.ceil((centre + half - azimuth[0]) / step))
            cols = np.arange(first, last + 1) % columns
        rays = (np.arange(beams)[:, None] * columns + cols[None, :]).ravel()
        t, _ = ray_box(origin, d[rays], box)
        closer = t < t_hit[rays]
        t_hit[rays[closer]] = t[closer]
        hit_intensity[rays[closer]] = value
    return t_hit, hit_intensity
