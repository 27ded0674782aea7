"""Inference over a dataset, and validation (loss + map AP)."""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
from tqdm import tqdm

from vmn.metrics import map_ap
from vmn.model.bev_features import DTYPE as BEV_DTYPE
from vmn.model.bev_features import BevFeatureWriter
from vmn.model.vectormapnet import VectorMapNet
from vmn.types import Frame, VectorMap


def predict_frames(model: VectorMapNet, frames: Sequence[Frame], batch_size: int = 4,
                   progress: bool = False, workers: int = 1, seed: int = 0,
                   bev_writer: BevFeatureWriter | None = None) -> list[VectorMap]:
    """The model's map for every frame, in order (eval mode, greedy unless the config says top_p).

    ``workers`` > 1 predicts batches in that many processes of one torch thread each
    (``vmn.parallel``): a second thread barely helps a model this small (9.2 s against 9.7 s for
    60 frames), a second process nearly halves the time. Top-p decoding draws each batch's
    samples from a generator seeded by ``seed`` and the batch's first frame, so its maps do
    not depend on the number of workers or on what drew random numbers before. ``bev_writer``
    also receives every frame's level-0 BEV features (float16), in order, at no extra encoder pass.
    """
    from vmn.parallel import forked_imap

    if workers > 1 and model.device.type != "cpu":
        raise ValueError(f"workers: a model on {model.device} predicts in this process alone (forked "
                         f"processes cannot share its CUDA context), got workers={workers}")
    model.eval()
    starts = range(0, len(frames), batch_size)
    maps = []
    keep_bev = bev_writer is not None
    for batch_maps, features in tqdm(forked_imap(_predict_batch, (model, frames, batch_size, seed, keep_bev),
                                                 starts, workers),
                                     total=len(starts), desc="predict", disable=not progress):
        maps.extend(batch_maps)
        if keep_bev:
            bev_writer.add([m.frame_id for m in batch_maps], features)
    return maps


def _predict_batch(state: tuple, start: int) -> tuple[list[VectorMap], np.ndarray | None]:
    """The maps of frames ``start .. start + batch_size - 1``, and their level-0 BEV features
    [B, C, H, W] float16 when asked for (else None)."""
    model, frames, batch_size, seed, keep_bev = state
    rng = None
    if model.config.generator.decoding == "top_p":
        entropy = np.random.SeedSequence([seed, start]).generate_state(2, np.uint64)[0]
        rng = torch.Generator(device=model.device).manual_seed(int(entropy) % 2**63)
    batch = model.encoder([frames[i] for i in range(start, min(start + batch_size, len(frames)))]).to(model.device)
    with torch.no_grad():
        levels = model.bev(batch)
    features = levels[0].cpu().numpy().astype(BEV_DTYPE) if keep_bev else None
    return model.predict_from_bev(batch, levels, rng=rng), features


@torch.no_grad()
def evaluate_model(model: VectorMapNet, frames: Sequence[Frame], batch_size: int = 4) -> dict:
    """Validation: stage-1 loss terms averaged over batches, and Chamfer and Fréchet mAP."""
    model.eval()
    sums, count = {}, 0
    for start in range(0, len(frames), batch_size):
        batch = model.encoder([frames[i] for i in range(start, min(start + batch_size, len(frames)))])
        loss, terms = model(batch.to(model.device), 1)
        terms["loss"] = loss.item()
        for k, v in terms.items():
            sums[k] = sums.get(k, 0.0) + v
        count += 1
    result = {k: v / max(count, 1) for k, v in sums.items()}
    predictions = predict_frames(model, frames, batch_size)
    gts = [frame.gt_map for frame in frames]
    for metric in ("chamfer", "frechet"):
        result[f"{metric}_mAP"] = float(map_ap(predictions, gts, metric=metric)["mAP"])
    return result
