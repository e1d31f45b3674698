"""The regularizer family end to end: every kind of strategies.regularizers.KINDS trains
two epochs of recurrent PPO on the tiny market, deterministically, on the reference
backend with the reason recorded, and moves the weights away from the same seed's
baseline; a resumed input-noise run equals the uninterrupted one (its generator is in the
checkpoint); a population of non-paper kinds equals its runs alone; `tradelab train` with
--set ppo.regularizer.* runs and records the regularizer, and a bad custom function is
exit 2 with one line. Each kind's oracle test is in its own file
(tests/test_regularizer_baselines.py and the test_regularizer files beside it)."""

from __future__ import annotations

import hashlib
import importlib
import json
import math
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from data_pipeline.errors import ConfigError
from data_pipeline.synthetic import synthetic_panel
from strategies.config import PPOConfig, RegularizerConfig
from strategies.ppo import RecurrentPPO
from strategies.regularizers import KINDS
from tests._train import write_small_toml
from tradelab.envs.trading import EnvConfig, TradingVectorEnv

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "custom_regularizer.py"
ENV = EnvConfig(episode_length=32, split="train")
# Each kind's table and strength for the runs below (a kind not named: its defaults at 0.1).
# 'contractive' as one of its readings: its default, the paper's, is the compiled path.
SETTINGS: dict[str, tuple[dict, float]] = {
    "contractive": ({"target": "z"}, 0.3),
    "input_noise": ({}, 0.1),                 # noise std 0.1 in feature units
    "weight_decay": ({}, 0.01),
    "spectral_norm": ({}, 1.0),               # sigma(W_ih) <= 1; a fresh LSTM's is ~1.3
    "custom": ({"function": f"{EXAMPLE}:expected_turnover"}, 0.1),
}
NO_PENALTY = ("input_noise", "spectral_norm")  # kinds that act outside J


@pytest.fixture(scope="module")
def panel():
    return synthetic_panel("tiny", seed=0)


def _config(kind: str, seed: int = 0, **changes) -> PPOConfig:
    table, lam = SETTINGS.get(kind, ({}, 0.1))
    return PPOConfig(n_envs=4, minibatch_envs=2, rollout_len=32, ppo_passes=1, epochs=2,
                     lr=1e-3, seed=seed, lam=lam,
                     regularizer=RegularizerConfig(kind=kind, **table), **changes)


def _model(panel, cfg: PPOConfig) -> RecurrentPPO:
    """The kind's trainer; skipped, with the reason, where its module is not in this
    branch yet or the kind is not built."""
    module, _, name = KINDS[cfg.regularizer.kind].partition(":")
    try:
        found = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name != module:
            raise
        pytest.skip(f"kind {cfg.regularizer.kind!r}: {module} is not in this branch")
    if not hasattr(found, name):
        pytest.skip(f"kind {cfg.regularizer.kind!r}: {module} has no {name} in this branch")
    env = TradingVectorEnv(panel, num_envs=cfg.n_envs, config=ENV, seed=cfg.seed)
    try:
        return RecurrentPPO(env, cfg)
    except ConfigError as exc:
        if "not built yet" in str(exc):
            pytest.skip(str(exc))
        raise


def _train(panel, cfg: PPOConfig, epochs: int = 2) -> RecurrentPPO:
    model = _model(panel, cfg)
    for _ in range(epochs):
        model.train_epoch()
    return model


def _weights(model: RecurrentPPO) -> dict[str, torch.Tensor]:
    return {f"{net}.{k}": v.detach().clone()
            for net, m in (("actor", model.actor), ("critic", model.critic))
            for k, v in m.state_dict().items()}


