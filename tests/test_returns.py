"""Both readings of Eq. 6's return (CostModel.returns = "log" | "simple"): the log-return
identity, the env's reward equal to the backtester's PnL under both, the C kernel equal to
the numpy path, the compounded equity untouched, and the option in config and CLI."""

from __future__ import annotations

import numpy as np
import pytest

from backtests import fused
from backtests.costs import RETURN_KINDS, CostModel
from backtests.engine import backtest, backtest_panel
from strategies.baselines import baseline_positions
from tests._panels import random_panel
from tradelab.config import TrainConfig, env_cost_model, load_train_config
from tradelab.envs.trading import EnvConfig, TradingVectorEnv
from tradelab.errors import ConfigError

KERNELS = ["numpy"] + (["c"] if fused.available() else [])


def _walk(n_bars=600, n_pairs=4, seed=0, vol=0.02):
    rng = np.random.default_rng(seed)
    return 50.0 * np.exp(np.cumsum(rng.normal(0, vol, (n_bars + 1, n_pairs)), axis=0))


@pytest.mark.parametrize("kernel", KERNELS)
def test_log_buy_and_hold_is_the_log_of_last_over_first_close(kernel, monkeypatch):
    """No missing bars: buy-and-hold's Eq. 6 PnL on log returns is sum_p log(C_T / C_0)
    (minus the entry commission), exactly; on simple returns it is larger by about half
    the sum of squared returns (volatility drag)."""
    monkeypatch.setenv("TRADELAB_BACKTEST_KERNEL", kernel)
    close = _walk()
    hold = np.ones((close.shape[0] - 1, close.shape[1]), np.int8)
    want = float(np.log(close[-1] / close[0]).sum())
    for c in (0.0, 2e-5):
        log = backtest(hold, close=close, cost_model=CostModel(commission=c, returns="log"))
        assert log.total == pytest.approx(want - c * close.shape[1], abs=1e-10)
        ret = close[1:] / close[:-1] - 1
        again = backtest(hold, ret, CostModel(commission=c, returns="log"))
        assert again.total == pytest.approx(log.total, abs=1e-12)
    simple = backtest(hold, ret, CostModel(commission=0.0, returns="simple"))
    assert simple.total == pytest.approx(ret.sum())
    drag = simple.total - log.total
    assert drag == pytest.approx(0.5 * (ret ** 2).sum(), rel=0.05) and drag > 0


def test_log_identity_on_a_panel_without_holes():
    """The same identity through a MarketPanel (the env's and the commands' data): buy and
    hold over every available bar of a split earns the log of its last close over its
    first, per pair, summed."""
    panel = random_panel(n_bars=500, n_pairs=3, seed=4)
    for split in ("train", "test"):
        part = panel.split(split)
        res = backtest_panel(panel, baseline_positions("buy_and_hold", part), split,
                             CostModel(commission=0.0, returns="log"))
        close = res.price_path()          # C_0 .. C_T of the split
        avail = part.available
        want = 0.0
        for p in range(part.n_pairs):
            rows = np.flatnonzero(avail[:, p])
            assert np.all(np.diff(rows) == 1)  # no hole inside the split
            want += np.log(close[rows[-1] + 1, p] / close[rows[0], p])
        assert res.total == pytest.approx(want, abs=1e-10)


@pytest.mark.parametrize("returns", RETURN_KINDS)
@pytest.mark.parametrize("kernel", KERNELS)
def test_kernel_equals_numpy_and_equity_stays_simple(returns, kernel, monkeypatch):
    close = _walk(seed=3)
    ret = close[1:] / close[:-1] - 1
    rng = np.random.default_rng(1)
    pos = rng.integers(-1, 2, ret.shape).astype(np.int8)
    costs = CostModel(commission=1e-3, returns=returns)
    monkeypatch.setenv("TRADELAB_BACKTEST_KERNEL", kernel)
    runs = [backtest(pos, ret, costs), backtest(pos, close=close, cost_model=costs),
            backtest(pos, ret, costs, available=np.ones(ret.shape, bool))]
    g = np.log1p(ret) if returns == "log" else ret
    prev = np.vstack([np.zeros((1, ret.shape[1]), np.int8), pos[:-1]])
    want = pos * g - np.abs(pos - prev) * 1e-3
    simple_equity = backtest(pos, ret, CostModel(commission=1e-3)).equity
    for res in runs:
        np.testing.assert_array_equal(res.pnl, want)  # the same bits on every path
        np.testing.assert_allclose(res.cum_pnl, np.cumsum(want, axis=0), atol=1e-12)
        np.testing.assert_allclose(res.equity, simple_equity, rtol=1e-12)
        np.testing.assert_array_equal(res.returns, runs[0].returns)  # simple, both readings
        np.testing.assert_allclose(res.gross, pos * g, atol=0)
        assert res.trades()["pnl"].sum() == pytest.approx(res.total, abs=1e-12)


