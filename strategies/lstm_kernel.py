"""A fixed-shape single-layer LSTM over (T, B) sequences with episode-start resets, forward
and backward each ONE C pass over time (the update path of :class:`RecurrentNet`).

Same parameters and numbers as ``nn.LSTM`` (``weight_ih_l0`` (4H, F), ``weight_hh_l0``
(4H, H), ``bias_ih_l0``, ``bias_hh_l0``, gate order i, f, g, o), plus a keep mask:
``keep[t, b] = 0`` zeroes h and c before step t (an episode start). No packing, no segment
bookkeeping: every minibatch has the same (T, B) shape whatever its resets.

Forward: the input part of all gate pre-activations is one matmul ``x @ W_ih^T + b`` for
all steps; the C pass then runs the recurrence (per step a (B, H) @ (H, 4H) product with
W_hh^T, register-blocked so gcc vectorises it, then the gate nonlinearities), keeping the
gate activations (T, B, 4H), the cell states c (T, B, H) and the masked previous outputs
h_{t-1} (T, B, H). Backward: the C pass runs the reverse recurrence (dL/dh_{t-1} =
W_hh^T dL/dP_t, dL/dc_{t-1} = f_t dL/dc_t, both zeroed at resets) and writes dL/dP
(T, B, 4H); the weight gradients are then ONE matmul dL/dP^T @ [x, h_{t-1}] and a column
sum (the bias).

The Function also returns the gate activations and the cell states and accepts gradients
on them: that is how the contractive loss (:mod:`strategies.contractive`) reuses them
without recomputing the gates, its backward folding into this one (see
:func:`lstm_run`).

Without a C compiler, or with ``TRADELAB_LSTM_KERNEL=eager`` (``TRADELAB_KERNELS=eager``
for all kernels), :func:`available` is False and callers use ``nn.LSTM``
(:func:`strategies.networks.lstm_sequence`): the same numbers up to float rounding.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.autograd.function import once_differentiable

from strategies import native

_C_TEMPLATE = r"""
typedef real_t vec_SFX __attribute__((vector_size(64)));
#define LD_SFX(v, p) __builtin_memcpy(&(v), (p), 64)  /* unaligned vector load / store */
#define ST_SFX(p, v) __builtin_memcpy((p), &(v), 64)

/* One row pair (x, y) of out (o, q) += [x; y] @ w over columns [n, n + 4V): 8 register
   accumulators, each loaded w vector used twice. */
static inline void pair4_SFX(long K, long N, long n, const real_t* restrict x,
                             const real_t* restrict y, const real_t* restrict w,
                             real_t* restrict o, real_t* restrict q) {
  const long V = 64 / sizeof(real_t);
  vec_SFX s0, s1, s2, s3, t0, t1, t2, t3, w0, w1, w2, w3;
  LD_SFX(s0, o + n); LD_SFX(s1, o + n + V); LD_SFX(s2, o + n + 2 * V);
  LD_SFX(s3, o + n + 3 * V);
  LD_SFX(t0, q + n); LD_SFX(t1, q + n + V); LD_SFX(t2, q + n + 2 * V);
  LD_SFX(t3, q + n + 3 * V);
  const real_t* wk = w + n;
  for (long k = 0; k < K; k++, wk += N) {
    LD_SFX(w0, wk); LD_SFX(w1, wk + V); LD_SFX(w2, wk + 2 * V); LD_SFX(w3, wk + 3 * V);
    real_t u = x[k], v = y[k];
    s0 += u * w0; s1 += u * w1; s2 += u * w2; s3 += u * w3;
    t0 += v * w0; t1 += v * w1; t2 += v * w2; t3 += v * w3;
  }
  ST_SFX(o + n, s0); ST_SFX(o + n + V, s1); ST_SFX(o + n + 2 * V, s2);
  ST_SFX(o + n + 3 * V, s3);
  ST_SFX(q + n, t0); ST_SFX(q + n + V, t1); ST_SFX(q + n + 2 * V, t2);
  ST_SFX(q + n + 3 * V, t3);
}

