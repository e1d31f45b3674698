"""Calibrated strength: how hard the penalty pulls on the actor next to the PPO loss.

lam alone does not say how strong a regularizer is: the same lam weighs penalties of very
different sizes (the readings of Eq. 4 differ by orders of magnitude), and what moves the
actor is the gradient. Every update (epoch) therefore logs, on the actor's parameters
theta (LSTM, position encoder, MLP and head; the critic is a separate network the penalty
does not reach):

* ``ppo_grad_norm``: ||d L_PPO / d theta||_2, L_PPO the PPO loss
  (:func:`strategies.ppo_loss.ppo_loss`: clipped surrogate, value loss and entropy bonus;
  the value loss has no gradient on the actor);
* ``penalty_grad_norm``: ||lam * d L_reg / d theta||_2, L_reg the regularizer's penalty
  (the paper's reading: the mean of :func:`strategies.contractive.contractive_norms`;
  any other kind: :meth:`strategies.regularizers.Regularizer.penalty`); nan where there is
  no penalty term (lam = 0, input noise, spectral normalisation);
* ``grad_ratio``: penalty_grad_norm / ppo_grad_norm (nan likewise).

Both are L2 norms over every actor parameter together, in loss units per unit of weight,
before the trainer's gradient-norm clip; the ratio has no unit.

What they are measured on: the update's first minibatch, at the parameters before the
update's first step, with dropout off (the deterministic network the rollouts ran), by the
reference parts (plain PyTorch and autograd; on the native backend the compiled
networks' weights are replayed by :func:`strategies.networks.lstm_sequence` and
:meth:`strategies.networks.RecurrentNet.head_out`). The measurement changes nothing the
run trains: no dropout mask is drawn (dropout is off) and the random streams a kind may
draw from (its own generator, torch's global one, the networks' dropout generators) are
put back as they were, so the update's first step draws what it would have drawn;
``torch.autograd.grad`` writes no ``.grad``. tests/test_regularizer_calibration.py checks
the norms against a direct autograd computation and the update bit for bit against one
without the measurement.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import torch

from strategies.config import PPOConfig
from strategies.networks import RecurrentNet, SeededDropout, lstm_sequence
from strategies.regularizers import Outputs, Regularizer, dropout_off

if TYPE_CHECKING:
    from strategies.update import Minibatch

__all__ = ["COLUMNS", "NOT_MEASURED", "GradientNorms", "gradient_norms", "kept_streams"]

# the EpochMetrics columns, in order
COLUMNS = ("ppo_grad_norm", "penalty_grad_norm", "grad_ratio")


@dataclass(frozen=True)
class GradientNorms:
    """The gradient norms of one minibatch on the actor's parameters (see the module
    docstring). Attributes: ppo: ||d L_PPO / d theta||_2; penalty: ||lam d L_reg /
    d theta||_2, nan without a penalty term."""

    ppo: float
    penalty: float

    @property
    def ratio(self) -> float:
        """penalty / ppo (nan without a penalty term; inf where the PPO gradient is 0)."""
        if math.isnan(self.penalty) or math.isnan(self.ppo):
            return math.nan
        return self.penalty / self.ppo if self.ppo > 0 else math.inf

    def as_dict(self) -> dict[str, float]:
        """The EpochMetrics columns :data:`COLUMNS`."""
        return dict(zip(COLUMNS, (self.ppo, self.penalty, self.ratio), strict=True))


NOT_MEASURED = GradientNorms(math.nan, math.nan)  # an update with no minibatch


def _norm(grads: Sequence[torch.Tensor | None]) -> float:
    """The L2 norm of a gradient over several tensors (None: a parameter it does not
    reach), accumulated in float64."""
    total = sum((float(g.detach().double().square().sum()) for g in grads if g is not None),
                0.0)
    return math.sqrt(total)


@contextmanager
def kept_streams(nets: Sequence[torch.nn.Module], regularizer: Regularizer | None
                 ) -> Iterator[None]:
    """Inside the block, random draws are undone afterwards: torch's global RNG, the
    ``regularizer``'s generator and the dropout generators of ``nets`` end in the states
    they had before it."""
    torch_state = torch.get_rng_state()
    reg_state = regularizer.generator.get_state() if regularizer is not None else None
    rngs: dict[int, np.random.Generator] = {}
    for net in nets:
        for m in net.modules():
            rng = getattr(m, "rng", None) if isinstance(m, SeededDropout) else None
            if rng is not None:
                rngs[id(rng)] = rng
    rng_states = {k: rng.bit_generator.state for k, rng in rngs.items()}
    try:
        yield
    finally:
        torch.set_rng_state(torch_state)
        if regularizer is not None and reg_state is not None:
            regularizer.generator.set_state(reg_state)
        for k, rng in rngs.items():
            rng.bit_generator.state = rng_states[k]


def _replay(net: RecurrentNet, mb: Minibatch, x: torch.Tensor, state, stock: bool
            ) -> tuple[torch.Tensor, torch.Tensor]:
    """The network's outputs (T, B, out) and LSTM outputs (T, B, H) over the minibatch's
    sequences; ``stock``: by the reference functions whatever the network's class."""
    if not stock:
        return net.forward_sequence(x, mb.pos, state, mb.starts)
    z = lstm_sequence(net.lstm, x, state, mb.starts)
    return RecurrentNet.head_out(net, z, mb.pos), z


