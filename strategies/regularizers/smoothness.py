"""CAPS-style smoothness of the action distribution (Mysore et al. 2021, "Regularizing
Action Policies for Smooth Control with Reinforcement Learning"): its temporal term (kind
'caps_temporal') and its spatial term (kind 'caps_spatial'). docs/regularizers.md states
both formulas and their cost.

CAPS penalises the distance between the deterministic actions of a continuous-control
policy. The actions here are discrete, so the distance is between the action
distributions: D(p, q) = sum_a (p_a - q_a)^2, the squared Euclidean distance of the
probability vectors. It is bounded (0 <= D <= 2), zero exactly when p = q, and smooth at
p = q (the unsquared distance of CAPS has no gradient there). Both terms evaluate the
policy with dropout off (:func:`strategies.regularizers.dropout_off`): the deterministic
policy the rollouts run, the same on both sides of every distance.
"""

from __future__ import annotations

import torch

from strategies.networks import RecurrentNet
from strategies.regularizers import Outputs, Regularizer, deterministic_replay
from strategies.regularizers.step_local import log_policy


def distance(p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """D(p, q) = sum_a (p_a - q_a)^2 of probability vectors (..., A); returns (...)."""
    return (p - q).square().sum(-1)


class CapsTemporal(Regularizer):
    """L_reg = mean over the pairs of consecutive steps (t, t+1) of one episode of
    D(pi(.|s_t), pi(.|s_{t+1})): pi from the replayed LSTM outputs and the position
    one-hot of each step. A pair across an episode reset (``mb.starts[t+1]``) is not
    counted; a minibatch without a pair has L_reg = 0. Dimensionless."""

    def penalty(self, actor: RecurrentNet, mb, out: Outputs) -> torch.Tensor:
        p = log_policy(actor, out.z, mb.pos).exp()                 # (T, B, A)
        same = (~mb.starts[1:]).to(p.dtype)                         # (T-1, B)
        return (distance(p[1:], p[:-1]) * same).sum() / same.sum().clamp_min(1.0)


class CapsSpatial(Regularizer):
    """L_reg = mean over the minibatch's (t, b) of D(pi(.|x), pi(.|x + sigma * eps)),
    eps ~ N(0, I) of the minibatch's shape (T, B, F), drawn from the regularizer's own
    generator at every penalty. Only the market features are perturbed (not the position
    one-hot, the agent's own state); the perturbed sequence is replayed through the LSTM
    from the minibatch's stored state, so a perturbation at step s reaches the policy at
    every later step of its episode. sigma (``ppo.regularizer.sigma``) is in feature
    units. Dimensionless."""

    def penalty(self, actor: RecurrentNet, mb, out: Outputs) -> torch.Tensor:
        noise = torch.randn(mb.x.shape, generator=self.generator, dtype=mb.x.dtype)
        logits, _ = deterministic_replay(actor, mb.x + self.config.sigma * noise, mb)
        p = log_policy(actor, out.z, mb.pos).exp()
        return distance(p, torch.softmax(logits, -1)).mean()
