"""Table I maths on known numbers; a tiny experiment grid end to end, its resume after an
interruption, and the same run through a local Ray instance."""

from __future__ import annotations

import json
import math
from dataclasses import asdict

import numpy as np
import pytest

from backtests.stats import bootstrap_diff, welch_t
from backtests.table_one import table_markdown, table_one
from strategies.backend import select
from tests._train import tiny_config
from tradelab.experiments.trading.data import DataSpec
from tradelab.experiments.trading.grid import ExperimentSpec, run_experiment


def _summary(lam, seed, train, test, sharpe=1.0):
    m = {"total_pnl": test, "sharpe": sharpe, "max_drawdown": 0.1, "n_trades": 10,
         "flip_rate": 0.01}
    return {"lam": lam, "seed": seed, "train_pnl": train, "test_pnl": test,
            "train": {**m, "total_pnl": train}, "test": m}


def test_table_maths_on_known_numbers():
    runs = [_summary(0.0, s, tr, te) for s, (tr, te) in enumerate([(10, 1), (12, 2), (14, 3)])]
    runs += [_summary(0.3, s, tr, te, sharpe=2.0 + s)
             for s, (tr, te) in enumerate([(5, 4), (5, 6), (5, 8)])]
    table = table_one(runs)
    base, con = table["methods"]
    assert base["method"] == "PPO-LSTM" and con["lam"] == 0.3
    assert base["train_pnl"] == {"mean": 12.0, "std": 2.0, "n": 3}
    assert base["test_pnl"] == {"mean": 2.0, "std": 1.0, "n": 3}
    assert con["test_pnl"] == {"mean": 6.0, "std": 2.0, "n": 3}
    assert con["train_pnl"]["std"] == 0.0
    assert con["test"]["sharpe"]["mean"] == 3.0 and con["test"]["sharpe"]["std"] == 1.0
    (cmp,) = table["comparisons"]
    assert cmp["diff_of_means"] == 4.0
    # Welch by hand: se^2 = 1/3 + 4/3, t = 4 / sqrt(5/3), Welch-Satterthwaite df.
    w = cmp["welch"]
    assert w["t"] == pytest.approx(4 / math.sqrt(5 / 3))
    df = (5 / 3) ** 2 / ((1 / 3) ** 2 / 2 + (4 / 3) ** 2 / 2)
    assert w["df"] == pytest.approx(df)
    from scipy import stats

    assert w["p_value"] == pytest.approx(2 * stats.t.sf(w["t"], df))
    # Bootstrap: every resampled difference lies in [mean(4,4,4) - 3, 8 - 1] = [1, 7].
    bs = cmp["bootstrap"]
    assert 1.0 <= bs["low"] < 4.0 < bs["high"] <= 7.0
    assert bootstrap_diff([1, 2, 3], [4, 6, 8]) == bs  # seeded: same interval
    md = table_markdown(table, synthetic=True)
    assert "SYNTHETIC" in md
    assert "| PPO-LSTM | 3 | 12.000 ± 2.000 | 2.000 ± 1.000 |" in md
    assert "+4.000" in md and "bootstrap" in md
    # P(better): every one of the 3 x 3 (contractive, baseline) pairs is better.
    assert cmp["prob_improvement"] == 1.0 and cmp["n_a"] == cmp["n_b"] == 3
    assert "P(better) 1.00 [1.00, 1.00]" in md


def test_welch_needs_two_values_per_group():
    assert welch_t([1.0], [2.0, 3.0])["t"] is None
    t = table_one([_summary(0.0, 0, 1, 1), _summary(0.3, 0, 2, 2)])
    assert t["methods"][0]["test_pnl"]["std"] is None
    assert "n/a" in table_markdown(t)


def _spec(seeds=(0, 1), lambdas=(0.0, 0.3)):
    return ExperimentSpec(config=tiny_config(), lambdas=list(lambdas), seeds=list(seeds),
                          epochs=2, data=asdict(DataSpec(kind="synthetic", preset="tiny")))


class _Interrupt(Exception):
    pass


