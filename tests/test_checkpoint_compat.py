"""Checkpoints of the previous version (format tradelab-ppo-train-v1, tests/data/
checkpoint_v1): they load for inference with the same outputs on every backend, backtest
from the CLI, and refuse to resume with an error that names the format. They predate the
digest and the record of what they trained on: they load with a warning that says they
cannot be checked."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from data_pipeline.errors import ConfigError
from strategies import backend as backends
from strategies.agent import RecurrentAgent
from tests._train import write_small_toml

V1 = Path(__file__).parent / "data" / "checkpoint_v1"


@pytest.mark.parametrize("backend", ["reference", "native"])
def test_v1_checkpoint_loads_with_the_same_outputs(backend):
    if backend == "native" and backends.native() is None:
        pytest.skip("no compiled kernels here")
    agent = RecurrentAgent.load(V1 / "last.pt", backend=backend)
    want = np.load(V1 / "logits.npz")
    h = torch.zeros(want["x"].shape[1], agent.actor.hidden_size)
    with torch.no_grad():
        logits, _ = agent.actor.forward_sequence(
            torch.from_numpy(want["x"]), torch.from_numpy(want["pos"]), (h, h.clone()),
            torch.from_numpy(want["starts"]))
    np.testing.assert_allclose(logits.numpy(), want["logits"], rtol=1e-5, atol=1e-6)


def test_v1_run_refuses_to_resume_naming_the_format(tmp_path):
    from data_pipeline.synthetic import synthetic_panel
    from tradelab.config import load_train_config
    from tradelab.training import TrainingRun

    run = tmp_path / "run"
    shutil.copytree(V1, run)
    cfg = load_train_config(_small_config(tmp_path))
    with pytest.raises(ConfigError, match="tradelab-ppo-train-v1"):
        TrainingRun(run, cfg, synthetic_panel("tiny", seed=0), resume=True)


def test_v1_checkpoint_backtests_from_the_cli(cli, tmp_path, monkeypatch):
    from data_pipeline.panel import panel_path
    from data_pipeline.synthetic import synthetic_panel
    from strategies import checkpoint

    monkeypatch.setattr(checkpoint, "_warned_undigested", set())  # warned once per process

    synthetic_panel("tiny", seed=0).save(panel_path(tmp_path / "features", "1h", 0))
    res = cli("backtest", "--strategy", V1 / "last.pt", "--features", tmp_path / "features",
              "--out", tmp_path / "bt")
    assert res.exit_code == 0, res.stdout + res.stderr
    assert (tmp_path / "bt").is_dir()
    err = " ".join(res.stderr.split())
    assert "carries no digest" in err and "loads unchecked" in err
    assert "records nothing about the data it trained on" in err


def _small_config(tmp_path: Path) -> Path:
    return write_small_toml(tmp_path / "small.toml", minibatch_envs=2, epochs=2)
