"""The penalty on an optimizer of its own (``[ppo.regularizer] optimizer = "sgd" | "adam"``).

With the paper's joint update the run's optimizer (RAdam or Adam) sees the gradient of
J = L_PPO + lam * L_reg as one vector and normalises it per weight: a small but consistent
penalty gradient next to a zero-mean policy gradient becomes a full-size step. To tell
that mechanism apart from the penalty itself, :class:`SplitStep` applies the two
gradients separately, both taken at the same weights theta (one replay of the minibatch):

1. the PPO loss's gradient over actor and critic, clipped to ``ppo.max_grad_norm`` (the
   rule of ``torch.nn.utils.clip_grad_norm_``) and applied by the run's optimizer, as
   :class:`strategies.update.AutogradStep` applies J's;
2. then the penalty's gradient lam * d L_reg / d theta_actor, not clipped, applied to the
   actor's parameters by plain SGD (theta <- theta - lr_pen * g) or by an Adam of its own
   (``torch.optim.Adam`` defaults, its own moments).

The penalty's learning rate is ``ppo.regularizer.lr`` (0: ``ppo.lr``) and follows the run's
schedule: each step it is lr_pen * (this update's lr / ``ppo.lr``), so the two step sizes
keep their ratio (with ``lr_schedule = "constant"`` it is fixed). Where there is no
penalty term (lam = 0, or a kind with none) the step is :class:`AutogradStep`'s.

It runs on the reference backend (:attr:`strategies.config.RegularizerConfig.is_paper` is
False for these optimizers, so :mod:`strategies.backend` picks the reference). A
checkpoint holds both optimizers' states (:meth:`SplitStep.state_dict`).
tests/test_regularizer_calibration.py checks it against AutogradStep at lam = 0, against a
step computed by hand with a penalty, and resume against an uninterrupted run.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from data_pipeline.errors import ConfigError
from strategies.config import PPOConfig
from strategies.networks import RecurrentNet
from strategies.update import Minibatch, NonFiniteLossError, Terms, check_finite

__all__ = ["SplitStep"]


class SplitStep:
    """One gradient step with the penalty on its own optimizer (see the module docstring);
    the interface of :class:`strategies.update.AutogradStep`.

    Args:
        actor, critic: the networks. config: the PPO config (optimizer, lr, clip, and
            ``regularizer.optimizer`` 'sgd' or 'adam', ``regularizer.lr``).
        loss_fn: ``(minibatch) -> Terms`` with ``Terms.ppo`` and ``Terms.penalty`` set
            (:func:`strategies.update.total_loss` sets them).
    Attributes:
        optimizer: the run's optimizer over actor and critic (the trainer sets its lr
            each update). penalty_optimizer: SGD or Adam over the actor's parameters.
        penalty_lr: the penalty's learning rate at the run's base lr ``ppo.lr``.
    """

    def __init__(self, actor: RecurrentNet, critic: RecurrentNet, config: PPOConfig,
                 loss_fn: Callable[[Minibatch], Terms]):
        reg = config.regularizer
        if reg.optimizer not in ("sgd", "adam"):
            raise ConfigError(f"SplitStep needs ppo.regularizer.optimizer 'sgd' or 'adam', "
                              f"got {reg.optimizer!r}")
        self.actor_params = list(actor.parameters())
        self.params = [*self.actor_params, *critic.parameters()]
        self.config, self.loss_fn = config, loss_fn
        opt = torch.optim.RAdam if config.optimizer == "radam" else torch.optim.Adam
        self.optimizer = opt(self.params, lr=config.lr)
        self.penalty_lr = reg.lr or config.lr
        pen = torch.optim.SGD if reg.optimizer == "sgd" else torch.optim.Adam
        self.penalty_optimizer = pen(self.actor_params, lr=self.penalty_lr)

    def __call__(self, mb: Minibatch, epoch: int) -> tuple[Terms, torch.Tensor]:
        """The step for one minibatch; returns its terms (``loss`` is J) and the PPO
        gradient's norm before clipping. Raises :class:`NonFiniteLossError` (nothing
        applied) on NaN/inf in the loss or either gradient."""
        terms = self.loss_fn(mb)
        ppo = terms.ppo if terms.ppo is not None else terms.loss
        penalty_grads = None
        if terms.penalty is not None and terms.penalty.requires_grad:
            # before the PPO backward frees the graph: both gradients at the same weights
            penalty_grads = torch.autograd.grad(terms.penalty, self.actor_params,
                                                retain_graph=True, allow_unused=True)
        self.optimizer.zero_grad(set_to_none=False)
        ppo.backward()
        max_norm = self.config.max_grad_norm
        if max_norm > 0:
            grad_norm = torch.nn.utils.clip_grad_norm_(self.params, max_norm)
        else:
            grad_norm = torch.linalg.vector_norm(
                torch.stack([torch.linalg.vector_norm(p.grad) for p in self.params]))
        check_finite(terms, grad_norm, epoch)
        if penalty_grads is not None:
            norm = torch.linalg.vector_norm(torch.stack(
                [torch.linalg.vector_norm(g) for g in penalty_grads if g is not None]
                or [torch.zeros(())]))
            if not bool(torch.isfinite(norm)):
                raise NonFiniteLossError(
                    f"non-finite penalty gradient norm ({float(norm)}) at epoch {epoch}; "
                    "the update was not applied (try a lower ppo.regularizer.lr)")
        self.optimizer.step()
        if penalty_grads is not None:
            scale = self.optimizer.param_groups[0]["lr"] / self.config.lr
            for group in self.penalty_optimizer.param_groups:
                group["lr"] = self.penalty_lr * scale
            for p, g in zip(self.actor_params, penalty_grads, strict=True):
                if p.grad is None:
                    p.grad = torch.zeros_like(p)
                if g is None:
                    p.grad.zero_()
                else:
                    p.grad.copy_(g)
            self.penalty_optimizer.step()
        return terms, grad_norm

    def state_dict(self) -> dict:
        """The run's optimizer state in ``torch.optim``'s per-parameter format, with the
        penalty optimizer's under ``"penalty"``."""
        return {**self.optimizer.state_dict(), "penalty": self.penalty_optimizer.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        if "penalty" not in state:
            raise ConfigError("this optimizer state has no penalty optimizer (it was saved "
                              "with ppo.regularizer.optimizer = 'joint'): continue it with "
                              "that setting")
        self.optimizer.load_state_dict({k: v for k, v in state.items() if k != "penalty"})
        self.penalty_optimizer.load_state_dict(state["penalty"])
