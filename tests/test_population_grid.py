"""Grids trained as populations (tradelab.runner.Batching, tradelab.population_training,
tradelab.population_policies): the same run folders and numbers as one process per run
(--no-population), resume after SIGKILL to the weights of an uninterrupted population,
finished members skipped, walk-forward folds grouped apart, the members' batched
positions equal to each member's alone, and the CLI's --no-population / --device."""

from __future__ import annotations

import csv
import json
import math
import os
import re
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch

from tests._cli import one_red_line
from tests._train import tiny_config
from tradelab.experiments.trading.data import DataSpec
from tradelab.experiments.trading.grid import ExperimentSpec, run_experiment
from tradelab.runner import Batching, Job, Population, plan, run_grid

ROOT = Path(__file__).resolve().parent.parent
# Wall-clock columns of metrics.csv: the only ones that differ between two equal runs.
TIMINGS = {"rollout_seconds", "update_seconds"}


def _config(**run) -> dict:
    cfg = tiny_config()
    cfg["run"].update({"eval_every": 1, **run})  # the periodic evaluation runs too
    return cfg


def _spec(config: dict | None = None, seeds=(1,), lambdas=(0.0, 0.3), epochs=2):
    return ExperimentSpec(config=config or _config(), lambdas=list(lambdas),
                          seeds=list(seeds), epochs=epochs,
                          data=DataSpec(kind="synthetic", preset="tiny").to_dict())


