"""Names and units: one name per quantity, every PnL figure with its reading and unit.

Trades are round trips (``n_trades`` = the rows of ``trades()``, vectorbt's trade count),
bars where the position changes are ``n_position_changes``; drawdown in PnL units and as
a fraction of the compounded equity; result files state the reading and the unit; result
folders written before the rename read back in today's names."""

from __future__ import annotations

import json

import numpy as np
import pytest

from backtests.costs import DEFAULT_RETURNS, PNL_UNITS, CostModel
from backtests.engine import backtest, backtest_panel
from backtests.metrics import METRICS, compute_metrics, metric_units
from backtests.results import FORMAT_VERSION, write_result
from dashboards import result_files
from strategies.baselines import baseline_positions
from tests._panels import random_panel


def test_every_metric_has_a_unit_in_both_readings():
    for reading in ("log", "simple"):
        units = metric_units(reading)
        assert set(units) == set(METRICS)
        assert units["total_pnl"] == units["max_drawdown"] == PNL_UNITS[reading]
        assert f"sum of {reading} returns" in units["annual_return"]
    assert "fraction of the peak equity" in metric_units("log")["compounded_max_drawdown"]
    assert metric_units("log")["n_trades"] == "round trips"
    # The dashboards repeat the units (they import nothing of the writers): the same words.
    assert result_files.PNL_UNITS == PNL_UNITS


def test_result_files_state_the_reading_and_the_unit(tmp_path):
    panel = random_panel(n_bars=200, n_pairs=2, seed=2)
    res = backtest_panel(panel, baseline_positions("momentum", panel.split("test")), "test")
    doc = json.loads((write_result(res, tmp_path / "r") / "metrics.json").read_text())
    meta = doc["meta"]
    assert meta["format_version"] == FORMAT_VERSION == 2
    assert meta["return_reading"] == DEFAULT_RETURNS == "log"
    assert meta["pnl_unit"] == "sum of log returns on 1 unit of notional per pair"
    assert meta["units"] == metric_units("log")
    simple = backtest_panel(panel, baseline_positions("momentum", panel.split("test")), "test",
                            CostModel(returns="simple"))
    doc = json.loads((write_result(simple, tmp_path / "s") / "metrics.json").read_text())
    assert doc["meta"]["return_reading"] == "simple"
    assert doc["meta"]["units"]["total_pnl"] == PNL_UNITS["simple"]


def test_trades_are_round_trips_and_vectorbt_agrees():
    rng = np.random.default_rng(7)
    close = 100 * np.exp(np.cumsum(rng.normal(0, 0.01, (301, 3)), axis=0))
    pos = np.repeat(rng.integers(-1, 2, (30, 3)), 10, axis=0).astype(np.int8)   # runs of 10
    res = backtest(pos, close=close)
    m = compute_metrics(res)
    trips = res.trades()
    per = {p: int((trips["pair"] == p).sum()) for p in res.pair_names}
    for p, n in per.items():
        assert m["per_pair"][p]["n_trades"] == n
    assert m["overall"]["n_trades"] == len(trips)
    changes = int((np.diff(np.vstack([np.zeros((1, 3), np.int8), pos]), axis=0) != 0).sum())
    assert m["overall"]["n_position_changes"] == changes
    assert m["overall"]["n_trades"] < changes            # in and out is two changes
    pytest.importorskip("vectorbt")  # to_vectorbt needs it
    assert len(res.to_vectorbt().trades.records_readable) == len(trips)
    # Drawdown twice: in PnL units (additive) and as a fraction of the compounded equity.
    cum = res.cum_pnl.sum(axis=1)
    peak = np.maximum.accumulate(np.maximum(cum, 0))
    assert m["overall"]["max_drawdown"] == pytest.approx((peak - cum).max())
    eq = res.portfolio_equity
    assert m["overall"]["compounded_max_drawdown"] == pytest.approx(
        1 - (eq / np.maximum.accumulate(np.maximum(eq, 1))).min())


def test_old_result_folders_read_back_in_todays_names(tmp_path):
    panel = random_panel(n_bars=200, n_pairs=2, seed=2)
    res = backtest_panel(panel, baseline_positions("momentum", panel.split("test")), "test")
    out = write_result(res, tmp_path / "old")
    doc = json.loads((out / "metrics.json").read_text())
    want = doc["overall"]["n_position_changes"]
    # A folder of format 1: n_trades held the position changes, no reading in the meta.
    for row in [doc["overall"], *doc["per_pair"].values()]:
        row["n_trades"] = row.pop("n_position_changes")
    for key in ("return_reading", "pnl_unit", "units"):
        doc["meta"].pop(key)
    doc["meta"]["format_version"] = 1
    doc["meta"]["cost_model"] = {"commission": 2e-5, "returns": "simple"}
    (out / "metrics.json").write_text(json.dumps(doc))
    back = result_files.read_result(out)
    assert back.metrics["overall"]["n_position_changes"] == want
    assert back.metrics["overall"]["n_trades"] is None          # not recorded then
    assert back.meta["return_reading"] == "simple"
    assert back.meta["pnl_unit"] == PNL_UNITS["simple"]


def test_the_cli_table_headers_state_the_reading_and_the_unit():
    from tradelab.commands.backtest import _TABLE, table_headers

    for reading in ("log", "simple"):
        heads = table_headers(reading)
        assert f"PnL (sum {reading} ret.)" in heads and f"MaxDD (sum {reading} ret.)" in heads
        assert {"MaxDD (% equity)", "Compounded (%)", "Trades (round trips)",
                "Position changes"} <= set(heads)
    cols = dict((k, fmt) for k, _, fmt in _TABLE)
    assert cols["compounded_return"].endswith("%}") and cols["compounded_max_drawdown"].endswith(
        "%}")                                   # fractions printed as percentages
    assert all(k in METRICS for k in cols)
