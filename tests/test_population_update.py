"""How strategies/population.py's batched update runs (member groups, the malloc policy): each
way still gives each member the numbers of its run alone."""

from __future__ import annotations

from dataclasses import replace

import strategies.population as population
from data_pipeline.synthetic import synthetic_panel
from strategies.config import PPOConfig
from strategies.population import PopulationPPO
from strategies.ppo import RecurrentPPO
from tradelab.envs.trading import EnvConfig, TradingVectorEnv

ENV = EnvConfig(episode_length=32, split="train")


def test_members_updated_in_groups_equal_their_runs_alone(monkeypatch):
    """Three members in groups of two (a group of 2 and one of 1) against their runs
    alone: the lam 0 member and a contractive one share the first group."""
    panel = synthetic_panel("tiny", seed=0)
    base = PPOConfig(n_envs=8, minibatch_envs=4, rollout_len=32, ppo_passes=2, epochs=2,
                     lr=1e-3, backend="reference")
    configs = [replace(base, seed=s, lam=lam) for s, lam in [(0, 0.0), (1, 0.3), (2, 0.3)]]
    monkeypatch.setattr(population, "MEMBER_GROUP", 2)
    env = TradingVectorEnv(panel, num_envs=24, config=ENV, members=3)
    pop = PopulationPPO(env, configs, update="batched")
    for _ in range(2):
        pop.train_epoch()
    for p, cfg in enumerate(configs):
        alone = RecurrentPPO(TradingVectorEnv(panel, num_envs=8, config=ENV, seed=cfg.seed),
                             cfg)
        for _ in range(2):
            alone.train_epoch()
        mine, theirs = pop.member_state(p), alone.state_dict()
        for net in ("actor", "critic"):
            for k, v in theirs[net].items():
                assert float((mine[net][k] - v).abs().max()) < 2e-6, (p, net, k)