def _rows(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _assert_rows_equal(mine: list[dict], theirs: list[dict]) -> None:
    assert len(mine) == len(theirs) and mine
    for a, b in zip(mine, theirs, strict=True):
        assert a.keys() == b.keys()
        for key in a.keys() - TIMINGS:
            try:
                x, y = float(a[key]), float(b[key])
            except ValueError:  # the reading columns: words
                assert a[key] == b[key], key
                continue
            if math.isnan(x) or math.isnan(y):
                assert math.isnan(x) and math.isnan(y), key
            else:
                assert x == pytest.approx(y, rel=1e-4, abs=1e-6), key


def _files(run: Path) -> set[str]:
    """The files of a run folder, TensorBoard's event files by folder (their names hold
    the time and the host)."""
    return {re.sub(r"events\.out\.tfevents\..*", "events", str(p.relative_to(run)))
            for p in run.rglob("*") if p.is_file()}


def _weights(path: Path) -> dict[str, torch.Tensor]:
    trainer = torch.load(path, weights_only=True)["trainer"]
    return {f"{net}.{k}": v for net in ("actor", "critic") for k, v in trainer[net].items()}


def _check_same_run(a: Path, b: Path, size: int) -> None:
    """Run folder ``a`` (a member of a population of ``size``) holds what run folder ``b``
    (the same run alone) holds, with the same numbers."""
    assert _files(a) == _files(b)
    assert {"config.json", "provenance.json", "metrics.csv", "last.pt", "final.pt",
            "done.json", "eval/train/metrics.json", "eval/test/metrics.json"} <= _files(a)
    _assert_rows_equal(_rows(a / "metrics.csv"), _rows(b / "metrics.csv"))
    mine = json.loads((a / "done.json").read_text())["result"]
    theirs = json.loads((b / "done.json").read_text())["result"]
    for split in ("train", "test"):
        assert mine[f"{split}_pnl"] == pytest.approx(theirs[f"{split}_pnl"], abs=1e-9)
        for key, value in theirs[split].items():  # None: a metric without trades
            assert mine[split][key] == (value if value is None else
                                        pytest.approx(value, rel=1e-6, abs=1e-9)), key
    # the last epoch's evaluation is the final backtest's, in both
    assert float(_rows(a / "metrics.csv")[-1]["test_pnl"]) == pytest.approx(
        mine["test_pnl"], abs=1e-6)
    # the records: the same config; the population as the path that ran
    ca, cb = (json.loads((d / "config.json").read_text()) for d in (a, b))
    record = ca["backend"].pop("population")
    assert ca == cb
    assert record["size"] == size == len(record["members"])
    assert record["members"][record["member"]]["run"] == a.name
    assert record["label"].startswith("population: ")
    prov = json.loads((a / "provenance.json").read_text())
    assert prov["backend"]["population"] == record
    assert "population" not in json.loads((b / "provenance.json").read_text())["backend"]
    # each member's checkpoint is a run alone's: the weights agree to float32 rounding
    wa, wb = _weights(a / "final.pt"), _weights(b / "final.pt")
    assert max(float((wa[k] - wb[k]).abs().max()) for k in wa) < 2e-6


def test_population_members_leave_the_folders_and_numbers_of_runs_alone(tmp_path):
    from tradelab.experiments.trading.grid import train_and_evaluate, train_population

    # a baseline and a contractive member of two seeds (two initialisations, two policies)
    jobs = [_spec(seeds=(0,), lambdas=(0.0,), epochs=1).jobs()[0],
            _spec(seeds=(1,), lambdas=(0.3,), epochs=1).jobs()[0]]
    results = train_population([tmp_path / "pop" / j.name for j in jobs],
                               [j.kwargs for j in jobs])
    for job, result in zip(jobs, results, strict=True):
        alone = train_and_evaluate(tmp_path / "alone" / job.name, **job.kwargs)
        assert result.keys() == alone.keys()
        assert result["test_pnl"] == pytest.approx(alone["test_pnl"], abs=1e-9)
        (tmp_path / "pop" / job.name / "done.json").write_text(json.dumps({"result": result}))
        (tmp_path / "alone" / job.name / "done.json").write_text(json.dumps({"result": alone}))
        _check_same_run(tmp_path / "pop" / job.name, tmp_path / "alone" / job.name, 2)
    assert results[0]["train"] != results[1]["train"]


@pytest.mark.slow
def test_a_population_grid_gives_the_table_of_runs_alone(tmp_path):
    spec = _spec()
    pop = run_experiment(spec, tmp_path / "pop", workers=1)
    alone = run_experiment(spec, tmp_path / "alone", workers=1, population=False)
    for name in ("lambda0_seed1", "lambda0.3_seed1"):
        _check_same_run(tmp_path / "pop" / "runs" / name, tmp_path / "alone" / "runs" / name,
                        2)
    for m, n in zip(pop["methods"], alone["methods"], strict=True):
        assert m["seeds"] == n["seeds"]
        for key in ("train_pnl", "test_pnl"):
            assert m[key]["mean"] == pytest.approx(n[key]["mean"], abs=1e-9)


def test_the_runner_plans_populations_split_evenly_over_the_workers(tmp_path, monkeypatch):
    log = tmp_path / "calls.log"
    monkeypatch.setenv("GRID_LOG", str(log))
    batching = Batching(key="grid_jobs:parity", target="grid_jobs:square_population",
                        options={"tag": "t"})
    jobs = [Job(f"x{i}", "grid_jobs:square", {"x": i}) for i in range(10)]
    units = plan(jobs, tmp_path, batching, workers=2)
    assert [[j.kwargs["x"] for j in u.jobs] for u in units if isinstance(u, Population)] == [
        [0, 2, 4, 6, 8], [1, 3, 5, 7, 9]]             # 10 runs, 2 workers: at most 5 each
    one_key = [Job(f"y{i}", "grid_jobs:square", {"x": 2 * i}) for i in range(10)]
    assert [len(u.jobs) for u in plan(one_key, tmp_path, batching, 2)] == [5, 5]
    assert [len(u.jobs) for u in plan(one_key, tmp_path, batching, 3)] == [4, 3, 3]
    capped = Batching(batching.key, batching.target, max_size=3)
    assert [len(u.jobs) for u in plan(one_key, tmp_path, capped, 1)] == [3, 3, 2, 2]
    alone = Job("neg", "grid_jobs:square", {"x": -3})
    assert plan([alone], tmp_path, batching, 2) == [alone]
    # run: each population in one call, every member marked done; finished ones skipped
    (tmp_path / "grid" / "x4").mkdir(parents=True)
    (tmp_path / "grid" / "x4" / "done.json").write_text(json.dumps(
        {"job": "x4", "result": {"square": 16}}))
    seen = []
    results = run_grid([*jobs[:6], alone], tmp_path / "grid", workers=1, batching=batching,
                       on_done=lambda job, result: seen.append(job.name))
    calls = [json.loads(line) for line in log.read_text().splitlines()]
    assert [c.get("population", c.get("x")) for c in calls] == [[0, 2], [1, 3, 5], -3]
    assert sorted(seen) == ["neg", "x0", "x1", "x2", "x3", "x5"]
    assert {k: v["result"]["square"] for k, v in results.items()} == {
        "x0": 0, "x1": 1, "x2": 4, "x3": 9, "x4": 16, "x5": 25, "neg": 9}
    assert results["x1"]["result"]["members"] == 3


def test_runs_at_different_epochs_train_in_different_populations(tmp_path):
    from tradelab.experiments.trading.grid import population_batching

    spec = _spec(seeds=(0, 1, 2), lambdas=(0.3,), epochs=1)
    batching = population_batching()
    assert batching is not None
    runs = tmp_path / "runs"
    run_grid(spec.jobs()[:1], runs, workers=1, batching=batching)  # seed 0: 1 epoch done
    (runs / "lambda0.3_seed0" / "done.json").unlink()      # as if killed before its eval
    longer = _spec(seeds=(0, 1, 2), lambdas=(0.3,), epochs=2)
    units = plan(longer.jobs(), runs, batching, workers=1)
    assert [[j.name for j in u.jobs] for u in units] == [
        ["lambda0.3_seed0"], ["lambda0.3_seed1", "lambda0.3_seed2"]]
    # envs carried across epochs: the member checkpoint lacks the env state, so alone
    carried = _config()
    carried["ppo"]["reset_each_epoch"] = False
    (job,) = _spec(carried, seeds=(0,), lambdas=(0.0,)).jobs()
    assert plan([job], tmp_path / "other", batching, workers=1) == [job]


def test_finished_members_are_skipped_and_a_population_of_one_gives_the_same(tmp_path):
    spec = _spec(epochs=1)
    root = tmp_path / "exp"
    run_experiment(spec, root, workers=1)
    keep, again = root / "runs" / "lambda0_seed1", root / "runs" / "lambda0.3_seed1"
    before = {p: p.stat().st_mtime_ns for p in (keep / "done.json", keep / "final.pt")}
    first = json.loads((again / "done.json").read_text())["result"]
    weights = _weights(again / "final.pt")
    rows = _rows(again / "metrics.csv")
    import shutil

    shutil.rmtree(again)
    ran = []
    run_experiment(spec, root, workers=1, on_done=lambda job, result: ran.append(job.name))
    assert ran == ["lambda0.3_seed1"]
    assert {p: p.stat().st_mtime_ns for p in before} == before
    second = json.loads((again / "done.json").read_text())["result"]
    assert second["test_pnl"] == pytest.approx(first["test_pnl"], abs=1e-12)
    now = _weights(again / "final.pt")
    assert max(float((now[k] - weights[k]).abs().max()) for k in now) < 1e-6
    _assert_rows_equal(_rows(again / "metrics.csv"), rows)
    config = json.loads((again / "config.json").read_text())
    assert config["backend"]["population"]["size"] == 1


_KILLED = """
import os, signal, sys, json
import torch
torch.set_num_threads(1)
from data_pipeline.synthetic import synthetic_panel
from tradelab.config import TrainConfig
from tradelab.population_training import PopulationRun

out, kill_at, resume = sys.argv[1], int(sys.argv[2]), sys.argv[3] == "resume"
cfg = TrainConfig.from_dict(json.loads(sys.argv[4]))
cfgs = [cfg.replace(seed=s, lam=lam) for s, lam in ((0, 0.0), (1, 0.3), (2, 0.3))]
dirs = [f"{out}/m{p}" for p in range(3)]
run = PopulationRun(dirs, cfgs, synthetic_panel("tiny", seed=0), resume=resume)

def on_epoch(rows):
    if rows[0]["epoch"] == kill_at:
        os.kill(os.getpid(), signal.SIGKILL)   # kill -9: no cleanup, no final checkpoint

run.run(on_epoch=on_epoch)
"""


def _population_process(out: Path, cfg: dict, kill_at: int, resume: bool
                        ) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", textwrap.dedent(_KILLED), str(out),
                           str(kill_at), "resume" if resume else "fresh", json.dumps(cfg)],
                          capture_output=True, text=True, timeout=300,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})


