"""Region-based training (mmTransformer's RTS) and mode selection.

The endpoint space (agent frame) is split into R regions by k-means over the
training set's ground-truth endpoints; proposal r * S ... r * S + S - 1 belongs to
region r (S proposals per region). A sample trains only the proposals of the
region holding its ground-truth endpoint: the best of them (smallest ADE) is
regressed onto the ground truth and is the target of the confidence softmax over
all R * S proposals. At inference the K most confident proposals are the modes.
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from scipy.cluster.vq import kmeans2


def fit_region_centers(endpoints: np.ndarray, num_regions: int, seed: int = 0) -> np.ndarray:
    """k-means centres [R, 2] of the ground-truth endpoints [M, 2], ordered by angle then range."""
    endpoints = np.asarray(endpoints, dtype=np.float64)
    if len(endpoints) < num_regions:
        raise ValueError(f"RTS: need at least {num_regions} training samples to fit {num_regions} regions, "
                         f"got {len(endpoints)}")
    centers, _ = kmeans2(endpoints, num_regions, minit="++", seed=np.random.default_rng(seed))
    order = np.lexsort((np.hypot(centers[:, 0], centers[:, 1]), np.arctan2(centers[:, 1], centers[:, 0])))
    return centers[order]


def assign_regions(endpoints: torch.Tensor, centers: torch.Tensor) -> torch.Tensor:
    """endpoints [B, 2], centers [R, 2] -> region index [B] (the nearest centre)."""
    return torch.cdist(endpoints, centers).argmin(dim=1)


def rts_loss(trajectories: torch.Tensor, logits: torch.Tensor, future: torch.Tensor, regions: torch.Tensor,
             proposals_per_region: int, confidence_weight: float) -> tuple[torch.Tensor, dict[str, float]]:
    """The training loss.

    Args:
        trajectories: [B, R * S, T, 2] predicted.
        logits: [B, R * S] confidence logits.
        future: [B, T, 2] ground truth.
        regions: [B] region of each ground-truth endpoint.
    """
    b, p = logits.shape
    ade = (trajectories - future[:, None]).norm(dim=-1).mean(dim=-1)                      # [B, P]
    in_region = torch.arange(p, device=logits.device)[None] // proposals_per_region == regions[:, None]
    best = ade.masked_fill(~in_region, float("inf")).argmin(dim=1)                        # [B]
    chosen = trajectories[torch.arange(b, device=best.device), best]                      # [B, T, 2]
    regression = F.smooth_l1_loss(chosen, future)
    confidence = F.cross_entropy(logits, best)
    loss = regression + confidence_weight * confidence
    return loss, {"regression": regression.item(), "confidence": confidence.item()}


def select_modes(trajectories: torch.Tensor, logits: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The k most confident proposals: ([B, k, T, 2], probabilities [B, k] summing to 1)."""
    top = logits.topk(k, dim=1).indices                                                   # [B, k]
    chosen = torch.gather(trajectories, 1, top[..., None, None].expand(-1, -1, *trajectories.shape[2:]))
    probabilities = torch.softmax(torch.gather(logits, 1, top), dim=1)
    return chosen, probabilities
