"""Forecasting metrics: minADE_K, minFDE_K, MR@2m, nuScenes miss rate, brier-minFDE.

Definitions (they agree with ``av2`` and ``nuscenes-devkit``, checked in the tests):
- minADE / minFDE: the smallest average / final displacement over the K modes,
  each minimum taken on its own;
- MR (Argoverse): a miss when minFDE > ``miss_threshold``;
- MR_nuscenes: a miss when every mode has some point >= ``miss_threshold`` off;
- brier_minFDE (Argoverse 2): FDE of the mode with the smallest FDE plus
  (1 - its probability)^2.
"""
from __future__ import annotations

import numpy as np

METRIC_NAMES = ("minADE", "minFDE", "MR", "MR_nuscenes", "brier_minFDE")


def forecast_errors(trajs: np.ndarray, probs: np.ndarray, gt: np.ndarray,
                    miss_threshold: float = 2.0) -> dict[str, np.ndarray]:
    """Per-sample values of every metric (arrays of shape [M]); the means are ``forecast_metrics``.

    Args:
        trajs: [M, K, T, 2] forecast trajectories.
        probs: [M, K] mode probabilities (non-negative, each row summing to 1).
        gt: [M, T, 2] ground-truth futures.
    """
    trajs, probs, gt = _validate(trajs, probs, gt, miss_threshold)
    displacement = np.linalg.norm(trajs - gt[:, None], axis=-1)  # [M, K, T]
    ade = displacement.mean(axis=-1)
    fde = displacement[..., -1]
    best = fde.argmin(axis=1)
    rows = np.arange(len(fde))
    return {
        "minADE": ade.min(axis=1),
        "minFDE": fde[rows, best],
        "MR": (fde[rows, best] > miss_threshold).astype(np.float64),
        "MR_nuscenes": np.all(displacement.max(axis=-1) >= miss_threshold, axis=1).astype(np.float64),
        "brier_minFDE": fde[rows, best] + (1.0 - probs[rows, best]) ** 2,
    }


def forecast_metrics(trajs: np.ndarray, probs: np.ndarray, gt: np.ndarray,
                     miss_threshold: float = 2.0) -> dict[str, float]:
    """Mean over samples of each metric: ``{"minADE", "minFDE", "MR", "MR_nuscenes", "brier_minFDE"}``."""
    errors = forecast_errors(trajs, probs, gt, miss_threshold)
    return {name: float(values.mean()) for name, values in errors.items()}


def _validate(trajs, probs, gt, miss_threshold):
    trajs = np.asarray(trajs, dtype=np.float64)
    probs = np.asarray(probs, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    if trajs.ndim != 4 or trajs.shape[-1] != 2:
        raise ValueError(f"trajs: expected shape (M, K, T, 2), got {trajs.shape}")
    num, modes, steps, _ = trajs.shape
    if num == 0 or modes == 0 or steps == 0:
        raise ValueError(f"trajs: need at least one sample, mode and step, got {trajs.shape}")
    if gt.shape != (num, steps, 2):
        raise ValueError(f"gt: expected shape {(num, steps, 2)} to match trajs, got {gt.shape}")
    if probs.shape != (num, modes):
        raise ValueError(f"probs: expected shape {(num, modes)} to match trajs, got {probs.shape}")
    for name, array in (("trajs", trajs), ("probs", probs), ("gt", gt)):
        if not np.all(np.isfinite(array)):
            raise ValueError(f"{name}: non-finite value (NaN or inf)")
    if np.any(probs < 0) or not np.allclose(probs.sum(axis=1), 1.0, atol=1e-4):
        raise ValueError("probs: each row must be non-negative and sum to 1")
    if not (np.isfinite(miss_threshold) and miss_threshold > 0):
        raise ValueError(f"miss_threshold: must be a positive distance, got {miss_threshold}")
    return trajs, probs, gt