@pytest.mark.slow
def test_experiment_runs_resumes_and_writes_table(tmp_path):
    root = tmp_path / "exp"
    spec = _spec(seeds=(0,))
    finished = []

    def stop_after_first(job, result):
        finished.append(job.name)
        raise _Interrupt  # as if Ctrl-C arrived right after the first run finished

    # one process per run: each run finishes on its own (tests/test_population_grid.py
    # covers the populations)
    with pytest.raises(_Interrupt):
        run_experiment(spec, root, workers=1, on_done=stop_after_first, population=False)
    first = root / "runs" / finished[0]
    done_before = (first / "done.json").stat().st_mtime_ns
    ckpt_before = (first / "final.pt").stat().st_mtime_ns
    assert not (root / "table1.json").exists()

    ran = []
    table = run_experiment(spec, root, workers=1, on_done=lambda j, r: ran.append(j.name),
                           population=False)
    assert ran == ["lambda0.3_seed0"] and finished == ["lambda0_seed0"]  # resumed, skipped
    assert (first / "done.json").stat().st_mtime_ns == done_before
    assert (first / "final.pt").stat().st_mtime_ns == ckpt_before

    # Run folders: provenance, training files, evaluation result folders.
    for name in ("lambda0_seed0", "lambda0.3_seed0"):
        run = root / "runs" / name
        prov = json.loads((run / "provenance.json").read_text())
        assert prov["data"]["synthetic"] and len(prov["data"]["hash"]) == 16
        assert "torch" in prov["versions"] and prov["git_commit"]
        # the backend that ran this run, as the trainer resolved it, in both records
        want = select(spec.config["ppo"]["backend"]).record()
        assert prov["backend"] == want and prov["backend"]["reason"]
        assert json.loads((run / "config.json").read_text())["backend"] == want
        for split in ("train", "test"):
            m = json.loads((run / "eval" / split / "metrics.json").read_text())
            assert m["meta"]["split"] == split and m["meta"]["seed"] == 0
        assert (run / "metrics.csv").read_text().count("\n") == 3  # header + 2 epochs
    assert json.loads((root / "experiment.json").read_text())["provenance"]["backend"] == want
    saved = json.loads((root / "table1.json").read_text())
    assert [m["lam"] for m in saved["methods"]] == [0.0, 0.3]
    per_run = {name: json.loads((root / "runs" / name / "done.json").read_text())["result"]
               for name in ("lambda0_seed0", "lambda0.3_seed0")}
    assert table["methods"][1]["test_pnl"]["mean"] == pytest.approx(
        per_run["lambda0.3_seed0"]["test_pnl"])
    m = json.loads((root / "runs/lambda0_seed0/eval/test/metrics.json").read_text())
    assert m["overall"]["total_pnl"] == pytest.approx(per_run["lambda0_seed0"]["test_pnl"])
    assert "SYNTHETIC" in (root / "table1.md").read_text()

    # A different spec in the same folder is refused (runs would mix).
    with pytest.raises(ValueError, match="different spec"):
        run_experiment(_spec(seeds=(0, 1)), root, workers=1)


@pytest.mark.slow
def test_interrupted_training_resumes_from_checkpoint(tmp_path):
    """A run killed mid-training (last.pt written, no done.json) continues from its
    checkpoint and ends with the numbers of an uninterrupted run."""
    from tradelab.experiments.trading.grid import train_and_evaluate

    spec = _spec()
    kw = {"config": spec.config, "data": spec.data, "lam": 0.3, "seed": 0}
    full = train_and_evaluate(tmp_path / "full", epochs=2, **kw)
    part = train_and_evaluate(tmp_path / "cut", epochs=1, **kw)  # "killed" after epoch 1
    assert part["epochs"] == 1
    resumed = train_and_evaluate(tmp_path / "cut", epochs=2, **kw)
    assert resumed["epochs"] == 2
    assert resumed["test_pnl"] == full["test_pnl"] and resumed["train"] == full["train"]


@pytest.mark.slow
@pytest.mark.timeout(900)  # a loaded machine starts a Ray worker in minutes, not seconds
def test_experiment_on_local_ray(tmp_path):
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    try:
        table = run_experiment(_spec(seeds=(0,), lambdas=(0.3,)), tmp_path / "ray",
                               engine="ray")
    finally:
        ray.shutdown()
    local = run_experiment(_spec(seeds=(0,), lambdas=(0.3,)), tmp_path / "local", workers=1)
    got, want = table["methods"][0], local["methods"][0]
    assert got["seeds"] == [0]
    assert np.isfinite(got["test_pnl"]["mean"])
    assert got["test_pnl"] == want["test_pnl"]  # same seed, same numbers on either engine


def test_the_synthetic_market_is_generated_once_per_process_and_handed_out_as_copies(
        monkeypatch):
    import data_pipeline.synthetic as synthetic
    from tradelab.experiments.trading import data as trading_data

    calls = []
    real = synthetic.synthetic_shifted_panels
    expected = synthetic.synthetic_panel("tiny", 3)

    def counted(*args, **kwargs):
        calls.append(args[1:3])
        return real(*args, **kwargs)

    monkeypatch.setattr(synthetic, "synthetic_shifted_panels", counted)
    trading_data._synthetic_market.cache_clear()
    spec = {"kind": "synthetic", "preset": "tiny", "seed": 3}
    first = trading_data.experiment_panel(spec)
    stats = trading_data.data_stats(spec)
    again = trading_data.experiment_panel(spec)
    assert len(calls) == 1
    assert first.fingerprint() == again.fingerprint() == expected.fingerprint()
    assert stats.to_dict() == real(synthetic.preset_config("tiny"), 3, [0]).stats.to_dict()
    first.features[...] = 0.0  # a caller's change stays in its copy
    assert trading_data.experiment_panel(spec).fingerprint() == expected.fingerprint()
    trading_data.experiment_panel(spec, 5)  # another shift is another market
    assert len(calls) == 2
    trading_data._synthetic_market.cache_clear()
