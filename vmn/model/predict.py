"""Inference over a dataset, and validation (loss + map AP when ``vmn.metrics`` is present)."""
from __future__ import annotations

from typing import Sequence

import torch
from tqdm import tqdm

from vmn.model.vectormapnet import VectorMapNet
from vmn.types import Frame, VectorMap


def predict_frames(model: VectorMapNet, frames: Sequence[Frame], batch_size: int = 4,
                   progress: bool = False) -> list[VectorMap]:
    """The model's map for every frame, in order (eval mode, greedy unless the config says top_p)."""
    model.eval()
    maps = []
    starts = range(0, len(frames), batch_size)
    for start in tqdm(starts, desc="predict", disable=not progress):
        maps.extend(model.predict_batch(model.encoder([frames[i] for i in range(start, min(start + batch_size,
                                                                                            len(frames)))])))
    return maps


@torch.no_grad()
def evaluate_model(model: VectorMapNet, frames: Sequence[Frame], batch_size: int = 4) -> dict:
    """Validation: stage-1 loss terms averaged over batches; Chamfer and Fréchet mAP if available."""
    model.eval()
    sums, count = {}, 0
    for start in range(0, len(frames), batch_size):
        batch = model.encoder([frames[i] for i in range(start, min(start + batch_size, len(frames)))])
        loss, terms = model(batch, 1)
        terms["loss"] = loss.item()
        for k, v in terms.items():
            sums[k] = sums.get(k, 0.0) + v
        count += 1
    result = {k: v / max(count, 1) for k, v in sums.items()}
    try:
        from vmn.metrics import map_ap  # written alongside; validation falls back to the loss without it
    except ImportError:
        return result
    predictions = predict_frames(model, frames, batch_size)
    gts = [frame.gt_map for frame in frames]
    for metric in ("chamfer", "frechet"):
        result[f"{metric}_mAP"] = float(map_ap(predictions, gts, metric=metric)["mAP"])
    return result
