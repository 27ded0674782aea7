"""Statistics for the benchmark report: bootstrap intervals, paired tests, gap closure, rank correlation."""
from __future__ import annotations

import numpy as np
from scipy import stats as scipy_stats

DEFAULT_RESAMPLES = 2000


def bootstrap_ci(values: np.ndarray, resamples: int = DEFAULT_RESAMPLES, seed: int = 0,
                 level: float = 0.95) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean of ``values`` [M] (resampling samples)."""
    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 1 or len(values) == 0:
        raise ValueError(f"values: expected a non-empty 1-D array, got shape {values.shape}")
    rng = np.random.default_rng(seed)
    means = values[rng.integers(0, len(values), size=(resamples, len(values)))].mean(axis=1)
    tail = (1.0 - level) / 2
    return float(np.quantile(means, tail)), float(np.quantile(means, 1.0 - tail))


def paired_comparison(a: np.ndarray, b: np.ndarray, resamples: int = DEFAULT_RESAMPLES, seed: int = 0) -> dict:
    """Compare two settings on the same samples: mean of ``b - a``, its bootstrap interval,
    and a two-sided sign-flip permutation p-value (no assumption on the distribution)."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 1 or len(a) == 0:
        raise ValueError(f"a, b: expected two 1-D arrays over the same samples, got {a.shape} and {b.shape}")
    diff = b - a
    rng = np.random.default_rng(seed)
    signs = rng.choice([-1.0, 1.0], size=(resamples, len(diff)))
    null = np.abs((signs * diff).mean(axis=1))
    p_value = (1 + np.sum(null >= abs(diff.mean()) - 1e-12)) / (resamples + 1)
    lo, hi = bootstrap_ci(diff, resamples, seed)
    return {"mean_diff": float(diff.mean()), "ci95": [lo, hi], "p_value": float(p_value)}


def gap_closure(without_map: float, predicted: float, ground_truth: float) -> float | None:
    """(without - predicted) / (without - ground truth): 1 when the predicted map is as good as
    the ground truth, 0 when it is no better than no map; ``None`` when the ground truth does
    not help at all (the ratio is meaningless)."""
    gain = without_map - ground_truth
    if abs(gain) < 1e-12:
        return None
    return float((without_map - predicted) / gain)


def spearman(x, y) -> float | None:
    """Spearman rank correlation; ``None`` for fewer than 3 points or a constant input."""
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    if len(x) < 3 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return None
    return float(scipy_stats.spearmanr(x, y).statistic)
