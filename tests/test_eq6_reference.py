"""Every place that computes Eq. 6 against the readable reference
(:func:`backtests.eq6.eq6_pnl`), on seeded random positions, returns and cost models: the
backtester's numpy paths (returns, close prices, per-bar and holding costs, outages) and
its C kernel where it is built, and the trading env's rewards."""

from __future__ import annotations

import numpy as np
import pytest

from backtests import fused
from backtests.costs import CostModel
from backtests.engine import backtest
from backtests.eq6 import eq6_pnl

KERNELS = ["numpy"] + (["c"] if fused.available() else [])
SEEDS = range(4)


def _inputs(seed: int, t: int = 257, p: int = 5):
    """Positions that stay put with probability 0.7 (runs of several bars, flips included),
    returns of a few percent, close prices, bar ranges and a random cost model."""
    rng = np.random.default_rng(seed)
    pos = rng.integers(-1, 2, (t, p)).astype(np.int8)
    for i in range(1, t):
        stay = rng.random(p) < 0.7
        pos[i, stay] = pos[i - 1, stay]
    ret = rng.normal(0.0, 0.02, (t, p))
    close = 100.0 * np.vstack([np.ones((1, p)), np.cumprod(1.0 + ret, axis=0)])
    costs = CostModel(commission=float(rng.uniform(0, 1e-3)),
                      returns=("log", "simple")[seed % 2],
                      half_spread_bp=float(rng.uniform(0, 3)))
    return rng, pos, ret, close, costs


def _assert_eq6(got, want):
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-15)


@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("seed", SEEDS)
def test_backtest_on_returns_and_on_closes(kernel, seed, monkeypatch):
    monkeypatch.setenv(fused.ENV, kernel)
    _, pos, ret, close, costs = _inputs(seed)
    want = eq6_pnl(pos, costs.eq6_returns(ret), costs.unit_cost)
    _assert_eq6(backtest(pos, ret, costs).pnl, want)
    simple = close[1:] / close[:-1] - 1.0  # the returns the close path derives
    _assert_eq6(backtest(pos, cost_model=costs, close=close).pnl,
                eq6_pnl(pos, costs.eq6_returns(simple), costs.unit_cost))


@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("seed", SEEDS)
def test_backtest_with_per_bar_and_holding_costs(kernel, seed, monkeypatch):
    monkeypatch.setenv(fused.ENV, kernel)
    rng, pos, ret, _, costs = _inputs(seed)
    costs = CostModel(commission=costs.commission, returns=costs.returns,
                      range_spread=0.05, short_rate=float(rng.uniform(0, 1e-4)),
                      long_rate=float(rng.uniform(0, 1e-4)))
    bar_range = rng.uniform(0.0, 0.03, pos.shape)
    res = backtest(pos, ret, costs, bar_range=bar_range)
    _assert_eq6(res.pnl, eq6_pnl(pos, costs.eq6_returns(ret), costs.trade_rates(bar_range),
                                 costs.short_rate, costs.long_rate))


@pytest.mark.parametrize("kernel", KERNELS)
@pytest.mark.parametrize("gaps", ["carry", "flat"])
@pytest.mark.parametrize("seed", SEEDS)
def test_backtest_through_outages_pays_eq6_of_what_it_held(kernel, gaps, seed, monkeypatch):
    """With unavailable bars the backtester first applies the gap rule (the positions held,
    the returns across a gap); its PnL is Eq. 6 of those."""
    monkeypatch.setenv(fused.ENV, kernel)
    rng, pos, ret, _, costs = _inputs(seed)
    costs = CostModel(commission=costs.commission, returns=costs.returns, gaps=gaps)
    available = rng.random(pos.shape) > 0.1
    res = backtest(pos, ret, costs, available=available)
    assert not (res.positions == pos).all()  # the gaps changed something
    _assert_eq6(res.pnl, eq6_pnl(res.positions, costs.eq6_returns(res.returns),
                                 costs.unit_cost))


@pytest.mark.parametrize("seed", range(3))
def test_env_rewards_are_eq6_of_the_positions_it_held(seed):
    from data_pipeline.synthetic import synthetic_panel
    from tradelab.envs.trading import EnvConfig, TradingVectorEnv

    rng, *_ = _inputs(seed)
    panel = synthetic_panel("tiny", seed=seed)
    costs = CostModel(commission=float(rng.uniform(0, 1e-3)), returns=("log", "simple")[seed % 2],
                      range_spread=0.05, short_rate=1e-4, long_rate=2e-5)
    env = TradingVectorEnv.evaluation(panel, "test", EnvConfig(cost_model=costs))
    m = env.market
    held = np.zeros((m.n_bars, m.n_pairs), np.int8)
    rewards = np.full((m.n_bars, m.n_pairs), np.nan)
    env.reset()
    for _ in range(m.n_bars):
        _, reward, _, truncated, info = env.step(rng.integers(0, 3, m.n_pairs))
        held[info["bar"] - m.offset, info["pair"]] = info["position"]
        rewards[info["bar"] - m.offset, info["pair"]] = reward
        if truncated.all():
            break
    test = panel.split("test")
    assert np.isfinite(rewards).all() and len(np.unique(held)) == 3
    _assert_eq6(rewards, eq6_pnl(held, costs.eq6_returns(test.returns),
                                 costs.trade_rates(test.bar_range), costs.short_rate,
                                 costs.long_rate))


def test_the_reference_by_hand():
    """A long bar, a flip to short (2 units traded), flat: the numbers written out."""
    pos = np.array([[1], [-1], [0]])
    g = np.array([[0.01], [-0.02], [0.03]])
    c, short = 1e-3, 1e-4
    want = [0.01 - c, 0.02 - 2 * c - short, -c]
    np.testing.assert_allclose(eq6_pnl(pos, g, c, short_rate=short)[:, 0], want, rtol=1e-15)