/* One row pair over columns [n, n + 2V): 8 accumulators (2 k-chains). */
static inline void pair2_SFX(long K, long N, long n, const real_t* restrict x,
                             const real_t* restrict y, const real_t* restrict w,
                             real_t* restrict o, real_t* restrict q) {
  const long V = 64 / sizeof(real_t);
  vec_SFX s0, s1, s2, s3, t0, t1, t2, t3, w0, w1, w2, w3;
  LD_SFX(s0, o + n); LD_SFX(s1, o + n + V); LD_SFX(t0, q + n); LD_SFX(t1, q + n + V);
  s2 = s0 - s0; s3 = s2; t2 = s2; t3 = s2;
  long k = 0;
  for (; k + 2 <= K; k += 2) {
    const real_t* wk = w + k * N + n;
    LD_SFX(w0, wk); LD_SFX(w1, wk + V); LD_SFX(w2, wk + N); LD_SFX(w3, wk + N + V);
    s0 += x[k] * w0; s1 += x[k] * w1; s2 += x[k + 1] * w2; s3 += x[k + 1] * w3;
    t0 += y[k] * w0; t1 += y[k] * w1; t2 += y[k + 1] * w2; t3 += y[k + 1] * w3;
  }
  for (; k < K; k++) {
    LD_SFX(w0, w + k * N + n); LD_SFX(w1, w + k * N + n + V);
    s0 += x[k] * w0; s1 += x[k] * w1; t0 += y[k] * w0; t1 += y[k] * w1;
  }
  s0 += s2; s1 += s3; t0 += t2; t1 += t3;
  ST_SFX(o + n, s0); ST_SFX(o + n + V, s1); ST_SFX(q + n, t0); ST_SFX(q + n + V, t1);
}

/* One row over columns [n, n + V), 4 k-chains; then the scalar tail from n_end on. */
static inline void row1_SFX(long K, long N, long n, const real_t* restrict x,
                            const real_t* restrict w, real_t* restrict o) {
  vec_SFX s0, s1, s2, s3, w0, w1, w2, w3;
  LD_SFX(s0, o + n);
  s1 = s0 - s0; s2 = s1; s3 = s1;
  long k = 0;
  for (; k + 4 <= K; k += 4) {
    const real_t* wk = w + k * N + n;
    LD_SFX(w0, wk); LD_SFX(w1, wk + N); LD_SFX(w2, wk + 2 * N); LD_SFX(w3, wk + 3 * N);
    s0 += x[k] * w0; s1 += x[k + 1] * w1; s2 += x[k + 2] * w2; s3 += x[k + 3] * w3;
  }
  for (; k < K; k++) { LD_SFX(w0, w + k * N + n); s0 += x[k] * w0; }
  s0 = (s0 + s1) + (s2 + s3);
  ST_SFX(o + n, s0);
}

/* out (M,N) += a (M,K, row stride lda) @ w (K,N) for the rows m with skip[m] == 0 (the
   others are left alone; skip NULL: all rows). Register-blocked for gcc's vector
   extensions: rows in pairs (each w vector loaded once for both), 4 or 2 vectors along N,
   then one vector, then scalars. */
static void gemm_SFX(long M, long K, long N, const real_t* restrict a, long lda,
                     const real_t* restrict w, real_t* restrict out,
                     const unsigned char* restrict skip) {
  const long V = 64 / sizeof(real_t);
  long rows[M], nr = 0;
  for (long m = 0; m < M; m++) if (!skip || !skip[m]) rows[nr++] = m;
  for (long r = 0; r < nr; r += 2) {
    long m = rows[r], m2 = r + 1 < nr ? rows[r + 1] : -1;
    const real_t* x = a + m * lda;
    real_t* o = out + m * N;
    long n = 0;
    if (m2 >= 0) {
      const real_t* y = a + m2 * lda;
      real_t* q = out + m2 * N;
      for (; n + 4 * V <= N; n += 4 * V) pair4_SFX(K, N, n, x, y, w, o, q);
      for (; n + 2 * V <= N; n += 2 * V) pair2_SFX(K, N, n, x, y, w, o, q);
      for (long n1 = n; n1 + V <= N; n1 += V) row1_SFX(K, N, n1, y, w, q);
      for (long n1 = n + (N - n) / V * V; n1 < N; n1++) {
        real_t s = q[n1];
        for (long k = 0; k < K; k++) s += y[k] * w[k * N + n1];
        q[n1] = s;
      }
    }
    for (; n + V <= N; n += V) row1_SFX(K, N, n, x, w, o);
    for (; n < N; n++) {
      real_t s = o[n];
      for (long k = 0; k < K; k++) s += x[k] * w[k * N + n];
      o[n] = s;
    }
  }
}

