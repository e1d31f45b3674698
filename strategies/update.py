"""One gradient step of recurrent PPO: a minibatch of whole env sequences in, the clipped
optimizer step of both networks out.

:func:`minibatch_terms` is the loss of one minibatch (both networks replayed, the PPO loss,
the contractive penalty) and :func:`total_loss` the ONE place where its terms are summed
into the minimised J; every backend's loss goes through it. :class:`AutogradStep` is the
reference step: J, ``J.backward()``, the global gradient-norm clip and the optimizer. A
backend may supply another step with the same interface (the compiled one of
:mod:`strategies.accel` keeps all parameters in one flat buffer and can write the whole
gradient without autograd); it must apply the same update up to float rounding, and it
mirrors this file: editing it sends backend 'auto' to this reference
(:mod:`strategies.accel.mirrors`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch

from strategies.config import PPOConfig
from strategies.networks import LSTMState, RecurrentNet
from strategies.ppo_loss import STAT_NAMES
from strategies.regularizers import Outputs, Regularizer
from strategies.rollout import Rollout


class NonFiniteLossError(FloatingPointError):
    """A loss became NaN or inf; the update that produced it was not applied."""


@dataclass
class Minibatch:
    """Whole env sequences of one rollout (time-major, B of its N columns)."""

    x: torch.Tensor  # (T, B, F)
    pos: torch.Tensor | None  # (T, B, P)
    starts: torch.Tensor  # (T, B) bool
    actor_state: LSTMState  # (B, H) each, before step 0
    critic_state: LSTMState
    actions: torch.Tensor  # (T, B) long
    logp: torch.Tensor  # (T, B) rollout log-probabilities
    advantages: torch.Tensor  # (T, B), normalised when configured
    returns: torch.Tensor  # (T, B)
    clip_eps: float  # this update's clipping epsilon (PPOConfig.clip_schedule)

    @classmethod
    def of(cls, ro: Rollout, idx: torch.Tensor, normalize: bool, clip_eps: float
           ) -> Minibatch:
        """The env columns ``idx`` of ``ro``."""
        adv = ro.advantages[:, idx]
        if normalize:
            adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        return cls(x=ro.x[:, idx], pos=ro.pos[:, idx] if ro.pos is not None else None,
                   starts=ro.starts[:, idx],
                   actor_state=(ro.actor_state[0][idx], ro.actor_state[1][idx]),
                   critic_state=(ro.critic_state[0][idx], ro.critic_state[1][idx]),
                   actions=ro.actions[:, idx], logp=ro.logp[:, idx], advantages=adv,
                   returns=ro.returns[:, idx], clip_eps=clip_eps)


@dataclass
class Terms:
    """One minibatch's loss and diagnostics (0-d tensors; ``stats`` (5,) as
    :data:`strategies.ppo_loss.STAT_NAMES`).

    ``ppo`` and ``penalty`` are J's two summands, differentiable, for a step that applies
    their gradients apart (:class:`strategies.regularizers.split_step.SplitStep`): the
    PPO loss, and lam * L_contractive (None without a penalty term). Where a backend
    writes the gradient by hand (the compiled direct path) they carry no graph."""

    loss: torch.Tensor  # J, differentiable
    stats: torch.Tensor
    contractive: torch.Tensor  # L_contractive (nan when lam = 0)
    contractive_ratio: torch.Tensor
    ppo: torch.Tensor | None = None  # the PPO loss, differentiable
    penalty: torch.Tensor | None = None  # lam * L_contractive, differentiable


def total_loss(ppo_loss: torch.Tensor, stats: torch.Tensor,
               contractive: torch.Tensor | None, lam: float) -> Terms:
    """The minimised loss of one minibatch, J = PPO loss + lam * L_contractive, with its
    diagnostics.

    Args:
        ppo_loss: the PPO loss (0-d), :func:`strategies.ppo_loss.ppo_loss`'s J.
        stats: its (5,) diagnostics. contractive: the penalty (0-d): the mean contractive
            norm (Eq. 4) or the configured regularizer's L_reg; None when ``lam == 0``
            (the baseline PPO: the penalty is not computed) or the regularizer has no
            penalty term (input noise, spectral normalisation).
        lam: the penalty's weight lambda.
    Returns: :class:`Terms` (``contractive`` nan and ``contractive_ratio`` 0 without the
        penalty; the ratio lam * L_contractive / |PPO loss| carries no gradient; ``ppo``
        and ``penalty`` the two summands of J, differentiable).
    The native direct path (:mod:`strategies.accel.direct`) writes the gradient of this
    sum by hand: d J / d ppo_loss = 1, d J / d contractive = lam (tests/test_accel_direct.py
    checks it against autograd through this function).
    """
    if contractive is None:
        nan = torch.tensor(math.nan, dtype=ppo_loss.dtype)
        return Terms(ppo_loss, stats, nan, torch.zeros((), dtype=ppo_loss.dtype),
                     ppo=ppo_loss)
    with torch.no_grad():
        ratio = lam * contractive / ppo_loss.abs().clamp_min(1e-12)
    penalty = lam * contractive
    return Terms(ppo_loss + penalty, stats, contractive.detach(), ratio, ppo=ppo_loss,
                 penalty=penalty)


def minibatch_terms(actor: RecurrentNet, critic: RecurrentNet, mb: Minibatch,
                    config: PPOConfig, ppo_loss: Callable, contractive_norms: Callable,
                    regularizer: Regularizer | None = None) -> Terms:
    """J of one minibatch (:func:`total_loss`): both networks replayed over its sequences,
    ``ppo_loss`` on their outputs, and, when ``config.lam > 0``, the penalty: the mean of
    ``contractive_norms`` on the actor LSTM (the functions of the running backend,
    :class:`strategies.backend.Backend`) for the paper's reading, else the
    ``regularizer``'s (:mod:`strategies.regularizers`: it may also change the replayed
    minibatch, :meth:`~strategies.regularizers.Regularizer.augment`)."""
    other = regularizer is not None and not regularizer.is_paper
    if other and config.lam != 0:
        mb = regularizer.augment(mb)  # type: ignore[union-attr]  # other implies not None
    logits, z = actor.forward_sequence(mb.x, mb.pos, mb.actor_state, mb.starts)
    values, _ = critic.forward_sequence(mb.x, mb.pos, mb.critic_state, mb.starts)
    loss, stats = ppo_loss(logits, values[..., 0], mb.actions, mb.logp, mb.advantages,
                           mb.returns, mb.clip_eps, config.c1, config.c2)
    penalty = None
    if config.lam != 0 and other:
        penalty = regularizer.penalty(  # type: ignore[union-attr]  # as above
            actor, mb, Outputs(logits, z, values[..., 0]))
    elif config.lam != 0:
        penalty = contractive_norms(actor.lstm, mb.x, z, mb.actor_state, mb.starts).mean()
    return total_loss(loss, stats, penalty, config.lam)


class AutogradStep:
    """One gradient step of both networks: ``loss.backward()``, the global norm clip (the
    rule of ``torch.nn.utils.clip_grad_norm_``) and the optimizer. Nothing is applied when
    the loss or the gradient norm is not finite.

    Args:
        actor, critic: the networks. config: the PPO config (optimizer, lr, clip).
        loss_fn: ``(minibatch) -> Terms``.
    """

    def __init__(self, actor: RecurrentNet, critic: RecurrentNet, config: PPOConfig,
                 loss_fn: Callable[[Minibatch], Terms]):
        self.params = [*actor.parameters(), *critic.parameters()]
        self.config, self.loss_fn = config, loss_fn
        opt = torch.optim.RAdam if config.optimizer == "radam" else torch.optim.Adam
        self.optimizer = opt(self.params, lr=config.lr)

    def __call__(self, mb: Minibatch, epoch: int) -> tuple[Terms, torch.Tensor]:
        """The step for one minibatch; returns its terms and the gradient norm before
        clipping. Raises :class:`NonFiniteLossError` (nothing applied) on NaN/inf."""
        terms = self.loss_fn(mb)
        self.optimizer.zero_grad(set_to_none=False)
        terms.loss.backward()
        max_norm = self.config.max_grad_norm
        if max_norm > 0:
            grad_norm = torch.nn.utils.clip_grad_norm_(self.params, max_norm)
        else:
            grad_norm = torch.linalg.vector_norm(
                torch.stack([torch.linalg.vector_norm(p.grad) for p in self.params]))
        check_finite(terms, grad_norm, epoch)
        self.optimizer.step()
        return terms, grad_norm

    def state_dict(self) -> dict:
        """The optimizer state in ``torch.optim``'s per-parameter format."""
        return self.optimizer.state_dict()

    def load_state_dict(self, state: dict) -> None:
        self.optimizer.load_state_dict(state)


def check_finite(terms: Terms, grad_norm: torch.Tensor, epoch: int) -> None:
    """Raise :class:`NonFiniteLossError` naming what is NaN/inf (one ``bool`` per step)."""
    with torch.no_grad():
        if bool(torch.isfinite(terms.loss + grad_norm)):
            return
        if not bool(torch.isfinite(terms.loss)):
            bad = {"loss": float(terms.loss.detach()),
                   **dict(zip(STAT_NAMES, terms.stats.tolist(), strict=True)),
                   "contractive": float(terms.contractive)}
            raise NonFiniteLossError(
                f"non-finite loss at epoch {epoch}: {bad}; the update was not applied "
                "(check the input data for NaN/inf, or try a lower learning rate)")
    raise NonFiniteLossError(
        f"non-finite gradient norm ({float(grad_norm)}) at epoch {epoch}; the update was "
        "not applied (try a lower learning rate)")
