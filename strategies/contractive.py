"""The contractive loss on the actor LSTM's output (paper Eq. 4), in closed form.

Per time step t, with h_{t-1} and c_{t-1} held fixed, the penalty is the Frobenius norm of
the Jacobian of the squared LSTM output z_t * z_t with respect to the current input x_t;
the loss is its mean over batch and time. PyTorch's gate order is (i, f, g, o):

    dc/dx = diag(c_{t-1} f (1-f)) W_f + diag(g i (1-i)) W_i + diag(i (1-g^2)) W_g
    dz/dx = diag(tanh(c_t) o (1-o)) W_o + diag(o (1 - tanh^2 c_t)) dc/dx
    d(z*z)/dx = diag(2 z_t) dz/dx

so row h of the (H, F) Jacobian is sum_k alpha_k[h] W_k[h, :] over the four gate blocks W_k
of ``weight_ih`` with per-unit coefficients alpha (T, B, H, 4): no autograd Jacobian, and
the (T, B, H, F) Jacobian is never stored.

``nn.LSTM`` returns only the hidden outputs, so the gates are recomputed in one batched
matmul from the inputs and the previous outputs (h_{t-1} = z_{t-1}, or the stored state /
zero at a reset) and the cell states follow from the recurrence c_t = f_t c_{t-1} + i_t g_t.
Gradients flow to all LSTM parameters through the gates, including through h_{t-1}, c_0.

Three implementations of the same formulas: the C kernel (:class:`_NativeContractive`,
default: one pass forward, one backward, built once per machine), the eager PyTorch
version with a hand-written backward (:class:`_FusedContractive`, fallback without a C
compiler, optionally ``torch.compile``'d) and plain ops with autograd
(:func:`contractive_norms_autograd`, the readable reference).
"""

from __future__ import annotations

import logging

import torch
from torch import nn
from torch.autograd.function import once_differentiable

from strategies import native
from strategies.lstm_kernel import RUN_ATTR

log = logging.getLogger(__name__)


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
_EAGER_STAGES: dict = dict(_EAGER)
_stages: dict = _EAGER_STAGES


def use_compiled_kernels(enabled: bool = True) -> None:
    """Run the elementwise stages through ``torch.compile`` (needs a C++ compiler; the first
    call per shape compiles for tens of seconds, later calls are several times faster)
    or eagerly (default)."""
    global _stages
    if not enabled:
        _stages = _EAGER_STAGES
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


# ------------------------------------------------------------------ native kernel
# Eager PyTorch pays one full memory pass (and, for tanh, a slow scalar loop) per
# elementwise op, ~60 of them per minibatch, plus two Python loops of T small ops for the
# cell-state recurrences: that made lambda = 0.3 cost 2-4x the baseline update. The whole
# closed form (gates, cell recurrence, norms) and its whole backward are each ONE pass over
# (T, B, 4H) in C, vectorised over the hidden units (glibc's libmvec exp/tanh), compiled
# once per machine with the system C compiler and loaded with ctypes (no torch headers, so
# ~1 s to build). Without a compiler the eager version below runs instead (same numbers).

