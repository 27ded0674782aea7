"""Frames -> model tensors and training targets.

``FrameEncoder`` turns ``vmn.types.Frame`` objects into a ``Batch``: resized,
normalized camera images with their rescaled calibration, LiDAR points in the
window, and for each ground-truth element its class index, keypoints and token
sequence on the BEV grid. Nothing here is learned.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from vmn.geometry import keypoints, sample_by_curvature, sample_fixed_interval
from vmn.model.config import MapModelConfig
from vmn.tokens import EOS, Grid
from vmn.types import Frame, Window

IMAGE_MEAN = (0.485, 0.456, 0.406)
IMAGE_STD = (0.229, 0.224, 0.225)


@dataclass
class Targets:
    """Ground truth of one frame (E elements, k keypoints, T = 2 * max_vertices + 1 tokens).

    labels: [E] int64 class indices; keypoints: [E, k, 2] in [0, 1] window coordinates;
    tokens: [E, T] int64 vertex tokens, EOS-terminated and EOS-padded; lengths: [E] tokens incl. EOS.
    """

    labels: torch.Tensor
    keypoints: torch.Tensor
    tokens: torch.Tensor
    lengths: torch.Tensor

    def to(self, device: torch.device) -> "Targets":
        return Targets(self.labels.to(device), self.keypoints.to(device), self.tokens.to(device),
                       self.lengths.to(device))


@dataclass
class Batch:
    """B frames. images: [B, N_cam, 3, H, W]; intrinsics: [B, N_cam, 3, 3] (for the resized image);
    cam_to_ego: [B, N_cam, 4, 4]; points: [P, 4] LiDAR of all frames; point_batch: [P] frame index."""

    frame_ids: list[str]
    images: torch.Tensor | None
    intrinsics: torch.Tensor | None
    cam_to_ego: torch.Tensor | None
    points: torch.Tensor | None
    point_batch: torch.Tensor | None
    targets: list[Targets]

    def __len__(self) -> int:
        return len(self.frame_ids)

    def to(self, device: torch.device) -> "Batch":
        """The same batch on ``device`` (the same tensors where they are already there)."""
        def move(tensor):
            return None if tensor is None else tensor.to(device)

        return Batch(self.frame_ids, move(self.images), move(self.intrinsics), move(self.cam_to_ego),
                     move(self.points), move(self.point_batch), [t.to(device) for t in self.targets])


class FrameEncoder:
    """Callable collate function: list[Frame] -> Batch, following a ``MapModelConfig``."""

    def __init__(self, config: MapModelConfig):
        self.config = config
        xmin, xmax, ymin, ymax = config.window
        self.window = Window(xmin, xmax, ymin, ymax)
        self.grid = Grid(self.window, *config.grid)
        self.num_keypoints = {"bbox": 2, "sme": 3, "extreme": 4}[config.detector.keypoint]
        self.max_tokens = 2 * config.generator.max_vertices + 1

    def __call__(self, frames: list[Frame]) -> Batch:
        if not frames:
            raise ValueError("frames: empty batch")
        use_camera = self.config.modality in ("camera", "fusion")
        use_lidar = self.config.modality in ("lidar", "fusion")
        images = intrinsics = cam_to_ego = points = point_batch = None
        if use_camera:
            images, intrinsics, cam_to_ego = self._cameras(frames)
        if use_lidar:
            points, point_batch = self._lidar(frames)
        return Batch([f.frame_id for f in frames], images, intrinsics, cam_to_ego, points, point_batch,
                     [self.targets(f) for f in frames])

    def _cameras(self, frames: list[Frame]):
        counts = {len(f.cameras) for f in frames}
        if 0 in counts:
            bad = next(f.frame_id for f in frames if not f.cameras)
            raise ValueError(f"frame {bad}: modality {self.config.modality!r} needs camera images, found none")
        if len(counts) > 1:
            raise ValueError(f"cameras: frames of one batch need the same number of cameras, got {sorted(counts)}")
        height, width = self.config.camera.image_size
        mean = torch.tensor(IMAGE_MEAN).view(3, 1, 1)
        std = torch.tensor(IMAGE_STD).view(3, 1, 1)
        images, intrinsics, extrinsics = [], [], []
        for frame in frames:
            for camera in frame.cameras:
                image = torch.from_numpy(np.ascontiguousarray(camera.image)).permute(2, 0, 1).float() / 255.0
                h, w = image.shape[1:]
                image = F.interpolate(image[None], size=(height, width), mode="bilinear", align_corners=False)[0]
                images.append((image - mean) / std)
                scale = np.diag([width / w, height / h, 1.0])
                intrinsics.append(torch.from_numpy(scale @ camera.intrinsics).float())
                extrinsics.append(torch.from_numpy(camera.extrinsics).float())
        n = len(frames[0].cameras)
        return (torch.stack(images).view(len(frames), n, 3, height, width),
                torch.stack(intrinsics).view(len(frames), n, 3, 3),
                torch.stack(extrinsics).view(len(frames), n, 4, 4))

    def _lidar(self, frames: list[Frame]):
        zmin, zmax = self.config.lidar.z_range
        chunks, owners = [], []
        for index, frame in enumerate(frames):
            cloud = frame.lidar
            keep = (self.window.contains(cloud[:, :2]) & (cloud[:, 2] >= zmin) & (cloud[:, 2] <= zmax))
            cloud = cloud[keep]
            limit = self.config.lidar.max_points
            if len(cloud) > limit:
                # An even stride keeps the subsample deterministic and spatially uniform.
                cloud = cloud[np.linspace(0, len(cloud) - 1, limit).astype(np.int64)]
            chunks.append(torch.from_numpy(np.ascontiguousarray(cloud)))
            owners.append(torch.full((len(cloud),), index, dtype=torch.int64))
        return torch.cat(chunks), torch.cat(owners)

    def vertices(self, points: np.ndarray) -> np.ndarray:
        """The GT polyline's vertices as the generator sees them: sampled, capped at max_vertices."""
        sampling = self.config.generator.sampling
        if sampling == "curvature":
            points = sample_by_curvature(points)
        elif sampling == "fixed":
            points = sample_fixed_interval(points)
        limit = self.config.generator.max_vertices
        if len(points) > limit:
            points = points[np.linspace(0, len(points) - 1, limit).round().astype(np.int64)]
        return points

    def targets(self, frame: Frame) -> Targets:
        """The frame's elements of the configured classes; beyond ``num_queries`` of them the rest
        are dropped (a set detector cannot match more elements than it has queries)."""
        classes = self.config.classes
        elements = [e for e in frame.gt_map.elements if e.label in classes][: self.config.detector.num_queries]
        k, T = self.num_keypoints, self.max_tokens
        labels = torch.zeros(len(elements), dtype=torch.int64)
        kps = torch.zeros(len(elements), k, 2)
        tokens = torch.full((len(elements), T), EOS, dtype=torch.int64)
        lengths = torch.zeros(len(elements), dtype=torch.int64)
        for i, element in enumerate(elements):
            labels[i] = classes.index(element.label)
            vertices = self.vertices(element.points)
            kps[i] = torch.from_numpy(self.normalize(keypoints(vertices, self.config.detector.keypoint)))
            sequence = self.grid.encode(vertices)
            tokens[i, : len(sequence)] = torch.from_numpy(sequence)
            lengths[i] = len(sequence)
        return Targets(labels, kps, tokens, lengths)

    def normalize(self, points: np.ndarray) -> np.ndarray:
        """Metres -> [0, 1] window coordinates (float32)."""
        w = self.window
        out = (points - [w.xmin, w.ymin]) / [w.xmax - w.xmin, w.ymax - w.ymin]
        return np.clip(out, 0.0, 1.0).astype(np.float32)

    def denormalize(self, points: np.ndarray) -> np.ndarray:
        w = self.window
        return np.asarray(points, dtype=np.float64) * [w.xmax - w.xmin, w.ymax - w.ymin] + [w.xmin, w.ymin]
