"""experiments/stats.py on fixed small arrays: against values worked by hand, and against scipy,
statsmodels and rliable computing the same thing directly."""

from __future__ import annotations

import numpy as np
import pytest

from experiments import stats

D = np.array([120.0, -35.0, 60.0, 210.0, -80.0, 15.0, 95.0, 40.0, -10.0])


def test_the_sign_flip_p_is_scipys_exact_permutation_test():
    from scipy.stats import permutation_test

    for d in (D, D[:5], D - D.mean(), np.array([3.0, 1.0, 4.0, 1.0, 5.0, 9.0, 2.0, 6.0, 5.0])):
        want = permutation_test((d,), np.mean, permutation_type="samples", n_resamples=np.inf).pvalue
        assert stats.sign_flip_p(d) == pytest.approx(want, abs=1e-12)


def test_the_sign_flip_p_by_hand():
    # Nine differences of one sign: only the flip of none and the flip of all are as far from 0.
    assert stats.sign_flip_p(np.arange(1.0, 10.0)) == 2 / 512
    # Three pairs (the three seeds of the earlier grid): the strongest two-sided p is 2/8.
    assert stats.sign_flip_p(np.array([5.0, 6.0, 7.0])) == 0.25
    # 1, 1, -2: the means of the 8 flips are 0, 0, 2/3, 2/3, -2/3, -2/3, 4/3, -4/3 (the observed 0 is
    # matched by all of them).
    assert stats.sign_flip_p(np.array([1.0, 1.0, -2.0])) == 1.0


def test_the_interval_is_the_shifts_the_test_does_not_reject():
    low, high = stats.sign_flip_interval(D)
    assert low < D.mean() < high
    eps = 1e-3 * (D.max() - D.min())
    assert stats.sign_flip_p(D, low + eps) >= 0.05 and stats.sign_flip_p(D, low - eps) < 0.05
    assert stats.sign_flip_p(D, high - eps) >= 0.05 and stats.sign_flip_p(D, high + eps) < 0.05
    grid = np.linspace(D.min() - 100, D.max() + 100, 4001)
    kept = grid[[stats.sign_flip_p(D, g) >= 0.05 for g in grid]]
    step = grid[1] - grid[0]
    assert kept.min() == pytest.approx(low, abs=step) and kept.max() == pytest.approx(high, abs=step)


def test_the_sign_test_counts_signs_and_leaves_ties_out():
    from scipy.stats import binomtest

    assert stats.sign_test_p(D) == binomtest(6, 9).pvalue
    assert stats.sign_test_p(np.array([1.0, 2.0, 0.0, 3.0])) == binomtest(3, 3).pvalue == 0.25


def test_holm():
    assert stats.holm([0.01, 0.04]) == pytest.approx([0.02, 0.04])
    assert stats.holm([0.04, 0.01]) == pytest.approx([0.04, 0.02])
    assert stats.holm([0.03, 0.02]) == pytest.approx([0.04, 0.04])  # step-down: never below the one before
    assert stats.holm([0.6, 0.9]) == pytest.approx([1.0, 1.0])


def test_the_detectable_difference_is_statsmodels_paired_t_power():
    from statsmodels.stats.power import TTestPower

    effect = TTestPower().solve_power(nobs=9, alpha=0.05, power=0.8, alternative="two-sided")
    assert stats.detectable(180.0, 9) == pytest.approx(effect * 180.0, rel=1e-6)
    assert stats.detectable(180.0, 9, power=0.5) < stats.detectable(180.0, 9)


def test_a_paired_comparison_takes_the_common_seeds():
    a = {s: 1000.0 + d for s, d in enumerate(D)}
    b = {s: 1000.0 for s in range(10)}
    c = stats.paired(a, b)
    assert c.seeds == tuple(range(9)) and np.array_equal(c.diffs, D)
    assert c.mean == pytest.approx(D.mean()) and c.sd == pytest.approx(D.std(ddof=1))
    assert (c.p, c.sign_p) == (stats.sign_flip_p(D), stats.sign_test_p(D))
    assert stats.paired({0: 1.0}, {0: 2.0, 1: 3.0}) is None


def test_rliable_figures_match_their_definitions_and_are_the_same_every_time():
    from scipy.stats import trim_mean

    x, y = (1.0, 2.0, 3.0), (0.0, 2.0, 5.0)
    # P(X > Y) over the 9 pairs of runs: 1 > 0; 2 > 0 and 2 = 2 (a half); 3 > 0 and 3 > 2: 4.5 / 9.
    p, low, high = stats.improvement(x, y, reps=500)
    assert p == 0.5 and 0.0 <= low <= p <= high <= 1.0
    assert stats.improvement(x, y, reps=500) == (p, low, high)
    runs = {"a": [float(v) for v in np.arange(12.0)], "b": [10.0, 20.0, 30.0, 40.0]}
    got = stats.iqm(runs, reps=500)
    assert got["a"][0] == pytest.approx(trim_mean(np.arange(12.0), 0.25)) == pytest.approx(5.5)
    assert got["b"][0] == pytest.approx(25.0)  # the middle two of four
    assert all(lo <= m <= hi for m, lo, hi in got.values())
    assert stats.iqm(runs, reps=500) == got
    # One variant's interval and band come from its own runs: listing another beside it moves neither.
    assert stats.iqm({"b": runs["b"]}, reps=500)["b"] == got["b"]
    assert stats.iqm({"b": runs["b"], "a": runs["a"]}, reps=500)["a"] == got["a"]
    taus = np.array([-1.0, 4.5, 11.0])
    prof = stats.profiles(runs, taus, reps=200)
    alone = stats.profiles({"b": runs["b"]}, taus, reps=200)["b"]
    assert all(np.array_equal(u, w) for u, w in zip(alone, prof["b"], strict=True))
    assert list(prof["a"][0]) == [1.0, 7 / 12, 0.0]  # the share of runs above each tau