def gradient_norms(actor: RecurrentNet, critic: RecurrentNet, mb: Minibatch,
                   config: PPOConfig, regularizer: Regularizer, *,
                   ppo_loss: Callable | None = None,
                   contractive_norms: Callable | None = None,
                   stock_networks: bool = False) -> GradientNorms:
    """The gradient norms of the PPO loss and of lam * L_reg on the actor's parameters for
    the minibatch ``mb`` (:class:`strategies.update.Minibatch`), with dropout off (see the
    module docstring). Nothing the run trains changes: not the weights, their ``.grad``,
    the networks' modes or any random stream.

    Args:
        actor, critic: the run's networks. config: its PPO config (``lam``, ``c1``,
            ``c2``). regularizer: its regularizer (:func:`strategies.regularizers.build`).
        ppo_loss, contractive_norms: the PPO loss and Eq. 4's norms to use (None: the
            reference :func:`strategies.ppo_loss.ppo_loss` and
            :func:`strategies.contractive.contractive_norms`).
        stock_networks: replay the networks by the reference functions rather than
            their own methods (for the compiled networks of the native backend).
    """
    from strategies import contractive
    from strategies import ppo_loss as loss_module

    ppo_loss = ppo_loss or loss_module.ppo_loss
    contractive_norms = contractive_norms or contractive.contractive_norms
    params = [p for p in actor.parameters() if p.requires_grad]
    other = not regularizer.is_paper
    with kept_streams((actor, critic), regularizer), dropout_off(actor, critic), \
            torch.enable_grad():
        if other and config.lam != 0:
            mb = regularizer.augment(mb)
        logits, z = _replay(actor, mb, mb.x, mb.actor_state, stock_networks)
        with torch.no_grad():
            values = _replay(critic, mb, mb.x, mb.critic_state, stock_networks)[0][..., 0]
        loss, _ = ppo_loss(logits, values, mb.actions, mb.logp, mb.advantages, mb.returns,
                           mb.clip_eps, config.c1, config.c2)
        penalty = None
        if config.lam != 0 and other:
            penalty = regularizer.penalty(actor, mb, Outputs(logits, z, values))
        elif config.lam != 0:
            penalty = contractive_norms(actor.lstm, mb.x, z, mb.actor_state,
                                        mb.starts).mean()
        weighted = config.lam * penalty if penalty is not None else None
        keep = weighted is not None and weighted.requires_grad
        ppo = _norm(torch.autograd.grad(loss, params, retain_graph=keep, allow_unused=True))
        if weighted is None:
            return GradientNorms(ppo, math.nan)
        if not weighted.requires_grad:  # a penalty that does not depend on the weights
            return GradientNorms(ppo, 0.0)
        return GradientNorms(ppo, _norm(torch.autograd.grad(weighted, params,
                                                             allow_unused=True)))