/* Forward. x (T,B,F); starts (T,B) bool: h, c zeroed before step t; w_ih (4H,F), w_hh
   (4H,H), b1, b2 (4H) as in nn.LSTM; h0, c0 (B,H); wT (F+H,4H) scratch for [W_ih, W_hh]^T
   (transposed here: no per-call torch ops, nothing cached across weight updates). Writes
   inp (T,B,F+H+1) = [x_t, h_{t-1} after the reset, 1] (the backward's matmul operand),
   act (T,B,4H) the gate activations (i,f,g,o), c, tc, z (T,B,H) cell states, tanh(c)
   (kept: the backward passes would otherwise recompute it) and outputs. */
void lstm_fwd_SFX(long T, long B, long H, long F, const real_t* restrict x,
                  const unsigned char* restrict starts, const real_t* restrict w_ih,
                  const real_t* restrict w_hh, const real_t* restrict b1,
                  const real_t* restrict b2, const real_t* restrict h0,
                  const real_t* restrict c0, real_t* restrict wT, real_t* restrict inp,
                  real_t* restrict act, real_t* restrict c, real_t* restrict tc,
                  real_t* restrict z) {
  const long G = 4 * H, L = F + H + 1;
  /* Transposed in column blocks of 16: each read is one cache line of w_hh, and the 16
     rows of wT being written stay in L1 (a plain loop went to L2 on every element). */
  for (long j = 0; j < F; j++) for (long k = 0; k < G; k++) wT[j * G + k] = w_ih[k * F + j];
  for (long j0 = 0; j0 < H; j0 += 16) {
    long j1 = j0 + 16 < H ? j0 + 16 : H;
    for (long k = 0; k < G; k++)
      for (long j = j0; j < j1; j++) wT[(F + j) * G + k] = w_hh[k * H + j];
  }
  for (long t = 0; t < T; t++) {
    for (long b = 0; b < B; b++) {
      long tb = t * B + b;
      const real_t* hs = t ? z + (tb - B) * H : h0 + b * H;
      real_t* row = inp + tb * L;
      real_t kp = starts[tb] ? 0 : 1;
      for (long j = 0; j < F; j++) row[j] = x[tb * F + j];
      #pragma omp simd
      for (long h = 0; h < H; h++) row[F + h] = kp * hs[h];
      row[F + H] = 1;
      real_t* a = act + tb * G;
      #pragma omp simd
      for (long k = 0; k < G; k++) a[k] = b1[k] + b2[k];
    }
    gemm_SFX(B, F + H, G, inp + t * B * L, L, wT, act + t * B * G, 0);
    for (long b = 0; b < B; b++) {
      long tb = t * B + b;
      real_t* a = act + tb * G;
      const real_t* cs = t ? c + (tb - B) * H : c0 + b * H;
      real_t kp = starts[tb] ? 0 : 1;
      real_t* cc = c + tb * H;
      real_t* tt = tc + tb * H;
      real_t* zz = z + tb * H;
      #pragma omp simd
      for (long h = 0; h < H; h++) {
        real_t i = 1 / (1 + EXP(-CLAMP(a[h])));
        real_t f = 1 / (1 + EXP(-CLAMP(a[H + h])));
        real_t g = TANH(a[2 * H + h]);
        real_t o = 1 / (1 + EXP(-CLAMP(a[3 * H + h])));
        real_t cn = f * (kp * cs[h]) + i * g;
        real_t th = TANH(cn);
        cc[h] = cn;
        tt[h] = th;
        zz[h] = o * th;
        a[h] = i; a[H + h] = f; a[2 * H + h] = g; a[3 * H + h] = o;
      }
    }
  }
}

/* One step of the reverse recurrence for one env: dL/dP from dL/dh_t (dhb + dz), dL/dc_t
   (dcb + the direct gcc), the direct gradients ga on the activations; dcb becomes
   dL/dc_{t-1}, dhb is cleared for the W_hh product. `extra` is a compile-time constant
   (a run-time test inside the SIMD loop made it ~10x slower). */