@pytest.mark.slow
def test_a_population_killed_with_sigkill_resumes_to_the_uninterrupted_weights(tmp_path):
    cfg = _config(checkpoint_every=2, eval_every=2)
    cfg["ppo"]["epochs"] = 4
    whole = _population_process(tmp_path / "whole", cfg, kill_at=0, resume=False)
    assert whole.returncode == 0, whole.stderr
    # killed after epoch 3: last.pt holds epoch 2, metrics.csv and tb/ already epoch 3
    cut = _population_process(tmp_path / "cut", cfg, kill_at=3, resume=False)
    assert cut.returncode == -signal.SIGKILL, cut.stderr
    for p in range(3):
        m = tmp_path / "cut" / f"m{p}"
        assert not (m / "final.pt").exists()
        assert torch.load(m / "last.pt", weights_only=True)["epoch"] == 2
        assert len(_rows(m / "metrics.csv")) == 3
    resumed = _population_process(tmp_path / "cut", cfg, kill_at=0, resume=True)
    assert resumed.returncode == 0, resumed.stderr
    for p in range(3):
        a, b = tmp_path / "cut" / f"m{p}", tmp_path / "whole" / f"m{p}"
        wa, wb = _weights(a / "final.pt"), _weights(b / "final.pt")
        for key in wa:
            assert torch.equal(wa[key], wb[key]), key    # exactly: the same computation
        _assert_rows_equal(_rows(a / "metrics.csv"), _rows(b / "metrics.csv"))
        prov = json.loads((a / "provenance.json").read_text())
        assert [r["epoch"] for r in prov["resumed"]] == [2]
        assert prov["resumed"][0]["backend"]["population"]["size"] == 3


