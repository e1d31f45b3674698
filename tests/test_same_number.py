"""One backtest, one number: the same positions through every door give the same Eq. 6 PnL.

The doors: the CLI (``tradelab backtest``: its printed total and metrics.json), Python
(:func:`backtests.engine.backtest_panel` with its defaults), the env's rewards (an
evaluation :class:`~tradelab.envs.trading.TradingVectorEnv` stepped with those positions as
actions, rewards summed, and the gymnasium registration ``tradelab/Trading-v0`` per
pair), the sb3 adapter (:class:`~tradelab.envs.sb3.SB3VecEnv` likewise) and
the dashboard's data (what its page reads from the result folder and what it embeds in the
per-pair table). Every door runs on its own default return reading, so the test also
holds them to one default (log returns).

The paths are compared with each other, never with a literal: the test holds whatever the
rule for bars without data is (positions forced flat or carried through an outage), as
long as every door applies the same one. The panel has a late listing and an outage in the
test period so that the rule matters.
"""

from __future__ import annotations

import json
import re
from html.parser import HTMLParser

import numpy as np
import pytest

from backtests.costs import DEFAULT_RETURNS, CostModel
from backtests.engine import backtest_panel
from dashboards.evaluations import MethodRuns, curves
from dashboards.result_files import read_result
from dashboards.run_page import build_dashboard
from data_pipeline.panel import panel_path
from strategies.baselines import baseline_positions
from tests._panels import random_panel
from tradelab.envs.sb3 import SB3VecEnv
from tradelab.envs.trading import EnvConfig, TradingVectorEnv

STRATEGIES = (("buy_and_hold", 0), ("momentum", 0), ("random", 3))
# The printed total has 4 decimals; the files and arrays agree to float rounding.
PRINTED, FLOAT = 5.1e-5, 1e-9


@pytest.fixture(scope="module")
def panel():
    # 300 bars, 3 pairs: pair 1 listed at bar 40 (train), pair 2 out at bars 220-230 (test).
    return random_panel(n_bars=300, n_pairs=3, seed=11, listing=(0, 40, 0),
                        outage=(2, 220, 230), vol=0.02)


def _env_totals(env, positions: np.ndarray) -> np.ndarray:
    """Per-pair sums of an evaluation env's rewards with ``positions`` (T, P) as target
    actions (action = position + 1: sell / hold-flat / buy)."""
    m = env.market
    env.reset()
    total = np.zeros(m.n_pairs)
    for k in range(m.n_bars):
        _, reward, _, _, info = env.step((positions[k] + 1).astype(np.int64))
        assert (info["bar"] - m.offset == k).all()          # env i = pair i, bar k of the split
        total += reward
    return total


def _gym_totals(panel, positions: np.ndarray) -> np.ndarray:
    """The same through the gymnasium registration: one ``tradelab/Trading-v0`` env per
    pair (evaluation mode over the test split), each on its own default config."""
    import gymnasium

    total = np.zeros(panel.n_pairs)
    for p in range(panel.n_pairs):
        env = gymnasium.make("tradelab/Trading-v0", panel=panel, pair=p, evaluation=True,
                             split="test", disable_env_checker=True)
        assert env.unwrapped.config.cost_model.returns == DEFAULT_RETURNS
        env.reset(seed=0)
        for k in range(len(positions)):
            _, reward, _, _, _ = env.step(int(positions[k, p]) + 1)
            total[p] += reward
        env.close()
    return total


def _sb3_totals(venv: SB3VecEnv, positions: np.ndarray) -> np.ndarray:
    """The same through sb3's VecEnv API (step_async / step_wait)."""
    venv.reset()
    total = np.zeros(venv.num_envs)
    for k in range(len(positions)):
        venv.step_async((positions[k] + 1).astype(np.int64))
        _, reward, _, _ = venv.step_wait()
        assert (venv.last_info["bar"] - venv.env.market.offset == k).all()
        total += reward
    return total


class _Table(HTMLParser):
    """The rows of the page's per-pair metrics table (id="pair-metrics"): header names
    and each cell's raw ``data-v`` value."""

    def __init__(self) -> None:
        super().__init__()
        self.inside, self.head, self.rows, self._th = False, [], [], False

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "table" and a.get("id") == "pair-metrics":
            self.inside = True
        elif self.inside and tag == "tr":
            self.rows.append([])
        elif self.inside and tag == "td":
            self.rows[-1].append(a.get("data-v", ""))
        self._th = self.inside and tag == "th"

    def handle_endtag(self, tag):
        if tag == "table":
            self.inside = False
        self._th = False

    def handle_data(self, data):
        if self._th:
            self.head.append(data)


