"""Eq. 4 and its readings (kind 'contractive'): the Jacobian of a target (z * z, z or
log pi) with respect to the input, its norm, how the norms of a minibatch are reduced and
which Jacobian is taken. docs/regularizers.md lists them, with what they measure.

The paper's reading (z * z, Frobenius, mean of per-step norms, current step with the past
state fixed) is the backend's ``contractive_norms`` (:mod:`strategies.contractive`, and
its kernel on the native backend): :func:`strategies.update.minibatch_terms` computes it
there, so this class is called for the paper's reading only when its optimizer is its own
(``ppo.regularizer.optimizer`` 'sgd' or 'adam'); it gives the same number.

Every reading is a function of one quantity per Jacobian taken, its squared Frobenius norm
q = ||J||_F^2 (:func:`squared_norms`), then of the norm and the reduction
(:func:`reduce_norms`):

* jacobian 'step': J_t = d y_t / d x_t with (h_{t-1}, c_{t-1}) as replayed, one per (t, b);
  'last': the same at t = T - 1 only, one per sequence b; 'history':
  J_t = [d y_t / d x_s for s <= t], the sensitivity of y_t to every input of its episode
  through the recurrence (the stored state before step 0 is held constant, a reset cuts
  the history), one per (t, b).
* target y: 'zz' (z * z), 'z', 'logpi' (log pi of the actor's head, dropout off).

The closed forms: for zz and z the step norms are :func:`strategies.contractive.cell_norms`
(for z with the factor 2 z of d(z * z)/dx = diag(2 z) dz/dx set to one). log pi's
Jacobians are d log pi_t / d z_t (autograd through the head, one pass per action) times
dz_t / dx_t from the gate coefficients. The history norms need no Jacobian of the whole
sequence either: with the state s_t = (h_t, c_t), A_t = d s_t / d s_{t-1} and
B_t = d s_t / d x_t (closed forms from the gates, :func:`state_jacobians`), the Gram
matrix G_t = sum_{s <= t} (d s_t / d x_s)(d s_t / d x_s)^T obeys
G_t = A_t G_{t-1} A_t^T + B_t B_t^T (G = 0 before step 0 and at a reset), and
q_t = tr(C_t G_t^{hh} C_t^T) with C_t = d y_t / d h_t. It is exact (no estimator) and costs
O(T B H^3), one sequential loop over the T steps (docs/regularizers.md has its time).
Gradients w.r.t. the actor's parameters are autograd's through all of it (the gates, the
replay that produced h_{t-1}, c_0 and the head); tests/test_regularizer_readings.py checks
values and gradients of all 54 readings against autograd Jacobians of the whole sequence.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from strategies.contractive import cell_norms, contractive_norms, lstm_gates
from strategies.networks import RecurrentNet
from strategies.regularizers import Outputs, Regularizer
from strategies.regularizers.step_local import log_policy

__all__ = ["PAPER", "ContractiveReading", "StateJacobians", "reduce_norms", "squared_norms",
           "state_jacobians"]

# Where a squared norm is exactly zero, the square root's gradient would be infinite: as
# strategies.contractive.cell_norms does, clamp first.
_TINY = 1e-20
# (target, norm, reduction, jacobian) of the paper's reading
PAPER = ("zz", "frobenius", "mean", "step")


class ContractiveReading(Regularizer):
    """Eq. 4 in the reading ``config`` names (target, norm, reduction, jacobian)."""

    def penalty(self, actor: RecurrentNet, mb, out: Outputs) -> torch.Tensor:
        cfg = self.config
        if (cfg.target, cfg.norm, cfg.reduction, cfg.jacobian) == PAPER:
            # the backend's reference function, to the bit
            return contractive_norms(actor.lstm, mb.x, out.z, mb.actor_state,
                                     mb.starts).mean()
        if cfg.target in ("zz", "z") and cfg.jacobian in ("step", "last"):
            norms = _closed_form_norms(actor.lstm, mb, out.z, cfg.target, cfg.jacobian)
            return reduce_norms(norms, cfg.norm, cfg.reduction, squared=False)
        return reduce_norms(squared_norms(actor, mb, out.z, cfg.target, cfg.jacobian),
                            cfg.norm, cfg.reduction)


def reduce_norms(values: torch.Tensor, norm: str, reduction: str, squared: bool = True
                 ) -> torch.Tensor:
    """The penalty (0-d) from one value per Jacobian taken, ``values`` (any shape):
    squared Frobenius norms q = ||J||_F^2 (``squared``) or the norms ||J||_F themselves.

    norm 'frobenius' / 'squared' x reduction 'mean' (of the per-Jacobian norms), 'batch'
    (the norm of all the Jacobians stacked: sqrt(sum q), or sum q when squared) and 'sum'.
    squared + batch and squared + sum are the same number (both sum q).
    """
    q = values if squared else values.square()
    if norm == "squared":
        return q.mean() if reduction == "mean" else q.sum()
    if reduction == "batch":
        return q.sum().clamp_min(_TINY).sqrt()
    n = q.clamp_min(_TINY).sqrt() if squared else values
    return n.mean() if reduction == "mean" else n.sum()


def _closed_form_norms(lstm: nn.LSTM, mb, z: torch.Tensor, target: str, jacobian: str
                       ) -> torch.Tensor:
    """||d y_t / d x_t||_F for y = z * z or z: (T, B) for 'step', (1, B) for 'last'."""
    p = lstm_gates(lstm, mb.x, z, mb.actor_state, mb.starts)
    if jacobian == "last":
        p, z = {k: v[-1:] for k, v in p.items()}, z[-1:]
    # cell_norms is ||diag(2 z) dz/dx||_F: with 1/2 in place of z it is ||dz/dx||_F
    return cell_norms(p, z if target == "zz" else torch.full_like(z, 0.5),
                      lstm.weight_ih_l0)  # type: ignore[arg-type]  # torch types nn.LSTM's weights Tensor | Module


@dataclass
class StateJacobians:
    """The LSTM step s_t = (h_t, c_t) = step(s_{t-1}, x_t) differentiated, per (t, b).

    Attributes:
        rows: (T, B, 2H, H) d s_t / d h_{t-1} (h's rows, then c's).
        diag: (T, B, 2H) d s_t / d c_{t-1}, two stacked diagonal (H, H) blocks: their
            diagonals, o (1 - tanh^2 c_t) f_t for h's rows, f_t for c's.
        inputs: (T, B, 2H, F) d s_t / d x_t.
    """

    rows: torch.Tensor
    diag: torch.Tensor
    inputs: torch.Tensor

    @property
    def dz_dx(self) -> torch.Tensor:
        """(T, B, H, F) d z_t / d x_t (z_t = h_t), the step Jacobian."""
        return self.inputs[..., : self.inputs.shape[-2] // 2, :]


def state_jacobians(lstm: nn.LSTM, p: dict[str, torch.Tensor], recurrent: bool = True
                    ) -> StateJacobians:
    """A_t = d s_t / d s_{t-1} and B_t = d s_t / d x_t from the cells ``p`` of a run
    (:func:`strategies.contractive.lstm_gates`), differentiable in the weights and the
    cells; ``recurrent`` False: B_t only (``rows`` and ``diag`` empty). With the gate
    pre-activations P_k = W_ih,k x_t + W_hh,k h_{t-1} + b_k:

        dc_t = f dc_{t-1} + sum_k beta_k dP_k,  beta = (g i (1-i), c_{t-1} f (1-f),
                                                       i (1-g^2), 0)
        dh_t = gamma dc_t + delta dP_o,          gamma = o (1 - tanh^2 c_t),
                                                 delta = tanh(c_t) o (1-o)
    """
    i, f, g, o, c_prev = p["i"], p["f"], p["g"], p["o"], p["c_prev"]
    tc = torch.tanh(p["c"])
    gamma = o * (1.0 - tc * tc)
    delta = tc * o * (1.0 - o)
    beta = torch.stack([g * i * (1.0 - i), c_prev * f * (1.0 - f), i * (1.0 - g * g)], -2)
    hidden = i.shape[-1]
    w_ih = lstm.weight_ih_l0.view(4, hidden, -1)  # type: ignore[operator]  # torch types nn.LSTM's weights Tensor | Module
    w_hh = lstm.weight_hh_l0.view(4, hidden, hidden)  # type: ignore[operator]  # as above

    def blocks(w: torch.Tensor) -> torch.Tensor:
        """d(h_t; c_t) / d(v) for the gate weights ``w`` (4, H, V) acting on v."""
        dc = torch.einsum("tbkh,khv->tbhv", beta, w[:3])
        dh = gamma[..., None] * dc + delta[..., None] * w[3]
        return torch.cat([dh, dc], -2)

    if not recurrent:
        empty = i.new_empty(0)
        return StateJacobians(rows=empty, diag=empty, inputs=blocks(w_ih))
    return StateJacobians(rows=blocks(w_hh), diag=torch.cat([gamma * f, f], -1),
                          inputs=blocks(w_ih))


def _head_jacobian(actor: RecurrentNet, z: torch.Tensor, pos: torch.Tensor | None
                   ) -> torch.Tensor:
    """d log pi / d z per cell, (..., A, H), for LSTM outputs ``z`` (..., H) that are part
    of the replay's graph (the rows stay differentiable in the head and in z)."""
    logp = log_policy(actor, z, pos)
    rows = [torch.autograd.grad(logp[..., a].sum(), z, create_graph=True,
                                retain_graph=True)[0] for a in range(logp.shape[-1])]
    return torch.stack(rows, -2)


