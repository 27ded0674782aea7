"""Scores with confidence intervals: ``forecast_metrics`` plus a bootstrap over samples."""
from __future__ import annotations

import numpy as np

from forecasting.metrics import forecast_errors

BOOTSTRAP_RESAMPLES = 1000


def score(trajs: np.ndarray, probs: np.ndarray, gt: np.ndarray, seed: int = 0,
          miss_threshold: float = 2.0) -> dict:
    """``forecast_metrics`` of the arrays plus ``"ci95": {metric: [lo, hi]}`` and ``"samples"``.

    The interval is the 2.5 / 97.5 percentile of the metric over bootstrap
    resamples of the samples (``BOOTSTRAP_RESAMPLES`` of them, seeded).
    """
    errors = forecast_errors(trajs, probs, gt, miss_threshold)
    rng = np.random.default_rng(seed)
    count = len(gt)
    picks = rng.integers(0, count, size=(BOOTSTRAP_RESAMPLES, count))
    out = {name: float(values.mean()) for name, values in errors.items()}
    out["ci95"] = {name: [float(v) for v in np.percentile(values[picks].mean(axis=1), [2.5, 97.5])]
                   for name, values in errors.items()}
    out["samples"] = int(count)
    return out
