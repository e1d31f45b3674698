"""Absurd sizes through the Python API are refused at the constructor, before anything is
allocated (issue 20, item 7): ``TradingVectorEnv(num_envs=10**12)``, the gymnasium
registration's ``make_vec``, ``SB3VecEnv``, ``RecurrentNet(lstm_hidden=10**8)``,
``RecurrentPPO`` and its rollout buffer. Each refusal is one ``ConfigError`` (a
``ValueError``) naming the parameter, within a second and with no jump of the resident
memory; normal sizes are accepted.

The CLI's checks (config keys, ``--yes``) are tests/test_bad_input_os.py's.
"""

from __future__ import annotations

import os
import time
from dataclasses import replace

import gymnasium
import numpy as np
import pytest
import torch

from data_pipeline.errors import ConfigError
from data_pipeline.memory import Part, available_memory, check_parts, fmt_bytes
from data_pipeline.synthetic import synthetic_panel
from strategies.config import PPOConfig
from strategies.networks import NetConfig, RecurrentNet
from strategies.ppo import RecurrentPPO
from strategies.rollout import ObsAdapter, RolloutWorker
from strategies.sizes import PYTHON, TOML, train_parts
from tradelab import sizes as cli_sizes
from tradelab.envs.sb3 import SB3VecEnv
from tradelab.envs.trading import TradingVectorEnv

_PAGE = os.sysconf("SC_PAGE_SIZE")


def rss() -> int:
    """This process's resident memory now, in bytes (/proc/self/statm)."""
    with open("/proc/self/statm", encoding="ascii") as fh:
        return int(fh.read().split()[1]) * _PAGE


def refused(make, *named: str) -> str:
    """The message of ``make()``'s refusal: a ConfigError within 1 s, resident memory up
    by less than 50 MB, the message one line containing every ``named`` text."""
    before, t0 = rss(), time.perf_counter()
    with pytest.raises(ConfigError) as info:
        make()
    elapsed, grown = time.perf_counter() - t0, rss() - before
    msg = str(info.value)
    assert isinstance(info.value, ValueError)
    assert elapsed < 1.0, f"{elapsed:.2f} s: {msg}"
    assert grown < 50e6, f"RSS grew by {fmt_bytes(grown)}: {msg}"
    assert "\n" not in msg and "this machine has" in msg and "available; lower" in msg, msg
    for text in named:
        assert text in msg, msg
    return msg


@pytest.fixture(scope="module")
def panel():
    return synthetic_panel("tiny", seed=0)


def small_ppo(**kw) -> PPOConfig:
    return PPOConfig(**{"n_envs": 4, "minibatch_envs": 2, "rollout_len": 8, "epochs": 1,
                        "ppo_passes": 1, "backend": "reference", **kw})


# ------------------------------------------------------------------ the env
def test_vector_env_refuses_an_absurd_num_envs_and_accepts_a_normal_one(panel):
    msg = refused(lambda: TradingVectorEnv(panel, num_envs=10**12, seed=0),
                  "num_envs=1000000000000 needs about", "the env's per-env arrays",
                  "lower num_envs")
    assert msg.startswith("num_envs=1000000000000 needs about 228 TB"), msg
    env = TradingVectorEnv(panel, num_envs=64, seed=0)
    obs, _ = env.reset(seed=0)
    assert obs["features"].shape == (64, panel.features.shape[2])


def test_gymnasium_make_vec_refuses_it_too():
    refused(lambda: gymnasium.make_vec("tradelab/Trading-v0", num_envs=10**12,
                                       synthetic=True), "num_envs=1000000000000")
    env = gymnasium.make_vec("tradelab/Trading-v0", num_envs=3, synthetic=True)
    assert env.num_envs == 3


def test_sb3_vec_env_counts_its_per_env_dicts(panel):
    # 10**8 envs: the env's own arrays (~23 GB) against 20 GB would already fail, but at
    # 2 x 10**7 the env (4.6 GB) fits 20 GB while sb3's dicts on top (25 GB) do not
    n = 2 * 10**7
    cli_sizes.check_env(n, 3, available=int(20e9))
    with pytest.raises(ConfigError, match=r"num_envs=20000000 needs about 25 GB for the "
                       r"env's per-env arrays and sb3's per-env info dicts, this machine "
                       r"has 20 GB available; lower num_envs"):
        cli_sizes.check_env(n, 3, sb3=True, available=int(20e9))
    refused(lambda: SB3VecEnv.from_panel(panel, num_envs=10**12, seed=0),
            "num_envs=1000000000000", "sb3's per-env info dicts")
    venv = SB3VecEnv.from_panel(panel, num_envs=8, seed=0)
    assert venv.reset()["features"].shape[0] == 8


def test_the_estimate_per_env_is_close_to_what_the_env_holds(panel):
    """The env's arrays at N = 200,000 (numpy's own nbytes, no RSS noise) lie within the
    estimate: the estimate covers them and is not 3x above."""
    n = 200_000
    env = TradingVectorEnv(panel, num_envs=n, seed=0, episode_length=16)
    obs, _ = env.reset(seed=0)
    out = env.step(np.ones(n, np.int64))
    held = sum(a.nbytes for a in (env._pair, env._bar, env._t, env._pos, env._pending,
                                  env.action_space.nvec, *obs.values(), out[1]))
    for space in env.observation_space.spaces.values():
        held += space.low.nbytes + space.high.nbytes
    est = n * cli_sizes.env_bytes_per_env(panel.features.shape[2])
    assert held <= est <= 3 * held, (held, est)


