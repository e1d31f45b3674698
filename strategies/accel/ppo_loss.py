"""The PPO loss of one minibatch and its gradient with respect to the logits and values,
in one C pass (src/ppo_loss_body.h): :func:`ppo_loss` for autograd callers,
:func:`loss_and_grad` for callers that run the backward themselves
(:mod:`strategies.accel.direct`).

Why: a minibatch is a few hundred steps, where each torch op costs microseconds of
dispatch and each autograd node more; the reference (:func:`strategies.ppo_loss.ppo_loss`,
plain ops and autograd) is about 25 ops forward and as many autograd nodes backward.

Loss (minimised), with n = T * B steps, p = softmax(logits), r = exp(logp - logp_old) the
ratio and A the advantage: ``-mean(min(r A, clip(r, 1 - eps, 1 + eps) A)) + c1
mean((values - returns)^2) - c2 mean(entropy)``; stats (5,) = (policy_loss, value_loss,
entropy, approx_kl = mean((r - 1) - log r), clip_fraction = mean(|r - 1| > eps)), not
differentiable. Any inf or NaN among the inputs makes the loss NaN.

See docs/accel.md.
"""

from __future__ import annotations

import math

import torch

from strategies.accel._loader import active


def loss_and_grad(logits: torch.Tensor, values: torch.Tensor, actions: torch.Tensor,
                  logp_old: torch.Tensor, advantages: torch.Tensor, returns: torch.Tensor,
                  clip_eps: float, c1: float, c2: float
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(loss 0-d, stats (5,), dL/dlogits (T, B, A), dL/dvalues (T, B)) without autograd:
    logits (T, B, A), values, logp_old, advantages, returns (T, B) CPU float32 / float64
    of one dtype, actions (T, B) integer. The same numbers as :func:`ppo_loss` and its
    backward."""
    dtype = logits.dtype
    n_act = logits.shape[-1]
    n = values.numel()
    for name, t in (("values", values), ("logp_old", logp_old), ("advantages", advantages),
                    ("returns", returns)):
        if t.dtype != dtype:
            raise TypeError(f"ppo loss: logits are {dtype}, {name} {t.dtype}: one dtype")
        if t.numel() != n:
            raise ValueError(f"ppo loss: {name} has {t.numel()} elements, values {n}")
    if logits.numel() != n * n_act or actions.numel() != n:
        raise ValueError(f"ppo loss: logits {tuple(logits.shape)}, actions "
                         f"{tuple(actions.shape)} for {n} steps")
    if not (logits.is_cpu and values.is_cpu and actions.is_cpu):
        raise ValueError("ppo loss: the tensors must be on the CPU")
    fns = active().fns(dtype)
    lg, val = logits.detach().contiguous(), values.detach().contiguous()
    act = actions.contiguous() if actions.dtype == torch.int64 else actions.to(torch.int64)
    ins = [t.detach().contiguous() for t in (logp_old, advantages, returns)]
    g_logits, g_values = torch.empty_like(lg), torch.empty_like(val)
    out = torch.empty(7, dtype=torch.float64)
    fns.ppo_loss(n, n_act, lg.data_ptr(), val.data_ptr(), act.data_ptr(),
                 *(t.data_ptr() for t in ins), float(clip_eps), float(c1), float(c2),
                 g_logits.data_ptr(), g_values.data_ptr(), out.data_ptr())
    res = out.numpy()
    if res[6] != 0:  # an inf or NaN in: the result is NaN, as the reference would give
        res[0] = math.nan
    terms = torch.from_numpy(res[:6]).to(dtype)
    return terms[0], terms[1:], g_logits, g_values


class _PPOLoss(torch.autograd.Function):
    """(loss, stats) from logits (T, B, A) and values (T, B), computed together with the
    loss's gradient in one C pass; the backward only scales the stored gradient."""

    @staticmethod
    def forward(ctx, logits, values, actions, logp_old, adv, returns, clip_eps: float,
                c1: float, c2: float):
        loss, stats, g_logits, g_values = loss_and_grad(logits, values, actions, logp_old,
                                                        adv, returns, clip_eps, c1, c2)
        ctx.grads = (g_logits, g_values)
        ctx.mark_non_differentiable(stats)
        return loss, stats

    @staticmethod
    def backward(ctx, grad_loss, _grad_stats):
        g_logits, g_values = ctx.grads
        return (g_logits * grad_loss, g_values * grad_loss, None, None, None, None, None,
                None, None)


def ppo_loss(logits: torch.Tensor, values: torch.Tensor, actions: torch.Tensor,
             logp_old: torch.Tensor, advantages: torch.Tensor, returns: torch.Tensor,
             clip_eps: float, c1: float, c2: float) -> tuple[torch.Tensor, torch.Tensor]:
    """PPO loss (0-d, differentiable in ``logits`` and ``values``) and its (5,)
    diagnostics (policy_loss, value_loss, entropy, approx_kl, clip_fraction); logits
    (T, B, A), the rest (T, B). See the module docstring."""
    return _PPOLoss.apply(logits, values, actions, logp_old, advantages, returns, clip_eps,
                          c1, c2)