def test_the_members_batched_positions_are_each_members_alone():
    from data_pipeline.synthetic import synthetic_panel
    from strategies.agent import RecurrentAgent
    from strategies.networks import NetConfig, RecurrentNet
    from strategies.rollout import ObsAdapter
    from tradelab.envs.trading import EnvConfig
    from tradelab.policies import agent_positions
    from tradelab.population_policies import members_positions

    panel = synthetic_panel("tiny", seed=0)
    net = NetConfig.trading().for_inputs(panel.features.shape[2], 3)
    nets = []
    for seed in range(3):
        torch.manual_seed(seed)
        nets.append(RecurrentNet(net, 3))
    adapter, part = ObsAdapter.trading(), panel.split("test")
    for env in (EnvConfig(), EnvConfig(hold_keeps_position=True)):  # positions fed back
        together = members_positions(nets, adapter, part, env)
        for p, actor in enumerate(nets):
            alone = agent_positions(RecurrentAgent(actor, None, adapter), part, env)
            np.testing.assert_array_equal(together[p], alone)
            assert together[p].dtype == alone.dtype
        assert len({t.tobytes() for t in together}) > 1  # the members differ


@pytest.mark.slow
def test_a_walkforward_trains_each_folds_runs_as_populations(tmp_path):
    from dataclasses import asdict

    from backtests.walkforward import FoldSpec
    from tradelab.experiments.trading.walkforward import WalkForwardSpec, run_walkforward

    spec = WalkForwardSpec(config=tiny_config(), folds=asdict(FoldSpec("20D", "10D", "10D",
                                                                       folds=2)),
                           lambdas=[0.0, 0.3], seeds=[1], epochs=2,
                           data={"kind": "synthetic", "preset": "tiny", "seed": 0,
                                 "signal": None}, min_train_bars=100)
    pop = run_walkforward(spec, tmp_path / "pop", workers=1)
    alone = run_walkforward(spec, tmp_path / "alone", workers=1, population=False)
    for fold in ("fold00", "fold01"):
        for lam in ("0", "0.3"):
            name = f"{fold}_lambda{lam}_seed1"
            a, b = tmp_path / "pop" / "runs" / name, tmp_path / "alone" / "runs" / name
            assert _files(a) == _files(b)
            _assert_rows_equal(_rows(a / "metrics.csv"), _rows(b / "metrics.csv"))
            record = json.loads((a / "config.json").read_text())["backend"]["population"]
            # one population per fold: the folds' panels differ
            assert [m["run"] for m in record["members"]] == [f"{fold}_lambda0_seed1",
                                                             f"{fold}_lambda0.3_seed1"]
    for m, n in zip(pop["methods"], alone["methods"], strict=True):
        assert m["stitched"]["test_pnl"]["mean"] == pytest.approx(
            n["stitched"]["test_pnl"]["mean"], abs=1e-9)
        for f, g in zip(m["folds"], n["folds"], strict=True):
            assert f["test_pnl"]["mean"] == pytest.approx(g["test_pnl"]["mean"], abs=1e-9)


