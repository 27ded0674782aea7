"""Scores with confidence intervals: ``forecast_metrics`` plus a bootstrap over samples."""
from __future__ import annotations

import numpy as np

from forecasting.metrics import forecast_errors
from vmn.stats import bootstrap_ci


def score(trajs: np.ndarray, probs: np.ndarray, gt: np.ndarray, seed: int = 0,
          miss_threshold: float = 2.0) -> dict:
    """``forecast_metrics`` of the arrays plus ``"ci95": {metric: [lo, hi]}`` and ``"samples"``.

    Each interval is the BCa bootstrap interval of the metric's mean over the samples
    (``vmn.stats.bootstrap_ci``, seeded).
    """
    errors = forecast_errors(trajs, probs, gt, miss_threshold)
    out = {name: float(values.mean()) for name, values in errors.items()}
    out["ci95"] = {name: list(bootstrap_ci(values, seed=seed)) for name, values in errors.items()}
    out["samples"] = int(len(gt))
    return out