def _same(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.parametrize("kind", list(KINDS))
def test_every_kind_trains_deterministically_on_the_reference(panel, kind):
    cfg = _config(kind)
    first = _train(panel, cfg)
    again = _train(panel, cfg)
    assert _same(_weights(first), _weights(again)), "same seed and config, same weights"
    record = first.backend.record()
    assert record["name"] == "reference"
    assert cfg.regularizer.label in record["reason"] and "Eq. 4" in record["reason"]
    # the kind acted: the same seed at lam = 0 (plain PPO) ends elsewhere
    plain = _train(panel, replace(cfg, lam=0.0))
    actor = [k for k in _weights(first) if k.startswith("actor.")]
    assert any(not torch.equal(_weights(first)[k], _weights(plain)[k]) for k in actor)
    m = first.train_epoch()                        # a third epoch's row, as a run logs it
    assert math.isfinite(m.loss)
    assert math.isnan(m.contractive) == (kind in NO_PENALTY)
    if kind == "spectral_norm":                    # held after every optimizer step
        sigma = torch.linalg.matrix_norm(first.actor.lstm.weight_ih_l0.detach(), ord=2)
        assert float(sigma) <= 1.0 / cfg.lam * (1 + 1e-6)
        assert float(torch.linalg.matrix_norm(plain.actor.lstm.weight_ih_l0.detach(),
                                              ord=2)) > 1.0 / cfg.lam


def test_a_resumed_input_noise_run_equals_the_uninterrupted_one(panel, tmp_path):
    cfg = _config("input_noise")
    full = _train(panel, cfg, epochs=2)
    half = _train(panel, cfg, epochs=1)
    path = half.save(tmp_path / "epoch1.pt")
    env = TradingVectorEnv(panel, num_envs=cfg.n_envs, config=ENV, seed=cfg.seed)
    resumed = RecurrentPPO.load(path, env)
    resumed.train_epoch()
    assert resumed.epoch == full.epoch == 2
    assert _same(_weights(resumed), _weights(full))
    # the noise generator's state is what makes it so: restarted, it draws other noise
    fresh = RecurrentPPO.load(path, TradingVectorEnv(panel, num_envs=cfg.n_envs,
                                                     config=ENV, seed=cfg.seed))
    fresh.regularizer.generator.set_state(_model(panel, cfg).regularizer.generator
                                          .get_state())
    fresh.train_epoch()
    assert not _same(_weights(fresh), _weights(full))


def test_a_population_of_other_kinds_equals_its_runs_alone(panel):
    from strategies.population import PopulationPPO

    configs = [_config("input_noise", seed=0), _config("weight_decay", seed=1),
               _config("spectral_norm", seed=2)]
    env = TradingVectorEnv(panel, num_envs=len(configs) * 4, config=ENV,
                           members=len(configs))
    pop = PopulationPPO(env, configs, update="members", rollout="members")
    for _ in range(2):
        pop.train_epoch()
    for p, cfg in enumerate(configs):
        alone = _train(panel, cfg)
        state = pop.member_state(p)
        for net, model in (("actor", alone.actor), ("critic", alone.critic)):
            mine, theirs = state[net], model.state_dict()
            assert all(torch.equal(mine[k], theirs[k]) for k in theirs), (cfg.regularizer, net)
    with pytest.raises(ConfigError, match="needs update 'members'"):
        PopulationPPO(TradingVectorEnv(panel, num_envs=8, config=ENV, members=2),
                      configs[:2], update="batched")


# --- the CLI --------------------------------------------------------------------------------

@pytest.fixture
def small_config(tmp_path):
    return write_small_toml(tmp_path / "small.toml", epochs=2)


def test_train_cli_with_weight_decay_records_it(cli, tiny_features, small_config, tmp_path):
    out = tmp_path / "wd"
    res = cli("train", "--config", small_config, "--features", tiny_features, "--out", out,
              "--set", "ppo.regularizer.kind=weight_decay",
              "--set", "ppo.regularizer.coef=0.01")
    assert res.exit_code == 0, res.stderr + res.stdout
    config = json.loads((out / "config.json").read_text())
    assert config["ppo"]["lam"] == 0.01
    assert config["ppo"]["regularizer"]["kind"] == "weight_decay"
    prov = json.loads((out / "provenance.json").read_text())
    assert prov["regularizer"] == {"kind": "weight_decay", "label": "weight_decay"}
    assert prov["backend"]["name"] == "reference" and "weight_decay" in \
        prov["backend"]["reason"]
    rows = (out / "metrics.csv").read_text().splitlines()
    header, last = rows[0].split(","), rows[-1].split(",")
    assert len(rows) == 3 and float(last[header.index("contractive")]) > 0
    # --lambda and the table's coef are one setting: both at once is refused
    res = cli("train", "--config", small_config, "--features", tiny_features, "--out",
              tmp_path / "both", "--lambda", "0.1", "--set", "ppo.regularizer.coef=0.01")
    assert res.exit_code == 2 and "ppo.lam is set by --lambda" in res.stderr


def test_train_cli_with_the_example_records_its_source(cli, tiny_features, small_config,
                                                       tmp_path):
    out = tmp_path / "custom"
    res = cli("train", "--config", small_config, "--features", tiny_features, "--out", out,
              "--epochs", "1", "--set", "ppo.regularizer.kind=custom",
              "--set", f"ppo.regularizer.function={EXAMPLE}:expected_turnover",
              "--set", "ppo.regularizer.coef=0.1")
    assert res.exit_code == 0, res.stderr + res.stdout
    rec = json.loads((out / "provenance.json").read_text())["regularizer"]
    assert rec["kind"] == "custom" and rec["module"] == str(EXAMPLE)
    assert rec["function"] == "expected_turnover" and rec["source"] == str(EXAMPLE)
    assert rec["source_sha256"] == hashlib.sha256(EXAMPLE.read_bytes()).hexdigest()
    # resumed: the resumption records what ran again (the file could have changed)
    res = cli("train", "--resume", out, "--features", tiny_features, "--epochs", "2")
    assert res.exit_code == 0, res.stderr + res.stdout
    resumed = json.loads((out / "provenance.json").read_text())["resumed"]
    assert [r["epoch"] for r in resumed] == [1] and resumed[0]["regularizer"] == rec


def test_train_cli_bad_custom_function_is_exit_2_with_one_line(cli, tiny_features,
                                                               small_config, tmp_path):
    from tests._cli import one_red_line

    base = ["train", "--config", small_config, "--features", tiny_features,
            "--set", "ppo.regularizer.kind=custom", "--set", "ppo.regularizer.coef=0.1"]
    res = cli(*base, "--out", tmp_path / "a",
              "--set", f"ppo.regularizer.function={EXAMPLE}:no_such_function")
    assert res.exit_code == 2
    assert one_red_line(res).startswith(
        f"error: ppo.regularizer.function '{EXAMPLE}:no_such_function': ")
    assert "has no 'no_such_function'" in res.stderr
    assert not (tmp_path / "a").exists()                  # refused before the run folder
    bad = tmp_path / "scalar.py"
    bad.write_text("def half(actor, minibatch, outputs):\n    return 0.5\n")
    res = cli(*base, "--out", tmp_path / "b", "--set", f"ppo.regularizer.function={bad}:half")
    assert res.exit_code == 2
    assert "returned 0.5 (a float, not a tensor)" in one_red_line(res)
