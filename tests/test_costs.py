"""The full cost model (backtests.costs): each part against a hand computation, the paper
preset equal to Eq. 6, the C kernel equal to the numpy path and to a per-bar account loop,
the env's rewards equal to the backtest's PnL, vectorbt's equity under per-bar fees, round
trips, and the panel's bar ranges."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pandas as pd
import pytest

from backtests import fused
from backtests.costs import PRESETS, CostModel, step_cost
from backtests.engine import backtest, backtest_panel
from backtests.metrics import compute_metrics
from data_pipeline.features import bar_ranges, build_panel
from data_pipeline.panel import MarketPanel
from tests._panels import random_panel

KERNELS = ["numpy"] + (["c"] if fused.available() else [])

# Four bars: long, long, short, flat; one pair.
POS = np.array([1, 1, -1, 0], np.int8)
RET = np.array([0.01, -0.02, 0.03, 0.05])
RANGE = np.array([0.010, 0.020, 0.040, 0.005])


def _pnl(cm: CostModel) -> np.ndarray:
    return backtest(POS, RET, cm, bar_range=RANGE).pnl[:, 0]


@pytest.mark.parametrize("kernel", KERNELS)
def test_each_cost_part_against_a_hand_computation(kernel, monkeypatch):
    monkeypatch.setenv(fused.ENV, kernel)
    gross = POS * np.log1p(RET)                         # the default reading: log returns
    traded = np.array([1, 0, 2, 1])                    # |d_t - d_{t-1}|, flat before bar 0
    # commission: c per unit traded
    np.testing.assert_allclose(_pnl(CostModel(commission=1e-3)), gross - traded * 1e-3,
                               rtol=0, atol=1e-15)
    # fixed half-spread, in bp per unit traded
    np.testing.assert_allclose(_pnl(CostModel(commission=0.0, half_spread_bp=5)),
                               gross - traded * 5e-4, rtol=0, atol=1e-15)
    # range-scaled spread: a share of the trading bar's (H - L) / C
    np.testing.assert_allclose(_pnl(CostModel(commission=0.0, range_spread=0.1)),
                               gross - traded * 0.1 * RANGE, rtol=0, atol=1e-15)
    # borrow per bar held short, funding per bar held long
    np.testing.assert_allclose(_pnl(CostModel(commission=0.0, short_rate=1e-4)),
                               gross - np.array([0, 0, 1e-4, 0]), rtol=0, atol=1e-15)
    np.testing.assert_allclose(_pnl(CostModel(commission=0.0, long_rate=3e-5)),
                               gross - np.array([3e-5, 3e-5, 0, 0]), rtol=0, atol=1e-15)
    # all four together add up
    cm = CostModel(commission=1e-3, half_spread_bp=5, range_spread=0.1, short_rate=1e-4,
                   long_rate=3e-5)
    want = (gross - traded * (1e-3 + 5e-4 + 0.1 * RANGE)
            - np.array([3e-5, 3e-5, 1e-4, 0]))
    res = backtest(POS, RET, cm, bar_range=RANGE)
    np.testing.assert_allclose(res.pnl[:, 0], want, rtol=0, atol=1e-15)
    np.testing.assert_allclose(res.costs[:, 0], gross - want, rtol=0, atol=1e-15)
    m = compute_metrics(res)["overall"]
    assert m["cost_drag"] == pytest.approx((gross - want).sum(), abs=1e-15)
    assert m["gross_pnl"] == pytest.approx(gross.sum(), abs=1e-15)


@pytest.mark.parametrize("kernel", KERNELS)
def test_compounded_equity_of_each_part_by_hand(kernel, monkeypatch):
    monkeypatch.setenv(fused.ENV, kernel)
    close = np.array([100.0, 110.0, 99.0])
    pos = np.array([1, 1], np.int8)
    # Long entry, cash-limited at fee rate u: units = 1 / (C0 (1 + u)); then held.
    u = 1e-3 + 0.1 * 0.02
    res = backtest(pos, cost_model=CostModel(commission=1e-3, range_spread=0.1),
                   close=close, bar_range=[0.02, 0.02])
    units = 1.0 / (100.0 * (1 + u))
    np.testing.assert_allclose(res.equity[:, 0], units * close[1:], rtol=1e-14)
    # Funding per bar held long: h * units * C_t from the cash at each bar.
    h = 1e-4
    res = backtest(pos, cost_model=CostModel(commission=0.0, long_rate=h), close=close)
    units = 1.0 / 100.0
    want = [units * 110 - h * units * 100, units * 99 - h * units * (100 + 110)]
    np.testing.assert_allclose(res.equity[:, 0], want, rtol=1e-14)
    # A short after flat at fee rate c sells 1 / (1 - c) of the value; borrow per bar.
    c, b = 1e-3, 2e-4
    res = backtest(-pos, cost_model=CostModel(commission=c, short_rate=b), close=close)
    v = 1.0 - c
    units = v * (-1 / (1 - c)) / 100.0
    cash = v * (1 + 1 / (1 - c))
    want = [cash - b * abs(units) * 100 + units * 110,
            cash - b * abs(units) * 210 + units * 99]
    np.testing.assert_allclose(res.equity[:, 0], want, rtol=1e-14)


def _account_loop(pos, close, cm, rates):
    """The engine's account, bar by bar (the module docstrings' rules, spelled out)."""
    t, p = pos.shape
    eq = np.zeros((t, p))
    for j in range(p):
        units, cash, prev, wiped = 0.0, 1.0, 0, False
        for i in range(t):
            d, s, u = int(pos[i, j]), close[i, j], rates[i, j]
            if d != prev and not wiped:
                v = cash + units * s
                x = units * s / v
                y = 1.0 if d > 0 else 0.0 if d == 0 else -1.0 / (1 - u * (1 + x))
                v *= 1 + (-u / (1 + u) if d > 0 else -u) * abs(d - x)
                units, cash = v * y / s, v * (1 - y)
            prev = d
            cash -= (cm.short_rate if d < 0 else cm.long_rate if d > 0 else 0.0) * abs(
                units) * s
            e = cash + units * close[i + 1, j]
            wiped |= e <= 0
            eq[i, j] = 0.0 if wiped else e
    return eq


FULL = [CostModel(commission=1e-3, range_spread=0.05),
        CostModel(commission=1e-3, short_rate=1e-4, long_rate=5e-5),
        CostModel(commission=5e-4, half_spread_bp=3, range_spread=0.05, short_rate=1e-4,
                  long_rate=2e-5, returns="log")]


@pytest.mark.parametrize("cm", FULL, ids=["range", "holding", "all-log"])
def test_kernel_equals_numpy_and_the_account_loop(cm, monkeypatch):
    rng = np.random.default_rng(3)
    t, p = 400, 4
    pos = np.repeat(rng.integers(-1, 2, (t // 8, p)), 8, axis=0).astype(np.int8)
    close = 100 * np.exp(np.cumsum(rng.normal(0, 0.01, (t + 1, p)), axis=0))
    rng_bar = rng.uniform(0, 0.03, (t, p))
    loop = _account_loop(pos, close, cm, np.broadcast_to(cm.trade_rates(rng_bar), (t, p)))
    out = {}
    for kernel in KERNELS:
        monkeypatch.setenv(fused.ENV, kernel)
        for mode, args in (("close", {"close": close}),
                           ("returns", {"returns": close[1:] / close[:-1] - 1})):
            res = backtest(pos, cost_model=cm, bar_range=rng_bar, **args)
            out[kernel, mode] = res
            np.testing.assert_allclose(res.equity, loop, rtol=1e-11)
    ref = out["numpy", "close"]
    for res in out.values():
        np.testing.assert_array_equal(res.pnl, ref.pnl)           # bit for bit
        np.testing.assert_allclose(res.cum_pnl, ref.cum_pnl, rtol=0, atol=1e-12)
    # Round trips: legs at the entry and exit bars' rates plus holding add to the total.
    trips = ref.trades()
    assert trips["pnl"].sum() == pytest.approx(ref.total, abs=1e-12)
    assert (trips["cost"] > 0).all()


def _held_by_loop(pos, avail):
    """Positions held under gaps="carry", bar by bar: the last available bar's position."""
    held = np.zeros_like(pos)
    for t in range(len(pos)):  # test-only reference loop
        prev = held[t - 1] if t else np.zeros_like(pos[0])
        held[t] = np.where(avail[t], pos[t], prev)
    return held


