"""A surround rig of six pinhole cameras in the nuScenes layout, rendered by ray casting.

Each pixel's ray (through the pixel centre) is intersected with the ground
plane z = 0, whose colour comes from the ground raster: asphalt, paint (lines
with their dash pattern, zebra bars), kerb stones and verge, each with a world-fixed texture
so the same spot looks the same from every frame; beyond the raster it fades
into haze, above the horizon it is sky. Vehicles, pedestrians and clutter are
boxes, shaded by the face they show, drawn where nearer than the ground. Each
image then gets a random gain and Gaussian pixel noise (``camera_noise``).

Rig (ego frame x forward, y left, z up; yaw from x, counter-clockwise), modelled
on nuScenes' calibration: positions in metres, horizontal fields of view of 65
degrees (front, sides) and 90 degrees (back). Camera axes: x right, y down,
z forward. ``extrinsic_*_noise`` perturb the *reported* extrinsics only (a
calibration error for robustness studies); images use the true pose.
"""
from __future__ import annotations

import numpy as np

from sim.config import SensorConfig
from sim.raster import ASPHALT, CURB, OFF_ROAD, OUTSIDE, PAINT, GroundRaster, ray_box, world_hash

#: name, (x, y, z), yaw degrees, horizontal field of view degrees
RIG = (
    ("CAM_FRONT", (1.70, 0.00, 1.51), 0.0, 65.0),
    ("CAM_FRONT_RIGHT", (1.55, -0.49, 1.50), -55.0, 65.0),
    ("CAM_FRONT_LEFT", (1.52, 0.49, 1.51), 55.0, 65.0),
    ("CAM_BACK", (0.03, 0.00, 1.57), 180.0, 90.0),
    ("CAM_BACK_LEFT", (1.04, 0.81, 1.49), 110.0, 65.0),
    ("CAM_BACK_RIGHT", (1.05, -0.81, 1.49), -110.0, 65.0),
)
GROUND_COLOURS = {ASPHALT: (72, 72, 76), PAINT: (232, 232, 226), OFF_ROAD: (96, 112, 72), CURB: (150, 148, 142)}
TEXTURE = {ASPHALT: 14.0, PAINT: 10.0, OFF_ROAD: 36.0, CURB: 12.0}
HAZE, SKY_TOP, SKY_HORIZON = np.array([160, 165, 170.0]), np.array([90, 130, 200.0]), np.array([190, 205, 220.0])
FACE_SHADE = np.array([0.75, 0.6, 1.0])  # front/back, sides, top


def rig(cfg: SensorConfig) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """(name, intrinsics [3, 3], extrinsics ego <- camera [4, 4]) for each camera."""
    out = []
    for name, position, yaw_deg, fov_deg in RIG:
        focal = cfg.image_width / 2 / np.tan(np.deg2rad(fov_deg) / 2)
        intrinsics = np.array([[focal, 0, cfg.image_width / 2], [0, focal, cfg.image_height / 2], [0, 0, 1.0]])
        out.append((name, intrinsics, _extrinsics(position, np.deg2rad(yaw_deg))))
    return out


def _extrinsics(position, yaw: float, pitch: float = 0.0, roll: float = 0.0) -> np.ndarray:
    forward = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    right = np.array([np.sin(yaw), -np.cos(yaw), 0.0])
    down = np.array([0.0, 0.0, -1.0])
    rotation = np.stack([right, down, forward], axis=1)
    if pitch or roll:
        rotation = rotation @ _small_rotation(pitch, roll)
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = rotation, position
    return pose


def _small_rotation(pitch: float, roll: float) -> np.ndarray:
    cp, sp, cr, sr = np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    about_x = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    about_z = np.array([[cr, -sr, 0], [sr, cr, 0], [0, 0, 1]])
    return about_x @ about_z


def perturb(extrinsics: np.ndarray, cfg: SensorConfig, rng: np.random.Generator) -> np.ndarray:
    """Reported extrinsics with the configured calibration error."""
    if cfg.extrinsic_rot_noise_deg == 0 and cfg.extrinsic_trans_noise_m == 0:
        return extrinsics
    angles = np.deg2rad(rng.normal(0.0, cfg.extrinsic_rot_noise_deg, 3))
    cz, sz = np.cos(angles[2]), np.sin(angles[2])
    yaw = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    out = extrinsics.copy()
    out[:3, :3] = yaw @ extrinsics[:3, :3] @ _small_rotation(angles[0], angles[1])
    out[:3, 3] += rng.normal(0.0, cfg.extrinsic_trans_noise_m, 3)
    return out


