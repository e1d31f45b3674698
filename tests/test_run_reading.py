"""Per-run result files state the return reading and the unit of their PnL figures (issue
20, item 3): a run's ``done.json`` summary has ``return_reading`` and ``pnl_unit``, the
trainer's ``metrics.csv`` has them as its last two columns on every row (a resumed run of
an older file gets them on its old rows too), and the dashboards' readers give files from
before them the reading they were written with (``[env] returns`` of the run's config,
simple where that predates the key)."""

from __future__ import annotations

import csv
import json
from dataclasses import asdict
from pathlib import Path

import pytest

from backtests.costs import PNL_UNITS, CostModel
from dashboards.result_files import finished_runs, training_rows
from tradelab.experiments.trading.data import DataSpec
from tradelab.experiments.trading.grid import JOB_TARGET, run_name
from tradelab.runner import Job, execute

DATA = asdict(DataSpec(kind="synthetic", preset="tiny"))


def tiny_config(returns: str) -> dict:
    """A TrainConfig dict of a run of ~1 s on one core, on ``returns``."""
    from strategies.config import PPOConfig
    from tradelab.config import EnvSettings, RunSettings, TrainConfig

    return TrainConfig(ppo=PPOConfig(n_envs=4, rollout_len=16, epochs=2, ppo_passes=1,
                                     minibatch_envs=4, lr=1e-3, backend="reference"),
                       env=EnvSettings(episode_length=16, returns=returns),
                       run=RunSettings(checkpoint_every=1, eval_every=0)).to_dict()


def csv_rows(path: Path) -> tuple[list[str], list[dict]]:
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        rows = list(reader)
        return list(reader.fieldnames or []), rows


@pytest.mark.parametrize("returns", ["log", "simple"])
def test_done_json_and_metrics_csv_state_the_reading(tmp_path, returns):
    job = Job(run_name(0.3, 0), JOB_TARGET,
              {"config": tiny_config(returns), "data": DATA, "lam": 0.3, "seed": 0})
    execute(job, str(tmp_path / "runs"))
    run = tmp_path / "runs" / job.name
    unit = CostModel(returns=returns).pnl_unit
    assert unit == PNL_UNITS[returns] and returns in unit

    done = json.loads((run / "done.json").read_text())["result"]
    assert done["return_reading"] == done["returns"] == returns
    assert done["pnl_unit"] == unit

    fields, rows = csv_rows(run / "metrics.csv")
    assert fields[-2:] == ["return_reading", "pnl_unit"]
    assert len(rows) == 2
    assert all(r["return_reading"] == returns and r["pnl_unit"] == unit for r in rows)
    float(rows[-1]["rollout_pnl"])  # the numeric columns stay numbers

    # the readers hand them on as written
    (got,) = finished_runs(tmp_path)
    assert got.summary["return_reading"] == returns and got.summary["pnl_unit"] == unit
    assert [r["pnl_unit"] for r in training_rows(run)] == [unit, unit]


def test_resuming_a_run_of_an_older_metrics_file_adds_the_reading_to_its_rows(tmp_path):
    from tradelab.config import TrainConfig
    from tradelab.experiments.trading.data import load_panel
    from tradelab.training import TrainingRun

    cfg = TrainConfig.from_dict(tiny_config("log"))
    panel = load_panel(DATA)
    out = tmp_path / "run"
    TrainingRun(out, cfg, panel).run(1, hparams=False)
    # the file as an older version wrote it: no reading columns
    fields, rows = csv_rows(out / "metrics.csv")
    old = [f for f in fields if f not in ("return_reading", "pnl_unit")]
    with open(out / "metrics.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=old, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    TrainingRun(out, cfg, panel, resume=True).run(2, hparams=False)
    fields, rows = csv_rows(out / "metrics.csv")
    assert fields == old + ["return_reading", "pnl_unit"]
    assert [r["epoch"] for r in rows] == ["1", "2"]
    assert all(r["return_reading"] == "log" and r["pnl_unit"] == PNL_UNITS["log"]
               for r in rows)
    float(rows[1]["loss"])  # the appended row sits under the right header


def test_readers_give_old_files_the_reading_they_were_written_with(tmp_path):
    run = tmp_path / "runs" / "lambda0_seed0"
    run.mkdir(parents=True)
    (run / "metrics.csv").write_text("epoch,rollout_pnl\n1,0.5\n")
    (run / "config.json").write_text(json.dumps({"env": {"commission": 2e-5}}))
    (row,) = training_rows(run)
    assert row["rollout_pnl"] == "0.5"
    assert row["return_reading"] == "simple" and row["pnl_unit"] == PNL_UNITS["simple"]
    (run / "config.json").write_text(json.dumps({"env": {"returns": "log"}}))
    assert training_rows(run)[0]["pnl_unit"] == PNL_UNITS["log"]

    summary = {"lam": 0.0, "seed": 0, "epochs": 1, "train_pnl": 1.0, "test_pnl": 0.5}
    (run / "done.json").write_text(json.dumps({"job": run.name, "result": summary}))
    (got,) = finished_runs(tmp_path)
    assert got.summary["return_reading"] == "simple"
    assert got.summary["pnl_unit"] == PNL_UNITS["simple"]
    (run / "done.json").write_text(json.dumps(
        {"job": run.name, "result": {**summary, "returns": "log"}}))
    (got,) = finished_runs(tmp_path)
    assert got.summary["return_reading"] == "log"
    assert got.summary["pnl_unit"] == PNL_UNITS["log"]
