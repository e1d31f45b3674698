"""No bar of the test period reaches training: every test-period bar changed (prices, and
so returns and features; then the panel's test-period arrays themselves), and no feature
statistic, training reward, value bootstrap input or train-period backtest moves."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pandas as pd
import pytest

from backtests.costs import CostModel
from backtests.engine import backtest_panel
from data_pipeline.features import build_panel
from tradelab.envs.trading import EnvConfig, TradingVectorEnv

START = pd.Timestamp("2021-03-01 00:00", tz="UTC")
SPLIT = "2021-03-11 00:00"                      # bar 240 opens the test period


def _bars(n: int, seed: int, skip: tuple[int, ...] = ()) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    c = 50 * np.exp(np.cumsum(rng.normal(0, 0.01, n)))
    o = np.r_[50.0, c[:-1]]
    return pd.DataFrame({
        "timestamp": START + pd.to_timedelta(np.arange(n), unit="h"),
        "open": o, "high": np.maximum(o, c) * (1 + rng.random(n) * 0.01),
        "low": np.minimum(o, c) * (1 - rng.random(n) * 0.01), "close": c,
        "volume": rng.random(n),
    }).drop(index=list(skip)).reset_index(drop=True)


def _changed_after_split(bars: dict[str, pd.DataFrame], seed: int) -> dict[str, pd.DataFrame]:
    """Every candle opening at or after the split moved by its own random factor."""
    rng = np.random.default_rng(seed)
    out = {}
    for pair, df in bars.items():
        df = df.copy()
        test = df["timestamp"] >= pd.Timestamp(SPLIT, tz="UTC")
        scale = np.exp(rng.normal(0, 0.05, test.sum()))
        for col in ("open", "high", "low", "close"):
            df.loc[test, col] = df.loc[test, col] * scale
        df.loc[test, "volume"] = rng.random(test.sum())
        out[pair] = df
    return out


@pytest.fixture(scope="module")
def panels():
    bars = {"AAA/USDT": _bars(480, 1), "BBB/USDT": _bars(480, 2, skip=(100, 101, 102)),
            "CCC/USDT": _bars(480, 3, skip=(236, 237))}   # an outage just before the split
    a, stats_a = build_panel(bars, SPLIT)
    b, stats_b = build_panel(_changed_after_split(bars, 7), SPLIT)
    assert stats_b == stats_a                               # feature statistics: unmoved
    test = ~a.train_mask
    assert not np.array_equal(a.returns[test], b.returns[test])   # the change is real
    assert not np.array_equal(a.features[test], b.features[test])
    # The split bar itself: the panel's last training return reads the first test close.
    last = int(a.train_mask.sum()) - 1
    assert a.returns[last, 0] != b.returns[last, 0]
    # And the panel's test-period arrays replaced outright (availability kept).
    rng = np.random.default_rng(8)
    c = replace(a, close=np.where(test[:, None], a.close * 1.7, a.close),
                returns=np.where(test[:, None] & a.available,
                                 rng.normal(0, 0.1, a.returns.shape), a.returns),
                features=np.where(test[:, None, None] & a.available[..., None],
                                  rng.normal(0, 1, a.features.shape),
                                  a.features).astype(np.float32))
    return a, b, c


def test_train_split_ends_on_an_unavailable_bar(panels):
    for panel in panels:
        train = panel.split("train")
        assert not train.available[-1].any()
        assert (train.returns[-1] == 0).all() and (train.features[-1] == 0).all()
    a, b, c = (p.split("train") for p in panels)
    for name in ("close", "features", "returns", "available", "bar_range"):
        for other in (b, c):
            np.testing.assert_array_equal(getattr(other, name), getattr(a, name), err_msg=name)


def _training_run(panel, gaps: str, steps: int = 300):
    """Rewards, observations and the final observations (the value bootstrap) of seeded
    training episodes over the train split."""
    env = TradingVectorEnv(panel, 64, EnvConfig(episode_length=20,
                                                cost_model=CostModel(1e-3, gaps=gaps)),
                           seed=0)
    rng = np.random.default_rng(0)
    obs, _ = env.reset()
    out, last_bar = [obs["features"]], 0
    for _ in range(steps):
        obs, reward, _, trunc, info = env.step(rng.integers(0, 3, 64))
        out += [reward, obs["features"], obs["position"]]
        if trunc.any():
            out.append(info["final_obs"]["features"][trunc])
        last_bar = max(last_bar, int(info["bar"].max()))
    return out, last_bar


def _evaluation_run(panel, gaps: str):
    env = TradingVectorEnv.evaluation(panel, "train",
                                      EnvConfig(cost_model=CostModel(1e-3, gaps=gaps)))
    rng = np.random.default_rng(1)
    obs, _ = env.reset()
    out, positions = [obs["features"]], []
    for _ in range(env.market.n_bars):
        obs, reward, _, trunc, info = env.step(rng.integers(0, 3, env.num_envs))
        out += [reward, obs["features"]]
        positions.append(info["position"])
    out.append(info["final_obs"]["features"])
    return out, np.array(positions)


@pytest.mark.parametrize("gaps", ["carry", "flat"])
def test_no_training_reward_or_bootstrap_reads_a_test_bar(panels, gaps):
    a = panels[0]
    runs = [_training_run(p, gaps) for p in panels]
    # The episodes reach the last bars a training window can hold (the split's edge).
    assert runs[0][1] >= int(a.train_mask.sum()) - 3
    evals = [_evaluation_run(p, gaps) for p in panels]
    for (got, _), (ev, pos) in zip(runs[1:], evals[1:], strict=True):
        for x, y in zip(got, runs[0][0], strict=True):
            np.testing.assert_array_equal(x, y)
        for x, y in zip(ev, evals[0][0], strict=True):
            np.testing.assert_array_equal(x, y)
        np.testing.assert_array_equal(pos, evals[0][1])
    # Train-period backtests (what training reports) are unmoved too.
    cm = CostModel(1e-3, gaps=gaps)
    res = [backtest_panel(p, evals[0][1], "train", cm) for p in panels]
    for r in res[1:]:
        for name in ("pnl", "cum_pnl", "equity", "positions", "close"):
            np.testing.assert_array_equal(getattr(r, name), getattr(res[0], name))