static inline __attribute__((always_inline)) void cell_bwd_SFX(
    long H, const real_t* restrict a, const real_t* restrict cs, const real_t* restrict tcs,
    const real_t* restrict dzz, const real_t* restrict ga, const real_t* restrict gcc,
    real_t* restrict p, real_t* restrict dhb, real_t* restrict dcb, real_t kp,
    const int extra) {
  #pragma omp simd
  for (long h = 0; h < H; h++) {
    real_t i = a[h], f = a[H + h], g = a[2 * H + h], o = a[3 * H + h];
    real_t tc = tcs[h];
    real_t dhv = dhb[h] + dzz[h];
    real_t dcv = dcb[h] + dhv * o * (1 - tc * tc);
    real_t go = dhv * tc, gi, gg, gf;
    if (extra) {
      dcv += gcc[h];
      gi = dcv * g + ga[h]; gf = dcv * (kp * cs[h]) + ga[H + h];
      gg = dcv * i + ga[2 * H + h]; go += ga[3 * H + h];
    } else {
      gi = dcv * g; gf = dcv * (kp * cs[h]); gg = dcv * i;
    }
    p[h] = gi * i * (1 - i); p[H + h] = gf * f * (1 - f);
    p[2 * H + h] = gg * (1 - g * g); p[3 * H + h] = go * o * (1 - o);
    dcb[h] = kp * dcv * f;
    dhb[h] = 0;
  }
}

/* Backward. whh (4H,H) = W_hh; act, c, tc, c0, starts as in the forward; dz (T,B,H) the
   gradient on z; gact (T,B,4H) on the activations and gcd (T,B,H) on c: both or neither
   (NULL). Writes gP (T,B,4H) = dL/d(pre-activations) and dh, dc (B,H) = dL/dh0, dL/dc0
   (through the step-0 reset). */
