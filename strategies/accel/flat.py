"""The native backend's gradient step: all parameters in one flat buffer, the gradient
written by hand where every part has a kernel, one fused optimizer kernel.

It applies the same update as :class:`strategies.update.AutogradStep` (the reference) up to
float rounding (tests/test_accel_direct.py, tests/test_checkpoint_compat.py), with three
differences in how:

* :class:`FlatParameters`: every parameter of both networks is a view of one flat buffer
  and its ``.grad`` a view of another, so the gradient norm, the clip, the zeroing and the
  optimizer are one op each instead of one per parameter (16 for the CartPole networks).
* Where the networks allow it (the CartPole shape: no position encoder, no active dropout),
  :mod:`strategies.accel.direct` writes the whole minibatch gradient into the flat buffer
  from the kernels' forward and backward passes, without an autograd graph; elsewhere the
  minibatch's loss runs through autograd (over the kernels' autograd Functions).
* Adam is torch's fused Adam on the one flat tensor, called as the two kernels its
  ``step()`` runs (:func:`fused_adam_step`, bitwise equal); RAdam has no fused kernel and
  runs its single-tensor loop on the flat tensor.

Checkpoints keep ``torch.optim``'s per-parameter optimizer format, so a run saved on one
backend loads on the other.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, cast

import torch

from strategies.accel import direct
from strategies.config import PPOConfig
from strategies.networks import RecurrentNet
from strategies.update import Minibatch, Terms, check_finite, total_loss


class FlatParameters:
    """Parameters that live in one flat buffer, and their gradients in another.

    Each parameter's ``data`` becomes a view of ``param`` (1-D, all parameters in order)
    and its ``grad`` a view of ``grad``: autograd accumulates into an existing ``.grad``
    in place, so after :meth:`zero` and ``backward()`` the flat gradient is complete. The
    optimizer updates ``param`` in place, which does not bump the parameters' own version
    counters (the LSTM step's cached weight layout is keyed on them): call :meth:`stepped`
    after each step. Module ``state_dict`` tensors are views of the shared buffer too:
    ``torch.save`` of one network alone stores the whole buffer.
    """

    def __init__(self, params: list[torch.nn.Parameter]):
        self.shapes = [p.shape for p in params]
        self.sizes = [p.numel() for p in params]
        total = sum(self.sizes)
        data = torch.empty(total, dtype=params[0].dtype)
        self.grad = torch.zeros(total, dtype=params[0].dtype)
        for p, d, g in zip(params, data.split(self.sizes), self.grad.split(self.sizes),
                           strict=True):
            d.copy_(p.detach().reshape(-1))
            p.data = d.view(p.shape)
            p.grad = g.view(p.shape)
        self.param = torch.nn.Parameter(data)  # shares the storage
        self.param.grad = self.grad
        self.params = params
        self._grad_views = cast("list[torch.Tensor]", [p.grad for p in params])  # set above

    def attach(self) -> None:
        """(Re)make every ``.grad`` a view of the buffer, e.g. after something set them to
        None (``zero_grad()``)."""
        for p, v in zip(self.params, self._grad_views, strict=True):
            if p.grad is None or p.grad.data_ptr() != v.data_ptr():
                p.grad = v

    def zero(self) -> None:
        self.grad.zero_()

    def stepped(self) -> None:
        """Bump the parameters' version counters after ``param`` changed in place."""
        torch.autograd.graph.increment_version(self.params)

    def per_parameter_state(self, flat: dict) -> dict:
        """``optimizer.state_dict()`` of the flat parameter -> that of the list."""
        group = {**flat["param_groups"][0], "params": list(range(len(self.sizes)))}
        state: dict = {}
        for key, val in flat["state"].get(0, {}).items():
            split = torch.is_tensor(val) and val.dim() == 1  # else a scalar such as step
            parts = val.split(self.sizes) if split else [val] * len(self.sizes)
            for i, (part, shape) in enumerate(zip(parts, self.shapes, strict=True)):
                state.setdefault(i, {})[key] = (
                    part.reshape(shape).clone() if split
                    else part.clone() if torch.is_tensor(part) else part)
        return {"state": state, "param_groups": [group]}

    def flat_state(self, per_param: dict) -> dict:
        """Inverse of :meth:`per_parameter_state`."""
        groups = per_param["param_groups"]
        if len(groups) != 1 or len(groups[0]["params"]) != len(self.sizes):
            raise ValueError(f"optimizer state for {len(groups[0]['params'])} parameters "
                             f"in {len(groups)} groups; expected {len(self.sizes)} in 1")
        state = per_param["state"]
        flat = {}
        if state:
            ids = groups[0]["params"]
            for key, first in state[ids[0]].items():
                if torch.is_tensor(first) and first.shape == self.shapes[0]:
                    flat[key] = torch.cat([state[i][key].reshape(-1) for i in ids])
                else:
                    flat[key] = first.clone() if torch.is_tensor(first) else first
        return {"state": {0: flat} if flat else {},
                "param_groups": [{**groups[0], "params": [0]}]}


def clip_grad_norm(grad: torch.Tensor, max_norm: float) -> torch.Tensor:
    """L2 norm of the flat gradient ``grad`` (0-d tensor); scales it in place to at most
    ``max_norm`` when ``max_norm > 0``, by the rule of ``torch.nn.utils.clip_grad_norm_``
    (factor max_norm / (norm + 1e-6), capped at 1)."""
    norm = torch.linalg.vector_norm(grad)
    if max_norm > 0:
        grad.mul_((max_norm / (norm + 1e-6)).clamp_(max=1.0))
    return norm


def fused_adam_step(optimizer: torch.optim.Optimizer, param: torch.nn.Parameter) -> None:
    """``optimizer.step()`` of a fused Adam over the single tensor ``param``, run as the two
    kernels that step runs (the step counter, the fused update) without its Python
    machinery, which costs more than the update itself at these sizes. The same numbers
    bit for bit (tests). Falls back to ``step()`` for the first step (which creates the
    state), for options the direct call does not cover, and where torch has no
    ``_fused_adam_``."""
    group = optimizer.param_groups[0]
    state = optimizer.state.get(param)
    if (not state or not group.get("fused") or group["amsgrad"] or group["maximize"]
            or group.get("decoupled_weight_decay") or torch.is_tensor(group["lr"])
            or not hasattr(torch, "_fused_adam_") or len(optimizer.param_groups) != 1):
        optimizer.step()
        return
    beta1, beta2 = group["betas"]
    steps = [state["step"]]
    torch._foreach_add_(steps, 1)
    torch._fused_adam_([param], [param.grad], [state["exp_avg"]], [state["exp_avg_sq"]],  # type: ignore[list-item]  # the first step() (above) made the grad
                       [], steps, amsgrad=False, lr=group["lr"], beta1=beta1, beta2=beta2,
                       weight_decay=group["weight_decay"], eps=group["eps"], maximize=False,
                       grad_scale=None, found_inf=None)


class FlatStep:
    """The native gradient step (see the module docstring); the interface of
    :class:`strategies.update.AutogradStep`."""

    def __init__(self, actor: RecurrentNet, critic: RecurrentNet, config: PPOConfig,
                 loss_fn: Callable[[Minibatch], Terms]):
        self.actor, self.critic, self.config, self.loss_fn = actor, critic, config, loss_fn
        self.flat = FlatParameters([*actor.parameters(), *critic.parameters()])
        # RAdam has no fused kernel: its single-tensor loop on one tensor is as cheap as
        # foreach. Adam: torch's fused CPU kernel (torch >= 2.4), else the loop.
        self._opt_kw: dict[str, Any] = ({"foreach": False} if config.optimizer == "radam"
                                        else {"fused": True})
        opt_class = torch.optim.RAdam if config.optimizer == "radam" else torch.optim.Adam
        try:
            self.optimizer = opt_class([self.flat.param], lr=config.lr, **self._opt_kw)
        except RuntimeError:
            self._opt_kw = {"foreach": False}
            self.optimizer = opt_class([self.flat.param], lr=config.lr, **self._opt_kw)
        self._plans: dict = {}  # (dtype, actor mode, critic mode) -> direct plan or None

    def _direct(self, mb: Minibatch):
        key = (mb.x.dtype, self.actor.training, self.critic.training)
        if key not in self._plans:
            self._plans[key] = direct.plan(self.actor, self.critic, mb.x, self.config.lam,
                                           self.flat.grad.numel())
        return self._plans[key]

    def __call__(self, mb: Minibatch, epoch: int) -> tuple[Terms, torch.Tensor]:
        cfg = self.config
        self.flat.attach()
        plan = self._direct(mb) if mb.pos is None else None
        if plan is not None:  # the gradient written by hand into flat.grad
            loss, stats, contractive = plan(
                mb.x, mb.starts, mb.actor_state, mb.critic_state, mb.actions, mb.logp,
                mb.advantages, mb.returns, mb.clip_eps, cfg.c1, cfg.c2)
            terms = total_loss(loss, stats, contractive, cfg.lam)
        else:
            terms = self.loss_fn(mb)
            self.flat.zero()
            terms.loss.backward()
        grad_norm = clip_grad_norm(self.flat.grad, cfg.max_grad_norm)
        check_finite(terms, grad_norm, epoch)
        if cfg.optimizer == "adam":
            fused_adam_step(self.optimizer, self.flat.param)
        else:
            self.optimizer.step()
        self.flat.stepped()
        return terms, grad_norm

    def state_dict(self) -> dict:
        """The optimizer state in ``torch.optim``'s per-parameter format."""
        return self.flat.per_parameter_state(self.optimizer.state_dict())

    def load_state_dict(self, state: dict) -> None:
        self.optimizer.load_state_dict(self.flat.flat_state(state))
        for group in self.optimizer.param_groups:  # this kernel, whichever backend saved it
            group.update(self._opt_kw)