def squared_norms(actor: RecurrentNet, mb, z: torch.Tensor, target: str, jacobian: str
                  ) -> torch.Tensor:
    """q = ||J||_F^2 of each Jacobian the reading takes: (T, B) for 'step' and 'history',
    (1, B) for 'last'; ``z`` (T, B, H) the replay's LSTM outputs on the minibatch ``mb``
    (:class:`strategies.update.Minibatch`), ``target`` 'zz', 'z' or 'logpi'."""
    p = lstm_gates(actor.lstm, mb.x, z, mb.actor_state, mb.starts)
    if jacobian == "last":
        p, z = {k: v[-1:] for k, v in p.items()}, z[-1:]
    pos = mb.pos if mb.pos is None or jacobian != "last" else mb.pos[-1:]
    jac = state_jacobians(actor.lstm, p, recurrent=jacobian == "history")
    if target == "logpi":
        head = _head_jacobian(actor, z, pos)                # (T, B, A, H)
    if jacobian != "history":
        if target == "logpi":
            return (head @ jac.dz_dx).square().sum((-2, -1))
        dz = jac.dz_dx.square().sum(-1)                     # (T, B, H) |row h|^2
        return (4.0 * z.square() * dz if target == "zz" else dz).sum(-1)
    return _history_squared_norms(jac, mb.starts, head if target == "logpi" else
                                  z.square() if target == "zz" else None)


