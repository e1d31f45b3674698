"""The actor's outputs at each step as functions of that step's input alone, the past state
held at its replayed value: what a per-step Jacobian d(.)_t / dx_t differentiates.

:func:`step_local` returns a leaf copy of the inputs, ``x`` (T, B, F), and z_t recomputed
from it with h_{t-1} and c_{t-1} taken from the replay: z_t depends on x_t only through
the current step's gates, so ``torch.autograd.grad(z[..., k].sum(), x)`` is column k of
every step's Jacobian at once (the (t, b) cells are independent in ``x``). The past state
is not detached: a penalty built from these Jacobians (``create_graph=True``) has the
gradient the closed form of :mod:`strategies.contractive` has, through the gates, through
h_{t-1} into the replay and through c_0.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from strategies.contractive import gate_preactivations, lstm_gates
from strategies.networks import RecurrentNet
from strategies.regularizers import dropout_off


@dataclass
class StepLocal:
    """Attributes: x (T, B, F) the leaf inputs; z (T, B, H) the LSTM outputs recomputed
    from them (equal to the replay's up to float rounding)."""

    x: torch.Tensor
    z: torch.Tensor


def step_local(actor: RecurrentNet, mb, z: torch.Tensor) -> StepLocal:
    """z_t as a function of x_t alone for the minibatch ``mb``
    (:class:`strategies.update.Minibatch`) whose replay gave the LSTM outputs ``z``
    (T, B, H)."""
    lstm = actor.lstm
    cells = lstm_gates(lstm, mb.x, z, mb.actor_state, mb.starts)
    keep = (~mb.starts).to(z.dtype)[..., None]
    h_prev = torch.cat([mb.actor_state[0][None], z[:-1]]) * keep
    x = mb.x.detach().clone().requires_grad_(True)
    i, f, g, o = gate_preactivations(lstm, x, h_prev).chunk(4, dim=-1)
    i, f, g, o = torch.sigmoid(i), torch.sigmoid(f), torch.tanh(g), torch.sigmoid(o)
    c = f * cells["c_prev"] + i * g
    return StepLocal(x, o * torch.tanh(c))


def log_policy(actor: RecurrentNet, z: torch.Tensor, pos: torch.Tensor | None
               ) -> torch.Tensor:
    """log pi (..., A) of the actor's head on LSTM outputs ``z`` (..., H), dropout off."""
    with dropout_off(actor):
        return torch.log_softmax(actor.head_out(z, pos), dim=-1)


def input_jacobian_columns(y: torch.Tensor, x: torch.Tensor, create_graph: bool = True
                           ) -> torch.Tensor:
    """Per-step Jacobians dy_t / dx_t, (T, B, K, F), of a step-local ``y`` (T, B, K) (each
    cell a function of the same cell of ``x`` (T, B, F) only): one backward pass per
    output coordinate k."""
    rows = [torch.autograd.grad(y[..., k].sum(), x, create_graph=create_graph,
                                retain_graph=True)[0] for k in range(y.shape[-1])]
    return torch.stack(rows, dim=-2)
