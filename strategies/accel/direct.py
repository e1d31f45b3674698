"""The gradient of one PPO minibatch computed by hand from the C kernels' forward and
backward passes, without autograd.

Per minibatch, in order: the fused LSTM forward of both networks
(:func:`strategies.accel.lstm.forward_kept`), their fused MLP heads
(:func:`strategies.accel.mlp_head.forward_kept`), the PPO loss with its gradient on the
logits and values (:func:`strategies.accel.ppo_loss.loss_and_grad`), the contractive norms
and their backward when lambda > 0 (:func:`strategies.accel.contractive.run_norms`), then
the heads' backward and the LSTMs' backward, which WRITE every parameter's gradient into
its ``.grad`` (views of one flat gradient buffer): no autograd graph, no per-parameter
accumulation, no zeroing. These are the same C calls the autograd wrappers make, so both
give the same numbers up to the order of a few float additions.

Why: at CartPole's size (256 steps, 64 units) the autograd machinery around the kernels
(five Function nodes, sixteen gradient accumulations, the engine, contiguity and zeroing
ops) costs about as much as their arithmetic.

The networks are :class:`strategies.networks.RecurrentNet`: this module reads
``net.lstm`` (an ``nn.LSTM``), its head through
:func:`strategies.accel.mlp_head.fused_head_params` ((w1, b1, w2, b2, activation name) or
None) and ``net.pos_encoder`` (must be None). :func:`plan` says whether the
direct path applies (kernels available, no position encoder, no active dropout, the flat
layout it writes into); otherwise the caller uses autograd.

See docs/accel.md.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, cast

import torch

from strategies import accel
from strategies.accel import contractive, lstm, mlp_head
from strategies.accel.ppo_loss import loss_and_grad

if TYPE_CHECKING:
    from strategies.networks import RecurrentNet


@dataclass
class _NetPlan:
    """Where one network's gradients go: ``lstm_grad`` (4H (F + H + 1)) covers the flat
    gradient of weight_ih, weight_hh and bias_ih in that order (``w_ih_grad``,
    ``b_ih_grad`` are views of the first and last part), ``b_hh_grad`` the second bias;
    ``head`` (w1, b1, w2, b2, activation) the head's parameters, ``head_grads`` their
    gradient views."""

    net: RecurrentNet
    lstm_grad: torch.Tensor
    b_ih_grad: torch.Tensor
    b_hh_grad: torch.Tensor
    w_ih_grad: torch.Tensor
    head: tuple
    head_grads: tuple[torch.Tensor, ...]


def _net_plan(net: RecurrentNet, dtype: torch.dtype) -> _NetPlan | None:
    module = net.lstm
    head = mlp_head.fused_head_params(net)
    if head is None or not module.bias or net.pos_encoder is not None:
        return None
    w_ih, w_hh = module.weight_ih_l0, module.weight_hh_l0
    b_ih, b_hh = module.bias_ih_l0, module.bias_hh_l0
    params: list[torch.Tensor] = [w_ih, w_hh, b_ih, b_hh, *head[:4]]  # type: ignore[list-item]  # torch types nn.LSTM's weights Tensor | Module
    if {id(p) for p in net.parameters()} != {id(p) for p in params}:
        return None  # parameters this path does not know about
    grads = cast("list[torch.Tensor]", [p.grad for p in params])  # a None is refused below
    if any(g is None or not g.is_contiguous() or g.dtype != dtype for g in grads):
        return None
    if not all(p.dtype == dtype and p.is_contiguous() and p.is_cpu for p in params):
        return None
    # weight_ih, weight_hh, bias_ih gradients back to back: the LSTM writes them in one go.
    item = grads[0].element_size()
    first = grads[0].data_ptr()
    if (grads[1].data_ptr() != first + grads[0].numel() * item
            or grads[2].data_ptr() != grads[1].data_ptr() + grads[1].numel() * item):
        return None
    n = grads[0].numel() + grads[1].numel() + grads[2].numel()
    lstm_grad = grads[0].view(-1).as_strided((n,), (1,))
    return _NetPlan(net, lstm_grad, grads[2], grads[3], grads[0], head, tuple(grads[4:]))


@dataclass
class DirectGradient:
    """Computes one minibatch's loss and writes its gradient (see the module docstring)."""

    actor: _NetPlan
    critic: _NetPlan
    lam: float

    def __call__(self, x: torch.Tensor, starts: torch.Tensor, actor_state, critic_state,
                 actions: torch.Tensor, logp: torch.Tensor, advantages: torch.Tensor,
                 returns: torch.Tensor, clip_eps: float, c1: float, c2: float
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """The PPO loss (0-d, without the penalty), diagnostics (5,) and the contractive
        term (0-d mean of the norms; None when lambda is 0) of one minibatch: x (T, B, F),
        starts (T, B) bool, states (h0, c0) each (B, H), the rest (T, B). The gradient of
        ``loss + lam * contractive`` is WRITTEN into the networks' ``.grad`` views."""
        starts = (starts if starts.dtype == torch.bool and starts.is_contiguous()
                  else starts.to(torch.bool).contiguous())
        a, c = self.actor, self.critic
        ka = lstm.forward_kept(a.net.lstm, x, starts, *actor_state)
        kc = lstm.forward_kept(c.net.lstm, x, starts, *critic_state)
        logits, keep_a = mlp_head.forward_kept(ka.z, *a.head)
        values, keep_c = mlp_head.forward_kept(kc.z, *c.head)
        loss, stats, g_logits, g_values = loss_and_grad(
            logits, values[..., 0], actions, logp, advantages, returns, clip_eps, c1, c2)
        contr = g_act = g_c = None
        if self.lam > 0:
            norms, saved = contractive.run_norms(ka.act, ka.c, ka.tc, ka.z, ka.c0, starts,
                                                 a.net.lstm.weight_ih_l0)  # type: ignore[arg-type]  # torch types nn.LSTM's weights Tensor | Module
            contr = norms.mean()
            g_act, g_c, g_z_contr, _, g_w = contractive.run_norms_backward(
                saved, torch.full_like(norms, self.lam / norms.numel()))
        for plan_, kept, keep, grad_out, g_act_, g_c_ in (
                (a, ka, keep_a, g_logits, g_act, g_c),
                (c, kc, keep_c, g_values.view(values.shape), None, None)):
            w1, _, w2, _, act = plan_.head
            gz = torch.empty_like(kept.z)
            mlp_head.backward_into(kept.z, w1, w2, keep, grad_out, act, gz,
                                   *plan_.head_grads)
            if g_act_ is not None:
                gz += g_z_contr
            lstm.backward_into(plan_.net.lstm, kept, gz, g_act_, g_c_, plan_.lstm_grad)
            plan_.b_hh_grad.copy_(plan_.b_ih_grad)
        if self.lam > 0:
            a.w_ih_grad += g_w
        return loss, stats, contr


def plan(actor: RecurrentNet, critic: RecurrentNet, x: torch.Tensor, lam: float,
         n_flat: int) -> DirectGradient | None:
    """The direct path for these networks and input, or None where it does not apply (no
    kernels, ``x`` not a CPU float32/float64 tensor, a position encoder or an active
    dropout, gradients that are not views of one flat buffer of ``n_flat`` elements
    covering every parameter)."""
    if not accel.supports(x):
        return None
    a, c = _net_plan(actor, x.dtype), _net_plan(critic, x.dtype)
    if a is None or c is None:
        return None
    n = sum(p.numel() for net in (actor, critic) for p in net.parameters())
    if n != n_flat:
        return None
    return DirectGradient(a, c, lam)