@pytest.mark.parametrize("gaps", ["flat", "carry"])
def test_paper_preset_is_eq6_exactly(gaps):
    panel = random_panel(600, 4, seed=1, listing=(0, 50, 0, 0), outage=(2, 200, 230))
    rng = np.random.default_rng(0)
    pos = rng.integers(-1, 2, panel.returns.shape).astype(np.int8)
    paper = replace(CostModel.preset("paper"), gaps=gaps)
    assert paper == replace(CostModel(), gaps=gaps) and paper.unit_cost == 2e-5
    assert paper.is_flat
    res = backtest(pos, panel.returns, paper, available=panel.available)
    held = pos * panel.available if gaps == "flat" else _held_by_loop(pos, panel.available)
    np.testing.assert_array_equal(res.positions, held)
    prev = np.vstack([np.zeros((1, 4), np.int8), held[:-1]])
    eq6 = held * np.log1p(panel.returns) - np.abs(held - prev) * 2e-5   # log by default
    np.testing.assert_array_equal(res.pnl, eq6)
    base = backtest(pos, panel.returns, replace(CostModel(), gaps=gaps),
                    available=panel.available)
    np.testing.assert_array_equal(res.equity, base.equity)
    assert CostModel.preset("paper", "simple").returns == "simple"


def test_presets_and_validation():
    assert set(PRESETS) == {"paper", "binance-spot", "zero"}
    spot = CostModel.preset("binance-spot")
    assert spot.commission == 1e-3 and spot.range_spread > 0 and spot.uses_range
    assert CostModel.preset("zero").unit_cost == 0.0
    with pytest.raises(ValueError, match="unknown cost preset 'kraken'"):
        CostModel.preset("kraken")
    for name in ("half_spread_bp", "range_spread", "short_rate", "long_rate"):
        with pytest.raises(ValueError, match=f"{name} must be a finite number >= 0"):
            CostModel(**{name: float("nan")})
        with pytest.raises(ValueError, match=f"{name} must be"):
            CostModel(**{name: -1.0})
    # Recorded: the extra parts only where they are not 0; read back either way.
    assert CostModel().to_dict() == {"commission": 2e-5, "returns": "log", "gaps": "carry"}
    full = FULL[2]
    assert CostModel.from_dict(full.to_dict()) == full
    assert spot.scaled(5).commission == pytest.approx(5e-3)
    # A range-scaled spread needs the bars' ranges.
    with pytest.raises(ValueError, match="no bar ranges were given"):
        backtest(POS, RET, spot)


