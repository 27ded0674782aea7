"""Training losses: the detector's set loss (per decoder layer) and the generator's NLL.

Detector (paper appendix): Hungarian matching, then focal classification
(weight 2) over all queries, smooth L1 on matched keypoints in metres (0.1) and
GIoU of the matched keypoint boxes (1), each normalized by the number of
ground-truth elements; every decoder layer adds the same loss (auxiliary losses).
Generator: token NLL averaged over each polyline's tokens (1 / 2N_v), then over lines.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from vmn.model.config import MapModelConfig
from vmn.model.data import Targets
from vmn.model.matcher import HungarianMatcher, keypoint_boxes, pairwise_giou, smooth_l1_metres

IGNORE = -100


def sigmoid_focal_loss(logits: torch.Tensor, targets: torch.Tensor, alpha: float, gamma: float) -> torch.Tensor:
    """Element-wise focal loss (Lin et al. 2017); logits and targets of the same shape."""
    prob = logits.sigmoid()
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = prob * targets + (1 - prob) * (1 - targets)
    weight = alpha * targets + (1 - alpha) * (1 - targets)
    return weight * ce * (1 - p_t) ** gamma


class SetCriterion:
    def __init__(self, config: MapModelConfig):
        self.config = config.detector
        self.window_size = (config.window[1] - config.window[0], config.window[3] - config.window[2])
        self.matcher = HungarianMatcher(config.detector, self.window_size)

    def detection(self, outputs: list[dict], targets: list[Targets]):
        """outputs: per layer {"logits" [B, N, C], "keypoints" [B, N, k, 2]}.

        Returns (loss, terms of the last layer, matches of the last layer: per frame (query idx, gt idx)).
        """
        c = self.config
        num_gt = max(sum(len(t.labels) for t in targets), 1)
        total = outputs[0]["logits"].new_zeros(())
        for layer_output in outputs:
            logits, kps = layer_output["logits"], layer_output["keypoints"]
            matches = [self.matcher.match(logits[b], kps[b], t.labels, t.keypoints) for b, t in enumerate(targets)]
            onehot = torch.zeros_like(logits)
            pred_kps, gt_kps = [], []
            for b, ((rows, cols), t) in enumerate(zip(matches, targets)):
                onehot[b, rows, t.labels[cols]] = 1.0
                pred_kps.append(kps[b, rows])
                gt_kps.append(t.keypoints[cols])
            pred_kps, gt_kps = torch.cat(pred_kps), torch.cat(gt_kps)
            cls = sigmoid_focal_loss(logits, onehot, c.focal_alpha, c.focal_gamma).sum() / num_gt
            reg = smooth_l1_metres(pred_kps, gt_kps, pred_kps.new_tensor(self.window_size)).sum() / num_gt
            giou = pairwise_giou(keypoint_boxes(pred_kps), keypoint_boxes(gt_kps)).diagonal()
            iou = (1 - giou).sum() / num_gt
            total = total + c.cls_weight * cls + c.reg_weight * reg + c.iou_weight * iou
        terms = {"cls": cls.item(), "reg": reg.item(), "iou": iou.item()}
        return total, terms, matches

    @staticmethod
    def generation(logits: torch.Tensor, tokens: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
        """logits [n, T, vocab], target tokens [n, T], lengths [n] -> mean per-line NLL."""
        T = tokens.shape[1]
        valid = torch.arange(T, device=tokens.device)[None] < lengths[:, None]
        targets = tokens.masked_fill(~valid, IGNORE)
        nll = F.cross_entropy(logits.transpose(1, 2), targets, ignore_index=IGNORE, reduction="none")  # [n, T]
        return (nll.sum(dim=1) / lengths.clamp(min=1)).mean()
