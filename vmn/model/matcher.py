"""Hungarian matching of detector queries to ground-truth elements (scipy), and the
keypoint-box geometry (GIoU) shared by the matching cost and the loss.

The cost is the paper's loss combination: focal classification (weight 2), smooth
L1 on keypoints in metres (0.1) and GIoU of the keypoint boxes (1).
"""
from __future__ import annotations

import torch
from scipy.optimize import linear_sum_assignment

from vmn.model.config import DetectorConfig

#: Boxes get at least this half-extent (window fraction) so a straight divider still has an area.
MIN_HALF_EXTENT = 2e-3


def keypoint_boxes(keypoints: torch.Tensor) -> torch.Tensor:
    """[..., k, 2] keypoints -> [..., 4] enclosing boxes (x0, y0, x1, y1), inflated to a minimal size."""
    low = keypoints.min(dim=-2).values - MIN_HALF_EXTENT
    high = keypoints.max(dim=-2).values + MIN_HALF_EXTENT
    return torch.cat([low, high], dim=-1)


def pairwise_giou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Generalized IoU of boxes a [N, 4] and b [M, 4] -> [N, M]."""
    area_a = (a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1])
    area_b = (b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1])
    low = torch.max(a[:, None, :2], b[None, :, :2])
    high = torch.min(a[:, None, 2:], b[None, :, 2:])
    inter = (high - low).clamp(min=0).prod(dim=-1)
    union = area_a[:, None] + area_b[None] - inter
    iou = inter / union.clamp(min=1e-12)
    hull = (torch.max(a[:, None, 2:], b[None, :, 2:]) - torch.min(a[:, None, :2], b[None, :, :2])).prod(dim=-1)
    return iou - (hull - union) / hull.clamp(min=1e-12)


def smooth_l1_metres(pred: torch.Tensor, target: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """Smooth L1 (beta 1 m) summed over keypoints and coordinates; inputs [..., k, 2] in [0, 1]."""
    diff = ((pred - target) * scale).abs()
    return torch.where(diff < 1.0, 0.5 * diff ** 2, diff - 0.5).sum(dim=(-1, -2))


class HungarianMatcher:
    """match(logits [N, C], keypoints [N, k, 2], labels [E], gt_keypoints [E, k, 2])
    -> (query indices [E], gt indices [E]) as int64 tensors, pairs of the optimal assignment."""

    def __init__(self, config: DetectorConfig, window_size: tuple[float, float]):
        self.config = config
        self.window_size = window_size

    def cost(self, logits, keypoints, labels, gt_keypoints) -> torch.Tensor:
        """[N, E] matching cost."""
        c = self.config
        prob = logits.sigmoid()[:, labels]                                      # [N, E]
        positive = c.focal_alpha * (1 - prob) ** c.focal_gamma * -(prob + 1e-8).log()
        negative = (1 - c.focal_alpha) * prob ** c.focal_gamma * -(1 - prob + 1e-8).log()
        cls_cost = positive - negative
        reg_cost = smooth_l1_metres(keypoints[:, None], gt_keypoints[None], keypoints.new_tensor(self.window_size))
        iou_cost = -pairwise_giou(keypoint_boxes(keypoints), keypoint_boxes(gt_keypoints))
        return c.cls_weight * cls_cost + c.reg_weight * reg_cost + c.iou_weight * iou_cost

    @torch.no_grad()
    def match(self, logits, keypoints, labels, gt_keypoints) -> tuple[torch.Tensor, torch.Tensor]:
        if len(labels) == 0:
            empty = torch.zeros(0, dtype=torch.int64, device=logits.device)
            return empty, empty
        cost = self.cost(logits.float(), keypoints.float(), labels, gt_keypoints.float())
        rows, cols = linear_sum_assignment(cost.cpu().numpy())   # scipy's solver runs on the CPU
        return (torch.as_tensor(rows, dtype=torch.int64, device=logits.device),
                torch.as_tensor(cols, dtype=torch.int64, device=logits.device))
