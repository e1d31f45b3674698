"""CartPole protocols (tradelab/configs/cartpole_{paper,zoo,zoo_ppo}.toml): the paper's
literal settings, RL Baselines3 Zoo's ppo_lstm CartPoleNoVel-v1 entry exactly (checked
against the installed sb3 / sb3-contrib defaults for what the entry leaves out), the zoo's
ppo.yml CartPole-v1 entry, and bad files."""

from __future__ import annotations

import inspect

import pytest

from data_pipeline.errors import ConfigError
from tradelab.experiments.cartpole.protocol import (
    CartPoleProtocol,
    load_protocol,
    shipped_path,
)

# hyperparams/ppo_lstm.yml of rl-baselines3-zoo, CartPoleNoVel-v1 (policy_kwargs: ortho_init
# False, ReLU, lstm_hidden_size 64, enable_critic_lstm True, net_arch pi [64] vf [64]).
ZOO_ENTRY = {"normalize": True, "n_envs": 8, "n_timesteps": 100_000, "n_steps": 32,
             "batch_size": 256, "gae_lambda": 0.8, "gamma": 0.98, "n_epochs": 20,
             "ent_coef": 0.0, "learning_rate": ("lin", 0.001), "clip_range": ("lin", 0.2)}


def test_zoo_protocol_is_the_zoo_entry_with_sb3_defaults():
    zoo = load_protocol("zoo")
    p = zoo.ppo
    assert (p.n_envs, p.rollout_len, p.minibatch_envs * p.rollout_len, p.ppo_passes) == (
        ZOO_ENTRY["n_envs"], ZOO_ENTRY["n_steps"], ZOO_ENTRY["batch_size"],
        ZOO_ENTRY["n_epochs"])
    assert (p.gamma, p.gae_lambda, p.c2) == (0.98, 0.8, 0.0)
    assert (p.lr, p.lr_schedule, p.clip_eps, p.clip_schedule) == (1e-3, "linear", 0.2,
                                                                  "linear")
    assert zoo.run.timesteps == ZOO_ENTRY["n_timesteps"]
    net = zoo.network
    assert (net.lstm_hidden, net.mlp_hidden, net.activation, net.mlp_dropout,
            net.head_dropout, net.pos_dim) == (64, 64, "relu", 0.0, 0.0, 0)
    # What the entry leaves out: the installed packages' own defaults.
    sb3 = pytest.importorskip("sb3_contrib")
    from stable_baselines3.common.vec_env import VecNormalize

    algo = inspect.signature(sb3.RecurrentPPO.__init__).parameters
    assert p.c1 == algo["vf_coef"].default == 0.5
    assert p.max_grad_norm == algo["max_grad_norm"].default
    assert p.normalize_advantages is algo["normalize_advantage"].default is True
    assert algo["clip_range_vf"].default is None and algo["target_kl"].default is None
    norm = inspect.signature(VecNormalize.__init__).parameters
    n = zoo.normalize
    # The zoo's `normalize: True` is VecNormalize(env, gamma=<agent gamma>) with the rest
    # at sb3's defaults: observations AND rewards (it turns norm_reward off only for its
    # evaluation env).
    assert (n.obs, n.reward) == (norm["norm_obs"].default, norm["norm_reward"].default) \
        == (True, True)
    assert (n.clip_obs, n.clip_reward, n.epsilon) == (
        norm["clip_obs"].default, norm["clip_reward"].default, norm["epsilon"].default)
    assert n.gamma == p.gamma
    assert zoo.optimizer.adam_eps == _sb3_adam_eps()


def _sb3_adam_eps() -> float:
    """Adam's eps in an sb3-contrib MlpLstmPolicy built with the zoo's policy_kwargs."""
    import gymnasium as gym
    import torch
    from sb3_contrib.common.recurrent.policies import RecurrentActorCriticPolicy

    policy = RecurrentActorCriticPolicy(
        gym.spaces.Box(-1, 1, (4,)), gym.spaces.Discrete(2), lambda _: 1e-3,
        net_arch={"pi": [64], "vf": [64]}, activation_fn=torch.nn.ReLU, ortho_init=False,
        lstm_hidden_size=64, enable_critic_lstm=True)
    return policy.optimizer.defaults["eps"]