_C_TEMPLATE = r"""
/* Shared by the four passes below. Row h of d(z_t^2)/dx_t is 2 z_h Y_h with
   Y_h[j] = sum_k be_k[h] W_k[h, j]: be (4,H) holds the per-unit coefficients of the gate
   blocks W_k of weight_ih, w (F,4,H) = weight_ih as w[j][k][h] = W_k[h, j]. */
static inline __attribute__((always_inline)) void jac_coef_SFX(
    long H, long h, real_t i, real_t f, real_t g, real_t o, real_t cp, real_t tc,
    real_t* restrict be) {
  real_t v = o * (1 - tc * tc);
  be[h] = v * g * i * (1 - i); be[H + h] = v * cp * f * (1 - f);
  be[2 * H + h] = v * i * (1 - g * g); be[3 * H + h] = tc * o * (1 - o);
}

/* The squared norm sum_h 4 z_h^2 |Y_h|^2 of one step; s (H) scratch, zero on entry. */
static inline __attribute__((always_inline)) real_t jac_sq_SFX(
    long H, long F, const real_t* restrict be, const real_t* restrict w,
    const real_t* restrict zz, real_t* restrict s) {
  real_t acc = 0;
  for (long j = 0; j < F; j++) {
    const real_t* wj = w + j * 4 * H;
    #pragma omp simd
    for (long h = 0; h < H; h++) {
      real_t y = be[h] * wj[h] + be[H + h] * wj[H + h] + be[2 * H + h] * wj[2 * H + h]
                 + be[3 * H + h] * wj[3 * H + h];
      s[h] += y * y;
    }
  }
  #pragma omp simd reduction(+:acc)
  for (long h = 0; h < H; h++) acc += 4 * zz[h] * zz[h] * s[h];
  return acc;
}

/* Its reverse for dL/dY_h[j] = k4[h] Y_h[j]: adds dL/d(be) to A (4,H), the direct
   weight_ih gradient to gw (F,4,H) and sum_j Y_h[j]^2 to y2 (H); A and y2 zero on entry. */
static inline __attribute__((always_inline)) void jac_back_SFX(
    long H, long F, const real_t* restrict be, const real_t* restrict w,
    const real_t* restrict k4, real_t* restrict y2, real_t* restrict A,
    real_t* restrict gw) {
  for (long j = 0; j < F; j++) {
    const real_t* wj = w + j * 4 * H;
    real_t* gwj = gw + j * 4 * H;
    #pragma omp simd
    for (long h = 0; h < H; h++) {
      real_t y = be[h] * wj[h] + be[H + h] * wj[H + h] + be[2 * H + h] * wj[2 * H + h]
                 + be[3 * H + h] * wj[3 * H + h];
      real_t dy = k4[h] * y;
      y2[h] += y * y;
      A[h] += dy * wj[h]; A[H + h] += dy * wj[H + h]; A[2 * H + h] += dy * wj[2 * H + h];
      A[3 * H + h] += dy * wj[3 * H + h];
      gwj[h] += dy * be[h]; gwj[H + h] += dy * be[H + h];
      gwj[2 * H + h] += dy * be[2 * H + h]; gwj[3 * H + h] += dy * be[3 * H + h];
    }
  }
}

/* P (T,B,4,H) gate pre-activations (i,f,g,o); z (T,B,H) outputs; c0 (B,H); keep (T,B);
   w (F,4,H) = weight_ih as w[j][k][h] = W_k[h, j]; bias (4H) is added to P here.
   Outputs c (T,B,H), sq, nrm (T,B).
   Every loop over h is a plain SIMD loop (the loop over the F inputs sits outside). */
void fwd_SFX(long T, long B, long H, long F, const real_t* restrict P,
             const real_t* restrict bias, const real_t* restrict z,
             const real_t* restrict c0,
             const real_t* restrict keep, const real_t* restrict w, real_t* restrict c,
             real_t* restrict sq, real_t* restrict nrm) {
  real_t be[4 * H], s[H];
  for (long t = 0; t < T; t++) for (long b = 0; b < B; b++) {
    long tb = t * B + b;
    const real_t* p = P + tb * 4 * H;
    const real_t* zz = z + tb * H;
    const real_t* cprev = t == 0 ? c0 + b * H : c + (tb - B) * H;
    real_t* cc = c + tb * H;
    real_t kp = keep[tb];
    #pragma omp simd
    for (long h = 0; h < H; h++) {
      real_t i = 1 / (1 + EXP(-CLAMP(p[h] + bias[h])));
      real_t f = 1 / (1 + EXP(-CLAMP(p[H + h] + bias[H + h])));
      real_t g = TANH(p[2 * H + h] + bias[2 * H + h]);
      real_t o = 1 / (1 + EXP(-CLAMP(p[3 * H + h] + bias[3 * H + h])));
      real_t cp = kp * cprev[h];
      real_t cn = f * cp + i * g;
      cc[h] = cn;
      real_t tc = TANH(cn);
      jac_coef_SFX(H, h, i, f, g, o, cp, tc, be);
      s[h] = 0;
    }
    real_t acc = jac_sq_SFX(H, F, be, w, zz, s);
    sq[tb] = acc;
    nrm[tb] = SQRT(acc > (real_t)1e-20 ? acc : (real_t)1e-20);
  }
}

/* Reverse pass. gn (T,B) = dL/dnorm. Outputs gP (T,B,4,H), gz (T,B,H) (the direct 2z
   factor only), gc0 (B,H); gw (F,4,H), gb (4H) (the bias gradient) and carry (B,H)
   must be zero on entry. c (T,B,H) comes from the forward pass; the gates are recomputed
   (cheaper than a round trip through memory). */
void bwd_SFX(long T, long B, long H, long F, const real_t* restrict P,
             const real_t* restrict bias, const real_t* restrict z,
             const real_t* restrict c0, const real_t* restrict keep,
             const real_t* restrict w, const real_t* restrict c,
             const real_t* restrict sq,
             const real_t* restrict nrm, const real_t* restrict gn, real_t* restrict gP,
             real_t* restrict gz, real_t* restrict gc0, real_t* restrict gw,
             real_t* restrict gb, real_t* restrict carry) {
  real_t be[4 * H], A[4 * H], y2[H], k4[H], ac[5 * H];  /* ac: i, f, g, o, tanh c */
  for (long t = T - 1; t >= 0; t--) for (long b = 0; b < B; b++) {
    long tb = t * B + b;
    const real_t* zz = z + tb * H;
    const real_t* p = P + tb * 4 * H;
    const real_t* cc = c + tb * H;
    const real_t* cprev = t == 0 ? c0 + b * H : c + (tb - B) * H;
    real_t* cr = carry + b * H;
    real_t* gp = gP + tb * 4 * H;
    real_t* gzz = gz + tb * H;
    real_t* out_carry = t == 0 ? gc0 + b * H : cr;
    real_t kp = keep[tb];
    real_t s = sq[tb] > (real_t)1e-20 ? gn[tb] / nrm[tb] : 0;
    #pragma omp simd
    for (long h = 0; h < H; h++) {
      real_t i = 1 / (1 + EXP(-CLAMP(p[h] + bias[h])));
      real_t f = 1 / (1 + EXP(-CLAMP(p[H + h] + bias[H + h])));
      real_t g = TANH(p[2 * H + h] + bias[2 * H + h]);
      real_t o = 1 / (1 + EXP(-CLAMP(p[3 * H + h] + bias[3 * H + h])));
      real_t cp = kp * cprev[h];
      real_t tc = TANH(cc[h]);
      ac[h] = i; ac[H + h] = f; ac[2 * H + h] = g; ac[3 * H + h] = o; ac[4 * H + h] = tc;
      jac_coef_SFX(H, h, i, f, g, o, cp, tc, be);
      k4[h] = 4 * zz[h] * zz[h] * s;  /* dL/dY_j = k4 * Y_j */
      y2[h] = 0; A[h] = 0; A[H + h] = 0; A[2 * H + h] = 0; A[3 * H + h] = 0;
    }
    jac_back_SFX(H, F, be, w, k4, y2, A, gw);
    #pragma omp simd
    for (long h = 0; h < H; h++) {
      real_t i = ac[h], f = ac[H + h], g = ac[2 * H + h], o = ac[3 * H + h];
      real_t cp = kp * cprev[h];
      real_t tc = ac[4 * H + h], dd = 1 - tc * tc, v = o * dd;
      real_t di = i * (1 - i), df = f * (1 - f), dg = 1 - g * g, dq = o * (1 - o);
      real_t ai = A[h], af = A[H + h], ag = A[2 * H + h], ao = A[3 * H + h];
      gzz[h] = 4 * s * zz[h] * y2[h];
      real_t r = ai * g * di + af * cp * df + ag * i * dg;  /* dL/dv */
      real_t go = r * dd + ao * tc * (1 - 2 * o);
      real_t gc = (ao * dq - 2 * r * o * tc) * dd + cr[h];  /* + path through c_{t+1} */
      real_t gi = ai * v * g * (1 - 2 * i) + ag * v * dg + gc * g;
      real_t gg = ai * v * di - 2 * ag * v * i * g + gc * i;
      real_t gf = af * v * cp * (1 - 2 * f) + gc * cp;
      gi *= di; gf *= df; gg *= dg; go *= dq;
      gp[h] = gi; gp[H + h] = gf; gp[2 * H + h] = gg; gp[3 * H + h] = go;
      gb[h] += gi; gb[H + h] += gf; gb[2 * H + h] += gg; gb[3 * H + h] += go;
      out_carry[h] = kp * (af * v * df + gc * f);  /* dL/dc_{t-1} */
    }
  }
}

/* From a fused LSTM run (strategies.lstm_kernel): act (T,B,4H) the gate activations
   (i,f,g,o), c, tcs (T,B,H) the cell states and their tanh, c0 (B,H), starts (T,B) bool
   (state zeroed before
   step t), z (T,B,H), w (F,4,H) as above. Outputs sq, nrm (T,B). No gate recomputation,
   no cell recurrence. */
void run_fwd_SFX(long T, long B, long H, long F, const real_t* restrict act,
                 const real_t* restrict c, const real_t* restrict tcs,
                 const real_t* restrict c0,
                 const unsigned char* restrict starts, const real_t* restrict z,
                 const real_t* restrict w, real_t* restrict sq, real_t* restrict nrm) {
  real_t be[4 * H], s[H];
  for (long t = 0; t < T; t++) for (long b = 0; b < B; b++) {
    long tb = t * B + b;
    const real_t* a = act + tb * 4 * H;
    const real_t* zz = z + tb * H;
    const real_t* tt = tcs + tb * H;
    const real_t* cprev = t == 0 ? c0 + b * H : c + (tb - B) * H;
    real_t kp = starts[tb] ? 0 : 1;
    #pragma omp simd
    for (long h = 0; h < H; h++) {
      real_t i = a[h], f = a[H + h], g = a[2 * H + h], o = a[3 * H + h];
      real_t cp = kp * cprev[h];
      real_t tc = tt[h];
      jac_coef_SFX(H, h, i, f, g, o, cp, tc, be);
      s[h] = 0;
    }
    real_t acc = jac_sq_SFX(H, F, be, w, zz, s);
    sq[tb] = acc;
    nrm[tb] = SQRT(acc > (real_t)1e-20 ? acc : (real_t)1e-20);
  }
}

/* Its reverse pass: the penalty's DIRECT gradients, which the LSTM's own backward then
   chains through the recurrence. gn (T,B) = dL/dnorm. Outputs gact (T,B,4H) on the
   activations, gc (T,B,H) on c (including the path through c_{t-1} of step t+1),
   gz (T,B,H) on z, gc0 (B,H); gw (F,4,H) and pend (B,H) must be zero on entry. */
void run_bwd_SFX(long T, long B, long H, long F, const real_t* restrict act,
                 const real_t* restrict c, const real_t* restrict tcs,
                 const real_t* restrict c0,
                 const unsigned char* restrict starts, const real_t* restrict z,
                 const real_t* restrict w, const real_t* restrict sq,
                 const real_t* restrict nrm, const real_t* restrict gn,
                 real_t* restrict gact, real_t* restrict gc, real_t* restrict gz,
                 real_t* restrict gc0, real_t* restrict gw, real_t* restrict pend) {
  real_t be[4 * H], A[4 * H], y2[H], k4[H];
  for (long t = T - 1; t >= 0; t--) for (long b = 0; b < B; b++) {
    long tb = t * B + b;
    const real_t* a = act + tb * 4 * H;
    const real_t* zz = z + tb * H;
    const real_t* tt = tcs + tb * H;
    const real_t* cprev = t == 0 ? c0 + b * H : c + (tb - B) * H;
    real_t* pe = pend + b * H;
    real_t* out_prev = t == 0 ? gc0 + b * H : pe;
    real_t* ga = gact + tb * 4 * H;
    real_t* gcc = gc + tb * H;
    real_t* gzz = gz + tb * H;
    real_t kp = starts[tb] ? 0 : 1;
    real_t s = sq[tb] > (real_t)1e-20 ? gn[tb] / nrm[tb] : 0;
    #pragma omp simd
    for (long h = 0; h < H; h++) {
      real_t i = a[h], f = a[H + h], g = a[2 * H + h], o = a[3 * H + h];
      real_t cp = kp * cprev[h];
      real_t tc = tt[h];
      jac_coef_SFX(H, h, i, f, g, o, cp, tc, be);
      k4[h] = 4 * zz[h] * zz[h] * s;  /* dL/dY_j = k4 * Y_j */
      y2[h] = 0; A[h] = 0; A[H + h] = 0; A[2 * H + h] = 0; A[3 * H + h] = 0;
    }
    jac_back_SFX(H, F, be, w, k4, y2, A, gw);
    #pragma omp simd
    for (long h = 0; h < H; h++) {
      real_t i = a[h], f = a[H + h], g = a[2 * H + h], o = a[3 * H + h];
      real_t cp = kp * cprev[h];
      real_t tc = tt[h], dd = 1 - tc * tc, v = o * dd;
      real_t di = i * (1 - i), df = f * (1 - f), dg = 1 - g * g, dq = o * (1 - o);
      real_t ai = A[h], af = A[H + h], ag = A[2 * H + h], ao = A[3 * H + h];
      gzz[h] = 4 * s * zz[h] * y2[h];
      real_t r = ai * g * di + af * cp * df + ag * i * dg;  /* dL/dv */
      ga[h] = ai * v * g * (1 - 2 * i) + ag * v * dg;
      ga[H + h] = af * v * cp * (1 - 2 * f);
      ga[2 * H + h] = ai * v * di - 2 * ag * v * i * g;
      ga[3 * H + h] = r * dd + ao * tc * (1 - 2 * o);
      gcc[h] = (ao * dq - 2 * r * o * tc) * dd + pe[h];
      out_prev[h] = kp * af * v * df;  /* via c_{t-1} (zero at a reset) */
    }
  }
}
"""

