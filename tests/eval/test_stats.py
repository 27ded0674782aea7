import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from eval.stats import gap_closure, spearman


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