@pytest.mark.parametrize("returns", RETURN_KINDS)
def test_env_reward_equals_backtest_pnl_under_both_readings(returns):
    """Evaluation env (all bars, listings and an outage) and the training env (random
    windows): every reward equals the backtester's per-bar PnL of the same positions."""
    panel = random_panel(n_bars=400, n_pairs=3, seed=2, listing=(0, 150, 0),
                         outage=(2, 40, 60), vol=0.03)
    costs = CostModel(commission=3e-4, returns=returns)
    other = CostModel(commission=3e-4, returns="simple" if returns == "log" else "log")
    rng = np.random.default_rng(5)
    for split in ("train", "test"):
        env = TradingVectorEnv.evaluation(panel, split, EnvConfig(cost_model=costs))
        part = panel.split(split)
        positions = np.zeros((part.n_bars, panel.n_pairs), np.int8)
        rewards = np.zeros((part.n_bars, panel.n_pairs))
        env.reset()
        for _ in range(part.n_bars):
            _, reward, _, _, info = env.step(rng.integers(0, 3, panel.n_pairs))
            row = info["bar"] - env.market.offset
            positions[row, info["pair"]] = info["position"]
            rewards[row, info["pair"]] = reward
        res = backtest_panel(panel, positions, split, costs)
        np.testing.assert_allclose(rewards, res.pnl, rtol=0, atol=1e-15)
        assert abs(backtest_panel(panel, positions, split, other).total - res.total) > 1e-6
    # Training mode: per step, reward = delta * g[bar] - |delta - delta_prev| * c.
    env = TradingVectorEnv(panel, 16, EnvConfig(episode_length=32, cost_model=costs), seed=0)
    env.reset(seed=0)
    g = costs.eq6_returns(np.where(panel.available, panel.returns, 0.0))
    prev = np.zeros(16, np.int8)
    for _ in range(100):
        _, reward, _, trunc, info = env.step(rng.integers(0, 3, 16))
        want = (info["position"] * g[info["bar"], info["pair"]]
                - np.abs(info["position"] - prev) * 3e-4)
        np.testing.assert_array_equal(reward, want)
        prev = np.where(trunc, 0, info["position"]).astype(np.int8)


def test_config_and_defaults():
    assert CostModel().returns == "log"      # one default: the library's is the CLI's
    assert CostModel.preset("binance-spot").returns == "log"
    cfg = load_train_config()                # the shipped config: log returns
    assert cfg.env.returns == "log" and cfg.env.cost_model() == CostModel(returns="log")
    with pytest.raises(ConfigError, match="env.returns"):
        TrainConfig.from_dict({"env": {"returns": "pct"}})
    with pytest.raises(ValueError, match="returns must be one of log, simple"):
        CostModel(returns="percent")
    # A saved [env] table from before the key trained on simple returns.
    assert env_cost_model({"commission": 1e-4}) == CostModel(commission=1e-4, returns="simple")
    assert env_cost_model({"commission": 1e-4, "returns": "log"}).returns == "log"


def test_backtest_cli_takes_both_readings(cli, tmp_path):
    from data_pipeline.panel import panel_path

    panel = random_panel(n_bars=240, n_pairs=2, seed=4)
    feats = tmp_path / "features"
    panel.save(panel_path(feats, "1h", 0))
    hold = baseline_positions("buy_and_hold", panel.split("test"))
    for returns in ("log", "simple", None):
        out = tmp_path / f"bh_{returns}"
        extra = [] if returns is None else ["--returns", returns]
        r = cli("backtest", "-s", "buy_and_hold", "--features", feats, "--out", out, *extra)
        assert r.exit_code == 0, r.stdout + r.stderr
        want = backtest_panel(panel, hold, "test", CostModel(returns=returns or "log"))
        import json

        doc = json.loads((out / "metrics.json").read_text())
        assert doc["overall"]["total_pnl"] == pytest.approx(want.total, abs=1e-12)
        assert doc["meta"]["cost_model"]["returns"] == (returns or "log")
        assert f"on {returns or 'log'} returns" in " ".join(r.stdout.split())
    r = cli("backtest", "-s", "flat", "--features", feats, "--returns", "pct")
    assert r.exit_code == 2 and "log" in r.stdout + r.stderr
