"""Table I with the collapse diagnostics (actor |z|, policy entropy, penalty-to-loss ratio,
share of bars long/short/flat), the references (buy-and-hold, one-bar momentum, flat,
perfect foresight) and the same agents tabulated under the other reading of Eq. 6."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from backtests.costs import CostModel
from backtests.engine import backtest_panel
from data_pipeline.synthetic import synthetic_panel
from strategies.baselines import baseline_positions
from tests._train import write_small_toml
from tradelab.experiments.trading.diagnostics import position_shares, training_diagnostics


def test_training_diagnostics_average_the_last_epochs(tmp_path):
    path = tmp_path / "metrics.csv"
    rows = ["epoch,z_abs_mean,rollout_entropy,entropy,contractive,loss,policy_loss"]
    # J = PPO loss + lam * contractive with lam = 0.5: PPO loss 2, actor's part -0.1 - c2 ent
    rows += [f"{e},{0.1 * e},{1.0 + e / 100},1.0,{'nan' if e < 3 else 0.02 * e},"
             f"{2 + 0.5 * 0.02 * e},-0.1" for e in range(1, 13)]
    path.write_text("\n".join(rows) + "\n")
    (tmp_path / "config.json").write_text(json.dumps({"ppo": {"lam": 0.5, "c2": 0.02}}))
    d = training_diagnostics(path, last=10)               # epochs 3..12
    assert d["epochs"] == 10
    assert d["z_abs"] == pytest.approx(0.1 * np.mean(range(3, 13)))
    assert d["entropy"] == pytest.approx(1 + np.mean(range(3, 13)) / 100)  # rollout's
    pen = 0.5 * 0.02 * np.arange(3, 13)
    assert d["penalty_ratio"] == pytest.approx(np.mean(pen / 2.0))
    assert d["penalty_actor_ratio"] == pytest.approx(np.mean(pen / 0.12))
    assert training_diagnostics(path, lam=0.0, c2=0.02)["penalty_actor_ratio"] == 0.0
    missing = training_diagnostics(tmp_path / "none.csv")
    assert missing == {"epochs": 0, "z_abs": None, "entropy": None, "penalty_ratio": None,
                       "penalty_actor_ratio": None}
    assert position_shares({"long_exposure": 0.5, "short_exposure": 0.2, "exposure": 0.7}) \
        == {"long": 0.5, "short": 0.2, "flat": pytest.approx(0.3)}


@pytest.mark.slow
def test_experiment_table_has_diagnostics_references_and_both_readings(cli, tmp_path):
    cfg = write_small_toml(tmp_path / "tiny.toml", epochs=None, checkpoint_every=2)
    out = tmp_path / "exp"
    r = cli("experiment", "--synthetic", "tiny", "--config", cfg, "--seeds", "0,1",
            "--lambdas", "0,0.3", "--epochs", "3", "--workers", "1", "--out", out,
            "--report-returns", "simple", "--report-returns", "log")
    assert r.exit_code == 0, r.stdout + r.stderr
    table = json.loads((out / "table1.json").read_text())
    assert table["returns"] == "log" and "on log returns" in table["units"]
    base, contractive = table["methods"]
    for m in table["methods"]:
        d = m["diagnostics"]
        assert 0 < d["z_abs"]["mean"] < 1 and d["z_abs"]["n"] == 2
        assert 0.9 < d["entropy"]["mean"] <= math.log(3) + 1e-9
        t = m["test"]
        total = t["long_exposure"]["mean"] + t["short_exposure"]["mean"]
        assert total == pytest.approx(t["exposure"]["mean"])
    assert base["diagnostics"]["penalty_ratio"]["mean"] == 0
    assert contractive["diagnostics"]["penalty_ratio"]["mean"] > 0
    assert contractive["diagnostics"]["penalty_actor_ratio"]["mean"] > 0
    # references on the same panel and costs (log returns)
    panel = synthetic_panel("tiny")
    refs = {x["name"]: x for x in table["references"]}
    assert list(refs) == ["buy_and_hold", "momentum", "flat", "perfect_foresight"]
    for name, ref in refs.items():
        for split in ("train", "test"):
            res = backtest_panel(panel, baseline_positions(name, panel.split(split)), split,
                                 CostModel(returns="log"))
            assert ref[split]["total_pnl"] == pytest.approx(res.total, abs=1e-12)
    assert refs["flat"]["test"]["total_pnl"] == 0
    md = (out / "table1.md").read_text()
    assert "actor abs(z)" in md and "one-bar momentum" in md and "long / short / flat" in md
    squeezed = "".join(r.stdout.split())          # rich wraps long cells
    assert "L/S/F" in squeezed and "perfect" in squeezed and "pen/actor" in squeezed
    # the same agents under simple returns: only the PnL moves, positions are the same
    simple = json.loads((out / "table1-simple.json").read_text())
    assert simple["returns"] == "simple" and not (out / "table1-log.json").exists()
    for m_log, m_simple in zip(table["methods"], simple["methods"], strict=True):
        assert m_simple["diagnostics"] == m_log["diagnostics"]
        assert m_simple["test"]["n_trades"] == m_log["test"]["n_trades"]
        for seed in ("0", "1"):
            lam = m_log["lam"]
            run = out / "runs" / f"lambda{lam:g}_seed{seed}" / "eval" / "test"
            import pandas as pd

            pos = pd.read_parquet(run / "curves.parquet").pivot(
                index="timestamp", columns="pair", values="position")[list(panel.pairs)]
            want = backtest_panel(panel, pos.to_numpy(np.int8), "test",
                                  CostModel(returns="simple")).total
            assert m_simple["per_seed"][seed]["test_pnl"] == pytest.approx(want, abs=1e-12)
    bh = {x["name"]: x for x in simple["references"]}["buy_and_hold"]
    # One entry per pair, held to the split's end (gaps="carry": no exit at its last,
    # unavailable bar; the tiny market has no outage inside the test period).
    assert bh["test"]["total_pnl"] == pytest.approx(panel.split("test").returns[
        panel.split("test").available].sum() - 2e-5 * panel.n_pairs, abs=1e-9)
    assert "table1-simple.md" in " ".join(r.stdout.split())


def test_dashboard_table_rows_show_the_diagnostics_and_references():
    from dashboards.run_page import _table_rows

    ms = {"mean": 0.5, "std": 0.1}
    test = {"sharpe": ms, "max_drawdown": ms, "n_trades": ms, "flip_rate": ms,
            "long_exposure": {"mean": 0.9, "std": 0.0}, "short_exposure": {"mean": 0.0},
            "exposure": {"mean": 0.9}}
    table = {"methods": [{"method": "PPO-LSTM contractive (lambda=0.3)", "seeds": [0, 1],
                          "train_pnl": ms, "test_pnl": ms, "test": test,
                          "diagnostics": {"z_abs": {"mean": 0.03, "std": 0.01},
                                          "entropy": {"mean": 1.097, "std": None},
                                          "penalty_ratio": {"mean": 0.2, "std": 0.05}}}],
             "references": [{"name": "momentum", "method": "one-bar momentum",
                             "train": {"total_pnl": 1.0},
                             "test": {"total_pnl": -2.0, "long_exposure": 0.5,
                                      "short_exposure": 0.5, "exposure": 1.0}}]}
    agent, ref = _table_rows(table)
    assert agent["actor |z|"] == "0.030 ± 0.010" and agent["entropy"] == "1.097"
    assert agent["penalty/loss"] == "0.2000 ± 0.0500"
    assert agent["test long/short/flat %"] == "90 / 0 / 10"
    assert ref["method"] == "one-bar momentum" and ref["test PnL"] == "-2.000"
    assert ref["test long/short/flat %"] == "50 / 50 / 0" and ref["seeds"] == "-"
