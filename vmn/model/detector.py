"""The map element detector: element queries of k keypoint embeddings, a transformer
decoder with self-attention and deformable cross-attention, keypoint and class heads.

Query (i, j) — keypoint j of element i — starts as e_p(i) + e_kp(j) (the paper's
keypoint embedding). Every keypoint query has a reference point in [0, 1] window
coordinates; each layer's keypoint head refines it (Deformable DETR's iterative
refinement) and the refined point is that layer's keypoint prediction, so every
layer gives an output for the auxiliary losses.
"""
from __future__ import annotations

import math

import torch
from torch import nn

from vmn.model.config import MapModelConfig
from vmn.model.deformable import MultiScaleDeformableAttention

KEYPOINT_COUNT = {"bbox": 2, "sme": 3, "extreme": 4}


def inverse_sigmoid(x: torch.Tensor, eps: float = 1e-5) -> torch.Tensor:
    x = x.clamp(eps, 1 - eps)
    return torch.log(x / (1 - x))


def mlp(in_dim: int, hidden: int, out_dim: int, layers: int) -> nn.Sequential:
    dims = [in_dim] + [hidden] * (layers - 1)
    modules = []
    for a, b in zip(dims[:-1], dims[1:]):
        modules += [nn.Linear(a, b), nn.ReLU()]
    modules.append(nn.Linear(dims[-1], out_dim))
    return nn.Sequential(*modules)


class DetectorLayer(nn.Module):
    """Post-norm DETR decoder layer: self-attention, deformable cross-attention, FFN.

    forward: queries [B, Q, d], positions [B, Q, d], reference [B, Q, 2], bev levels -> [B, Q, d].
    """

    def __init__(self, d_model: int, heads: int, ffn_dim: int, dropout: float, levels: int, points: int):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(d_model, heads, dropout=dropout, batch_first=True)
        self.cross_attn = MultiScaleDeformableAttention(d_model, heads, levels, points)
        self.ffn = nn.Sequential(nn.Linear(d_model, ffn_dim), nn.ReLU(), nn.Dropout(dropout),
                                 nn.Linear(ffn_dim, d_model))
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(d_model), nn.LayerNorm(d_model), nn.LayerNorm(d_model)
        self.dropout = nn.Dropout(dropout)

    def forward(self, queries, positions, reference, levels):
        q = queries + positions
        queries = self.norm1(queries + self.dropout(self.self_attn(q, q, queries, need_weights=False)[0]))
        queries = self.norm2(queries + self.dropout(self.cross_attn(queries + positions, reference, levels)))
        return self.norm3(queries + self.dropout(self.ffn(queries)))


class MapElementDetector(nn.Module):
    """forward: BEV levels (list of [B, d, H_l, W_l]) -> one dict per decoder layer with
    ``logits`` [B, N, num_classes] and ``keypoints`` [B, N, k, 2] in [0, 1] (x, y)."""

    def __init__(self, config: MapModelConfig):
        super().__init__()
        det, d = config.detector, config.d_model
        self.num_queries, self.k = det.num_queries, KEYPOINT_COUNT[det.keypoint]
        self.element_embed = nn.Embedding(self.num_queries, d)      # e_p(i)
        self.keypoint_embed = nn.Embedding(self.k, d)               # e_kp(j)
        self.initial_reference = nn.Linear(d, 2)
        self.position = mlp(2, d, d, 2)
        self.layers = nn.ModuleList(
            DetectorLayer(d, det.heads, det.ffn_dim, det.dropout, config.bev_levels, det.deform_points)
            for _ in range(det.layers))
        self.keypoint_heads = nn.ModuleList(mlp(d, d, 2, 3) for _ in range(det.layers))
        self.class_heads = nn.ModuleList(mlp(self.k * d, d, len(config.classes), 2) for _ in range(det.layers))
        self._reset_parameters()

    def _reset_parameters(self):
        prior = 0.01  # focal-loss prior: every query starts as "probably background"
        for head in self.class_heads:
            nn.init.constant_(head[-1].bias, -math.log((1 - prior) / prior))
        for head in self.keypoint_heads:
            nn.init.zeros_(head[-1].weight)
            nn.init.zeros_(head[-1].bias)

    def forward(self, levels: list[torch.Tensor]) -> list[dict[str, torch.Tensor]]:
        B, N, k = levels[0].shape[0], self.num_queries, self.k
        queries = (self.element_embed.weight[:, None] + self.keypoint_embed.weight[None]).reshape(N * k, -1)
        queries = queries[None].expand(B, -1, -1)                                # [B, N*k, d]
        reference = self.initial_reference(queries).sigmoid()                     # [B, N*k, 2]
        outputs = []
        for layer, kp_head, cls_head in zip(self.layers, self.keypoint_heads, self.class_heads):
            queries = layer(queries, self.position(reference), reference, levels)
            refined = (inverse_sigmoid(reference) + kp_head(queries)).sigmoid()
            logits = cls_head(queries.reshape(B, N, -1))                          # concat of the k embeddings
            outputs.append({"logits": logits, "keypoints": refined.view(B, N, k, 2)})
            reference = refined.detach()  # as Deformable DETR: no gradient through the reference chain
        return outputs