_FUNCTIONS = [f"{k}_{s}" for k in ("fwd", "bwd", "run_fwd", "run_bwd") for s in ("f32", "f64")]
_NAME = "contractive"
_CASES = [{"H": 32, "F": 3}, {"H": 64, "F": 4}, {"H": 32}, {"H": 64}]  # trading, CartPole
_SOURCE = native.instantiate(  # once: the string work costs ~0.1 ms
    native.specialize(native.specialize(_C_TEMPLATE, "run_fwd", _CASES), "run_bwd", _CASES))


def _load_kernel():
    """The compiled kernel (ctypes library), built on first use (:mod:`strategies.native`);
    None if unavailable (no C compiler) or disabled by TRADELAB_CONTRACTIVE_KERNEL=eager."""
    return native.load_kernel(_NAME, _SOURCE, _FUNCTIONS)


def use_native_kernel(enabled: bool = True) -> bool:
    """Switch the C kernel on (default when it builds) or off (the eager PyTorch version);
    returns whether the kernel is in use. For benchmarks and debugging."""
    native.forget(_NAME)
    if not enabled:
        native._libs[_NAME] = None
        return False
    return _load_kernel() is not None


_ptr = native.ptr


class _NativeContractive(torch.autograd.Function):
    """Per-step norms (T, B) of a single-layer LSTM run, gate matmul included.

    Forward: one (T*B, F+H) @ (F+H, 4H) matmul for all gate pre-activations (bias added in
    C), then the C pass. Backward: the C pass gives dL/d(pre-activations), the bias and
    the direct weight_ih gradient; two matmuls give the weight and h_{t-1} gradients."""

    @staticmethod
    def forward(ctx, x, z, h0, c0, keep, w_ih, w_hh, b_ih, b_hh):
        import ctypes

        lib = _load_kernel()
        sfx = "f32" if x.dtype == torch.float32 else "f64"
        t_len, b, n_in = x.shape
        hidden = z.shape[-1]
        z = z.detach().contiguous()
        # inp = [x_t, h_{t-1}] for all steps, h_{t-1} zeroed at resets.
        inp = x.new_empty(t_len, b, n_in + hidden)
        inp[..., :n_in] = x
        inp[0, :, n_in:] = h0
        inp[1:, :, n_in:] = z[:-1]
        # Resets only at t = 0 (the trading default: a rollout is one episode) need only the
        # first step's h_{t-1} masked, not a pass over all of them.
        later = keep is not None and bool((keep[1:] == 0).any())
        if later:
            inp[..., n_in:] *= keep
        elif keep is not None:
            inp[0, :, n_in:] *= keep[0]
        inp = inp.view(t_len * b, n_in + hidden)
        w_cat = torch.cat([w_ih.detach(), w_hh.detach()], 1)  # (4H, F+H)
        P = inp @ w_cat.T  # (T*B, 4H), bias added in C
        bias = (b_ih.detach() + b_hh.detach()).contiguous()
        w = w_ih.detach().view(4, hidden, n_in).permute(2, 0, 1).contiguous()  # (F, 4, H)
        c0 = c0.detach().contiguous()
        keep_tb = (keep.reshape(t_len, b).contiguous() if keep is not None
                   else x.new_ones(t_len, b))
        c = torch.empty_like(z)
        sq = x.new_empty(t_len, b)
        norms = x.new_empty(t_len, b)
        dims = [ctypes.c_long(n) for n in (t_len, b, hidden, n_in)]
        getattr(lib, f"fwd_{sfx}")(*dims, *map(_ptr, (P, bias, z, c0, keep_tb, w, c, sq,
                                                      norms)))
        ctx.save_for_backward(inp, w_cat, P, bias, z, c0, keep_tb, w, c, sq, norms)
        ctx.mask = "all" if later else ("first" if keep is not None else None)
        return norms

    @staticmethod
    def backward(ctx, grad_n):
        import ctypes

        inp, w_cat, P, bias, z, c0, keep_tb, w, c, sq, norms = ctx.saved_tensors
        lib = _load_kernel()
        sfx = "f32" if z.dtype == torch.float32 else "f64"
        t_len, b, hidden = z.shape
        n_in = w.shape[0]
        grad_n = grad_n.contiguous()
        gP = z.new_empty(t_len * b, 4 * hidden)
        gz = torch.empty_like(z)
        gc0 = torch.empty_like(c0)
        gw = torch.zeros_like(w)
        gb = z.new_zeros(4 * hidden)
        carry = torch.zeros_like(c0)
        dims = [ctypes.c_long(n) for n in (t_len, b, hidden, n_in)]
        getattr(lib, f"bwd_{sfx}")(*dims, *map(_ptr, (P, bias, z, c0, keep_tb, w, c, sq,
                                                      norms, grad_n, gP, gz, gc0, gw, gb,
                                                      carry)))
        g_wcat = (inp.T @ gP).T  # (4H, F+H)
        g_wih = g_wcat[:, :n_in] + gw.permute(1, 2, 0).reshape(4 * hidden, n_in)
        g_whh = g_wcat[:, n_in:]
        g_hprev = (gP @ w_cat[:, n_in:]).view(t_len, b, hidden)  # dL/dh_{t-1}
        if ctx.mask == "all":
            g_hprev *= keep_tb[..., None]
        elif ctx.mask == "first":
            g_hprev[0] *= keep_tb[0, :, None]
        gz[:-1] += g_hprev[1:]
        # x is rollout data (the native path is only taken when it needs no grad).
        return None, gz, g_hprev[0], gc0, None, g_wih, g_whh, gb, gb


