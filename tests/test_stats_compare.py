"""backtests.stats: the probability of improvement and its bootstrap on hand examples, the
comparison every robustness and walk-forward report prints, and the seed-by-seed one."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import mannwhitneyu

from backtests.stats import (
    bootstrap_diff,
    bootstrap_prob_improvement,
    compare,
    compare_paired,
    comparison_text,
    paired_text,
    prob_improvement,
)


def test_prob_improvement_by_hand():
    # b = [2, 3] over a = [1, 2]: pairs (2>1), (2=2 -> 1/2), (3>1), (3>2): 3.5 / 4.
    assert prob_improvement([1, 2], [2, 3]) == 0.875
    assert prob_improvement([2, 3], [1, 2]) == 0.125          # the complement
    assert prob_improvement([1, 1], [1, 1]) == 0.5             # all ties
    assert prob_improvement([0.0], [5.0]) == 1.0
    assert prob_improvement([], [1.0]) is None
    # = Mann-Whitney U of b over a / (n_a n_b) (rliable's definition)
    rng = np.random.default_rng(0)
    a, b = rng.normal(0, 1, 5), rng.normal(0.5, 1, 7)
    u = mannwhitneyu(b, a, alternative="greater").statistic
    assert prob_improvement(a, b) == pytest.approx(u / 35)


def test_bootstraps_by_hand_and_seeded():
    # Constant groups: every resample gives the same value, so the interval is a point.
    bs = bootstrap_diff([1.0, 1.0, 1.0], [3.0, 3.0])
    assert bs["low"] == bs["high"] == 2.0
    pi = bootstrap_prob_improvement([1.0, 1.0], [3.0, 3.0, 3.0])
    assert pi["low"] == pi["high"] == 1.0
    # One run each of a = [0, 1] vs b = [0.5]: a resample of a is {0,0}, {0,1}, {1,0} or
    # {1,1}; P(b > a) is 1, 1/2, 1/2, 0 with probabilities 1/4, 1/2, 1/4: the 30 % and
    # 70 % quantiles are 1/2, the 5 % and 95 % ones 0 and 1.
    pi = bootstrap_prob_improvement([0.0, 1.0], [0.5], n_boot=20_000, level=0.4, seed=1)
    assert (pi["low"], pi["high"]) == (0.5, 0.5)
    pi = bootstrap_prob_improvement([0.0, 1.0], [0.5], n_boot=20_000, level=0.9, seed=1)
    assert (pi["low"], pi["high"]) == (0.0, 1.0)
    # Seeded: the same inputs give the same interval; another seed another one.
    a, b = [0.1, -0.3, 0.4, 0.2], [0.5, 0.0, 0.9]
    assert bootstrap_prob_improvement(a, b, seed=3) == bootstrap_prob_improvement(a, b, seed=3)
    assert bootstrap_diff(a, b, seed=3) == bootstrap_diff(a, b, seed=3)
    rng = np.random.default_rng(5)
    a, b = rng.normal(0, 1, 9), rng.normal(0, 1, 9)
    assert bootstrap_diff(a, b, 500, seed=3) != bootstrap_diff(a, b, 500, seed=4)


def test_compare_reports_everything_and_drops_missing_values():
    c = compare([1.0, 2.0, None, float("nan")], [2.0, 3.0])
    assert (c["n_a"], c["n_b"]) == (2, 2)
    assert c["diff_of_means"] == pytest.approx(1.0)
    assert c["prob_improvement"] == 0.875
    assert c["bootstrap"]["low"] <= 1.0 <= c["bootstrap"]["high"]
    assert c["welch"]["p_value"] is not None
    assert "P(better) 0.88" in comparison_text(c)
    empty = compare([], [1.0])
    assert empty["diff_of_means"] is None and empty["prob_improvement"] is None
    assert comparison_text(empty).startswith("n/a")


def test_the_paired_comparison_by_hand():
    # Seeds 0-4 share a start: the baseline spreads 0 .. 15 with the seed, the method is
    # the baseline plus 1 on every seed but one. Unpaired, the seed's spread hides the
    # shift; paired, every difference is 1 or 0.
    base = {0: 0.0, 1: 15.0, 2: 6.0, 3: 3.0, 4: 9.0}
    meth = {0: 1.0, 1: 16.0, 2: 7.0, 3: 3.0, 4: 10.0, 5: 99.0}    # seed 5: no pair
    c = compare_paired(base, meth)
    assert c["n"] == 5 and c["seeds"] == ["0", "1", "2", "3", "4"]
    assert c["mean_diff"] == pytest.approx(0.8)
    assert (c["n_better"], c["n_worse"], c["n_tied"]) == (4, 0, 1)
    # a resample of the differences {1, 1, 1, 0, 1} has a mean in [0, 1]; 0.8 is inside
    assert 0.0 <= c["bootstrap"]["low"] <= 0.8 <= c["bootstrap"]["high"] <= 1.0
    assert c["bootstrap"]["low"] > 0.0                    # P(all five 0) is 0.2^5 per draw
    unpaired = compare(list(base.values()), [meth[k] for k in base])
    assert unpaired["bootstrap"]["low"] < 0.0 < unpaired["bootstrap"]["high"]
    # the paired t-test on the differences, as scipy's ttest_rel
    from scipy.stats import ttest_rel

    ref = ttest_rel([meth[k] for k in base], list(base.values()))
    assert c["t_test"]["p_value"] == pytest.approx(ref.pvalue)
    assert c["t_test"]["t"] == pytest.approx(ref.statistic) and c["t_test"]["df"] == 4
    # the bootstrap by hand: the same generator, the same draws
    d = np.asarray([1.0, 1.0, 1.0, 0.0, 1.0])
    means = d[np.random.default_rng(0).integers(0, 5, (10_000, 5))].mean(axis=1)
    assert c["bootstrap"]["low"] == pytest.approx(np.quantile(means, 0.025))
    assert c["bootstrap"]["high"] == pytest.approx(np.quantile(means, 0.975))
    assert paired_text(c) == (f"+0.800 [{c['bootstrap']['low']:+.3f}, "
                              f"{c['bootstrap']['high']:+.3f}] (4/0/1)")


def test_the_paired_comparison_drops_missing_and_equal_values():
    c = compare_paired({0: 1.0, 1: None, 2: float("nan"), 3: 2.0}, {0: 1.0, 1: 3.0, 2: 0.0,
                                                                      3: 2.0})
    assert c["n"] == 2 and c["mean_diff"] == 0.0 and c["n_tied"] == 2
    assert c["t_test"]["p_value"] is None                    # no spread: no test
    assert c["bootstrap"]["low"] == c["bootstrap"]["high"] == 0.0
    empty = compare_paired({0: 1.0}, {1: 2.0})
    assert empty["n"] == 0 and empty["mean_diff"] is None and paired_text(empty) == "n/a"
    assert empty["bootstrap"]["low"] is None