void lstm_bwd_SFX(long T, long B, long H, const real_t* restrict whh,
                  const real_t* restrict act, const real_t* restrict c,
                  const real_t* restrict tc, const real_t* restrict c0,
                  const unsigned char* restrict starts, const real_t* restrict dz,
                  const real_t* restrict gact, const real_t* restrict gcd,
                  real_t* restrict gP, real_t* restrict dh, real_t* restrict dc) {
  const long G = 4 * H;
  for (long k = 0; k < B * H; k++) { dh[k] = 0; dc[k] = 0; }
  for (long t = T - 1; t >= 0; t--) {
    for (long b = 0; b < B; b++) {
      long tb = t * B + b;
      const real_t* cs = t ? c + (tb - B) * H : c0 + b * H;
      real_t kp = starts[tb] ? 0 : 1;
      if (gact)
        cell_bwd_SFX(H, act + tb * G, cs, tc + tb * H, dz + tb * H, gact + tb * G,
                     gcd + tb * H, gP + tb * G, dh + b * H, dc + b * H, kp, 1);
      else
        cell_bwd_SFX(H, act + tb * G, cs, tc + tb * H, dz + tb * H, 0, 0, gP + tb * G,
                     dh + b * H, dc + b * H, kp, 0);
    }
    /* dL/dh_{t-1} = gP_t W_hh, zero where step t reset the state */
    gemm_SFX(B, G, H, gP + t * B * G, G, whh, dh, starts + t * B);
  }
}
"""

_FUNCTIONS = [f"lstm_{d}_{s}" for d in ("fwd", "bwd") for s in ("f32", "f64")]
_NAME = "lstm"
# The trading (H 32, F 3) and CartPole (H 64, F 4) sizes get compile-time copies.
_CASES = [{"H": 32, "F": 3}, {"H": 64, "F": 4}, {"H": 32}, {"H": 64}]
_SOURCE = native.instantiate(  # once: the string work costs ~0.1 ms
    native.specialize(native.specialize(_C_TEMPLATE, "lstm_fwd", _CASES), "lstm_bwd",
                      [{"H": 32}, {"H": 64}]))


def _lib():
    return native.load_kernel(_NAME, _SOURCE, _FUNCTIONS)


def available(x: torch.Tensor | None = None) -> bool:
    """Whether the C kernel is built and usable (for ``x``: a float32/float64 CPU tensor)."""
    if x is not None and (x.dtype not in (torch.float32, torch.float64)
                          or x.device.type != "cpu"):
        return False
    return _lib() is not None


def use_native_kernel(enabled: bool = True) -> bool:
    """Switch the C LSTM on (default when it builds) or off (``nn.LSTM``); returns whether
    it is in use. For benchmarks and tests."""
    native.forget(_NAME)
    if not enabled:
        native._libs[_NAME] = None
        return False
    return _lib() is not None


def _forward(lstm: nn.LSTM, x: torch.Tensor, starts: torch.Tensor, h0: torch.Tensor,
             c0: torch.Tensor):
    """The C forward pass; returns inp (T*B, F+H+1), act (T, B, 4H), c, tanh(c), z
    (T, B, H)."""
    t_len, b, n_in = x.shape
    hidden = lstm.hidden_size
    w_ih, w_hh = lstm.weight_ih_l0.detach(), lstm.weight_hh_l0.detach()
    if lstm.bias:
        b1, b2 = lstm.bias_ih_l0.detach(), lstm.bias_hh_l0.detach()
    else:
        b1 = b2 = x.new_zeros(4 * hidden)
    if w_ih.dtype != x.dtype or h0.dtype != x.dtype or c0.dtype != x.dtype:
        raise TypeError(f"fused LSTM: input {x.dtype}, state {h0.dtype}/{c0.dtype} and "
                        f"weights {w_ih.dtype} must have one dtype")
    # One allocation for the four outputs and the transposed-weight scratch.
    g4, width = 4 * hidden, n_in + hidden + 1
    n_tb = t_len * b
    buf = x.new_empty(n_tb * (width + g4 + 3 * hidden) + (n_in + hidden) * g4)
    inp, act, c, tc, z, w_t = buf.split([n_tb * width, n_tb * g4, n_tb * hidden,
                                         n_tb * hidden, n_tb * hidden, (n_in + hidden) * g4])
    # Every tensor handed to C is held by a name: a temporary could be freed (and its
    # memory reused) before the call runs.
    x, starts, h0, c0 = x.contiguous(), starts.contiguous(), h0.contiguous(), c0.contiguous()
    w_ih, w_hh, b1, b2 = w_ih.contiguous(), w_hh.contiguous(), b1.contiguous(), b2.contiguous()
    getattr(_lib(), f"lstm_fwd_{native.suffix(x.dtype)}")(
        *native.dims(t_len, b, hidden, n_in),
        *map(native.ptr, (x, starts, w_ih, w_hh, b1, b2, h0, c0, w_t, inp, act, c, tc, z)))
    shape = (t_len, b, hidden)
    return (inp.view(n_tb, width), act.view(t_len, b, g4), c.view(shape), tc.view(shape),
            z.view(shape))


class _FusedLSTM(torch.autograd.Function):
    """(x, h0, c0, starts, weights) -> (z, act, c, tanh(c)); see the module docstring.
    ``lstm`` rides along (not differentiated): the C pass reads its parameters."""

    @staticmethod
    def forward(ctx, x, h0, c0, starts, lstm, w_ih, w_hh, b_ih, b_hh):
        inp, act, c, tc, z = _forward(lstm, x.detach(), starts, h0.detach(), c0.detach())
        ctx.save_for_backward(inp, act, c, c0, w_ih, w_hh)
        ctx.starts, ctx.tc = starts, tc
        ctx.mark_non_differentiable(tc)  # tanh(c): read by the penalty, its c carries the grad
        ctx.set_materialize_grads(False)
        return z, act, c, tc

    @staticmethod
    @once_differentiable
    def backward(ctx, g_z, g_act, g_c, _g_tc):
        inp, act, c, c0, w_ih, w_hh = ctx.saved_tensors
        starts, tc = ctx.starts, ctx.tc
        t_len, b, g4 = act.shape
        hidden, n_in = g4 // 4, w_ih.shape[1]
        gP = act.new_empty(t_len * b, g4)
        dh = act.new_empty(b, hidden)
        dc = act.new_empty(b, hidden)
        whh = w_hh.detach().contiguous()
        c0 = c0.detach().contiguous()
        g_z = torch.zeros_like(c) if g_z is None else g_z.contiguous()
        if g_act is not None or g_c is not None:  # the C pass takes both or neither
            g_act = torch.zeros_like(act) if g_act is None else g_act.contiguous()
            g_c = torch.zeros_like(c) if g_c is None else g_c.contiguous()
        getattr(_lib(), f"lstm_bwd_{native.suffix(act.dtype)}")(
            *native.dims(t_len, b, hidden),
            *map(native.ptr, (whh, act, c, tc, c0, starts, g_z, g_act, g_c, gP, dh, dc)))
        # (F+H+1, 4H): [dL/dW_ih, dL/dW_hh, dL/db]^T; this orientation of the product runs
        # ~30% faster in MKL than gP^T @ inp.
        g_wt = inp.T @ gP
        g_b = g_wt[-1]
        g_x = (gP @ w_ih.detach()).view(t_len, b, n_in) if ctx.needs_input_grad[0] else None
        return (g_x, dh, dc, None, None, g_wt[:n_in].T, g_wt[n_in:-1].T,
                g_b if ctx.needs_input_grad[7] else None,
                g_b if ctx.needs_input_grad[8] else None)


@dataclass
class LSTMRun:
    """What one :func:`lstm_run` call kept, for the contractive loss to reuse.

    ``act`` (T, B, 4H) gate activations (i, f, g, o), ``c`` (T, B, H) cell states (both
    autograd outputs of the LSTM Function: gradients on them flow into its backward),
    ``tc`` = tanh(c) (no gradient of its own: the penalty's backward returns dL/dc),
    ``resets`` (T, B) the resets as a contiguous bool tensor; ``lstm``, ``x``, ``state``,
    ``starts`` (the caller's objects) identify the run (:meth:`matches`)."""

    act: torch.Tensor
    c: torch.Tensor
    tc: torch.Tensor
    resets: torch.Tensor
    lstm: nn.LSTM
    x: torch.Tensor
    state: tuple[torch.Tensor, torch.Tensor]
    starts: torch.Tensor

    def matches(self, lstm: nn.LSTM, x: torch.Tensor,
                state: tuple[torch.Tensor, torch.Tensor], starts: torch.Tensor) -> bool:
        """True when this run is ``lstm`` on exactly these inputs (same tensor objects)."""
        return (self.lstm is lstm and self.x is x and self.starts is starts
                and self.state[0] is state[0] and self.state[1] is state[1])


RUN_ATTR = "_tradelab_lstm_run"


def _check(lstm: nn.LSTM) -> None:
    if lstm.num_layers != 1 or lstm.bidirectional or lstm.batch_first or lstm.proj_size:
        raise ValueError("the fused LSTM supports a single-layer, unidirectional, "
                         "time-major nn.LSTM without projections")


def lstm_run(lstm: nn.LSTM, x: torch.Tensor, state: tuple[torch.Tensor, torch.Tensor],
             starts: torch.Tensor) -> torch.Tensor:
    """Outputs z (T, B, H) of single-layer ``lstm`` over ``x`` (T, B, F) from ``state``
    (h0, c0) each (B, H), the state zeroed before every step where ``starts`` (T, B, bool)
    is True. Needs :func:`available`. The returned tensor carries an :class:`LSTMRun` (as
    attribute ``RUN_ATTR``) that :func:`strategies.contractive.contractive_norms` picks
    up."""
    _check(lstm)
    h0, c0 = state
    resets = starts.to(torch.bool).contiguous()  # C reads one byte per step and env
    if lstm.bias:
        b_ih, b_hh = lstm.bias_ih_l0, lstm.bias_hh_l0
    else:
        b_ih = b_hh = torch.zeros(4 * lstm.hidden_size, dtype=x.dtype)
    z, act, c, tc = _FusedLSTM.apply(x, h0, c0, resets, lstm, lstm.weight_ih_l0,
                                 lstm.weight_hh_l0, b_ih, b_hh)
    setattr(z, RUN_ATTR, LSTMRun(act, c, tc, resets, lstm, x, state, starts))
    return z


def lstm_step(lstm: nn.LSTM, x: torch.Tensor, state: tuple[torch.Tensor, torch.Tensor],
              start: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
    """One step without autograd (the rollout path): x (B, F), state (h, c) each (B, H),
    start (B,) bool (state zeroed first) or None. Returns the new (h, c); h is the
    output z."""
    _check(lstm)
    start = (torch.zeros(x.shape[0], dtype=torch.bool) if start is None
             else start.to(torch.bool))
    _, _, c, _, z = _forward(lstm, x[None], start[None], state[0], state[1])
    return z[0], c[0]
