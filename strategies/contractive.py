"""The contractive loss on the actor LSTM's output (paper Eq. 4), in closed form.

Per time step t, with h_{t-1} and c_{t-1} held fixed, the penalty is the Frobenius norm of
the Jacobian of the squared LSTM output z_t * z_t with respect to the current input x_t;
the loss is its mean over batch and time. PyTorch's gate order is (i, f, g, o):

    dc/dx = diag(c_{t-1} f (1-f)) W_f + diag(g i (1-i)) W_i + diag(i (1-g^2)) W_g
    dz/dx = diag(tanh(c_t) o (1-o)) W_o + diag(o (1 - tanh^2 c_t)) dc/dx
    d(z*z)/dx = diag(2 z_t) dz/dx

so row h of the (H, F) Jacobian is sum_k alpha_k[h] W_k[h, :] over the four gate blocks W_k
of ``weight_ih`` with per-unit coefficients alpha (T, B, H, 4): one small einsum, no
autograd Jacobian.

``nn.LSTM`` returns only the hidden outputs, so the gates are recomputed in one batched
matmul from the inputs and the previous outputs (h_{t-1} = z_{t-1}, or the stored state /
zero at a reset) and the cell states follow from the linear recurrence
c_t = f_t c_{t-1} + i_t g_t, evaluated by :class:`_LinearRecurrence` (one fused
``addcmul`` per step forward and one backward, measured cheap: see benchmarks/ppo_speed.py).
Gradients flow to all LSTM parameters through the gates, including through h_{t-1}.
"""

from __future__ import annotations

import torch
from torch import nn


class _LinearRecurrence(torch.autograd.Function):
    """c_t = a_t * c_{t-1} + u_t for t = 0..T-1 given c_{-1}; a, u: (T, B, H), c0: (B, H).

    A hand-written backward keeps it at one elementwise op per step each way (autograd of
    a Python loop would record several ops per step)."""

    @staticmethod
    def forward(ctx, a: torch.Tensor, u: torch.Tensor, c0: torch.Tensor) -> torch.Tensor:
        c = torch.empty_like(u)
        prev = c0
        for t in range(u.shape[0]):
            torch.addcmul(u[t], a[t], prev, out=c[t])
            prev = c[t]
        ctx.save_for_backward(a, c, c0)
        return c

    @staticmethod
    def backward(ctx, grad_c: torch.Tensor):
        a, c, c0 = ctx.saved_tensors
        g = torch.empty_like(grad_c)  # dL/dc_t including the path through later steps
        t_len = grad_c.shape[0]
        g[t_len - 1] = grad_c[t_len - 1]
        for t in range(t_len - 2, -1, -1):
            torch.addcmul(grad_c[t], a[t + 1], g[t + 1], out=g[t])
        prev = torch.cat([c0[None], c[:-1]], 0)
        grad_a = g * prev
        grad_c0 = a[0] * g[0]
        return grad_a, g, grad_c0


def linear_recurrence(a: torch.Tensor, u: torch.Tensor, c0: torch.Tensor) -> torch.Tensor:
    """c_t = a_t * c_{t-1} + u_t, returns c (T, B, H)."""
    return _LinearRecurrence.apply(a.contiguous(), u.contiguous(), c0.contiguous())


