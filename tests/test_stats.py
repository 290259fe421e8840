"""The report's statistics (dreamer_sac/experiments/stats.py) against hand-computed numbers."""

import itertools

import numpy as np
import pytest

from dreamer_sac.experiments import stats


def test_diff_ci_is_mean_b_minus_mean_a_with_arms_resampled_apart():
    d, low, high = stats.diff_ci([1.0, 3.0], [10.0, 10.0], n=10_000, seed=0)
    assert d == 8.0
    # b is constant; a's resampled means are 1 (1/4), 2 (1/2), 3 (1/4) -> b - a in {9, 8, 7}
    assert (low, high) == (7.0, 9.0)
    assert stats.diff_ci([2.0], [5.0]) == (3.0, 3.0, 3.0)  # one seed per arm: zero width
    with pytest.raises(ValueError, match="a value in each arm"):
        stats.diff_ci([], [1.0])


def test_mean_difference_is_mean_a_minus_mean_b_and_gives_no_interval_below_two_seeds_an_arm():
    d = stats.mean_difference([10.0, 10.0], [1.0, 3.0], n=10_000, seed=0)
    assert d == {"diff": 8.0, "low": 7.0, "high": 9.0}  # the same resamples as diff_ci([1, 3], [10, 10])
    # one seed in an arm: the difference is shown, the interval (only the other arm's spread) is not
    assert stats.mean_difference([300.0], [297.7, 291.6, 313.4]) == {"diff": pytest.approx(300.0 - 300.9), "low": None, "high": None}
    assert stats.mean_difference([], [1.0]) == {"diff": None, "low": None, "high": None}
    assert stats.mean_difference([2.0], [5.0], min_seeds=1) == {"diff": -3.0, "low": -3.0, "high": -3.0}


def test_paired_ci_resamples_units_and_drops_non_finite():
    assert stats.paired_ci([2.0, 2.0, np.nan]) == (2.0, 2.0, 2.0)
    mean, low, high = stats.paired_ci([-1.0, 1.0], n=10_000)
    assert mean == 0.0 and (low, high) == (-1.0, 1.0)
    assert all(np.isnan(stats.paired_ci([np.nan])))


def test_spearman_and_its_exact_permutation_p_value():
    h = [0, 1, 5, 10, 20]
    assert stats.spearman(h, [1, 2, 3, 4, 5]) == 1.0
    assert stats.spearman(h, [5, 4, 3, 2, 1]) == -1.0
    # exact two-sided p for a perfect order of 5 pairs: 2 of 120 permutations reach |rho| = 1
    p = stats.permutation_p(h, [1, 2, 3, 4, 5], n=20_000, seed=0)
    assert p == pytest.approx(2 / 120, abs=0.004)
    # the exact p of a weaker order, enumerated by hand
    y = [1, 3, 2, 5, 4]
    rho = stats.spearman(h, y)
    exact = np.mean([abs(stats.spearman(perm, y)) >= abs(rho) - 1e-12 for perm in itertools.permutations(h)])
    assert stats.permutation_p(h, y, n=20_000, seed=1) == pytest.approx(exact, abs=0.01)
    assert stats.permutation_p([1, 1, 1], [1, 2, 3]) is None
