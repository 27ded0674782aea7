"""LiDAR branch: PointPillars with dynamic voxelization, then a small BEV CNN.

Dynamic voxelization (Zhou et al. 2020) keeps every point: each point finds its
pillar on the BEV grid, a one-layer PointNet embeds it together with its offsets
from the pillar's mean and centre, and a scatter-max pools each pillar. No
fixed pillar or point budget, no padding.
"""
from __future__ import annotations

import math

import torch
from torch import nn

from vmn.model.config import LidarConfig

POINT_FEATURES = 9  # x, y, z, intensity, offsets to the pillar mean (3), offsets to the pillar centre (2)


def conv_bn_relu(in_ch: int, out_ch: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(in_ch, out_ch, 3, stride, 1, bias=False), nn.BatchNorm2d(out_ch), nn.ReLU())


class PillarEncoder(nn.Module):
    """forward: points [P, 4] (x, y, z, intensity), point_batch [P], batch_size
    -> canvas [B, pointnet_channels, ny, nx] (rows follow y, columns follow x)."""

    def __init__(self, config: LidarConfig, window: tuple[float, float, float, float], grid: tuple[int, int]):
        super().__init__()
        self.window = window
        self.nx, self.ny = grid
        self.channels = config.pointnet_channels
        self.pointnet = nn.Sequential(nn.Linear(POINT_FEATURES, self.channels, bias=False),
                                      nn.BatchNorm1d(self.channels), nn.ReLU())

    def forward(self, points: torch.Tensor, point_batch: torch.Tensor, batch_size: int) -> torch.Tensor:
        xmin, xmax, ymin, ymax = self.window
        cell_x, cell_y = (xmax - xmin) / self.nx, (ymax - ymin) / self.ny
        canvas = points.new_zeros(batch_size * self.ny * self.nx, self.channels)
        if len(points) == 0:
            return canvas.view(batch_size, self.ny, self.nx, self.channels).permute(0, 3, 1, 2)
        ix = ((points[:, 0] - xmin) / cell_x).floor().long().clamp(0, self.nx - 1)
        iy = ((points[:, 1] - ymin) / cell_y).floor().long().clamp(0, self.ny - 1)
        cell = (point_batch * self.ny + iy) * self.nx + ix
        pillars, inverse = torch.unique(cell, return_inverse=True)
        counts = points.new_zeros(len(pillars)).index_add_(0, inverse, points.new_ones(len(points)))
        mean = points.new_zeros(len(pillars), 3).index_add_(0, inverse, points[:, :3]) / counts[:, None]
        centre = torch.stack([xmin + (ix.float() + 0.5) * cell_x, ymin + (iy.float() + 0.5) * cell_y], dim=1)
        scale = points.new_tensor([xmax - xmin, ymax - ymin, 1.0]) / 2
        features = torch.cat([points[:, :3] / scale, points[:, 3:4], points[:, :3] - mean[inverse],
                              points[:, :2] - centre], dim=1)
        embedded = self.pointnet(features)                                         # [P, C]
        pooled = embedded.new_zeros(len(pillars), self.channels)
        pooled = pooled.scatter_reduce(0, inverse[:, None].expand_as(embedded), embedded, "amax",
                                       include_self=False)
        canvas = canvas.index_copy(0, pillars, pooled)
        return canvas.view(batch_size, self.ny, self.nx, self.channels).permute(0, 3, 1, 2)


class LidarBranch(nn.Module):
    """Pillars on the full grid, then a BEV CNN that halves the resolution log2(downsample) times.

    forward: points [P, 4], point_batch [P], batch_size -> [B, out_channels, ny / ds, nx / ds].
    """

    def __init__(self, config: LidarConfig, window, grid, downsample: int):
        super().__init__()
        self.pillars = PillarEncoder(config, window, grid)
        steps = int(round(math.log2(downsample)))
        if 2 ** steps != downsample:
            raise ValueError(f"bev_downsample: must be a power of two, got {downsample}")
        layers = [conv_bn_relu(config.pointnet_channels, config.cnn_channels)]
        for _ in range(steps):
            layers += [conv_bn_relu(config.cnn_channels, config.cnn_channels, 2),
                       conv_bn_relu(config.cnn_channels, config.cnn_channels)]
        layers.append(conv_bn_relu(config.cnn_channels, config.out_channels))
        self.cnn = nn.Sequential(*layers)

    def forward(self, points: torch.Tensor, point_batch: torch.Tensor, batch_size: int) -> torch.Tensor:
        return self.cnn(self.pillars(points, point_batch, batch_size))
