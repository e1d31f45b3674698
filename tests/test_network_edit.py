"""Editing the network in the reference code is all it takes: the native backend runs the
edited network too, its kernels where they still apply and the reference elsewhere, with
the same numbers. The edit here is what a newcomer might try in ``strategies/networks.py``:
a deeper MLP base (two layers, tanh then SiLU) in place of the one-layer one."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from strategies import networks
from strategies.backend import native_unavailable_reason, select
from strategies.config import PPOConfig
from strategies.networks import NetConfig, RecurrentNet, SeededDropout
from strategies.ppo import RecurrentPPO
from tradelab.experiments.cartpole.env import BatchedCartPole

_original_init = RecurrentNet.__init__


def _deeper_base(self, config: NetConfig, out_dim: int) -> None:
    _original_init(self, config, out_dim)
    width = self.mlp[0].in_features
    self.mlp = nn.Sequential(nn.Linear(width, config.mlp_hidden), nn.Tanh(),
                             nn.Linear(config.mlp_hidden, config.mlp_hidden), nn.SiLU(),
                             SeededDropout(config.mlp_dropout))


def _train(backend: str) -> tuple[RecurrentPPO, list[torch.Tensor]]:
    """Two epochs of CartPole PPO (lambda 0.3); the model and its actor's initial weights."""
    cfg = PPOConfig(n_envs=4, rollout_len=16, epochs=2, ppo_passes=3, minibatch_envs=4,
                    lr=3e-3, optimizer="adam", lam=0.3, seed=0, backend=backend)
    ppo = RecurrentPPO(BatchedCartPole(4, seed=0), cfg, NetConfig.cartpole())
    start = [p.detach().clone() for p in ppo.actor.parameters()]
    for _ in range(cfg.epochs):
        ppo.train_epoch()
    return ppo, start


def test_an_edited_network_trains_alike_on_both_backends(monkeypatch):
    if select("auto").name != "native":  # no kernels, or TRADELAB_BACKEND=reference
        pytest.skip(f"'auto' runs the {select('auto').label} backend here "
                    f"({native_unavailable_reason()})")
    monkeypatch.setattr(networks.RecurrentNet, "__init__", _deeper_base)
    (ref, start), (nat, _) = _train("reference"), _train("native")
    assert type(nat.actor).__name__ == "NativeRecurrentNet"
    assert len(nat.actor.mlp) == 5 and len(ref.actor.mlp) == 5  # the edit reached both
    # the fused head does not take the deeper base: that part runs the reference code,
    # while the LSTM stays on its kernel
    assert nat.actor.fused_head_params() is None and nat.actor._lstm_ok
    moved = diff = 0.0
    for a, b, s in zip(ref.actor.parameters(), nat.actor.parameters(), start, strict=True):
        diff += float((a - b).detach().square().sum())
        moved += float((a - s).detach().square().sum())
    assert moved ** 0.5 > 1e-3 and diff ** 0.5 < 1e-4 * moved ** 0.5, (diff, moved)
    for a, b in zip(ref.critic.parameters(), nat.critic.parameters(), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
