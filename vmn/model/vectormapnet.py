"""VectorMapNet: BEV feature extractor -> map element detector -> polyline generator.

``model(batch, stage)`` returns the training loss and its terms; ``predict_batch``
and ``predict`` run inference and post-processing into ``VectorMap`` objects,
with an instance score (the detector's, rescaled by ``extent_score`` when
``extent_tau`` is set) and the generator's per-vertex scores.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn

from vmn.model.bev import BEVFeatureExtractor
from vmn.model.config import MapModelConfig
from vmn.model.criterion import SetCriterion
from vmn.model.data import Batch, FrameEncoder, Targets
from vmn.model.detector import MapElementDetector
from vmn.model.generator import PolylineGenerator, augment_vertices, jitter_keypoints, polyline_from_tokens
from vmn.types import Frame, MapElement, VectorMap


class VectorMapNet(nn.Module):
    def __init__(self, config: MapModelConfig):
        super().__init__()
        self.config = config
        self.encoder = FrameEncoder(config)
        self.bev = BEVFeatureExtractor(config)
        self.detector = MapElementDetector(config)
        self.generator = PolylineGenerator(config)
        self.criterion = SetCriterion(config)

    def without_cameras(self) -> VectorMapNet:
        """A fusion model for sweeps without camera images (their frames carry a placeholder image
        for batching): the camera branch is not run and gives zero BEV features, so the fusion
        layers see only the LiDAR half of their input. The model was never trained that way,
        so its scores then measure a LiDAR-only use of a fusion model, not the model."""
        if self.config.modality != "fusion":
            raise ValueError(f"without_cameras: a fusion model's switch; this model is {self.config.modality!r}")
        self.bev.cameras_absent = True
        return self

    @property
    def device(self) -> torch.device:
        """Where the weights are (``model.to(device)`` moves them); batches must be there too."""
        return next(self.parameters()).device

    def forward(self, batch: Batch, stage: int = 1,
                keypoint_gate: float = 0.0) -> tuple[torch.Tensor, dict[str, float]]:
        """Training loss. Stage 1: detector + generator teacher-forced on GT keypoints.
        Stage 2: the generator alone, conditioned on the matched predicted keypoints; with
        ``keypoint_gate`` > 0 (metres) only on those within it of the truth on every axis, and on
        the true keypoints elsewhere (``MapTrainConfig.finetune_keypoint_gate``). Stage 3 (the
        generator alone on cached BEV features) calls ``generation_loss`` directly."""
        with torch.set_grad_enabled(torch.is_grad_enabled() and stage != 2):   # stage 2: encoder and detector frozen
            levels = self.bev(batch)
            outputs = self.detector(levels)
            det_loss, terms, matches = self.criterion.detection(outputs, batch.targets)
        if stage != 2:
            gen_loss = self.generation_loss(levels[0], batch.targets)
            terms = {"det": det_loss.item(), **terms, "gen": gen_loss.item()}
            return det_loss + gen_loss, terms
        predicted = []
        for b, (target, (rows, cols)) in enumerate(zip(batch.targets, matches)):
            found, true = outputs[-1]["keypoints"][b, rows].detach(), target.keypoints[cols]   # [M, k, 2]
            if keypoint_gate > 0:
                error = ((found - true).abs() * found.new_tensor(self.criterion.window_size))  # metres
                near = (error <= keypoint_gate).flatten(1).all(1)                              # [M]
                found = torch.where(near[:, None, None], found, true)
            predicted.append((cols, found))
        gen_loss = self.generation_loss(levels[0], batch.targets, predicted)
        return gen_loss, {"det": det_loss.item(), **terms, "gen": gen_loss.item()}

    def generation_loss(self, bev: torch.Tensor, targets: list[Targets],
                        predicted: list[tuple[torch.Tensor, torch.Tensor]] | None = None) -> torch.Tensor:
        """The generator's token loss over a batch, teacher-forced. bev [B, d, H, W] (level 0);
        targets: each frame's truth. Lines are drawn from the true keypoints (jittered in training
        when ``generator.keypoint_noise`` is set) or, with ``predicted`` (stage 2), from each frame's
        (true element indices [M], their matched predicted keypoints [M, k, 2])."""
        batch_index, labels, keypoints, tokens, lengths = [], [], [], [], []
        for b, target in enumerate(targets):
            if predicted is None:
                order, points = torch.arange(len(target.labels), device=target.labels.device), target.keypoints
            else:
                order, points = predicted[b]
            batch_index.append(torch.full((len(order),), b, dtype=torch.int64, device=order.device))
            labels.append(target.labels[order])
            keypoints.append(points)
            tokens.append(target.tokens[order])
            lengths.append(target.lengths[order])
        batch_index, labels = torch.cat(batch_index), torch.cat(labels)
        keypoints, tokens, lengths = torch.cat(keypoints), torch.cat(tokens), torch.cat(lengths)
        if not len(tokens):  # no ground-truth element in the batch: a zero that still reaches every weight (DDP)
            return sum(p.sum() for p in self.generator.parameters()) * 0.0
        # Most lines end long before max_vertices: every step past the batch's longest is padding
        # that causal attention never lets an earlier step see, so dropping it changes no logit.
        tokens = tokens[:, : int(lengths.max())]
        gen = self.config.generator
        inputs = augment_vertices(tokens, lengths, gen.noise_prob, gen.noise_std, self.config.grid) \
            if self.training and gen.noise_prob > 0 else tokens
        if self.training and predicted is None and any(gen.keypoint_noise):
            keypoints = jitter_keypoints(keypoints, gen.keypoint_noise, self.criterion.window_size)
        logits = self.generator(bev, batch_index, labels, keypoints, inputs)
        return self.criterion.generation(logits, tokens, lengths)

    @torch.no_grad()
    def predict_batch(self, batch: Batch, rng: torch.Generator | None = None,
                      use_cache: bool = True) -> list[VectorMap]:
        """Detections above ``score_threshold`` (at most ``max_elements`` a frame) -> decoded polylines."""
        return self.predict_from_bev(batch, self.bev(batch), rng, use_cache)

    @torch.no_grad()
    def predict_from_bev(self, batch: Batch, levels: list[torch.Tensor], rng: torch.Generator | None = None,
                         use_cache: bool = True) -> list[VectorMap]:
        """``predict_batch`` from the BEV levels ``self.bev(batch)`` already computed
        (``predict-map --bev-out`` keeps level 0)."""
        det, gen = self.config.detector, self.config.generator
        last = self.detector(levels)[-1]
        # NaN logits never pass the score threshold and infinite ones always do: either way the
        # map would look like an answer (no element, or every query one).
        finite = (last["logits"].isfinite().flatten(1).all(1) & last["keypoints"].isfinite().flatten(1).all(1)).cpu()
        if not bool(finite.all()):
            frame_id = batch.frame_ids[int((~finite).nonzero()[0])]
            raise ValueError(f"{frame_id}: the map model's detections are not finite (NaN or infinite): its "
                             "weights overflow on this frame or its sensor data is broken")
        scores, labels = last["logits"].sigmoid().max(dim=-1)                   # [B, N]
        keep_index, batch_index = [], []
        for b in range(len(batch)):
            order = scores[b].argsort(descending=True)[: det.max_elements]
            order = order[scores[b, order] > det.score_threshold]
            keep_index.append(order)
            batch_index.append(torch.full((len(order),), b, dtype=torch.int64, device=order.device))
        batch_index = torch.cat(batch_index)
        queries = torch.cat(keep_index)
        keypoints = last["keypoints"][batch_index, queries]
        line_labels, line_scores = labels[batch_index, queries], scores[batch_index, queries]
        tokens, probs, coordinates = self.generator.generate(
            levels[0], batch_index, line_labels, keypoints, greedy=gen.decoding == "greedy", top_p=gen.top_p,
            rng=rng, use_cache=use_cache)
        # Post-processing is numpy's: the decoded lines come back to the CPU once, all together.
        tokens, probs, coordinates, keypoints = tokens.cpu(), probs.cpu(), coordinates.cpu(), keypoints.cpu()
        batch_index, line_labels, line_scores = batch_index.cpu(), line_labels.cpu(), line_scores.cpu()
        elements = [[] for _ in range(len(batch))]
        for i in range(len(queries)):
            pairs, vertex_scores = polyline_from_tokens(tokens[i], probs[i], coordinates[i])
            if len(pairs) < 2:
                continue
            points = self.encoder.grid.dequantize(pairs.numpy())
            score = extent_score(float(line_scores[i]), points, self.encoder.denormalize(keypoints[i].numpy()),
                                 det.extent_tau)
            elements[int(batch_index[i])].append(MapElement(
                self.config.classes[int(line_labels[i])], points, score=score,
                point_scores=vertex_scores.double().numpy()))
        return [VectorMap(frame_id, found, self.encoder.window) for frame_id, found in zip(batch.frame_ids, elements)]

    def predict(self, frame: Frame) -> VectorMap:
        """One frame -> its predicted map (switches the model to eval mode)."""
        self.eval()
        return self.predict_batch(self.encoder([frame]).to(self.device))[0]


def extent_score(score: float, points, keypoints, tau: float) -> float:
    """The detection ``score`` x exp(-gap / tau): gap is the mean absolute difference (metres)
    between the bounding-box corners of the decoded ``points`` [N, 2] and of the ``keypoints``
    [k, 2] the line was drawn from. tau = 0 leaves the score as it is."""
    if tau == 0:
        return score
    gap = np.abs(np.concatenate([points.min(0) - keypoints.min(0), points.max(0) - keypoints.max(0)])).mean()
    return score * float(np.exp(-gap / tau))


def build_model(config: MapModelConfig) -> VectorMapNet:
    return VectorMapNet(config)