def _history_squared_norms(jac: StateJacobians, starts: torch.Tensor,
                           weights: torch.Tensor | None) -> torch.Tensor:
    """q_t = tr(C_t G_t^{hh} C_t^T), (T, B), from the Gram recurrence
    G_t = A_t G_{t-1} A_t^T + B_t B_t^T; ``weights``: C_t (T, B, A, H) for log pi, z_t^2
    (T, B, H) for z * z (C_t = diag(2 z_t)), None for z (C_t = I)."""
    t_len, batch, hidden = jac.rows.shape[0], jac.rows.shape[1], jac.rows.shape[-1]
    # A reset before step t zeroes the state there: zeroing A_t drops G_{t-1}.
    keep = (~starts).to(jac.rows.dtype)
    rows = (jac.rows * keep[..., None, None]).unbind()
    # E_t = d s_t / d c_{t-1}, two stacked diagonals: (T, B, 2, H)
    diag = (jac.diag * keep[..., None]).view(t_len, batch, 2, hidden).unbind()
    noise = (jac.inputs @ jac.inputs.mT).unbind()             # B_t B_t^T
    # Unbound once, not indexed [t] in the loop: each step's backward would write a
    # whole (T, ...) gradient.
    c = [None] * t_len if weights is None else weights.unbind()
    gram = jac.rows.new_zeros(batch, 2 * hidden, 2 * hidden)  # G before step 0
    out = []
    for rows_t, diag_t, noise_t, c_t in zip(rows, diag, noise, c, strict=True):
        # A G A^T with A = [rows | E]: E M and M E^T are broadcasts, the two products
        # left (2H x H) @ (H x 2H), half the work of full (2H x 2H) ones.
        e_gram = (gram[:, None, hidden:] * diag_t[..., None]).reshape(gram.shape)
        a_gram = torch.baddbmm(e_gram, rows_t, gram[:, :hidden])
        a_gram_e = (a_gram[:, :, None, hidden:] * diag_t[:, None]).reshape(gram.shape)
        gram = torch.baddbmm(noise_t + a_gram_e, a_gram[..., :hidden], rows_t.mT)
        g_hh = gram[:, :hidden, :hidden]
        if c_t is None:
            out.append(torch.diagonal(g_hh, dim1=-2, dim2=-1).sum(-1))
        elif c_t.dim() == 2:
            out.append((4.0 * c_t * torch.diagonal(g_hh, dim1=-2, dim2=-1)).sum(-1))
        else:
            out.append(((c_t @ g_hh) * c_t).sum((-2, -1)))
    return torch.stack(out)