# ------------------------------------------------------------------ the networks
def test_recurrent_net_refuses_a_huge_lstm_and_builds_a_normal_one():
    refused(lambda: RecurrentNet(NetConfig(obs_dim=3, lstm_hidden=10**8), 3),
            "NetConfig.lstm_hidden=100000000 needs about", "the network's weights",
            "lower NetConfig.lstm_hidden")
    refused(lambda: RecurrentNet(NetConfig(obs_dim=3, mlp_hidden=10**11), 1),
            "NetConfig.mlp_hidden=100000000000", "lower NetConfig.mlp_hidden")
    net = RecurrentNet(NetConfig(obs_dim=3), 3)
    assert net.lstm.hidden_size == 32


# ------------------------------------------------------------------ PPO
@pytest.mark.parametrize("ppo, net, named", [
    (dict(n_envs=10**12, minibatch_envs=4), {},
     ("PPOConfig.n_envs=1000000000000 x PPOConfig.rollout_len=8", "the rollout buffer",
      "lower PPOConfig.n_envs or PPOConfig.rollout_len")),
    (dict(rollout_len=10**11), {},
     ("PPOConfig.rollout_len=100000000000", "lower PPOConfig.")),
    ({}, dict(lstm_hidden=10**8),
     ("NetConfig.lstm_hidden=100000000", "optimiser state", "lower NetConfig.lstm_hidden")),
])
def test_recurrent_ppo_refuses_before_the_env_copies_and_the_networks(ppo, net, named):
    # a single CartPole env: n_envs copies would be made (10**12 of them) after the check
    refused(lambda: RecurrentPPO(gymnasium.make("CartPole-v1"), small_ppo(**ppo),
                                 replace(NetConfig.cartpole(), **net)), *named)


def test_recurrent_ppo_on_the_trading_env_accepts_normal_sizes(panel):
    model = RecurrentPPO(TradingVectorEnv(panel, 4, seed=0), small_ppo())
    m = model.train_epoch()
    assert m.env_steps == 4 * 8 and np.isfinite(m.loss)
    refused(lambda: RecurrentPPO(TradingVectorEnv(panel, 4, seed=0),
                                 small_ppo(n_envs=4 * 10**11, minibatch_envs=4)),
            "PPOConfig.n_envs=400000000000")


def test_a_model_for_predict_only_counts_its_networks_alone(panel):
    env = TradingVectorEnv(panel, 4, seed=0)
    spaces = (env.single_observation_space, env.single_action_space)
    # n_envs = 10**12 is only a training setting: without an env it allocates nothing
    RecurrentPPO(None, small_ppo(n_envs=10**12, minibatch_envs=4), _spaces=spaces)
    refused(lambda: RecurrentPPO(None, small_ppo(), NetConfig(lstm_hidden=10**8),
                                 _spaces=spaces), "NetConfig.lstm_hidden=100000000")


def test_the_rollout_worker_refuses_an_absurd_t_len(panel):
    env = TradingVectorEnv(panel, 4, seed=0)
    actor = RecurrentNet(NetConfig(obs_dim=3, pos_dim=3), 3)
    critic = RecurrentNet(NetConfig(obs_dim=3, pos_dim=3), 1)
    worker = RolloutWorker(env, actor, critic, ObsAdapter.trading())
    worker.reset(0)
    gen = torch.Generator().manual_seed(0)
    refused(lambda: worker.collect(10**12, gen, 1.0, 0.99, 0.95),
            "t_len=1000000000000 x 4 envs", "the rollout buffer", "lower t_len")
    ro = worker.collect(5, gen, 1.0, 0.99, 0.95)
    assert tuple(ro.actions.shape) == (5, 4)


# ------------------------------------------------------------------ one estimate, one reader
def test_the_cli_and_the_api_share_one_estimate_spelled_two_ways():
    ppo, net = PPOConfig(n_envs=10**12, minibatch_envs=32), NetConfig()
    toml, py = train_parts(ppo, net, 3, TOML), train_parts(ppo, net, 3, PYTHON)
    assert [p.nbytes for p in toml] == [p.nbytes for p in py]
    assert toml[0].setting == "[ppo] n_envs = 1000000000000 x [ppo] rollout_len = 256"
    assert py[0].setting == "PPOConfig.n_envs=1000000000000 x PPOConfig.rollout_len=256"
    # tradelab.sizes adds the panel's part to the same terms and reads memory through
    # data_pipeline.memory: one reader, one refusal
    cli = cli_sizes.train_parts(ppo, net, 3, n_pairs=4, n_bars=1000)
    assert [p.nbytes for p in cli[:4]] == [p.nbytes for p in toml] and len(cli) == 5
    assert cli_sizes.available_memory is available_memory
    assert cli_sizes.check_parts is check_parts and cli_sizes.Part is Part
    assert 0 < available_memory()