@pytest.mark.parametrize("cm", [CostModel.preset("binance-spot", "log"), FULL[2]],
                         ids=["binance-spot", "all"])
def test_env_rewards_equal_backtest_pnl_bit_for_bit(cm):
    from tradelab.envs.trading import EnvConfig, TradingVectorEnv, rollout_positions

    panel = _built_panel()
    env = TradingVectorEnv.evaluation(panel, "test", EnvConfig(cost_model=cm))
    rng = np.random.default_rng(0)
    rewards = np.zeros((env.market.n_bars, panel.n_pairs))
    env.reset()
    for _ in range(env.market.n_bars):
        _, r, _, trunc, info = env.step(rng.integers(0, 3, panel.n_pairs))
        rewards[info["bar"] - env.market.offset, info["pair"]] = r
        if trunc.all():
            break
    env2 = TradingVectorEnv.evaluation(panel, "test", EnvConfig(cost_model=cm))
    rng = np.random.default_rng(0)
    pos = rollout_positions(env2, lambda obs, info: rng.integers(0, 3, panel.n_pairs))
    res = backtest_panel(panel, pos, "test", cm)
    np.testing.assert_array_equal(rewards, res.pnl)
    prev = np.vstack([np.zeros((1, panel.n_pairs), np.int8), res.positions[:-1]])
    assert res.costs.sum() == pytest.approx(
        step_cost(res.positions, prev, cm, res.trade_rates).sum())


