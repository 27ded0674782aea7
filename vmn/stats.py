"""Intervals and paired tests for every score the suite reports, on ``scipy.stats``.

- ``bootstrap_ci``: the BCa bootstrap interval of a mean (``scipy.stats.bootstrap``). BCa
  corrects the percentile interval for bias and skew, which matters for minFDE (a long
  right tail) and for miss rates and collision flags (binary values).
- ``paired_comparison``: the mean difference of two settings scored on the same samples, its
  BCa interval, and a two-sided permutation p-value that swaps each sample's pair
  (``scipy.stats.permutation_test``, exact when the samples are few enough).

Map AP, forecasting and the closed loop all use these, with ``RESAMPLES`` resamples and a seed,
so an interval means the same wherever it is printed.
"""
from __future__ import annotations

import numpy as np
from scipy import stats

RESAMPLES = 2000
LEVEL = 0.95
# Values held at once by one batch of resamples (and of BCa's jackknife): bounds memory on
# large splits without changing the interval.
BATCH_VALUES = 4_000_000


def _mean_difference(a: np.ndarray, b: np.ndarray, axis: int = -1) -> np.ndarray:
    return np.mean(b - a, axis=axis)


def _checked(values, name: str) -> np.ndarray:
    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 1 or len(values) == 0:
        raise ValueError(f"{name}: expected a non-empty 1-D array, got shape {values.shape}")
    if not np.isfinite(values).all():
        raise ValueError(f"{name}: {int(np.sum(~np.isfinite(values)))} values are not finite")
    return values


def bootstrap_ci(values, resamples: int = RESAMPLES, seed: int = 0, level: float = LEVEL) -> tuple[float, float]:
    """BCa bootstrap interval of the mean of ``values`` [M], resampling the M samples.

    Where every value is the same (one sample, a miss rate of 0 or 1) no resample differs and
    the interval is that value."""
    values = _checked(values, "values")
    if np.ptp(values) == 0:
        return float(values[0]), float(values[0])
    result = stats.bootstrap((values,), np.mean, n_resamples=resamples, confidence_level=level, method="BCa",
                             vectorized=True, batch=max(1, BATCH_VALUES // len(values)),
                             random_state=np.random.default_rng(seed))
    low, high = result.confidence_interval
    return float(low), float(high)


def paired_comparison(a, b, resamples: int = RESAMPLES, seed: int = 0) -> dict:
    """``b`` against ``a`` on the same samples [M]: ``mean_diff`` (mean of ``b - a``), its BCa
    ``ci95``, and ``p_value``, two-sided, from permutations that swap a and b within samples
    (no assumption on the distribution of the differences)."""
    a, b = _checked(a, "a"), _checked(b, "b")
    if a.shape != b.shape:
        raise ValueError(f"a, b: expected two 1-D arrays over the same samples, got {a.shape} and {b.shape}")
    difference = b - a
    # One sample: swapping its pair gives the same |mean difference|, so the exact p-value is 1
    # (scipy's test needs two samples).
    p_value = 1.0
    if len(a) > 1:
        p_value = stats.permutation_test((a, b), _mean_difference, permutation_type="samples", vectorized=True,
                                         n_resamples=resamples, alternative="two-sided",
                                         batch=max(1, BATCH_VALUES // len(a)),
                                         random_state=np.random.default_rng(seed)).pvalue
    low, high = bootstrap_ci(difference, resamples, seed)
    return {"mean_diff": float(difference.mean()), "ci95": [low, high], "p_value": float(p_value)}
