"""Bootstrap intervals and paired tests (``vmn.stats``): coverage, hand-computed exact values,
degenerate and bad input."""
import numpy as np
import pytest

from vmn.stats import bootstrap_ci, paired_comparison


def test_bootstrap_interval_covers_the_mean_and_shrinks_with_more_samples():
    rng = np.random.default_rng(0)
    small, large = rng.normal(1.0, 1.0, 50), rng.normal(1.0, 1.0, 5000)
    lo_s, hi_s = bootstrap_ci(small)
    lo_l, hi_l = bootstrap_ci(large)
    assert lo_s < small.mean() < hi_s and lo_l < large.mean() < hi_l
    assert hi_l - lo_l < (hi_s - lo_s) / 5
    assert hi_l - lo_l == pytest.approx(2 * 1.96 / np.sqrt(5000), rel=0.15)
    assert bootstrap_ci(small, seed=3) == bootstrap_ci(small, seed=3)


def test_paired_comparison_detects_a_real_difference_only():
    rng = np.random.default_rng(1)
    a = rng.normal(2.0, 1.0, 300)
    better = a - 0.3 + rng.normal(0, 0.1, 300)
    result = paired_comparison(a, better)
    assert result["mean_diff"] == pytest.approx(-0.3, abs=0.03)
    assert result["p_value"] < 0.01 and result["ci95"][1] < 0
    noise = paired_comparison(a, a + rng.normal(0, 0.1, 300))
    assert noise["p_value"] > 0.05 and noise["ci95"][0] < 0 < noise["ci95"][1]
    with pytest.raises(ValueError, match="same samples"):
        paired_comparison(a, a[:-1])


def test_a_skewed_metric_gets_an_interval_longer_on_its_tail_side():
    """minFDE-like errors (exponential): BCa stretches the interval towards the long tail."""
    errors = np.random.default_rng(2).exponential(1.0, 200)
    low, high = bootstrap_ci(errors)
    assert high - errors.mean() > errors.mean() - low > 0


def test_constant_values_give_a_point_interval():
    """A miss rate of 0 on every sample, or one sample: no resample differs."""
    assert bootstrap_ci(np.zeros(40)) == (0.0, 0.0)
    assert bootstrap_ci([1.5]) == (1.5, 1.5)
    same = paired_comparison(np.ones(5), np.ones(5))
    assert same == {"mean_diff": 0.0, "ci95": [0.0, 0.0], "p_value": 1.0}
    one = paired_comparison([2.0], [1.5])   # one episode: its only swap is as far from 0
    assert one == {"mean_diff": -0.5, "ci95": [-0.5, -0.5], "p_value": 1.0}


def test_the_paired_p_value_is_exact_on_few_samples():
    """Four samples, all better: of the 2^4 ways to swap pairs, only none and all reach the
    observed |mean difference|, so the two-sided p-value is 2 / 16."""
    a = np.array([3.0, 2.0, 4.0, 5.0])
    result = paired_comparison(a, a - np.array([1.0, 2.0, 1.5, 0.5]))
    assert result["p_value"] == pytest.approx(2 / 16)
    assert result["mean_diff"] == pytest.approx(-1.25)


def test_non_finite_or_empty_values_are_refused():
    with pytest.raises(ValueError, match="not finite"):
        bootstrap_ci([1.0, np.nan, 2.0])
    with pytest.raises(ValueError, match="not finite"):
        paired_comparison([1.0, 2.0], [1.0, np.inf])
    with pytest.raises(ValueError, match="non-empty 1-D"):
        bootstrap_ci([])
