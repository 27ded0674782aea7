"""Inverse perspective mapping: image features -> BEV features on several ground planes.

Each BEV cell centre is lifted to every plane height z, projected into every
camera with its calibration, and the camera's feature map is sampled there with
``grid_sample``. A cell's feature is the average over the cameras that see it
(point in front of the camera and inside the image); the planes are concatenated
and mixed by a 1 x 1 convolution, as the paper's camera branch does.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def bev_cell_centres(window: tuple[float, float, float, float], height: int, width: int) -> torch.Tensor:
    """[height, width, 2] ego (x, y) of the cell centres; rows follow y, columns follow x."""
    xmin, xmax, ymin, ymax = window
    xs = xmin + (torch.arange(width, dtype=torch.float32) + 0.5) * (xmax - xmin) / width
    ys = ymin + (torch.arange(height, dtype=torch.float32) + 0.5) * (ymax - ymin) / height
    grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([grid_x, grid_y], dim=-1)


def project_to_cameras(points: torch.Tensor, intrinsics: torch.Tensor, cam_to_ego: torch.Tensor,
                       image_size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """Project ego points into cameras.

    Args:
        points: [M, 3] ego-frame points.
        intrinsics: [B, N, 3, 3]; cam_to_ego: [B, N, 4, 4]; image_size: (H, W) of the images.
    Returns:
        grid: [B, N, M, 2] grid_sample coordinates in [-1, 1] (x right, y down);
        visible: [B, N, M] bool, in front of the camera and inside the image.
    """
    ego_to_cam = torch.linalg.inv(cam_to_ego)
    homogeneous = torch.cat([points, torch.ones_like(points[:, :1])], dim=1)            # [M, 4]
    in_camera = torch.einsum("bnij,mj->bnmi", ego_to_cam, homogeneous)[..., :3]         # [B, N, M, 3]
    pixels = torch.einsum("bnij,bnmj->bnmi", intrinsics, in_camera)
    depth = pixels[..., 2]
    uv = pixels[..., :2] / depth.clamp(min=1e-5)[..., None]
    height, width = image_size
    grid = torch.stack([2.0 * uv[..., 0] / width - 1.0, 2.0 * uv[..., 1] / height - 1.0], dim=-1)
    visible = (depth > 1e-3) & (grid.abs() <= 1.0).all(dim=-1)
    return grid, visible


class IPM(nn.Module):
    """forward: features [B, N, C, h, w], intrinsics [B, N, 3, 3], cam_to_ego [B, N, 4, 4]
    -> [B, out_channels, bev_h, bev_w]."""

    def __init__(self, in_channels: int, out_channels: int, plane_heights: tuple[float, ...],
                 window: tuple[float, float, float, float], bev_size: tuple[int, int],
                 image_size: tuple[int, int]):
        super().__init__()
        self.plane_heights = tuple(plane_heights)
        self.bev_size = bev_size
        self.image_size = image_size
        self.register_buffer("cells", bev_cell_centres(window, *bev_size), persistent=False)
        planes = len(self.plane_heights)
        self.mix = nn.Sequential(nn.Conv2d(planes * in_channels, out_channels, 1, bias=False),
                                 nn.BatchNorm2d(out_channels), nn.ReLU(),
                                 nn.Conv2d(out_channels, out_channels, 3, 1, 1, bias=False),
                                 nn.BatchNorm2d(out_channels), nn.ReLU())

    def lifted_points(self) -> torch.Tensor:
        """[P * bev_h * bev_w, 3]: every cell centre on every plane, plane-major."""
        cells = self.cells.reshape(-1, 2)
        return torch.cat([torch.cat([cells, torch.full_like(cells[:, :1], z)], dim=1)
                          for z in self.plane_heights])

    def forward(self, features: torch.Tensor, intrinsics: torch.Tensor, cam_to_ego: torch.Tensor) -> torch.Tensor:
        return self.mix(self.sample(features, intrinsics, cam_to_ego))

    def sample(self, features: torch.Tensor, intrinsics: torch.Tensor, cam_to_ego: torch.Tensor) -> torch.Tensor:
        """The plane features before mixing: [B, P * C, bev_h, bev_w], plane-major; 0 where no camera sees."""
        B, N, C, h, w = features.shape
        bev_h, bev_w = self.bev_size
        planes = len(self.plane_heights)
        grid, visible = project_to_cameras(self.lifted_points(), intrinsics, cam_to_ego, self.image_size)
        sampled = F.grid_sample(features.reshape(B * N, C, h, w), grid.reshape(B * N, 1, -1, 2),
                                mode="bilinear", padding_mode="zeros", align_corners=False)
        sampled = sampled.view(B, N, C, -1) * visible[:, :, None].float()                  # [B, N, C, P*HW]
        count = visible.float().sum(dim=1).clamp(min=1.0)                                 # [B, P*HW]
        bev = sampled.sum(dim=1) / count[:, None]                                          # [B, C, P*HW]
        return bev.view(B, C, planes, bev_h, bev_w).permute(0, 2, 1, 3, 4).reshape(B, planes * C, bev_h, bev_w)