def test_paper_protocol_is_the_paper_read_literally():
    paper = load_protocol("paper")
    p = paper.ppo
    assert (p.lr, p.lr_schedule, p.clip_eps, p.clip_schedule, p.c1, p.c2) == (
        1e-3, "constant", 0.2, "constant", 0.5, 0.0)
    assert (p.n_envs, p.rollout_len, p.ppo_passes, p.minibatch_envs) == (8, 32, 20, 8)
    assert not paper.normalize.active
    assert paper.run.timesteps == 100_000 and paper.run.eval_every == 10_000
    assert paper.run.eval_episodes == 10
    # The two files differ in exactly the schedules and the normalisation.
    zoo = load_protocol("zoo")
    a, b = paper.to_dict(), zoo.to_dict()
    diff = {(t, k) for t in a for k in a[t] if a[t][k] != b[t][k]}
    assert diff == {("protocol", "name"), ("protocol", "description"),
                    ("ppo", "lr_schedule"), ("ppo", "clip_schedule"),
                    ("normalize", "obs"), ("normalize", "reward")}
    cfg = paper.ppo_config(0.3, seed=2)
    assert (cfg.lam, cfg.seed, cfg.epochs) == (0.3, 2, 391)  # ceil(100000 / 256)
    assert CartPoleProtocol.from_dict(zoo.to_dict()) == zoo


# hyperparams/ppo.yml of rl-baselines3-zoo, CartPole-v1 (policy 'MlpPolicy', no normalize
# key, no policy_kwargs).
ZOO_PPO_ENTRY = {"n_envs": 8, "n_timesteps": 100_000, "n_steps": 32, "batch_size": 256,
                 "gae_lambda": 0.8, "gamma": 0.98, "n_epochs": 20, "ent_coef": 0.0,
                 "learning_rate": ("lin", 0.001), "clip_range": ("lin", 0.2)}


def test_zoo_ppo_protocol_is_the_zoo_cartpole_entry_without_vecnormalize():
    zoo_ppo = load_protocol("zoo-ppo")
    assert zoo_ppo.name == "zoo-ppo" and shipped_path("zoo-ppo").name == \
        "cartpole_zoo_ppo.toml"
    p, e = zoo_ppo.ppo, ZOO_PPO_ENTRY
    assert (p.n_envs, p.rollout_len, p.minibatch_envs * p.rollout_len, p.ppo_passes) == (
        e["n_envs"], e["n_steps"], e["batch_size"], e["n_epochs"])
    assert (p.gamma, p.gae_lambda, p.c2) == (e["gamma"], e["gae_lambda"], e["ent_coef"])
    assert ("lin", p.lr) == e["learning_rate"] and p.lr_schedule == "linear"
    assert ("lin", p.clip_eps) == e["clip_range"] and p.clip_schedule == "linear"
    assert zoo_ppo.run.timesteps == e["n_timesteps"]
    assert not zoo_ppo.normalize.active  # the entry has no normalize key
    assert zoo_ppo.network == load_protocol("zoo").network  # our recurrent networks
    assert zoo_ppo.ppo.regularizer.is_paper
    # sb3's defaults for what the entry leaves out, as the zoo protocol takes them
    zoo = load_protocol("zoo")
    assert (p.c1, p.max_grad_norm, p.normalize_advantages, p.reset_each_epoch) == (
        zoo.ppo.c1, zoo.ppo.max_grad_norm, zoo.ppo.normalize_advantages,
        zoo.ppo.reset_each_epoch)
    assert zoo_ppo.optimizer == zoo.optimizer
    # With the same keys, the paper protocol differs from it only in the schedules.
    a, b = load_protocol("paper").to_dict(), zoo_ppo.to_dict()
    diff = {(t, k) for t in a for k in a[t] if a[t][k] != b[t][k]}
    assert diff == {("protocol", "name"), ("protocol", "description"),
                    ("ppo", "lr_schedule"), ("ppo", "clip_schedule")}
    assert CartPoleProtocol.from_dict(zoo_ppo.to_dict()) == zoo_ppo


