"""The mapper's BEV features as forecaster input: a few feature vectors per agent.

The BEV feature map (``vmnbench predict-map --bev-out``, ``vmn/model/bev_features.py``) is
the ego's; a forecaster reasons in its agent's frame. Each sample therefore reads the map at a
fixed set of points of its agent frame, ``forecast_model.bev_ahead`` x ``bev_across`` metres
(``ForecastModelConfig.bev_points``; by default 6 x 3 points from 6 m behind to 34 m ahead,
4 m apart sideways: the road the agent is on and the lanes beside it, over the distance it
covers in its 3 s future), bilinearly, as the map model's own
deformable attention reads it. A point outside the mapper's window has no feature and is
masked. The forecaster attends to these tokens (``forecasting/model.py``), each one its
feature vector plus an embedding of its agent-frame position.

Why points rather than pooled tokens of the whole map: a forecaster needs the map where the
agent can go, in its own frame; 18 points of 128 channels are 4.6 KB a sample in float16, and
sampling them once, before training, costs one pass over the frames' features.

Mirroring (``forecast_train.mirror_prob``) cannot mirror the features (a CNN's channels are
not mirror-symmetric), so a mirrored training sample reads none (``encoding.mirrored``): the
other parts of the model still learn from mirrored samples, the BEV attention from unmirrored
ones only.
"""
from __future__ import annotations

from dataclasses import replace
from typing import Sequence

import numpy as np
import torch
from torch.nn import functional as F

from forecasting.samples import ForecastSample
from forecasting.transforms import apply, invert
from vmn.model.bev_features import BevFeatures
from vmn.types import Window

DTYPE = np.float16   # as the features are stored


def sample_features(features: torch.Tensor, points: np.ndarray, window: Window) -> tuple[np.ndarray, np.ndarray]:
    """One frame's BEV features at ego-frame points -> ([N, C] float16, inside [N] bool).

    features [C, H, W] (rows follow y from ``window.ymin``, columns x from ``window.xmin``), points
    [N, 2] metres. Bilinear between cell centres, as ``grid_sample`` with ``align_corners=False``
    reads a grid whose cells tile the window; in the outer half cell, the edge cell's value (not
    a fade to zero); a point outside the window gets zeros and False.
    """
    width, height = window.size
    u = (points[:, 0] - window.xmin) / width * 2 - 1                                        # [N] in [-1, 1]
    v = (points[:, 1] - window.ymin) / height * 2 - 1
    grid = torch.from_numpy(np.stack([u, v], axis=-1).astype(np.float32))[None, :, None]   # [1, N, 1, 2]
    sampled = F.grid_sample(features[None], grid, mode="bilinear", padding_mode="border",
                            align_corners=False)[0, :, :, 0]                                # [C, N]
    inside = window.contains(points)
    out = sampled.T.numpy().astype(DTYPE)                                                    # [N, C]
    out[~inside] = 0
    return out, inside


def with_bev(samples: Sequence[ForecastSample], bev: BevFeatures, points: np.ndarray) -> list[ForecastSample]:
    """``samples`` with ``bev`` [T, C] and ``bev_valid`` [T] read at agent-frame ``points`` [T, 2]
    (``ForecastModelConfig.bev_points``) from their frame's features; a frame without features
    is an error (``BevFeatureError``)."""
    by_frame: dict[str, list[int]] = {}
    for i, sample in enumerate(samples):
        by_frame.setdefault(sample.frame_id, []).append(i)
    out = list(samples)
    t = len(points)
    for frame_id, indices in by_frame.items():
        features = bev.features([frame_id])[0]                                                # [C, H, W]
        ego_points = np.concatenate([apply(invert(samples[i].agent_from_ego), points) for i in indices])
        values, inside = sample_features(features, ego_points, bev.window)                    # [n * T, C], [n * T]
        for k, i in enumerate(indices):
            out[i] = replace(samples[i], bev=values[k * t:(k + 1) * t], bev_valid=inside[k * t:(k + 1) * t])
    return out
