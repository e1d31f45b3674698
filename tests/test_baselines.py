"""Baseline strategies: shapes, masking, seeding and their known PnL."""

from __future__ import annotations

import numpy as np
import pytest

from backtests.costs import CostModel
from backtests.engine import backtest_panel
from strategies.baselines import (
    BASELINES,
    baseline_positions,
    buy_and_hold,
    flat,
    perfect_foresight,
    random,
)
from tests._panels import random_panel


@pytest.fixture(scope="module")
def panel():
    return random_panel(n_bars=300, n_pairs=3, seed=3, listing=(0, 100, 0), outage=(2, 50, 59))


@pytest.mark.parametrize("name", list(BASELINES))
def test_shapes_values_and_masking(panel, name):
    for part in (panel, panel.split("train"), panel.split("test")):
        pos = baseline_positions(name, part, seed=1)
        assert pos.shape == part.returns.shape and pos.dtype == np.int8
        assert np.isin(pos, (-1, 0, 1)).all()
        assert np.all(pos[~part.available] == 0)


def test_known_pnl(panel):
    c = 2e-5
    assert backtest_panel(panel, flat(panel), cost_model=CostModel(commission=c)).total == 0
    bh = backtest_panel(panel, buy_and_hold(panel), cost_model=CostModel(commission=c))
    # Long on every available bar: sum of returns minus one entry + one exit per stretch.
    av = panel.available
    prev = np.vstack([np.zeros((1, 3), bool), av[:-1]])
    nxt = np.vstack([av[1:], np.zeros((1, 3), bool)])
    stretches = (av & ~prev).sum(axis=0)
    assert (stretches == [1, 1, 2]).all()
    exits = (av & ~nxt).sum(axis=0)
    want = np.log1p(panel.returns).sum(axis=0) - (stretches + exits) * c   # log returns
    np.testing.assert_allclose(bh.total_per_pair, want, atol=1e-12)
    pf = backtest_panel(panel, perfect_foresight(panel), cost_model=CostModel(commission=0.0))
    np.testing.assert_allclose(pf.total_per_pair, np.abs(np.log1p(panel.returns)).sum(axis=0))
    rnd = backtest_panel(panel, random(panel, 0), cost_model=CostModel(commission=c))
    for res in (bh, rnd):
        assert np.all(pf.total_per_pair > res.total_per_pair)


def test_random_is_seeded(panel):
    np.testing.assert_array_equal(random(panel, 5), random(panel, 5))
    assert not np.array_equal(random(panel, 5), random(panel, 6))
    share = np.bincount(random(panel, 0)[panel.available] + 1) / panel.available.sum()
    np.testing.assert_allclose(share, [1 / 3] * 3, atol=0.05)


def test_names(panel):
    np.testing.assert_array_equal(baseline_positions("buy-and-hold", panel),
                                  buy_and_hold(panel))
    with pytest.raises(ValueError, match="unknown strategy 'macd'"):
        baseline_positions("macd", panel)


def test_momentum_is_the_sign_of_the_last_close_change(panel):
    from strategies.baselines import momentum

    pos = momentum(panel)
    c = panel.close
    for t, p in [(10, 0), (120, 1), (200, 2), (61, 2)]:
        want = np.sign(c[t, p] - c[t - 1, p]) if np.isfinite(c[t - 1, p]) else 0
        assert pos[t, p] == (want if panel.available[t, p] else 0)
    assert pos[100, 1] == 0 and pos[60, 2] == 0        # first bar after listing / outage
    # no look-ahead: changing bars after t changes no position at or before t
    later = panel.close.copy()
    later[151:] *= 1.5
    from dataclasses import replace

    moved = momentum(replace(panel, close=later))
    np.testing.assert_array_equal(moved[:151], pos[:151])