def test_overrides_rename_and_a_file_with_one_key_is_the_paper_plus_that_key(tmp_path):
    paper = load_protocol("paper")
    lin = paper.with_settings({"ppo": {"lr_schedule": "linear"}, "run": {"timesteps": 2048}})
    assert lin.name == "paper-lrlinear" and lin.ppo.lr_schedule == "linear"
    assert lin.run.timesteps == 2048 and lin.epochs() == 8
    assert paper.with_settings({"ppo": {"lr_schedule": "constant"}}).name == "paper"
    with pytest.raises(ConfigError, match=r"ppo.lam is set per run"):
        paper.with_settings({"ppo": {"lam": 0.3}})
    with pytest.raises(ConfigError, match=r"run.timesteps=-1: run.timesteps must be >= 1"):
        paper.with_settings({"run": {"timesteps": -1}})
    f = tmp_path / "cartpole_mine.toml"
    f.write_text('[ppo]\nclip_schedule = "linear"\n')
    mine = load_protocol(f)
    assert mine.name == "mine" and mine.ppo.clip_schedule == "linear"
    assert mine.ppo == paper.ppo.__class__(**{**paper.ppo.__dict__,
                                              "clip_schedule": "linear"})
    assert shipped_path("zoo").parent == shipped_path("paper").parent  # side by side


@pytest.mark.parametrize("text,msg", [
    ('[ppo]\nlam = 0.3\n', r"\['lam'\] are set per run"),
    ('[ppo.regularizer]\ncoef = 0.3\n', r"regularizer.coef \(= lam\)'\] are set per run"),
    ('[ppo.regularizer]\nkind = "nope"\n', "ppo.regularizer.kind 'nope' unknown"),
    ('[ppo]\nlr_shedule = "linear"\n', r"unknown key\(s\) \['lr_shedule'\]"),
    ('[ppo]\nlr_schedule = "cosine"\n', "ppo.lr_schedule 'cosine' unknown"),
    ('[normalize]\nobs = "yes"\n', "normalize.obs must be true or false"),
    ('[normalize]\nclip_obs = -1.0\n', "normalize.clip_obs must be > 0"),
    ('[optimizer]\nadam_eps = 0\n', "optimizer.adam_eps must be > 0"),
    ('[run]\ntimesteps = 0\n', "run.timesteps must be >= 1"),
    ('[network]\npos_dim = 3\n', "pos_dim must be 0"),
    ('[protocol]\nname = "a b"\n', "protocol.name 'a b'"),
    ('[extra]\nx = 1\n', r"unknown table\(s\) \['extra'\]"),
    ('[ppo\n', "invalid TOML"),
])
def test_bad_protocol_files_name_the_problem(tmp_path, text, msg):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ConfigError, match=msg):
        load_protocol(f)


def test_unknown_protocol_name():
    with pytest.raises(ConfigError, match="use paper, zoo, zoo-ppo or the path"):
        load_protocol("zoo2")


def test_the_grid_lays_out_its_jobs_and_refuses_to_mix_settings(tmp_path):
    """The Table II grid of the Python API (what ``tradelab cartpole`` runs): sb3 runs
    first, then every (protocol, noise, lambda, seed); a folder that holds a protocol of
    the same name with other settings is refused naming the key."""
    import json

    from tradelab.experiments.cartpole.experiment import CartPoleGrid, merged_protocols

    paper, zoo = load_protocol("paper"), load_protocol("zoo")
    grid = CartPoleGrid(tmp_path, [paper], [False, True], [0.0, 0.3], [1], sb3_seeds=[0],
                        sb3=zoo)
    names = [j.name for j in grid.jobs()]
    assert names[:2] == ["CartPole-v1_sb3-zoo_clean_seed0", "CartPole-v1_sb3-zoo_noise_seed0"]
    assert names[2:] == [f"CartPole-v1_paper_{n}_lam{lam}_seed1" for n in ("clean", "noise")
                         for lam in ("0", "0.3")]
    assert set(grid.asked()) == {"paper", "sb3-zoo"}
    (tmp_path / "config.json").write_text(json.dumps({"env": "CartPole-v1",
                                                      "protocols": grid.asked()}))
    assert merged_protocols(tmp_path, "CartPole-v1", grid.asked()) == grid.asked()
    longer = paper.with_settings({"run": {"timesteps": 2048}})
    with pytest.raises(ConfigError, match=r"holds 'paper' runs made with other settings "
                                          r"\{'run.timesteps': 100000\}"):
        merged_protocols(tmp_path, "CartPole-v1", {"paper": longer.to_dict()})
    with pytest.raises(ConfigError, match="holds CartPole-v1 runs"):
        merged_protocols(tmp_path, "CartPoleNoVel", {})