class _RunContractive(torch.autograd.Function):
    """Per-step norms (T, B) from what the fused LSTM (:mod:`strategies.lstm_kernel`) kept:
    gate activations ``act`` (T, B, 4H), cell states ``c`` (T, B, H) and ``tc`` = tanh(c)
    (no gradient of its own), outputs ``z``, ``c0`` (B, H), ``starts`` (T, B) bool and
    ``weight_ih`` (4H, F). No matmul: the backward returns the penalty's direct gradients on
    act, c, z, c0 and weight_ih, and the LSTM Function's own
    backward (which also produced them) chains them through the recurrence together with
    the PPO loss's gradient, in its single reverse pass and weight-gradient matmul."""

    @staticmethod
    def forward(ctx, act, c, tc, z, c0, starts, w_ih):
        norms, saved = run_norms(act, c, tc, z, c0, starts, w_ih)
        ctx.save_for_backward(*saved)
        return norms

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_n):
        g_act, g_c, g_z, g_c0, g_w = run_norms_backward(ctx.saved_tensors, grad_n)
        return g_act, g_c, None, g_z, g_c0, None, g_w


def run_kernel_available() -> bool:
    """Whether :func:`run_norms` can run (the C kernel is built and in use)."""
    return _stages is _EAGER_STAGES and _load_kernel() is not None


