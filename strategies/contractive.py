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


def _recurrence(a: torch.Tensor, u: torch.Tensor, c0: torch.Tensor) -> torch.Tensor:
    """c_t = a_t * c_{t-1} + u_t, no autograd: one fused multiply-add per step."""
    c = torch.empty_like(u)
    prev = c0
    for t in range(u.shape[0]):
        torch.addcmul(u[t], a[t], prev, out=c[t])
        prev = c[t]
    return c


class _LinearRecurrence(torch.autograd.Function):
    """c_t = a_t * c_{t-1} + u_t for t = 0..T-1 given c_{-1}; a, u: (T, B, H), c0: (B, H).

    A hand-written backward keeps it at one elementwise op per step each way (autograd of
    a Python loop would record several ops per step)."""

    @staticmethod
    def forward(ctx, a: torch.Tensor, u: torch.Tensor, c0: torch.Tensor) -> torch.Tensor:
        c = _recurrence(a, u, c0)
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


def contractive_norms_autograd(lstm: nn.LSTM, x: torch.Tensor, z: torch.Tensor,
                               state: tuple[torch.Tensor, torch.Tensor], starts: torch.Tensor
                               ) -> torch.Tensor:
    """The same closed form as :func:`contractive_norms`, written as plain tensor ops
    (autograd derives its backward): the readable reference of the fused version."""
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


def _gate_preacts(lstm: nn.LSTM, x: torch.Tensor, z: torch.Tensor, h0: torch.Tensor,
                  keep: torch.Tensor) -> torch.Tensor:
    """All gate pre-activations (T, B, 4, H) in one batched matmul (autograd-tracked)."""
    h_prev = torch.cat([h0[None], z[:-1]], 0) * keep
    gates = torch.addmm(lstm.bias_ih_l0 + lstm.bias_hh_l0,
                        x.reshape(-1, x.shape[-1]), lstm.weight_ih_l0.T)
    gates = gates.addmm(h_prev.reshape(-1, h_prev.shape[-1]), lstm.weight_hh_l0.T)
    return gates.view(*z.shape[:2], 4, z.shape[-1])


# The elementwise stages of the fused closed form, as pure functions so that they can run
# eagerly or compiled by torch.compile (which fuses each stage into a few C++ loops). The
# two cell-state recurrences stay outside: a Python loop of one fused op per step.

def _fwd_pre(P, keep):
    # Gate-major copies: every gate a contiguous (T, B, H) block from here on.
    sig = torch.sigmoid(P).permute(2, 0, 1, 3).contiguous()
    g = torch.tanh(P[:, :, 2])
    return sig, g, sig[1] * keep, sig[0] * g


def _fwd_post(sig, g, c, c0, keep, z, w):
    i, o = sig[0], sig[3]
    cp = torch.cat([c0[None], c[:-1]], 0) * keep
    tc = torch.tanh(c)
    d = 1.0 - tc * tc
    sgm = sig * (1.0 - sig)
    si, sf, so = sgm[0], sgm[1], sgm[3]
    sg = 1.0 - g * g
    two_z = 2.0 * z
    q = two_z * o * d
    alpha = torch.stack([q * g * si, q * cp * sf, q * i * sg, two_z * tc * so])
    # J_j = sum_k alpha_k W_k[:, j] for each input j (F is 3 or 4): (F, T, B, H)
    jac = torch.stack([alpha[0] * w[j, 0] + alpha[1] * w[j, 1] + alpha[2] * w[j, 2]
                       + alpha[3] * w[j, 3] for j in range(w.shape[0])])
    sq = jac.square().sum(dim=(0, 3))
    norms = sq.clamp_min(1e-20).sqrt()
    return norms, sq, cp, tc, d, sgm, sg, q, alpha, jac


def _bwd_pre(grad_n, norms, sq, sig, g, cp, tc, d, sgm, sg, q, z, keep, alpha, jac, w):
    i, f, o = sig[0], sig[1], sig[3]
    si, sf, so = sgm[0], sgm[1], sgm[3]
    s = torch.where(sq > 1e-20, grad_n / norms, torch.zeros_like(norms))[..., None]
    g_jac = jac * s  # dL/dJ_j = J_j * grad / n
    n_in = w.shape[0]
    # dL/d alpha_k = sum_j dL/dJ_j W_k[:, j]
    A = [sum(g_jac[j] * w[j, k] for j in range(n_in)) for k in range(4)]
    A_i, A_f, A_g, A_o = A
    two_z = 2.0 * z
    gq = A_i * g * si + A_f * cp * sf + A_g * i * sg  # dL/dq
    g_z = 2.0 * A_o * tc * so + 2.0 * gq * o * d
    g_o = A_o * two_z * tc * (1.0 - 2.0 * o) + gq * two_z * d
    g_c = (A_o * two_z * so - 2.0 * gq * two_z * o * tc) * d  # via tanh(c_t), direct
    g_i = A_i * q * g * (1.0 - 2.0 * i) + A_g * q * sg
    g_g = A_i * q * si - 2.0 * A_g * q * g * i
    g_f = A_f * q * cp * (1.0 - 2.0 * f)
    g_cp_keep = A_f * q * sf * keep  # dL/d c_{t-1}, through the reset mask
    g_c = g_c + torch.cat([g_cp_keep[1:], torch.zeros_like(g_cp_keep[:1])], 0)
    # dL/dW_k[h, j] = sum_{t,b} dL/dJ_j alpha_k  -> (4, H, F)
    grad_w = (alpha[:, None] * g_jac[None]).sum(dim=(2, 3)).transpose(1, 2)
    return grad_w, g_z, g_o, g_c, g_i, g_g, g_f, g_cp_keep


