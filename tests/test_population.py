"""Population training (strategies/population.py): each member equals the same member
trained alone, to float32 rounding, on every path this CPU runs: weights after N updates,
positions and PnL, checkpoints that move between a population and a run alone."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from data_pipeline.synthetic import synthetic_panel
from strategies.config import PPOConfig
from strategies.population import PopulationPPO, batch_key, population_groups
from strategies.ppo import RecurrentPPO
from strategies.stacked import StackedNet
from tradelab.envs.trading import EnvConfig, TradingVectorEnv

MEMBERS = [(0, 0.0), (1, 0.3), (2, 0.3)]  # (seed, lam): a baseline and two contractive
ENV = EnvConfig(episode_length=32, split="train")
# float32 rounding after a few RAdam steps: the weights are O(0.5)
ATOL = 2e-6


@pytest.fixture(scope="module")
def panel():
    return synthetic_panel("tiny", seed=0)


def _configs(backend: str, **changes) -> list[PPOConfig]:
    base = PPOConfig(n_envs=8, minibatch_envs=4, rollout_len=32, ppo_passes=2, epochs=3,
                     lr=1e-3, backend=backend, **changes)
    return [replace(base, seed=s, lam=lam) for s, lam in MEMBERS]


def _alone(panel, cfg: PPOConfig, epochs: int) -> RecurrentPPO:
    model = RecurrentPPO(TradingVectorEnv(panel, num_envs=cfg.n_envs, config=ENV,
                                          seed=cfg.seed), cfg)
    for _ in range(epochs):
        model.train_epoch()
    return model


def _population(panel, configs, update: str) -> PopulationPPO:
    env = TradingVectorEnv(panel, num_envs=len(configs) * configs[0].n_envs, config=ENV,
                           members=len(configs))
    return PopulationPPO(env, configs, update=update)


def _max_diff(a: dict, b: dict) -> float:
    return max(float((a[k] - b[k]).abs().max()) for k in a)


def _check_members_equal_runs_alone(panel, backend: str, update: str, epochs: int = 3):
    configs = _configs(backend)
    pop = _population(panel, configs, update)
    rows = [pop.train_epoch() for _ in range(epochs)]
    for p, cfg in enumerate(configs):
        alone = _alone(panel, cfg, epochs)
        state = pop.member_state(p)
        assert _max_diff(state["actor"], alone.actor.state_dict()) < ATOL
        assert _max_diff(state["critic"], alone.critic.state_dict()) < ATOL
        # the weights moved: the comparison is not between two untrained networks
        assert _max_diff(state["actor"], RecurrentPPO(None, cfg, _spaces=(
            alone.env.single_observation_space, alone.env.single_action_space)
        ).actor.state_dict()) > 1e-4
        assert state["epoch"] == alone.epoch == epochs == rows[-1][p].epoch
    return pop


@pytest.mark.parametrize("update", ["batched", "members"])
def test_members_equal_runs_alone_on_the_reference(panel, update):
    _check_members_equal_runs_alone(panel, "reference", update)


@pytest.mark.parametrize("update", ["batched", "members"])
def test_members_equal_runs_alone_on_every_native_variant(panel, variant, update):
    pop = _check_members_equal_runs_alone(panel, "native", update)
    assert pop.members[0].backend.name == "native"
    assert pop.update_path == update


def test_metrics_positions_and_pnl_equal_those_of_the_runs_alone(panel):
    from backtests.engine import backtest_panel
    from strategies.agent import RecurrentAgent
    from tradelab.policies import agent_positions

    configs = _configs("auto")
    pop = _population(panel, configs, "auto")
    pop_rows = [pop.train_epoch() for _ in range(2)]
    for p, cfg in enumerate(configs):
        alone = RecurrentPPO(TradingVectorEnv(panel, num_envs=cfg.n_envs, config=ENV,
                                              seed=cfg.seed), cfg)
        alone_rows = [alone.train_epoch() for _ in range(2)]
        for mine, theirs in zip(pop_rows, alone_rows, strict=True):
            assert mine[p].rollout_reward == pytest.approx(theirs.rollout_reward, abs=1e-9)
            assert mine[p].episodes == theirs.episodes
            for name in ("loss", "policy_loss", "value_loss", "entropy", "grad_norm",
                         "z_abs_mean", "rollout_entropy"):
                assert getattr(mine[p], name) == pytest.approx(getattr(theirs, name),
                                                               rel=1e-4, abs=1e-6), name
            if cfg.lam == 0:
                assert np.isnan(mine[p].contractive) and np.isnan(theirs.contractive)
            else:
                assert mine[p].contractive == pytest.approx(theirs.contractive, rel=1e-4)
        member = pop.member_model(p)
        test = panel.split("test")
        positions = agent_positions(RecurrentAgent(member.actor, None, member.adapter),
                                    test, ENV)
        expected = agent_positions(RecurrentAgent(alone.actor, None, alone.adapter),
                                   test, ENV)
        np.testing.assert_array_equal(positions, expected)
        assert backtest_panel(panel, positions, "test").total == pytest.approx(
            backtest_panel(panel, expected, "test").total, abs=1e-12)


@pytest.mark.parametrize("update", ["batched", "members"])
def test_a_member_continues_alone_and_a_run_alone_joins_a_population(panel, update):
    configs = _configs("auto")
    pop = _population(panel, configs, update)
    pop.train_epoch()
    states = [pop.member_state(p) for p in range(len(configs))]
    pop.train_epoch()
    # member 1 continued alone from its state after epoch 1
    alone = RecurrentPPO(TradingVectorEnv(panel, num_envs=8, config=ENV, seed=1),
                         configs[1])
    alone.load_state_dict(states[1])
    alone.train_epoch()
    assert _max_diff(pop.member_state(1)["actor"], alone.actor.state_dict()) < ATOL
    # a fresh population resumed from the states of epoch 1 (a killed run's last.pt)
    resumed = _population(panel, configs, update)
    for p, state in enumerate(states):
        resumed.load_member_state(p, state)
    assert resumed.epoch == 1
    resumed.train_epoch()
    for p in range(len(configs)):
        assert _max_diff(resumed.member_state(p)["actor"],
                         pop.member_state(p)["actor"]) < ATOL
        assert resumed.member_state(p)["numpy_rng"] == pop.member_state(p)["numpy_rng"]


def test_a_population_is_deterministic(panel):
    a, b = (_population(panel, _configs("reference"), "batched") for _ in range(2))
    a.train_epoch()
    b.train_epoch()
    for p in range(len(MEMBERS)):
        assert _max_diff(a.member_state(p)["actor"], b.member_state(p)["actor"]) == 0.0


def test_the_population_env_gives_each_member_the_episodes_of_its_env_alone(panel):
    pop_env = TradingVectorEnv(panel, num_envs=12, config=ENV, members=3)
    alone = [TradingVectorEnv(panel, num_envs=4, config=ENV) for _ in range(3)]
    seeds = [11, 12, 13]
    obs, info = pop_env.reset(seed=seeds)
    parts = [env.reset(seed=s) for env, s in zip(alone, seeds, strict=True)]
    rng = np.random.default_rng(0)
    for _ in range(40):  # past an episode end: each member draws its next starts itself
        for k, (o, i) in enumerate(parts):
            rows = slice(4 * k, 4 * k + 4)
            np.testing.assert_array_equal(obs["features"][rows], o["features"])
            np.testing.assert_array_equal(info["bar"][rows], i["bar"])
        actions = rng.integers(0, 3, 12)
        obs, reward, _, trunc, info = pop_env.step(actions)
        parts = []
        for k, env in enumerate(alone):
            o, r, _, t, i = env.step(actions[4 * k:4 * k + 4])
            np.testing.assert_array_equal(reward[4 * k:4 * k + 4], r)
            np.testing.assert_array_equal(trunc[4 * k:4 * k + 4], t)
            parts.append((o, i))


def test_stacked_networks_compute_what_each_network_computes():
    from strategies.networks import NetConfig, RecurrentNet

    torch.manual_seed(0)
    config = NetConfig(obs_dim=5)
    nets = [RecurrentNet(config, 3) for _ in range(4)]
    stacked = StackedNet(nets)
    x = torch.randn(4, 16, 6, 5)
    pos = torch.nn.functional.one_hot(torch.randint(0, 3, (4, 16, 6)), 3).float()
    starts = torch.rand(4, 16, 6) < 0.1
    starts[:, 0] = True
    h0, c0 = torch.randn(4, 6, 32), torch.randn(4, 6, 32)
    out, z = stacked.forward_sequence(x, pos, (h0, c0), starts)
    for p, net in enumerate(nets):
        net.eval()
        ref_out, ref_z = net.forward_sequence(x[p], pos[p], (h0[p], c0[p]), starts[p])
        torch.testing.assert_close(z[p], ref_z, atol=1e-6, rtol=1e-5)
        torch.testing.assert_close(out[p], ref_out, atol=1e-6, rtol=1e-5)
        step, _, (h, _) = stacked.forward_step(x[:, 0], pos[:, 0], (h0, c0), starts[:, 0])
        ref_step, _, (ref_h, _) = net.forward_step(x[p, 0], pos[p, 0], (h0[p], c0[p]),
                                                   starts[p, 0])
        torch.testing.assert_close(step[p], ref_step, atol=1e-6, rtol=1e-5)
        torch.testing.assert_close(h[p], ref_h, atol=1e-6, rtol=1e-5)


def test_only_members_that_differ_in_seed_and_lambda_batch_together():
    a = PPOConfig(seed=0, lam=0.0)
    assert batch_key(a) == batch_key(replace(a, seed=3, lam=0.3))
    assert batch_key(a) != batch_key(replace(a, lr=1e-3))
    # epochs matter only to a schedule
    assert batch_key(a) == batch_key(replace(a, epochs=10))
    linear = replace(a, lr_schedule="linear")
    assert batch_key(linear) != batch_key(replace(linear, epochs=10))
    configs = [replace(a, seed=s) for s in range(5)] + [replace(a, lr=1e-3, seed=9)]
    assert population_groups(configs, max_size=3) == [[0, 1, 2], [3, 4], [5]]


def test_a_population_refuses_what_it_cannot_batch(panel):
    from data_pipeline.errors import ConfigError

    configs = _configs("reference")
    with pytest.raises(ConfigError, match="differ only in seed, lam and regularizer"):
        _population(panel, [*configs[:2], replace(configs[2], lr=1e-2)], "batched")
    env = TradingVectorEnv(panel, num_envs=8, config=ENV, members=1)
    with pytest.raises(ConfigError, match="3 members x ppo.n_envs 8 = 24 expected"):
        PopulationPPO(env, configs)
    with pytest.raises(ConfigError, match="update 'fast' unknown"):
        _population(panel, configs, "fast")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU (torch sees "
                    "none here); the CPU is the default and CI never needs one")
def test_the_batched_population_on_cuda_equals_the_cpu(panel):
    configs = _configs("reference")
    env = TradingVectorEnv(panel, num_envs=24, config=ENV, members=3)
    gpu = PopulationPPO(env, configs, update="batched", device="cuda")
    cpu = _population(panel, configs, "batched")
    gpu.train_epoch()
    cpu.train_epoch()
    for p in range(3):
        assert _max_diff(gpu.member_state(p)["actor"], cpu.member_state(p)["actor"]) < 1e-4


def test_cuda_without_a_gpu_is_one_clear_error(panel):
    from data_pipeline.errors import ConfigError

    if torch.cuda.is_available():
        pytest.skip("this machine has a CUDA GPU")
    with pytest.raises(ConfigError, match="torch sees no CUDA GPU"):
        PopulationPPO(TradingVectorEnv(panel, num_envs=24, config=ENV, members=3),
                      _configs("reference"), device="cuda")
