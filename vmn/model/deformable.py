"""Multi-scale deformable attention (Zhu et al. 2021) written with ``grid_sample``.

Each query looks at ``points`` locations per head and per BEV level, placed by
learned offsets around its reference point, and averages the bilinearly sampled
values with learned softmax weights. Coordinates are in [0, 1] of the window
(x along the columns, y along the rows).
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


def deformable_sample(values: list[torch.Tensor], locations: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """The core of deformable attention.

    Args:
        values: per level l, [B, heads, head_dim, H_l, W_l].
        locations: [B, Q, heads, L, P, 2] sampling locations in [0, 1] (x, y).
        weights: [B, Q, heads, L, P] attention weights (softmax over L * P).
    Returns:
        [B, Q, heads * head_dim].
    """
    B, Q, heads, L, P, _ = locations.shape
    head_dim = values[0].shape[2]
    grid = 2.0 * locations - 1.0
    out = locations.new_zeros(B * heads, head_dim, Q)
    for level, value in enumerate(values):
        value = value.flatten(0, 1)                                               # [B*heads, hd, H, W]
        level_grid = grid[:, :, :, level].permute(0, 2, 1, 3, 4).flatten(0, 1)     # [B*heads, Q, P, 2]
        sampled = F.grid_sample(value, level_grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        level_weights = weights[:, :, :, level].permute(0, 2, 1, 3).flatten(0, 1)  # [B*heads, Q, P]
        out = out + (sampled * level_weights[:, None]).sum(dim=-1)
    return out.view(B, heads, head_dim, Q).permute(0, 3, 1, 2).reshape(B, Q, heads * head_dim)


class MultiScaleDeformableAttention(nn.Module):
    """forward: query [B, Q, d], reference [B, Q, 2] in [0, 1], values list of [B, d, H_l, W_l] -> [B, Q, d]."""

    def __init__(self, d_model: int, heads: int, levels: int, points: int):
        super().__init__()
        if d_model % heads:
            raise ValueError(f"d_model {d_model} must be divisible by heads {heads}")
        self.heads, self.levels, self.points = heads, levels, points
        self.offsets = nn.Linear(d_model, heads * levels * points * 2)
        self.attention = nn.Linear(d_model, heads * levels * points)
        self.value_proj = nn.Linear(d_model, d_model)
        self.output_proj = nn.Linear(d_model, d_model)
        self._reset_parameters()

    def _reset_parameters(self):
        # As Deformable DETR: heads start looking in evenly spread directions, farther for later points.
        nn.init.zeros_(self.offsets.weight)
        angles = torch.arange(self.heads, dtype=torch.float32) * (2.0 * math.pi / self.heads)
        directions = torch.stack([angles.cos(), angles.sin()], dim=-1)
        directions = directions / directions.abs().max(dim=-1, keepdim=True).values
        bias = directions[:, None, None, :].repeat(1, self.levels, self.points, 1)
        bias *= torch.arange(1, self.points + 1, dtype=torch.float32)[None, None, :, None]
        with torch.no_grad():
            self.offsets.bias.copy_(bias.flatten())
        nn.init.zeros_(self.attention.weight)
        nn.init.zeros_(self.attention.bias)
        nn.init.xavier_uniform_(self.value_proj.weight)
        nn.init.zeros_(self.value_proj.bias)
        nn.init.xavier_uniform_(self.output_proj.weight)
        nn.init.zeros_(self.output_proj.bias)

    def forward(self, query: torch.Tensor, reference: torch.Tensor, values: list[torch.Tensor]) -> torch.Tensor:
        B, Q, d = query.shape
        heads, L, P = self.heads, self.levels, self.points
        head_dim = d // heads
        projected = []
        for value in values:
            H, W = value.shape[-2:]
            v = self.value_proj(value.flatten(2).transpose(1, 2))                 # [B, HW, d]
            projected.append(v.transpose(1, 2).reshape(B, heads, head_dim, H, W))
        sizes = query.new_tensor([[v.shape[-1], v.shape[-2]] for v in values])   # [L, 2] (W, H)
        offsets = self.offsets(query).view(B, Q, heads, L, P, 2)
        locations = reference[:, :, None, None, None, :] + offsets / sizes[None, None, None, :, None, :]
        weights = self.attention(query).view(B, Q, heads, L * P).softmax(dim=-1).view(B, Q, heads, L, P)
        return self.output_proj(deformable_sample(projected, locations, weights))