class CameraView:
    """Per-camera constants: pixel rays and their ground hits in the ego frame (the ground moves with the ego)."""

    def __init__(self, intrinsics: np.ndarray, extrinsics: np.ndarray, cfg: SensorConfig, max_distance: float):
        h, w = cfg.image_height, cfg.image_width
        u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
        pixels = np.stack([u.ravel(), v.ravel(), np.ones(h * w)], axis=1)
        self.intrinsics, self.extrinsics, self.cfg = intrinsics, extrinsics, cfg
        self.rays = pixels @ np.linalg.inv(intrinsics).T @ extrinsics[:3, :3].T  # [H*W, 3] ego frame
        self.origin = extrinsics[:3, 3]
        self.down = self.rays[:, 2] < -1e-9
        self.t_ground = np.where(self.down, self.origin[2] / np.where(self.down, -self.rays[:, 2], 1.0), np.inf)
        self.ground_xy = self.origin[:2] + self.rays[:, :2] * np.where(self.down, self.t_ground, 0.0)[:, None]
        distance = np.linalg.norm(self.ground_xy - self.origin[:2], axis=1)
        self.fade = (np.clip(distance / max_distance, 0.0, 1.0) ** 2)[:, None]
        elevation = np.clip(self.rays[:, 2] / np.linalg.norm(self.rays, axis=1), 0.0, 1.0)[:, None]
        self.sky = SKY_HORIZON * (1 - elevation) + SKY_TOP * elevation

    def render(self, raster: GroundRaster, ego_pose: np.ndarray, boxes: np.ndarray, box_colours: np.ndarray,
               rng: np.random.Generator) -> np.ndarray:
        """One [H, W, 3] uint8 image. ``boxes`` [M, 7] ego frame, ``box_colours`` [M, 3]."""
        cfg = self.cfg
        h, w = cfg.image_height, cfg.image_width
        rotation, translation = ego_pose[:2, :2], ego_pose[:2, 3]
        world_xy = self.ground_xy @ rotation.T + translation
        classes = raster.lookup(world_xy)
        texture = world_hash(world_xy) - 0.5
        base = np.zeros((256, 3))
        amplitude = np.zeros(256)
        for cls, colour_value in GROUND_COLOURS.items():
            base[cls], amplitude[cls] = colour_value, TEXTURE[cls]
        base[OUTSIDE] = HAZE
        colour = base[classes] + (amplitude[classes] * texture)[:, None]
        colour = colour * (1 - self.fade) + HAZE * self.fade
        colour[~self.down] = self.sky[~self.down]
        if len(boxes):
            nearest = self.t_ground.copy()
            for m, x0, x1, y0, y1 in _box_windows(boxes, self.intrinsics, self.extrinsics, w, h):
                box, box_colour = boxes[m], box_colours[m]
                index = (np.arange(y0, y1)[:, None] * w + np.arange(x0, x1)[None, :]).ravel()
                t, face = ray_box(self.origin, self.rays[index], box)
                closer = t < nearest[index]
                hit = index[closer]
                nearest[hit] = t[closer]
                colour[hit] = box_colour * FACE_SHADE[face[closer]][:, None]
        gain = rng.uniform(0.85, 1.15)
        noisy = colour * gain + rng.normal(0.0, cfg.camera_noise, colour.shape).astype(np.float32)
        return np.clip(noisy, 0, 255).astype(np.uint8).reshape(h, w, 3)


def _box_windows(boxes, intrinsics, extrinsics, w, h) -> list[tuple[int, int, int, int, int]]:
    """(box index, x0, x1, y0, y1): pixel rectangles covering each visible box's projection."""
    x, y, z0, yaw, length, width, height = (boxes[:, i:i + 1] for i in range(7))
    c, s = np.cos(yaw), np.sin(yaw)
    dx = np.array([1, 1, -1, -1, 1, 1, -1, -1]) * length / 2
    dy = np.array([1, -1, 1, -1, 1, -1, 1, -1]) * width / 2
    dz = np.array([0, 0, 0, 0, 1, 1, 1, 1]) * height
    corners = np.stack([x + c * dx - s * dy, y + s * dx + c * dy, z0 + dz], axis=-1)  # [M, 8, 3]
    camera = (corners - extrinsics[:3, 3]) @ extrinsics[:3, :3]
    depth = camera[..., 2]
    projected = camera @ intrinsics.T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = projected[..., :2] / np.maximum(projected[..., 2:], 1e-6)
    out = []
    for m in np.flatnonzero(np.any(depth >= 0.1, axis=1)):
        if np.any(depth[m] < 0.1):  # straddles the image plane: test the whole image
            out.append((int(m), 0, w, 0, h))
            continue
        x0, y0 = np.floor(uv[m].min(axis=0)).astype(int)
        x1, y1 = np.ceil(uv[m].max(axis=0)).astype(int) + 1
        x0, x1, y0, y1 = max(x0, 0), min(x1, w), max(y0, 0), min(y1, h)
        if x0 < x1 and y0 < y1:
            out.append((int(m), x0, x1, y0, y1))
    return out