def _page_row(html: str, split: str, method: str, pair: str = "ALL") -> dict[str, str]:
    parser = _Table()
    parser.feed(html)
    rows = [dict(zip(parser.head, r, strict=True)) for r in parser.rows if r]
    hits = [r for r in rows if r["split"] == split and r["method"] == method
            and r["pair"] == pair]
    assert len(hits) == 1, (split, method, pair, rows[:3])
    return hits[0]


@pytest.mark.parametrize(("strategy", "seed"), STRATEGIES)
def test_cli_python_env_sb3_and_dashboard_give_one_number(cli, panel, tmp_path, strategy,
                                                          seed):
    feats = tmp_path / "features"
    panel.save(panel_path(feats, "1h", 0))
    test = panel.split("test")
    positions = baseline_positions(strategy, test, seed)

    # The CLI: its printed total and its result folder.
    out = tmp_path / "res"
    r = cli("backtest", "--strategy", strategy, "--split", "test", "--seed", seed,
            "--features", feats, "--out", out)
    assert r.exit_code == 0, r.stdout + r.stderr
    printed = re.search(r"total Eq\. 6 PnL on (\w+) returns \(sum over pairs\): ([-+][\d.]+)",
                        " ".join(r.stdout.split()))
    assert printed is not None, r.stdout
    doc = json.loads((out / "metrics.json").read_text())
    cli_total = doc["overall"]["total_pnl"]
    cli_pairs = np.array([doc["per_pair"][p]["total_pnl"] for p in panel.pairs])

    # Python, on its own defaults (no cost model passed).
    res = backtest_panel(panel, positions, split="test")

    # The env's rewards and the sb3 adapter's, on their own defaults.
    env_pairs = _env_totals(TradingVectorEnv.evaluation(panel, "test"), positions)
    sb3_pairs = _sb3_totals(SB3VecEnv.evaluation(panel, "test"), positions)
    gym_pairs = _gym_totals(panel, positions)

    # The dashboard's data: the result folder it reads, the curves it draws, the table it
    # embeds.
    back = read_result(out)
    drawn, _ = curves([MethodRuns(strategy, "#000", [seed], [{"test": back}])])
    drawn_total = float(drawn[strategy]["splits"]["test"]["mean"][-1].sum())
    page = build_dashboard(out, tmp_path / "page.html").read_text()
    table_total = float(_page_row(page, "test", strategy)["PnL (sum of log returns)"])

    # One reading everywhere: the default is log, and every door says so.
    assert DEFAULT_RETURNS == "log" == printed.group(1)
    assert res.cost_model.returns == EnvConfig().cost_model.returns == DEFAULT_RETURNS
    assert doc["meta"]["return_reading"] == "log"
    assert doc["meta"]["pnl_unit"] == CostModel().pnl_unit == back.meta["pnl_unit"]
    assert doc["meta"]["units"]["total_pnl"] == CostModel().pnl_unit

    # One number: every door against the Python backtest.
    assert res.total != 0.0 or strategy == "flat"
    np.testing.assert_allclose(cli_pairs, res.total_per_pair, rtol=0, atol=FLOAT)
    np.testing.assert_allclose(env_pairs, res.total_per_pair, rtol=0, atol=FLOAT)
    np.testing.assert_allclose(sb3_pairs, res.total_per_pair, rtol=0, atol=FLOAT)
    np.testing.assert_allclose(gym_pairs, res.total_per_pair, rtol=0, atol=FLOAT)
    for got in (cli_total, env_pairs.sum(), sb3_pairs.sum(), drawn_total,
                float(back.portfolio["cum_pnl"].iloc[-1]), back.metrics["overall"]["total_pnl"]):
        assert got == pytest.approx(res.total, abs=FLOAT)
    assert float(printed.group(2)) == pytest.approx(res.total, abs=PRINTED)
    assert table_total == pytest.approx(res.total, rel=1e-6, abs=1e-7)   # data-v: 7 digits
    # Trades are round trips in the CLI's file, Python and the trades file alike.
    assert doc["overall"]["n_trades"] == len(res.trades()) == len(back.trades)
    assert doc["overall"]["n_position_changes"] >= doc["overall"]["n_trades"]
