"""Checkpoints of older formats.

tradelab-ppo-train-v1 (tests/data/checkpoint_v1): loads for inference with the same outputs
on every backend, backtests from the CLI, and refuses to resume with an error that names
the format. It predates the digest and the record of what it trained on: it loads with a
warning that says it cannot be checked.

One file of each format written until the one format (tests/data/checkpoint_formats:
train-v2, model-v2, agent-v1) loads through the one converter with the same outputs, its
digest checked, its env settings kept; every writer now writes the one format."""

from __future__ import annotations

import json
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


# ------------------------------------------------ one format; each older one, one converter
FORMATS = Path(__file__).parent / "data" / "checkpoint_formats"
OLD = {"train_v2.pt": "tradelab-ppo-train-v2", "model_v2.pt": "tradelab-ppo-model-v2",
       "agent_v1.pt": "tradelab-ppo-agent-v1"}


def _logits(agent, want) -> np.ndarray:
    h = torch.zeros(want["x"].shape[1], agent.actor.hidden_size)
    with torch.no_grad():
        logits, _ = agent.actor.forward_sequence(
            torch.from_numpy(want["x"]), torch.from_numpy(want["pos"]), (h, h.clone()),
            torch.from_numpy(want["starts"]))
    return logits.numpy()


@pytest.mark.parametrize("name", sorted(OLD))
def test_each_older_format_loads_through_the_one_converter(name):
    from strategies.checkpoint import (
        FORMAT,
        load_checkpoint,
        payload_digest,
        resumable,
        upgrade_payload,
    )

    raw = torch.load(FORMATS / name, weights_only=True)
    assert raw["format"] == OLD[name] and "digest" in raw
    payload = load_checkpoint(FORMATS / name)
    # load_checkpoint = the digest check, then the converter
    assert payload_digest(payload) == payload_digest(upgrade_payload(raw))
    assert payload["format"] == FORMAT and payload["source_format"] == OLD[name]
    assert set(payload["trainer"]) >= {"actor", "critic"} and payload["epoch"] == 1 - (
        name == "agent_v1.pt")
    assert "ppo" in json.loads(payload["config_json"])
    assert resumable(payload) == (name != "agent_v1.pt")
    want = np.load(FORMATS / "logits.npz")
    np.testing.assert_allclose(_logits(RecurrentAgent.load(FORMATS / name, "reference"), want),
                               want["logits"], rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("name", sorted(OLD))
def test_an_older_format_keeps_its_digest_check(tmp_path, name):
    from strategies.checkpoint import CheckpointError, load_checkpoint

    raw = torch.load(FORMATS / name, weights_only=True)
    raw["config_json"] = raw["config_json"].replace('"lam": 0.3', '"lam": 0.4')
    assert '"lam": 0.4' in raw["config_json"]
    torch.save(raw, tmp_path / name)
    with pytest.raises(CheckpointError, match="digest mismatch"):
        load_checkpoint(tmp_path / name)


def test_older_formats_keep_their_env_settings():
    """A run's and an agent's file hold the [env] table (commission 1e-4, gaps flat); the
    v2 RecurrentPPO.save() model held none: its reading comes from trained_on."""
    from backtests.costs import CostModel
    from tradelab.envs.trading import EnvConfig
    from tradelab.policies import load_agent

    saved = EnvConfig(episode_length=16, cost_model=CostModel(commission=1e-4, gaps="flat"))
    assert load_agent(FORMATS / "train_v2.pt")[1] == saved
    assert load_agent(FORMATS / "agent_v1.pt")[1] == saved
    assert load_agent(FORMATS / "model_v2.pt")[1] == EnvConfig(
        cost_model=CostModel(returns="log"))


def test_every_writer_writes_the_one_format(tmp_path):
    from strategies.checkpoint import FORMAT
    from strategies.ppo import RecurrentPPO

    want = np.load(FORMATS / "logits.npz")
    model = RecurrentPPO.load(FORMATS / "model_v2.pt")
    assert model.epoch == 1
    agent = RecurrentAgent.load(FORMATS / "agent_v1.pt", "reference")
    for path in (model.save(tmp_path / "model.pt"), agent.save(tmp_path / "agent.pt")):
        raw = torch.load(path, weights_only=True)
        assert raw["format"] == FORMAT, path
        np.testing.assert_allclose(_logits(RecurrentAgent.load(path, "reference"), want),
                                   want["logits"], rtol=1e-6, atol=1e-7)
    assert RecurrentPPO.load(tmp_path / "model.pt").epoch == 1
    with pytest.raises(ConfigError, match="'tradelab-ppo-agent-v1' file with no training state"):
        RecurrentPPO.load(FORMATS / "agent_v1.pt")


def test_a_v2_run_resumes_and_continues_in_the_one_format(tmp_path):
    """Every run trained so far is tradelab-ppo-train-v2: it resumes (to the same config)
    and its next checkpoints are written in the one format."""
    from data_pipeline.synthetic import synthetic_panel
    from strategies.checkpoint import FORMAT
    from tradelab.config import TrainConfig
    from tradelab.training import TrainingRun

    run = tmp_path / "run"
    run.mkdir()
    shutil.copy(FORMATS / "train_v2.pt", run / "last.pt")
    shutil.copy(FORMATS / "train_v2_config.json", run / "config.json")
    cfg = TrainConfig.from_dict(json.loads((run / "config.json").read_text())).replace(epochs=2)
    training = TrainingRun(run, cfg, synthetic_panel("tiny", seed=0), resume=True)
    assert training.ppo.epoch == 1
    training.run(hparams=False)
    raw = torch.load(run / "final.pt", weights_only=True)
    assert raw["format"] == FORMAT and raw["epoch"] == 2
