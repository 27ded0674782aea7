"""Statistics for the benchmark report: gap closure and rank correlation (intervals and paired
tests: ``vmn.stats``)."""
from __future__ import annotations

import numpy as np
from scipy import stats as scipy_stats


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
