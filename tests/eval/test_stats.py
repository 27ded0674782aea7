import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from eval.stats import bootstrap_ci, gap_closure, paired_comparison, spearman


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


def test_gap_closure_matches_the_papers_table_4():
    # nuScenes: trajectories only 0.909 / 1.577 / 19.6, + GT 0.779 / 1.390 / 18.0, + VectorMapNet 0.826 / 1.477 / 18.2.
    assert gap_closure(0.909, 0.826, 0.779) == pytest.approx(0.64, abs=0.005)
    assert gap_closure(1.577, 1.477, 1.390) == pytest.approx(0.53, abs=0.005)
    assert gap_closure(19.6, 18.2, 18.0) == pytest.approx(0.88, abs=0.005)
    assert gap_closure(1.0, 0.9, 1.0) is None


@given(st.lists(st.integers(-1000, 1000), min_size=3, max_size=20, unique=True))
def test_spearman_of_a_monotone_map_is_one(xs):
    assert spearman(xs, np.exp(np.asarray(xs) / 500)) == pytest.approx(1.0)
    assert spearman(xs, -np.asarray(xs)) == pytest.approx(-1.0)
    assert spearman([1, 1, 1], [1, 2, 3]) is None