def _bwd_post(gc, a, cp, sig, g, sgm, sg, g_i, g_g, g_f, g_o, g_cp_keep):
    i = sig[0]
    g_f = g_f + gc * cp
    g_i = g_i + gc * g
    g_g = g_g + gc * i
    g_c0 = a[0] * gc[0] + g_cp_keep[0]
    grad_p = torch.stack([g_i * sgm[0], g_f * sgm[1], g_g * sg, g_o * sgm[3]], dim=2)
    return grad_p, g_c0


_EAGER = {"fwd_pre": _fwd_pre, "fwd_post": _fwd_post, "bwd_pre": _bwd_pre,
          "bwd_post": _bwd_post}
_stages: dict = dict(_EAGER)


def use_compiled_kernels(enabled: bool = True) -> None:
    """Run the elementwise stages through ``torch.compile`` (needs a C++ compiler; the first
    call per shape compiles for tens of seconds, later calls are several times faster)
    or eagerly (default)."""
    global _stages
    if not enabled:
        _stages = dict(_EAGER)
        return
    _stages = {k: torch.compile(fn, dynamic=False, fullgraph=True) for k, fn in _EAGER.items()}


def _reverse_recurrence(g_c: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
    """gc_t = g_c[t] + a[t+1] * gc_{t+1}: the adjoint of c_t = a_t c_{t-1} + u_t."""
    gc = torch.empty_like(g_c)
    t_len = g_c.shape[0]
    gc[t_len - 1] = g_c[t_len - 1]
    for t in range(t_len - 2, -1, -1):
        torch.addcmul(g_c[t], a[t + 1], gc[t + 1], out=gc[t])
    return gc


class _FusedContractive(torch.autograd.Function):
    """Per-step norms (T, B) from gate pre-activations P (T, B, 4, H), outputs z (T, B, H),
    c0 (B, H), keep (T, B, 1) and weight_ih (4H, F), with a hand-derived backward.

    Autograd of the plain formula records ~70 full-size ops; here the chain rule is
    written out once (verified against the vmap(jacfwd) oracle in
    tests/test_contractive.py) in four elementwise stages around the two cell-state loops.
    q = d(z^2)/dc_t; alpha_k = coefficients of W_k's rows in the Jacobian."""

    @staticmethod
    def forward(ctx, P, z, c0, keep, w_ih):
        hidden = z.shape[-1]
        w = w_ih.view(4, hidden, -1).permute(2, 0, 1).contiguous()  # (F, 4, H)
        sig, g, a, u = _stages["fwd_pre"](P, keep)
        c = _recurrence(a, u, c0)
        norms, sq, cp, tc, d, sgm, sg, q, alpha, jac = _stages["fwd_post"](
            sig, g, c, c0, keep, z, w)
        ctx.save_for_backward(sig, g, a, cp, tc, d, sgm, sg, q, z, keep, alpha, jac, norms,
                              sq, w)
        return norms

    @staticmethod
    def backward(ctx, grad_n):
        (sig, g, a, cp, tc, d, sgm, sg, q, z, keep, alpha, jac, norms, sq,
         w) = ctx.saved_tensors
        n_in, _, hidden = w.shape
        grad_w, g_z, g_o, g_c, g_i, g_g, g_f, g_cp_keep = _stages["bwd_pre"](
            grad_n.contiguous(), norms, sq, sig, g, cp, tc, d, sgm, sg, q, z, keep, alpha,
            jac, w)
        gc = _reverse_recurrence(g_c, a)
        grad_p, g_c0 = _stages["bwd_post"](gc, a, cp, sig, g, sgm, sg, g_i, g_g, g_f, g_o,
                                           g_cp_keep)
        return grad_p, g_z, g_c0, None, grad_w.reshape(4 * hidden, n_in)


def contractive_norms(lstm: nn.LSTM, x: torch.Tensor, z: torch.Tensor,
                      state: tuple[torch.Tensor, torch.Tensor], starts: torch.Tensor
                      ) -> torch.Tensor:
    """Per-step Frobenius norms ||d(z_t * z_t)/dx_t||_F, shape (T, B) (Eq. 4).

    Arguments as :func:`lstm_internals`; ``z`` must be the LSTM's own output on ``x`` from
    ``state`` with ``starts`` resets (e.g. from :func:`strategies.networks.lstm_sequence`).
    Gradients flow to all LSTM parameters, to ``z`` (so on into the LSTM that produced
    it) and to the initial state.
    """
    if lstm.num_layers != 1 or lstm.bidirectional or lstm.batch_first:
        raise ValueError("the closed-form contractive loss supports a single-layer, "
                         "unidirectional, time-major nn.LSTM")
    h0, c0 = state
    keep = (~starts).to(x.dtype)[..., None]
    P = _gate_preacts(lstm, x, z, h0, keep)
    return _FusedContractive.apply(P, z, c0, keep, lstm.weight_ih_l0)


def contractive_loss(lstm: nn.LSTM, x: torch.Tensor, z: torch.Tensor,
                     state: tuple[torch.Tensor, torch.Tensor], starts: torch.Tensor,
                     mask: torch.Tensor | None = None) -> torch.Tensor:
    """Eq. 4 averaged over batch and time (over ``mask`` (T, B) entries when given)."""
    norms = contractive_norms(lstm, x, z, state, starts)
    if mask is None:
        return norms.mean()
    m = mask.to(norms.dtype)
    return (norms * m).sum() / m.sum().clamp_min(1.0)