def run_norms(act: torch.Tensor, c: torch.Tensor, tc: torch.Tensor, z: torch.Tensor,
              c0: torch.Tensor, starts: torch.Tensor, w_ih: torch.Tensor
              ) -> tuple[torch.Tensor, tuple[torch.Tensor, ...]]:
    """The per-step norms (T, B) from a fused-LSTM run's kept tensors (see
    :class:`_RunContractive`), without autograd; returns them and what
    :func:`run_norms_backward` needs. Needs :func:`run_kernel_available`."""
    lib = _load_kernel()
    sfx = native.suffix(z.dtype)
    t_len, b, hidden = z.shape
    n_in = w_ih.shape[1]
    act, c, z = act.detach().contiguous(), c.detach().contiguous(), z.detach().contiguous()
    tc = tc.contiguous()
    c0 = c0.detach().contiguous()
    w = w_ih.detach().view(4, hidden, n_in).permute(2, 0, 1).contiguous()  # (F, 4, H)
    sq = z.new_empty(t_len, b)
    norms = z.new_empty(t_len, b)
    getattr(lib, f"run_fwd_{sfx}")(*native.dims(t_len, b, hidden, n_in),
                                   *map(native.ptr, (act, c, tc, c0, starts, z, w, sq,
                                                     norms)))
    return norms, (act, c, tc, z, c0, starts, w, sq, norms)


