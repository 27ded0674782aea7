"""VectorNet's polyline subgraph (Gao et al., CVPR 2020): one token per polyline.

The forecaster uses it for map elements and for agents' histories (a trajectory
is a polyline too).

Each layer encodes every vertex with a shared MLP, max-pools over the polyline's
vertices, and concatenates the pooled vector back onto each vertex, so a vertex
learns about its whole polyline. The last layer's pooled vector is the token.
"""
from __future__ import annotations

import torch
from torch import nn


class SubgraphLayer(nn.Module):
    def __init__(self, in_dim: int, hidden: int):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(in_dim, hidden), nn.LayerNorm(hidden), nn.ReLU())

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
        """x: [batch, polylines, vertices, in_dim] -> [batch, polylines, vertices, 2 * hidden]."""
        encoded = self.mlp(x)
        pooled = masked_max(encoded, mask).unsqueeze(2).expand_as(encoded)
        return torch.cat([encoded, pooled], dim=-1)


def masked_max(x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    """Max over dim 2 of x [B, P, V, C] counting only vertices where mask [B, P, V] is True.

    A polyline with no valid vertex pools to zeros (callers mask such polylines out).
    """
    if mask is None:
        return x.max(dim=2).values
    pooled = x.masked_fill(~mask[..., None], float("-inf")).max(dim=2).values
    return torch.where(mask.any(dim=2, keepdim=True), pooled, torch.zeros_like(pooled))


class PolylineSubgraph(nn.Module):
    def __init__(self, in_dim: int, d_model: int, num_layers: int):
        super().__init__()
        hidden = d_model // 2
        dims = [in_dim] + [2 * hidden] * (num_layers - 1)
        self.layers = nn.ModuleList([SubgraphLayer(d, hidden) for d in dims])
        self.out = nn.Linear(2 * hidden, d_model)

    def forward(self, polylines: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """polylines: [batch, P, V, in_dim], mask [batch, P, V] of valid vertices -> tokens [batch, P, d_model]."""
        x = polylines
        for layer in self.layers:
            x = layer(x, mask)
        return self.out(masked_max(x, mask))