def lstm_internals(lstm: nn.LSTM, x: torch.Tensor, z: torch.Tensor,
                   state: tuple[torch.Tensor, torch.Tensor], starts: torch.Tensor
                   ) -> dict[str, torch.Tensor]:
    """Recompute gates and cell states of a single-layer ``lstm`` run.

    Args:
        x: (T, B, F) inputs; z: (T, B, H) the LSTM's outputs on them.
        state: (h0, c0) each (B, H), the state before step 0.
        starts: (T, B) bool, state zeroed before step t.
    Returns: dict with i, f, g, o, c (cell state c_t), c_prev (c_{t-1} after any reset),
        each (T, B, H).
    """
    if lstm.num_layers != 1 or lstm.bidirectional or lstm.batch_first:
        raise ValueError("the closed-form contractive loss supports a single-layer, "
                         "unidirectional, time-major nn.LSTM")
    h0, c0 = state
    keep = (~starts).to(x.dtype)[..., None]  # (T, B, 1)
    h_prev = torch.cat([h0[None], z[:-1]], 0) * keep
    gates = torch.addmm(lstm.bias_ih_l0 + lstm.bias_hh_l0,
                        x.reshape(-1, x.shape[-1]), lstm.weight_ih_l0.T)
    gates = gates.addmm_(h_prev.reshape(-1, h_prev.shape[-1]), lstm.weight_hh_l0.T)
    gates = gates.view(*z.shape[:2], 4, z.shape[-1])
    sig = torch.sigmoid(gates)  # the g slot is wasted, but one op beats a gather copy
    i, f, o = sig[:, :, 0], sig[:, :, 1], sig[:, :, 3]
    g = torch.tanh(gates[:, :, 2])
    a = f * keep  # a reset zeroes c_{t-1}
    c = linear_recurrence(a, i * g, c0)
    c_prev = torch.cat([c0[None], c[:-1]], 0) * keep
    return {"i": i, "f": f, "g": g, "o": o, "c": c, "c_prev": c_prev}


def contractive_norms(lstm: nn.LSTM, x: torch.Tensor, z: torch.Tensor,
                      state: tuple[torch.Tensor, torch.Tensor], starts: torch.Tensor
                      ) -> torch.Tensor:
    """Per-step Frobenius norms ||d(z_t * z_t)/dx_t||_F, shape (T, B) (Eq. 4).

    Arguments as :func:`lstm_internals`; ``z`` must be the LSTM's own output on ``x`` from
    ``state`` with ``starts`` resets (e.g. from :func:`strategies.networks.lstm_sequence`).
    """
    p = lstm_internals(lstm, x, z, state, starts)
    i, f, g, o, c, c_prev = p["i"], p["f"], p["g"], p["o"], p["c"], p["c_prev"]
    tc = torch.tanh(c)
    two_z = 2.0 * z
    dz_dc = two_z * o * (1.0 - tc * tc)  # d(z^2)/dc_t
    alphas = (
        dz_dc * g * i * (1.0 - i),            # W_i
        dz_dc * c_prev * f * (1.0 - f),       # W_f
        dz_dc * i * (1.0 - g * g),            # W_g
        two_z * tc * o * (1.0 - o),           # W_o
    )  # each (T, B, H)
    hidden = z.shape[-1]
    w = lstm.weight_ih_l0.view(4, hidden, -1).transpose(1, 2).contiguous()  # (4, F, H)
    # One (T, B, H) column of the Jacobian per input feature: F is tiny (3 or 4), and
    # elementwise multiply-adds with (H,) weight vectors beat a batched matmul of
    # T*B*H 1x4 @ 4xF products on a CPU.
    sq = None
    for j in range(w.shape[1]):
        col = alphas[0] * w[0, j] + alphas[1] * w[1, j] + alphas[2] * w[2, j] \
            + alphas[3] * w[3, j]
        sq = col.square() if sq is None else sq + col.square()
    # The clamp keeps the sqrt's gradient finite where the Jacobian is exactly zero.
    return sq.sum(-1).clamp_min(1e-20).sqrt()


def contractive_loss(lstm: nn.LSTM, x: torch.Tensor, z: torch.Tensor,
                     state: tuple[torch.Tensor, torch.Tensor], starts: torch.Tensor,
                     mask: torch.Tensor | None = None) -> torch.Tensor:
    """Eq. 4 averaged over batch and time (over ``mask`` (T, B) entries when given)."""
    norms = contractive_norms(lstm, x, z, state, starts)
    if mask is None:
        return norms.mean()
    m = mask.to(norms.dtype)
    return (norms * m).sum() / m.sum().clamp_min(1.0)
