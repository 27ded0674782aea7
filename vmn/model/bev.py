"""The BEV feature extractor: camera branch, LiDAR branch, fusion, multi-scale levels.

Output: a list of ``bev_levels`` maps [B, d_model, H_l, W_l]; level 0 is the grid
divided by ``bev_downsample`` (rows follow y, columns follow x), each further level
halves it. The deformable detector reads all levels; the generator reads level 0.
"""
from __future__ import annotations

import torch
from torch import nn

from vmn.model.backbone import ImageEncoder
from vmn.model.config import MapModelConfig
from vmn.model.data import Batch
from vmn.model.ipm import IPM
from vmn.model.pillars import LidarBranch, conv_bn_relu


class CameraBranch(nn.Module):
    """forward: images [B, N, 3, H, W], intrinsics [B, N, 3, 3], cam_to_ego [B, N, 4, 4]
    -> [B, camera.out_channels, bev_h, bev_w]."""

    def __init__(self, config: MapModelConfig):
        super().__init__()
        camera = config.camera
        self.encoder = ImageEncoder(camera)
        nx, ny = config.grid
        self.out_channels = camera.out_channels
        self.bev_size = (ny // config.bev_downsample, nx // config.bev_downsample)
        self.ipm = IPM(camera.neck_channels, camera.out_channels, camera.plane_heights, config.window,
                       self.bev_size, camera.image_size)

    def forward(self, images, intrinsics, cam_to_ego) -> torch.Tensor:
        B, N = images.shape[:2]
        features = self.encoder(images.flatten(0, 1))
        return self.ipm(features.view(B, N, *features.shape[1:]), intrinsics, cam_to_ego)


class BEVFeatureExtractor(nn.Module):
    """forward: Batch -> list of [B, d_model, H_l, W_l], l = 0 .. bev_levels - 1."""

    def __init__(self, config: MapModelConfig):
        super().__init__()
        self.modality = config.modality
        channels = 0
        self.camera = self.lidar = None
        # A fusion model on sweeps without images: the camera half of the fused input is zero,
        # the value of "no camera evidence" (``VectorMapNet.without_cameras``).
        self.cameras_absent = False
        if config.modality in ("camera", "fusion"):
            self.camera = CameraBranch(config)
            channels += config.camera.out_channels
        if config.modality in ("lidar", "fusion"):
            self.lidar = LidarBranch(config.lidar, config.window, config.grid, config.bev_downsample)
            channels += config.lidar.out_channels
        # The paper's fusion: concatenation then two conv layers (applied to one branch too, as a projection).
        self.fuse = nn.Sequential(conv_bn_relu(channels, config.d_model), conv_bn_relu(config.d_model, config.d_model))
        self.down = nn.ModuleList(conv_bn_relu(config.d_model, config.d_model, 2)
                                  for _ in range(config.bev_levels - 1))

    def forward(self, batch: Batch) -> list[torch.Tensor]:
        maps = []
        if self.camera is not None and self.cameras_absent:
            maps.append(torch.zeros(len(batch), self.camera.out_channels, *self.camera.bev_size,
                                    device=batch.images.device))
        elif self.camera is not None:
            maps.append(self.camera(batch.images, batch.intrinsics, batch.cam_to_ego))
        if self.lidar is not None:
            maps.append(self.lidar(batch.points, batch.point_batch, len(batch)))
        levels = [self.fuse(torch.cat(maps, dim=1))]
        for down in self.down:
            levels.append(down(levels[-1]))
        return levels
