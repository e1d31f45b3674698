"""Runs compare in TensorBoard: scalar tags grouped train/, rollout/, eval/, and the HPARAMS
tab's hyperparameters (lambda, seed, the config's values) with the final train and test
PnL, read back with TensorBoard's own event reader."""

from __future__ import annotations

import json
from dataclasses import asdict

import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from tensorboard.plugins.hparams import plugin_data_pb2

from data_pipeline.synthetic import synthetic_panel
from tests._train import write_small_toml
from tradelab.config import load_train_config
from tradelab.tensorboard import hparams_of, tag


def _config(tmp_path, eval_every: int):
    return load_train_config(write_small_toml(
        tmp_path / "small.toml", n_envs=8, epochs=3, lam=0.3, seed=4, checkpoint_every=3,
        eval_every=eval_every))


def _read(tb_dir):
    # Each events file on its own: a folder's directory watcher reads the files in name
    # order and never goes back, so a second writer's file whose name sorts first (two
    # files created in the same second) would be skipped.
    scalars: dict[str, list[float]] = {}
    content: dict[str, bytes] = {}
    for path in sorted(tb_dir.glob("events.out.tfevents.*")):
        ea = EventAccumulator(str(path), size_guidance={"scalars": 0, "tensors": 0})
        ea.Reload()
        for t in ea.Tags()["scalars"]:
            scalars.setdefault(t, []).extend(e.value for e in ea.Scalars(t))
        try:
            content.update(ea.PluginTagToContent("hparams"))
        except KeyError:  # this file holds no hparams
            pass
    start = plugin_data_pb2.HParamsPluginData.FromString(
        content["_hparams_/session_start_info"]).session_start_info
    exp = plugin_data_pb2.HParamsPluginData.FromString(
        content["_hparams_/experiment"]).experiment
    hparams = {}
    for k, v in start.hparams.items():
        kind = v.WhichOneof("kind")
        hparams[k] = getattr(v, kind)
    return scalars, hparams, [m.name.tag for m in exp.metric_infos]


def test_tags_are_grouped_and_hparams_carry_the_final_pnl(tmp_path):
    from tradelab.training import TrainingRun

    cfg = _config(tmp_path, eval_every=3)
    panel = synthetic_panel("tiny", seed=0)
    out = tmp_path / "run"
    result = TrainingRun(out, cfg, panel).run()
    scalars, hparams, metric_tags = _read(out / "tb")
    groups = {t.split("/")[0] for t in scalars}
    assert groups == {"train", "rollout", "eval", "hparams"}
    for t in ("train/policy_loss", "train/value_loss", "train/contractive", "train/entropy",
              "train/lr", "rollout/rollout_reward", "rollout/rollout_pnl",
              "eval/train_pnl", "eval/test_pnl"):
        assert t in scalars, t
    assert len(scalars["train/policy_loss"]) == 3 and len(scalars["eval/test_pnl"]) == 1
    # The HPARAMS tab: lambda, seed and the config's values; the final PnL as metrics.
    assert hparams["lambda"] == pytest.approx(0.3) and hparams["seed"] == 4
    assert hparams["ppo.lr"] == pytest.approx(1e-3) and hparams["ppo.n_envs"] == 8
    assert hparams["ppo.optimizer"] == "radam" and hparams["env.episode_length"] == 32
    assert hparams["network.lstm_hidden"] == 32 and "ppo.lam" not in hparams
    assert sorted(metric_tags) == ["hparams/test_pnl", "hparams/train_pnl"]
    final = result.last_metrics
    assert scalars["hparams/test_pnl"] == [pytest.approx(final["test_pnl"], rel=1e-6)]
    assert scalars["hparams/train_pnl"] == [pytest.approx(final["train_pnl"], rel=1e-6)]
    assert scalars["eval/test_pnl"] == scalars["hparams/test_pnl"]


def test_experiment_runs_write_the_backtests_pnl_as_hparam_metrics(tmp_path):
    from tradelab.experiments.trading.data import DataSpec
    from tradelab.experiments.trading.grid import train_and_evaluate

    cfg = _config(tmp_path, eval_every=0)          # no evaluation during training
    out = tmp_path / "lambda0.3_seed4"
    summary = train_and_evaluate(out, cfg.to_dict(), asdict(DataSpec(kind="synthetic",
                                                                     preset="tiny")),
                                 0.3, 4, epochs=2)
    scalars, hparams, _ = _read(out / "tb")
    assert not any(t.startswith("eval/") for t in scalars)   # nothing evaluated in training
    assert scalars["hparams/test_pnl"] == [pytest.approx(summary["test_pnl"], rel=1e-6)]
    assert scalars["hparams/train_pnl"] == [pytest.approx(summary["train_pnl"], rel=1e-6)]
    assert hparams["lambda"] == pytest.approx(0.3) and hparams["ppo.epochs"] == 2
    assert json.loads((out / "config.json").read_text())["ppo"]["epochs"] == 2


def test_tag_and_hparams_helpers():
    assert tag("policy_loss") == "train/policy_loss"
    assert tag("test_pnl") == "eval/test_pnl" and tag("episodes") == "rollout/episodes"
    assert tag("something_new") == "train/something_new"
    hp = hparams_of({"ppo": {"lam": 0.0, "seed": 2, "lr": 1e-4, "backend": "auto"},
                     "network": {"obs_dim": None, "lstm_hidden": 16},
                     "env": {"commission": 2e-5}, "run": {"eval_every": 5}})
    assert hp == {"lambda": 0.0, "seed": 2, "ppo.lr": 1e-4, "ppo.backend": "auto",
                  "network.lstm_hidden": 16, "env.commission": 2e-5}