def test_population_training_unavailable_is_one_warning_and_runs_alone(monkeypatch, caplog):
    import strategies.population
    from tradelab.experiments.trading.grid import population_batching

    monkeypatch.setattr(strategies.population, "unavailable_reason",
                        lambda net_class=None: "strategies/networks.py was edited")
    with caplog.at_level("WARNING"):
        assert population_batching() is None
    (record,) = [r for r in caplog.records if r.levelname == "WARNING"]
    assert "strategies/networks.py was edited" in record.getMessage()
    assert "one process per run" in record.getMessage()
    assert population_batching(population=False) is None


def test_the_grid_commands_offer_no_population_and_device(cli):
    for command in ("experiment", "walkforward"):
        res = cli(command, "--help")
        assert res.exit_code == 0
        text = re.sub(r"\s+", " ", res.stdout)
        assert "--no-population" in text and "--device" in text, command


@pytest.mark.parametrize("command", [["experiment"], ["walkforward", "--synthetic", "tiny"]])
def test_device_cuda_without_a_gpu_or_without_populations_is_one_clear_line(cli, tmp_path,
                                                                           command):
    out = tmp_path / "out"
    res = cli(*command, "--device", "cuda", "--no-population", "--out", out)
    assert res.exit_code == 2
    assert "--no-population" in one_red_line(res) and "--device cuda" in res.stderr
    if torch.cuda.is_available():
        pytest.skip("this machine has a CUDA GPU")
    res = cli(*command, "--device", "cuda", "--out", out)
    assert res.exit_code == 2
    line = one_red_line(res)
    assert "--device cuda" in line and "no CUDA GPU" in line and "--device cpu" in line
    assert not out.exists()


def test_a_diverging_population_stops_naming_the_member_and_the_checkpoints(tmp_path):
    from data_pipeline.synthetic import synthetic_panel
    from tradelab.config import TrainConfig
    from tradelab.population_training import PopulationRun
    from tradelab.training import TrainingDivergedError

    cfg = TrainConfig.from_dict(tiny_config())
    bad = cfg.replace(c1=1e308)  # a value-loss weight that overflows the first update
    dirs = [tmp_path / "a", tmp_path / "b"]
    run = PopulationRun(dirs, [bad.replace(seed=0, lam=0.0), bad.replace(seed=1, lam=0.3)],
                        synthetic_panel("tiny", seed=0))
    with pytest.raises(TrainingDivergedError) as err:
        run.run()
    text = str(err.value)
    assert "training stopped: population member 0 (seed 0, lam 0)" in text
    assert "non-finite loss at epoch 1" in text and text.endswith("No checkpoint was written "
                                                                  "yet")
    assert not any((d / "last.pt").exists() for d in dirs)
    with pytest.raises(Exception, match="differs from .* in more than ppo.seed, ppo.lam and"):
        PopulationRun([tmp_path / "c", tmp_path / "d"], [cfg, cfg.replace(lr=1e-2)],
                      synthetic_panel("tiny", seed=0))