def test_vectorbt_follows_per_bar_fees_and_refuses_holding_costs():
    pytest.importorskip("vectorbt")
    from backtests.vectorbt_export import equity_from_portfolio

    panel = _built_panel()
    rng = np.random.default_rng(2)
    part = panel.split("all")
    pos = np.repeat(rng.integers(-1, 2, (part.n_bars // 6 + 1, part.n_pairs)), 6,
                    axis=0)[:part.n_bars].astype(np.int8)
    res = backtest_panel(panel, pos, "all", CostModel.preset("binance-spot"))
    flat = backtest_panel(panel, pos, "all", CostModel(commission=1e-3))
    assert (res.equity[-1] < flat.equity[-1]).all()               # the spread costs
    np.testing.assert_allclose(equity_from_portfolio(res.to_vectorbt()), res.equity,
                               rtol=0, atol=1e-9)
    with pytest.raises(ValueError, match="no borrow or funding"):
        backtest_panel(panel, pos, "all", CostModel(short_rate=1e-5)).to_vectorbt()


def _bars(n=60, seed=0, drop=()):
    rng = np.random.default_rng(seed)
    ts = pd.date_range("2021-01-01", periods=n, freq="1h", tz="UTC")
    close = 100 * np.exp(np.cumsum(rng.normal(0, 0.01, n)))
    high = close * (1 + rng.uniform(0, 0.02, n))
    low = close * (1 - rng.uniform(0, 0.02, n))
    df = pd.DataFrame({"timestamp": ts, "open": close, "high": high, "low": low,
                       "close": close, "volume": 1.0})
    return df.drop(index=list(drop)).reset_index(drop=True)


def _built_panel() -> MarketPanel:
    bars = {"A/USDT": _bars(300, 0), "B/USDT": _bars(300, 1, drop=(100, 101))}
    return build_panel(bars, "2021-01-08")[0]


def test_panel_bar_range_is_the_bars_range_forward_filled(tmp_path):
    a, b = _bars(60, 0), _bars(60, 1, drop=(10, 11))
    panel, _ = build_panel({"A/USDT": a, "B/USDT": b}, "2021-01-02")
    want = ((a["high"] - a["low"]) / a["close"]).to_numpy()
    np.testing.assert_allclose(panel.bar_range[:, 0], want, rtol=1e-15)
    rb = ((b["high"] - b["low"]) / b["close"]).to_numpy()
    np.testing.assert_allclose(panel.bar_range[[9, 10, 11, 12], 1], [rb[9], rb[9], rb[9], rb[10]])
    # Saved and loaded; the fingerprint does not depend on it (rebuilt panels keep theirs).
    back = MarketPanel.load(panel.save(tmp_path / "p.npz"))
    np.testing.assert_array_equal(back.bar_range, panel.bar_range)
    from dataclasses import replace

    assert replace(panel, bar_range=None).fingerprint() == panel.fingerprint()
    assert panel.split("test").bar_range.shape == panel.split("test").returns.shape
    # 0 before a pair's first bar; negative ranges (bad data) count as 0.
    r = bar_ranges(np.array([[np.nan], [1.0], [2.0]]), np.array([[np.nan], [2.0], [1.0]]),
                   np.array([[np.nan], [1.0], [1.0]]))
    np.testing.assert_array_equal(r[:, 0], [0.0, 0.0, 1.0])


def test_backtest_cli_costs_preset(cli, tmp_path):
    import json

    from strategies.baselines import random
    from tradelab.commands.choices import Costs

    assert [c.value for c in Costs] == list(PRESETS)
    panel = _built_panel()
    panel.save(tmp_path / "features" / "1h_shift+0.npz")
    out = tmp_path / "spot"
    r = cli("backtest", "--strategy", "random", "--seed", "2", "--features",
            tmp_path / "features", "--costs", "binance-spot", "--out", out)
    assert r.exit_code == 0, r.stdout + r.stderr
    want = backtest_panel(panel, random(panel.split("test"), 2), "test",
                          CostModel.preset("binance-spot", "log"))
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["overall"]["total_pnl"] == pytest.approx(want.total, abs=1e-12)
    assert doc["meta"]["cost_model"] == CostModel.preset("binance-spot", "log").to_dict()
    r = cli("backtest", "--strategy", "random", "--features", tmp_path / "features",
            "--costs", "kraken", "--out", tmp_path / "bad")
    assert r.exit_code == 2