def run_norms_backward(saved: tuple[torch.Tensor, ...], grad_n: torch.Tensor
                       ) -> tuple[torch.Tensor, ...]:
    """Gradients of :func:`run_norms` for ``grad_n`` (T, B) on the norms: on act
    (T, B, 4H), c (T, B, H), z (T, B, H), c0 (B, H) and weight_ih (4H, F)."""
    act, c, tc, z, c0, starts, w, sq, norms = saved
    lib = _load_kernel()
    sfx = native.suffix(z.dtype)
    t_len, b, hidden = z.shape
    n_in = w.shape[0]
    grad_n = grad_n.contiguous()
    g_act = torch.empty_like(act)
    g_c = torch.empty_like(c)
    g_z = torch.empty_like(z)
    g_c0 = torch.empty_like(c0)
    g_w = torch.zeros_like(w)
    pend = torch.zeros_like(c0)
    getattr(lib, f"run_bwd_{sfx}")(
        *native.dims(t_len, b, hidden, n_in),
        *map(native.ptr, (act, c, tc, c0, starts, z, w, sq, norms, grad_n, g_act, g_c,
                          g_z, g_c0, g_w, pend)))
    return g_act, g_c, g_z, g_c0, g_w.permute(1, 2, 0).reshape(4 * hidden, n_in)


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
    run = getattr(z, RUN_ATTR, None)
    if run is not None and run.matches(lstm, x, state, starts) and run_kernel_available():
        # z came from the fused LSTM on these inputs: reuse its gates and cell states.
        return _RunContractive.apply(run.act, run.c, run.tc, z, c0, run.resets,
                                     lstm.weight_ih_l0)
    keep = (~starts).to(x.dtype)[..., None]
    if (_stages is _EAGER_STAGES and x.dtype in (torch.float32, torch.float64)
            and x.device.type == "cpu" and not x.requires_grad
            and _load_kernel() is not None):
        resets = keep if bool(starts.any()) else None
        return _NativeContractive.apply(x, z, h0, c0, resets, lstm.weight_ih_l0,
                                        lstm.weight_hh_l0, lstm.bias_ih_l0, lstm.bias_hh_l0)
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
