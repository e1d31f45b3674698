"""Baseline strategies: shapes, masking, seeding and their known PnL."""

from __future__ import annotations

from dataclasses import replace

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
from tests._panels import availability_and_returns, random_panel


@pytest.fixture(scope="module")
def panel():
    return random_panel(n_bars=300, n_pairs=3, seed=3, listing=(0, 100, 0), outage=(2, 50, 59))


@pytest.mark.parametrize("name", list(BASELINES))
def test_shapes_values_and_masking(panel, name):
    for part in (panel, panel.split("train"), panel.split("test")):
        pos = baseline_positions(name, part, seed=1, gaps="flat")
        assert pos.shape == part.returns.shape and pos.dtype == np.int8
        assert np.isin(pos, (-1, 0, 1)).all()
        assert np.all(pos[~part.available] == 0)
        # carry (the default): the same positions where available, and where not the
        # position of the last available bar (flat before the first one).
        held = baseline_positions(name, part, seed=1)
        np.testing.assert_array_equal(held[part.available], pos[part.available])
        for t in np.flatnonzero(~part.available.all(axis=1)):  # test-only loop
            gap = ~part.available[t]
            before = held[t - 1, gap] if t else 0
            assert np.all(held[t, gap] == before)


def test_buy_and_hold_carried_through_outages_enters_once(panel):
    # Log returns: a position held from the first available bar to the end earns exactly
    # log(last close / first close) per pair, outages included; one entry, no exit.
    c = 2e-5
    bh = backtest_panel(panel, buy_and_hold(panel), cost_model=CostModel(c, returns="log"))
    first = panel.available.argmax(axis=0)
    last_close = np.array([panel.close[np.flatnonzero(np.isfinite(panel.close[:, p]))[-1], p]
                           for p in range(3)])
    want = np.log(last_close / panel.close[first, range(3)]) - c
    np.testing.assert_allclose(bh.total_per_pair, want, rtol=0, atol=1e-12)
    changes = np.diff(np.vstack([np.zeros((1, 3)), bh.positions]), axis=0) != 0
    assert (changes.sum(axis=0) == 1).all()
    assert (bh.positions[first[2]:, 2] == 1).all()         # through the outage of pair 2
    # Under "flat" the outage closes and reopens it: two entries and two exits.
    flat_bh = backtest_panel(panel, buy_and_hold(panel, gaps="flat"),
                             cost_model=CostModel(c, returns="log", gaps="flat"))
    changes = np.diff(np.vstack([np.zeros((1, 3)), flat_bh.positions]), axis=0) != 0
    assert changes.sum(axis=0)[2] == 4


def test_known_pnl(panel):
    c = 2e-5
    assert backtest_panel(panel, flat(panel), cost_model=CostModel(commission=c)).total == 0
    # The flat rule: closed at every outage.
    bh = backtest_panel(panel, buy_and_hold(panel),
                        cost_model=CostModel(commission=c, gaps="flat"))
    # Long on every available bar: sum of returns minus one entry + one exit per stretch.
    av = panel.available
    prev = np.vstack([np.zeros((1, 3), bool), av[:-1]])
    nxt = np.vstack([av[1:], np.zeros((1, 3), bool)])
    stretches = (av & ~prev).sum(axis=0)
    assert (stretches == [1, 1, 2]).all()
    exits = (av & ~nxt).sum(axis=0)
    want = np.log1p(panel.returns).sum(axis=0) - (stretches + exits) * c   # log returns
    np.testing.assert_allclose(bh.total_per_pair, want, atol=1e-12)
    pf = backtest_panel(panel, perfect_foresight(panel),
                        cost_model=CostModel(commission=0.0, gaps="flat"))
    np.testing.assert_allclose(pf.total_per_pair, np.abs(np.log1p(panel.returns)).sum(axis=0))
    rnd = backtest_panel(panel, random(panel, 0), cost_model=CostModel(commission=c,
                                                                        gaps="flat"))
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
    with pytest.raises(ValueError, match="gaps must be one of carry, flat"):
        baseline_positions("buy_and_hold", panel, gaps="hold")


def test_momentum_is_the_sign_of_the_last_close_change(panel):
    from strategies.baselines import momentum

    pos = momentum(panel, gaps="flat")
    c = panel.close
    for t, p in [(10, 0), (120, 1), (200, 2), (61, 2)]:
        want = np.sign(c[t, p] - c[t - 1, p]) if np.isfinite(c[t - 1, p]) else 0
        assert pos[t, p] == (want if panel.available[t, p] else 0)
    assert pos[100, 1] == 0 and pos[60, 2] == 0        # first bar after listing / outage
    # no look-ahead: changing bars after t changes no position at or before t
    later = panel.close.copy()
    later[151:] *= 1.5
    from dataclasses import replace

    moved = momentum(replace(panel, close=later), gaps="flat")
    np.testing.assert_array_equal(moved[:151], pos[:151])


def test_buy_and_hold_matches_vectorbts_benchmark_through_outages():
    """Carried through its outages, buy-and-hold is one order per pair in vectorbt and its
    total return is vectorbt's own benchmark (the close's buy and hold) less the one
    entry fee; the flat rule closes and reopens at every outage."""
    pytest.importorskip("vectorbt")
    from backtests.vectorbt_export import equity_from_portfolio

    c = 1e-3
    panel = random_panel(n_bars=600, n_pairs=3, seed=11, outage=(1, 200, 260), vol=0.02)
    holes = panel.close.copy()
    holes[400:405, 2] = np.nan                         # a second pair with an outage
    panel = _with_closes(panel, holes)
    res = backtest_panel(panel, buy_and_hold(panel), cost_model=CostModel(c))
    pf = res.to_vectorbt()
    assert (pf.orders.count().to_numpy() == 1).all()          # one entry per pair
    np.testing.assert_allclose(equity_from_portfolio(pf), res.equity, rtol=1e-9)
    bench = pf.total_benchmark_return().to_numpy()
    np.testing.assert_allclose(1 + pf.total_return().to_numpy(), (1 + bench) / (1 + c),
                               rtol=1e-9)
    np.testing.assert_allclose(res.equity[-1], (1 + bench) / (1 + c), rtol=1e-9)
    free = backtest_panel(panel, buy_and_hold(panel), cost_model=CostModel(0.0)).to_vectorbt()
    np.testing.assert_allclose(free.total_return().to_numpy(), bench, rtol=1e-9)
    # The old rule: every outage closes the position and pays a fee to reopen it.
    old = backtest_panel(panel, buy_and_hold(panel, gaps="flat"),
                         cost_model=CostModel(c, gaps="flat"))
    opf = old.to_vectorbt()
    assert (opf.orders.count().to_numpy() > 1)[1:].all()
    assert (opf.total_return().to_numpy()[1:] != pytest.approx(pf.total_return().to_numpy()[1:]))


def _with_closes(panel, close):
    """``panel`` rebuilt on other closes (NaN: no bar), availability and returns as
    tests._panels builds them."""
    available, returns = availability_and_returns(close)
    features = np.where(available[..., None], panel.features, 0.0).astype(np.float32)
    return replace(panel, close=close, available=available, returns=returns, features=features)
