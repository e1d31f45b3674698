"""The regularizer family: what ``lam`` weighs in J (``[ppo.regularizer]``,
:class:`strategies.config.RegularizerConfig`; docs/regularizers.md).

A regularizer acts at up to three points of the PPO update, each a method of
:class:`Regularizer` that does nothing by default:

* :meth:`Regularizer.augment`: the minibatch the networks replay (input-noise
  augmentation changes its inputs);
* :meth:`Regularizer.penalty`: the 0-d penalty L_reg of one minibatch, from the actor, the
  minibatch and the replay's outputs; J = PPO loss + lam * L_reg
  (:func:`strategies.update.total_loss`);
* :meth:`Regularizer.after_step`: the actor after each optimizer step (spectral
  normalisation projects the LSTM input weights there).

Every kind is plain PyTorch, differentiated by autograd, and runs on the reference backend;
the default (the paper's Eq. 4 as the project reads it) is also computed by the compiled
kernels (:mod:`strategies.accel`), which run only for it. Each kind is tested against an
autograd oracle (values and gradients; tests/test_regularizers.py and the files it
names).

A kind's extra forward passes (perturbed inputs, input gradients) run the actor with
dropout off (:func:`deterministic_replay`): they measure the deterministic policy that the
rollouts and the evaluations run, and they draw no dropout masks, so the training's random
streams are the same with and without them.
"""

from __future__ import annotations

import importlib
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import torch

from strategies.config import PPOConfig, RegularizerConfig
from strategies.networks import RecurrentNet

__all__ = ["KINDS", "Outputs", "Regularizer", "build", "deterministic_replay"]

# kind -> "module:Class" (imported when a run uses it)
KINDS: dict[str, str] = {
    "contractive": "strategies.regularizers.contractive_readings:ContractiveReading",
    "normalized_jacobian": "strategies.regularizers.sensitivity:NormalizedJacobian",
    "policy_sensitivity": "strategies.regularizers.sensitivity:PolicySensitivity",
    "caps_temporal": "strategies.regularizers.smoothness:CapsTemporal",
    "caps_spatial": "strategies.regularizers.smoothness:CapsSpatial",
    "sa_ppo": "strategies.regularizers.adversarial:SmoothPolicyKL",
    "input_noise": "strategies.regularizers.baselines:InputNoise",
    "weight_decay": "strategies.regularizers.baselines:WeightDecay",
    "spectral_norm": "strategies.regularizers.baselines:SpectralNorm",
    "custom": "strategies.regularizers.custom:CustomRegularizer",
}


@dataclass
class Outputs:
    """The replay's outputs on a minibatch (time-major, dropout as in the update).

    Attributes:
        logits: (T, B, A) the actor's action logits.
        z: (T, B, H) the actor LSTM's outputs.
        values: (T, B) the critic's values.
    """

    logits: torch.Tensor
    z: torch.Tensor
    values: torch.Tensor


class Regularizer:
    """No regularization; each kind overrides what it uses.

    Args:
        config: the ``[ppo.regularizer]`` table. seed: the run's ``ppo.seed``.
        lam: the run's strength ``ppo.lam``.
    Attributes:
        generator: a torch generator of the kind's own (noise, random perturbations),
            seeded from ``seed``; its state is in the run's checkpoints.
    """

    def __init__(self, config: RegularizerConfig, seed: int, lam: float):
        self.config, self.lam = config, lam
        self.generator = torch.Generator().manual_seed(
            int(np.random.SeedSequence([seed, 13]).generate_state(1)[0]))

    @property
    def is_paper(self) -> bool:
        """Eq. 4 as the paper's reading, computed by the backend's contractive norms (the
        path the compiled kernels mirror)."""
        return self.config.is_paper

    def augment(self, mb):
        """The minibatch the networks replay (default: ``mb`` itself)."""
        return mb

    def penalty(self, actor: RecurrentNet, mb, out: Outputs) -> torch.Tensor | None:
        """L_reg of the minibatch ``mb`` (:class:`strategies.update.Minibatch`), 0-d and
        differentiable; None: no penalty term (J is the PPO loss)."""
        return None

    def after_step(self, actor: RecurrentNet) -> None:
        """Called after each optimizer step (default: nothing)."""

    def record(self) -> dict:
        """What a run's provenance records of the regularizer that ran: ``kind`` and
        ``label`` (:attr:`strategies.config.RegularizerConfig.label`); a kind that loads
        code adds where it came from (kind 'custom': its module, function and source
        digest)."""
        return {"kind": self.config.kind, "label": self.config.label}

    def state_dict(self) -> dict:
        return {"generator": self.generator.get_state()}

    def load_state_dict(self, state: dict) -> None:
        self.generator.set_state(state["generator"])


def build(config: PPOConfig) -> Regularizer:
    """The regularizer of ``config.regularizer`` with strength ``config.lam``."""
    module, _, name = KINDS[config.regularizer.kind].partition(":")
    cls = getattr(importlib.import_module(module), name)
    return cls(config.regularizer, config.seed, config.lam)


@contextmanager
def dropout_off(*nets: torch.nn.Module) -> Iterator[None]:
    """The networks in ``eval()`` mode (no dropout, no masks drawn) inside the block."""
    modes = [n.training for n in nets]
    for n in nets:
        n.eval()
    try:
        yield
    finally:
        for n, mode in zip(nets, modes, strict=True):
            n.train(mode)


def deterministic_replay(actor: RecurrentNet, x: torch.Tensor, mb
                         ) -> tuple[torch.Tensor, torch.Tensor]:
    """The actor's logits (T, B, A) and LSTM outputs z (T, B, H) on inputs ``x``
    (T, B, F) in place of ``mb.x``, from the minibatch's stored state and resets, with
    dropout off; differentiable in ``x`` and the actor's weights."""
    with dropout_off(actor):
        return actor.forward_sequence(x, mb.pos, mb.actor_state, mb.starts)
