"""A fixed-shape single-layer LSTM over (T, B) sequences with episode-start resets, forward
and backward each ONE C pass over time (the update path of :class:`RecurrentNet`).

Same parameters and numbers as ``nn.LSTM`` (``weight_ih_l0`` (4H, F), ``weight_hh_l0``
(4H, H), ``bias_ih_l0``, ``bias_hh_l0``, gate order i, f, g, o), plus a keep mask:
``keep[t, b] = 0`` zeroes h and c before step t (an episode start). No packing, no segment
bookkeeping: every minibatch has the same (T, B) shape whatever its resets.

Forward: the C pass first lays the weights out as wT = [W_ih, W_hh]^T (F+H, 4H) and
b_ih + b_hh (16 x 16 register-block transposes, ~2 us), then per step one (B, F+H) @
(F+H, 4H) product of [x_t, h_{t-1}] with wT (rows in fours, 16 vector accumulators, so
each wT vector read from L2 serves four envs; ~45 GMAC/s, about the FMA peak here) and
the gate nonlinearities, keeping the gate activations (T, B, 4H), the cell states c and
tanh(c) (T, B, H) and inp = [x_t, h_{t-1} after the reset, 1] (T*B, F+H+1). Backward: the
C pass runs the reverse recurrence (dL/dh_{t-1} = W_hh^T dL/dP_t, dL/dc_{t-1} = f_t
dL/dc_t, both zeroed at resets) and writes dL/dP (T, B, 4H); the weight and bias
gradients are then ONE matmul inp^T @ dL/dP, which a second C call transposes into the
parameters' own layout (autograd's accumulation into their ``.grad`` is then a plain
add). The rollout step (:func:`lstm_step`) keeps wT on the module between calls, keyed
on the parameters' storage and version counters.

The Function also returns the gate activations and the cell states and accepts gradients
on them: that is how the contractive loss (:mod:`strategies.contractive`) reuses them
without recomputing the gates, its backward folding into this one (see
:func:`lstm_run`).

Without a C compiler, or with ``TRADELAB_LSTM_KERNEL=eager`` (``TRADELAB_KERNELS=eager``
for all kernels), :func:`available` is False and callers use ``nn.LSTM``
(:func:`strategies.networks.lstm_sequence`): the same numbers up to float rounding.
"""

from __future__ import annotations

import ctypes
from dataclasses import dataclass

import torch
from torch import nn
from torch.autograd.function import once_differentiable

from strategies import native

_PRELUDE = r"""
#define IELEM_f32 int32_t
#define IELEM_f64 int64_t
#define IS32_f32 1
#define IS32_f64 0
/* fast_expf clamps its argument itself; libm's exp needs the clamp (fast-math: no inf) */
#define SIGM_f32(x) (1.0f / (1.0f + fast_expf(-(x))))
#define SIGM_f64(x) (1 / (1 + exp(-CLAMP_f64(x))))
#define FMA_f32 __builtin_fmaf
#define FMA_f64 __builtin_fma
typedef float v16f_t __attribute__((vector_size(64)));
typedef int v16i_t __attribute__((vector_size(64)));
#define SW16(a, b, lo, hi) do { v16f_t p_ = a, q_ = b; a = __builtin_shuffle(p_, q_, lo); \
                                b = __builtin_shuffle(p_, q_, hi); } while (0)
/* dst (16 x 16 block, row stride ldd) = src block^T: four rounds of two-vector shuffles,
   round s swapping the off-diagonal s x s blocks of the row pairs s apart. */
static inline void block16_f32(const float* restrict src, long lds, float* restrict dst,
                               long ldd) {
  v16f_t r[16];
  for (int i = 0; i < 16; i++) __builtin_memcpy(&r[i], src + i * lds, 64);
  const v16i_t lo8 = {0, 1, 2, 3, 4, 5, 6, 7, 16, 17, 18, 19, 20, 21, 22, 23};
  const v16i_t hi8 = {8, 9, 10, 11, 12, 13, 14, 15, 24, 25, 26, 27, 28, 29, 30, 31};
  const v16i_t lo4 = {0, 1, 2, 3, 16, 17, 18, 19, 8, 9, 10, 11, 24, 25, 26, 27};
  const v16i_t hi4 = {4, 5, 6, 7, 20, 21, 22, 23, 12, 13, 14, 15, 28, 29, 30, 31};
  const v16i_t lo2 = {0, 1, 16, 17, 4, 5, 20, 21, 8, 9, 24, 25, 12, 13, 28, 29};
  const v16i_t hi2 = {2, 3, 18, 19, 6, 7, 22, 23, 10, 11, 26, 27, 14, 15, 30, 31};
  const v16i_t lo1 = {0, 16, 2, 18, 4, 20, 6, 22, 8, 24, 10, 26, 12, 28, 14, 30};
  const v16i_t hi1 = {1, 17, 3, 19, 5, 21, 7, 23, 9, 25, 11, 27, 13, 29, 15, 31};
  /* fully unrolled by gcc: the masks are constants, r lives in registers */
  for (int i = 0; i < 16; i++) if (!(i & 8)) SW16(r[i], r[i + 8], lo8, hi8);
  for (int i = 0; i < 16; i++) if (!(i & 4)) SW16(r[i], r[i + 4], lo4, hi4);
  for (int i = 0; i < 16; i++) if (!(i & 2)) SW16(r[i], r[i + 2], lo2, hi2);
  for (int i = 0; i < 16; i++) if (!(i & 1)) SW16(r[i], r[i + 1], lo1, hi1);
  for (int i = 0; i < 16; i++) __builtin_memcpy(dst + i * ldd, &r[i], 64);
}
"""

_C_TEMPLATE = r"""
typedef real_t vec_SFX __attribute__((vector_size(64)));
#define LD_SFX(v, p) __builtin_memcpy(&(v), (p), 64)  /* unaligned vector load / store */
#define ST_SFX(p, v) __builtin_memcpy((p), &(v), 64)

/* Four rows x0..x3 of out (o0..o3) += [x0..x3] @ w over columns [n, n + 4V): 16 register
   accumulators, each loaded w vector used four times (two rows per load left the gemm
   bound by the L2 reads of w, which does not fit L1: (F+H) x 4H floats = 70 KB). */
static inline void quad4_SFX(long K, long N, long n, const real_t* restrict x0,
                             const real_t* restrict x1, const real_t* restrict x2,
                             const real_t* restrict x3, const real_t* restrict w,
                             real_t* restrict o0, real_t* restrict o1, real_t* restrict o2,
                             real_t* restrict o3) {
  const long V = 64 / sizeof(real_t);
  vec_SFX a0, a1, a2, a3, b0, b1, b2, b3, c0, c1, c2, c3, d0, d1, d2, d3, w0, w1, w2, w3;
  LD_SFX(a0, o0 + n); LD_SFX(a1, o0 + n + V); LD_SFX(a2, o0 + n + 2 * V);
  LD_SFX(a3, o0 + n + 3 * V);
  LD_SFX(b0, o1 + n); LD_SFX(b1, o1 + n + V); LD_SFX(b2, o1 + n + 2 * V);
  LD_SFX(b3, o1 + n + 3 * V);
  LD_SFX(c0, o2 + n); LD_SFX(c1, o2 + n + V); LD_SFX(c2, o2 + n + 2 * V);
  LD_SFX(c3, o2 + n + 3 * V);
  LD_SFX(d0, o3 + n); LD_SFX(d1, o3 + n + V); LD_SFX(d2, o3 + n + 2 * V);
  LD_SFX(d3, o3 + n + 3 * V);
  const real_t* wk = w + n;
  for (long k = 0; k < K; k++, wk += N) {
    LD_SFX(w0, wk); LD_SFX(w1, wk + V); LD_SFX(w2, wk + 2 * V); LD_SFX(w3, wk + 3 * V);
    real_t u = x0[k], v = x1[k], p = x2[k], q = x3[k];
    a0 += u * w0; a1 += u * w1; a2 += u * w2; a3 += u * w3;
    b0 += v * w0; b1 += v * w1; b2 += v * w2; b3 += v * w3;
    c0 += p * w0; c1 += p * w1; c2 += p * w2; c3 += p * w3;
    d0 += q * w0; d1 += q * w1; d2 += q * w2; d3 += q * w3;
  }
  ST_SFX(o0 + n, a0); ST_SFX(o0 + n + V, a1); ST_SFX(o0 + n + 2 * V, a2);
  ST_SFX(o0 + n + 3 * V, a3);
  ST_SFX(o1 + n, b0); ST_SFX(o1 + n + V, b1); ST_SFX(o1 + n + 2 * V, b2);
  ST_SFX(o1 + n + 3 * V, b3);
  ST_SFX(o2 + n, c0); ST_SFX(o2 + n + V, c1); ST_SFX(o2 + n + 2 * V, c2);
  ST_SFX(o2 + n + 3 * V, c3);
  ST_SFX(o3 + n, d0); ST_SFX(o3 + n + V, d1); ST_SFX(o3 + n + 2 * V, d2);
  ST_SFX(o3 + n + 3 * V, d3);
}

/* Four rows over columns [n, n + 2V): 16 accumulators (2 k-chains). */
static inline void quad2_SFX(long K, long N, long n, const real_t* restrict x0,
                             const real_t* restrict x1, const real_t* restrict x2,
                             const real_t* restrict x3, const real_t* restrict w,
                             real_t* restrict o0, real_t* restrict o1, real_t* restrict o2,
                             real_t* restrict o3) {
  const long V = 64 / sizeof(real_t);
  vec_SFX a0, a1, a2, a3, b0, b1, b2, b3, c0, c1, c2, c3, d0, d1, d2, d3, w0, w1, w2, w3;
  LD_SFX(a0, o0 + n); LD_SFX(a1, o0 + n + V); LD_SFX(b0, o1 + n); LD_SFX(b1, o1 + n + V);
  LD_SFX(c0, o2 + n); LD_SFX(c1, o2 + n + V); LD_SFX(d0, o3 + n); LD_SFX(d1, o3 + n + V);
  a2 = a0 - a0; a3 = a2; b2 = a2; b3 = a2; c2 = a2; c3 = a2; d2 = a2; d3 = a2;
  long k = 0;
  for (; k + 2 <= K; k += 2) {
    const real_t* wk = w + k * N + n;
    LD_SFX(w0, wk); LD_SFX(w1, wk + V); LD_SFX(w2, wk + N); LD_SFX(w3, wk + N + V);
    a0 += x0[k] * w0; a1 += x0[k] * w1; a2 += x0[k + 1] * w2; a3 += x0[k + 1] * w3;
    b0 += x1[k] * w0; b1 += x1[k] * w1; b2 += x1[k + 1] * w2; b3 += x1[k + 1] * w3;
    c0 += x2[k] * w0; c1 += x2[k] * w1; c2 += x2[k + 1] * w2; c3 += x2[k + 1] * w3;
    d0 += x3[k] * w0; d1 += x3[k] * w1; d2 += x3[k + 1] * w2; d3 += x3[k + 1] * w3;
  }
  for (; k < K; k++) {
    LD_SFX(w0, w + k * N + n); LD_SFX(w1, w + k * N + n + V);
    a0 += x0[k] * w0; a1 += x0[k] * w1; b0 += x1[k] * w0; b1 += x1[k] * w1;
    c0 += x2[k] * w0; c1 += x2[k] * w1; d0 += x3[k] * w0; d1 += x3[k] * w1;
  }
  a0 += a2; a1 += a3; b0 += b2; b1 += b3; c0 += c2; c1 += c3; d0 += d2; d1 += d3;
  ST_SFX(o0 + n, a0); ST_SFX(o0 + n + V, a1); ST_SFX(o1 + n, b0); ST_SFX(o1 + n + V, b1);
  ST_SFX(o2 + n, c0); ST_SFX(o2 + n + V, c1); ST_SFX(o3 + n, d0); ST_SFX(o3 + n + V, d1);
}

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

/* One row over columns [n, n + V), 4 k-chains. */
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

/* One row's columns [n, N): whole vectors, then scalars. */
static inline void tail_SFX(long K, long N, long n, const real_t* restrict x,
                            const real_t* restrict w, real_t* restrict o) {
  const long V = 64 / sizeof(real_t);
  for (; n + V <= N; n += V) row1_SFX(K, N, n, x, w, o);
  for (; n < N; n++) {
    real_t s = o[n];
    for (long k = 0; k < K; k++) s += x[k] * w[k * N + n];
    o[n] = s;
  }
}

/* out (M,N) += a (M,K, row stride lda) @ w (K,N) for the rows m with skip[m] == 0 (the
   others are left alone; skip NULL: all rows). Register-blocked for gcc's vector
   extensions: rows in fours (each w vector loaded once for four), 4 or 2 vectors along
   N; leftover rows in pairs, then one; leftover columns one vector, then scalars. */
static void gemm_SFX(long M, long K, long N, const real_t* restrict a, long lda,
                     const real_t* restrict w, real_t* restrict out,
                     const unsigned char* restrict skip) {
  const long V = 64 / sizeof(real_t);
  long rows[M], nr = 0;
  for (long m = 0; m < M; m++) if (!skip || !skip[m]) rows[nr++] = m;
  long r = 0;
  for (; r + 4 <= nr; r += 4) {
    const real_t *x0 = a + rows[r] * lda, *x1 = a + rows[r + 1] * lda,
                 *x2 = a + rows[r + 2] * lda, *x3 = a + rows[r + 3] * lda;
    real_t *o0 = out + rows[r] * N, *o1 = out + rows[r + 1] * N,
           *o2 = out + rows[r + 2] * N, *o3 = out + rows[r + 3] * N;
    long n = 0;
    for (; n + 4 * V <= N; n += 4 * V) quad4_SFX(K, N, n, x0, x1, x2, x3, w, o0, o1, o2, o3);
    for (; n + 2 * V <= N; n += 2 * V) quad2_SFX(K, N, n, x0, x1, x2, x3, w, o0, o1, o2, o3);
    if (n < N) {
      tail_SFX(K, N, n, x0, w, o0); tail_SFX(K, N, n, x1, w, o1);
      tail_SFX(K, N, n, x2, w, o2); tail_SFX(K, N, n, x3, w, o3);
    }
  }
  for (; r < nr; r += 2) {
    long m = rows[r], m2 = r + 1 < nr ? rows[r + 1] : -1;
    const real_t* x = a + m * lda;
    real_t* o = out + m * N;
    long n = 0;
    if (m2 >= 0) {
      const real_t* y = a + m2 * lda;
      real_t* q = out + m2 * N;
      for (; n + 4 * V <= N; n += 4 * V) pair4_SFX(K, N, n, x, y, w, o, q);
      for (; n + 2 * V <= N; n += 2 * V) pair2_SFX(K, N, n, x, y, w, o, q);
      tail_SFX(K, N, n, y, w, q);
    }
    tail_SFX(K, N, n, x, w, o);
  }
}

/* dst (C, R) (row stride ldd) = src (R, C)^T (row stride lds); float32 in 16 x 16 register
   blocks (block16_f32), the ragged edges and float64 element by element. A plain loop cost
   ~25 us for the CartPole weights. */
static void transpose_SFX(long R, long C, const real_t* restrict src, long lds,
                          real_t* restrict dst, long ldd) {
  long r0 = 0;
#if IS32_SFX
  for (; r0 + 16 <= R; r0 += 16) {
    long c0 = 0;
    for (; c0 + 16 <= C; c0 += 16)
      block16_f32(src + r0 * lds + c0, lds, dst + c0 * ldd + r0, ldd);
    for (long c = c0; c < C; c++)
      for (long i = 0; i < 16; i++) dst[c * ldd + r0 + i] = src[(r0 + i) * lds + c];
  }
#endif
  for (long r = r0; r < R; r++)
    for (long c = 0; c < C; c++) dst[c * ldd + r] = src[r * lds + c];
}

/* The weights in the forward's layout: wT (F+H, 4H) = [W_ih, W_hh]^T and bs (4H) = b1 + b2
   (b1, b2 NULL: no bias). */
static inline void prepare_SFX(long H, long F, const real_t* restrict w_ih,
                               const real_t* restrict w_hh, const real_t* restrict b1,
                               const real_t* restrict b2, real_t* restrict wT,
                               real_t* restrict bs) {
  const long G = 4 * H;
  transpose_SFX(G, F, w_ih, F, wT, G);
  transpose_SFX(G, H, w_hh, H, wT + F * G, G);
  for (long k = 0; k < G; k++) bs[k] = b1 ? b1[k] + b2[k] : 0;
}

/* Forward. x (T,B,F); starts (T,B) bool: h, c zeroed before step t; w_ih (4H,F), w_hh
   (4H,H), b1, b2 (4H, or NULL) as in nn.LSTM; wT (F+H,4H), bs (4H) the prepared weights
   (see prepare_SFX), written first when `prepare` is nonzero, else as a previous call left
   them; h0, c0 (B,H). Writes inp (T,B,F+H+1) = [x_t, h_{t-1} after the reset, 1] (the
   backward's matmul operand), act (T,B,4H) the gate activations (i,f,g,o), c, tc, z
   (T,B,H) cell states, tanh(c) (kept: the backward passes would otherwise recompute it)
   and outputs. */
void lstm_fwd_SFX(long T, long B, long H, long F, const real_t* restrict x,
                  const unsigned char* restrict starts, const real_t* restrict w_ih,
                  const real_t* restrict w_hh, const real_t* restrict b1,
                  const real_t* restrict b2, long prepare, real_t* restrict wT,
                  real_t* restrict bs, const real_t* restrict h0,
                  const real_t* restrict c0, real_t* restrict inp, real_t* restrict act,
                  real_t* restrict c, real_t* restrict tc, real_t* restrict z) {
  const long G = 4 * H, L = F + H + 1;
  if (prepare) prepare_SFX(H, F, w_ih, w_hh, b1, b2, wT, bs);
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
      for (long k = 0; k < G; k++) a[k] = bs[k];
    }
    gemm_SFX(B, F + H, G, inp + t * B * L, L, wT, act + t * B * G, 0);
    /* The nonlinearities in two passes: first each gate alone over all envs (short,
       independent chains), then the cell; one pass per element kept too few elements in
       flight for the out-of-order window (its chain: exp, sigmoid, c, exp, tanh). */
    for (long b = 0; b < B; b++) {
      real_t* a = act + (t * B + b) * G;
      #pragma omp simd
      for (long k = 0; k < 2 * H; k++) a[k] = SIGM_SFX(a[k]);
      #pragma omp simd
      for (long k = 2 * H; k < 3 * H; k++) a[k] = TANH(a[k]);
      #pragma omp simd
      for (long k = 3 * H; k < G; k++) a[k] = SIGM_SFX(a[k]);
    }
    for (long b = 0; b < B; b++) {
      long tb = t * B + b;
      const real_t* a = act + tb * G;
      const real_t* cs = t ? c + (tb - B) * H : c0 + b * H;
      real_t kp = starts[tb] ? 0 : 1;
      real_t* cc = c + tb * H;
      real_t* tt = tc + tb * H;
      real_t* zz = z + tb * H;
      #pragma omp simd
      for (long h = 0; h < H; h++) {
        real_t i = a[h], f = a[H + h], g = a[2 * H + h], o = a[3 * H + h];
        real_t cn = FMA_SFX(f, kp * cs[h], i * g);  /* as gcc contracted it before */
        real_t th = TANH(cn);
        cc[h] = cn;
        tt[h] = th;
        zz[h] = o * th;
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

/* The weight gradients in nn.LSTM's layout from gw (F+H+1, 4H) = inp^T @ gP (the
   orientation MKL runs fastest): out = [dL/dW_ih (4H,F), dL/dW_hh (4H,H), dL/db (4H)],
   contiguous, so that autograd's accumulation into the parameters' .grad is a plain add
   (into a transposed view it cost ~25 us per network). */
void lstm_wgrad_SFX(long H, long F, const real_t* restrict gw, real_t* restrict out) {
  const long G = 4 * H;
  transpose_SFX(F, G, gw, G, out, F);
  transpose_SFX(H, G, gw + F * G, G, out + G * F, H);
  for (long k = 0; k < G; k++) out[G * (F + H) + k] = gw[(F + H) * G + k];
}
"""

_FUNCTIONS = [f"lstm_{d}_{s}" for d in ("fwd", "bwd", "wgrad") for s in ("f32", "f64")]
_NAME = "lstm"
# The trading (H 32, F 3) and CartPole (H 64, F 4) sizes get compile-time copies.
_CASES = [{"H": 32, "F": 3}, {"H": 64, "F": 4}, {"H": 32}, {"H": 64}]
_SOURCE = _PRELUDE + native.instantiate(
    # once: the string work costs ~0.1 ms
    native.specialize(native.specialize(native.specialize(
        _C_TEMPLATE, "lstm_fwd", _CASES), "lstm_bwd", [{"H": 32}, {"H": 64}]),
        "lstm_wgrad", _CASES))
_L, _P = ctypes.c_long, ctypes.c_void_p
# Argument types set once: ctypes then converts plain ints (data_ptr()) itself, ~3 us per
# call less than building a c_void_p / c_long object per argument in Python.
_ARGTYPES = {"fwd": [_L] * 4 + [_P] * 6 + [_L] + [_P] * 9, "bwd": [_L] * 3 + [_P] * 12,
             "wgrad": [_L] * 2 + [_P] * 2}


def _lib():
    lib = native.load_kernel(_NAME, _SOURCE, _FUNCTIONS)
    if lib is not None and not getattr(lib, "_tradelab_typed", False):
        for fn in _FUNCTIONS:
            getattr(lib, fn).argtypes = _ARGTYPES[fn.split("_")[1]]
        lib._tradelab_typed = True
    return lib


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


PREP_ATTR = "_tradelab_lstm_prepared"


def _params(lstm: nn.LSTM) -> tuple[torch.Tensor, ...]:
    """(w_ih, w_hh, b_ih, b_hh) of ``lstm``; the biases None without bias."""
    d = lstm._parameters  # nn.Module.__getattr__ costs ~0.4 us per name
    if lstm.bias:
        return d["weight_ih_l0"], d["weight_hh_l0"], d["bias_ih_l0"], d["bias_hh_l0"]
    return d["weight_ih_l0"], d["weight_hh_l0"], None, None


def _prepared(lstm: nn.LSTM, params: tuple, dtype: torch.dtype, force: bool
              ) -> tuple[torch.Tensor, bool]:
    """The buffer of ``lstm``'s prepared weights (wT (F+H, 4H) then b_ih + b_hh (4H), as
    the C forward lays them out) and whether the C call must (re)write it.

    The buffer lives on the module; it is current while every parameter has the same
    storage and version counter as when it was written (an optimizer step, ``copy_``,
    ``load_state_dict``, ``FlatParameters.stepped`` all bump the version; an in-place
    change through ``p.data``, which has a version counter of its own, is not seen: make
    such changes under ``torch.no_grad()`` on ``p`` itself). ``force``: the caller
    rewrites it anyway (the update path, where the weights change every step)."""
    key = (dtype, *((p.data_ptr(), p._version) for p in params if p is not None))
    held = lstm.__dict__.get(PREP_ATTR)
    if held is not None and held[0] == key and not force:
        return held[1], False
    if held is not None and held[1].dtype == dtype:
        buf = held[1]
    else:
        hidden, n_in = lstm.hidden_size, lstm.input_size
        buf = torch.empty((n_in + hidden + 1) * 4 * hidden, dtype=dtype)
    lstm.__dict__[PREP_ATTR] = (key, buf)
    return buf, True


def _forward(lstm: nn.LSTM, t_len: int, b: int, x: torch.Tensor, starts: torch.Tensor,
             h0: torch.Tensor, c0: torch.Tensor, force: bool) -> tuple[torch.Tensor, int]:
    """The C forward pass over ``t_len`` steps of ``b`` envs into one new buffer: inp
    (T*B, F+H+1), act (T, B, 4H), c, tanh(c), z (T, B, H) one after the other; returns it
    and the offset (elements) of c. ``x`` (T*B*F elements), ``starts`` (bool, T*B), ``h0``,
    ``c0`` (B*H) contiguous; ``force``: prepare the weights even when the cached layout
    looks current."""
    hidden, n_in = lstm.hidden_size, lstm.input_size
    params = _params(lstm)
    w_ih = params[0]
    if w_ih.dtype != x.dtype or h0.dtype != x.dtype or c0.dtype != x.dtype:
        raise TypeError(f"fused LSTM: input {x.dtype}, state {h0.dtype}/{c0.dtype} and "
                        f"weights {w_ih.dtype} must have one dtype")
    if (x.numel() != t_len * b * n_in or starts.numel() != t_len * b
            or h0.numel() != b * hidden or c0.numel() != b * hidden):  # C trusts the sizes
        raise ValueError(f"fused LSTM: x {tuple(x.shape)}, starts {tuple(starts.shape)}, "
                         f"state {tuple(h0.shape)}/{tuple(c0.shape)} for T {t_len}, B {b}, "
                         f"F {n_in}, H {hidden}")
    if not all(p is None or p.is_contiguous() for p in params):
        raise ValueError("fused LSTM: the parameters must be contiguous")
    prep, prepare = _prepared(lstm, params, x.dtype, force)
    g4, n_tb = 4 * hidden, t_len * b
    o_act = n_tb * (n_in + hidden + 1)
    o_c = o_act + n_tb * g4
    # Each C argument is held by a name: a temporary could be freed (and its memory
    # reused) before the call runs.
    buf = x.new_empty(o_c + 3 * n_tb * hidden)
    p, item, p_prep = buf.data_ptr(), buf.element_size(), prep.data_ptr()
    o_tc = o_c + n_tb * hidden
    getattr(_lib(), f"lstm_fwd_{native.suffix(x.dtype)}")(
        t_len, b, hidden, n_in, x.data_ptr(), starts.data_ptr(),
        *(q.data_ptr() if q is not None else None for q in params), int(prepare), p_prep,
        p_prep + (n_in + hidden) * g4 * item, h0.data_ptr(), c0.data_ptr(), p,
        p + o_act * item, p + o_c * item, p + o_tc * item, p + (o_tc + n_tb * hidden) * item)
    return buf, o_c


class _FusedLSTM(torch.autograd.Function):
    """(x, h0, c0, starts, weights) -> (z, act, c, tanh(c)); see the module docstring.
    ``lstm`` rides along (not differentiated): the C pass reads its parameters."""

    @staticmethod
    def forward(ctx, x, h0, c0, starts, lstm, w_ih, w_hh, b_ih, b_hh):
        t_len, b, _ = x.shape
        hidden = lstm.hidden_size
        buf, o_c = _forward(lstm, t_len, b, x.contiguous(), starts, h0.contiguous(),
                            c0.contiguous(), force=True)
        n, shape, stride = t_len * b * hidden, (t_len, b, hidden), (b * hidden, hidden, 1)
        act = buf.as_strided((t_len, b, 4 * hidden), (4 * b * hidden, 4 * hidden, 1),
                             o_c - 4 * n)
        c, tc, z = (buf.as_strided(shape, stride, o_c + k * n) for k in range(3))
        ctx.save_for_backward(act, c, c0, w_hh)
        # Not autograd outputs (no reference cycle): the buffer (inp is read from it in the
        # backward), tanh(c) (non-differentiable), the resets.
        ctx.buf, ctx.tc, ctx.starts, ctx.n_in = buf, tc, starts, x.shape[2]
        ctx.w_ih = w_ih if ctx.needs_input_grad[0] else None
        ctx.mark_non_differentiable(tc)  # tanh(c): read by the penalty, its c carries the grad
        ctx.set_materialize_grads(False)
        return z, act, c, tc

    @staticmethod
    @once_differentiable
    def backward(ctx, g_z, g_act, g_c, _g_tc):
        act, c, c0, w_hh = ctx.saved_tensors
        needs = ctx.needs_input_grad
        t_len, b, g4 = act.shape
        hidden = g4 // 4
        g_z = torch.zeros_like(c) if g_z is None else g_z
        if g_act is not None or g_c is not None:  # the C pass takes both or neither
            g_act = torch.zeros_like(act) if g_act is None else g_act
            g_c = torch.zeros_like(c) if g_c is None else g_c
        buf, gP, o_dh, o_g = _backward(act, c, ctx.tc, c0, w_hh, ctx.starts, ctx.buf,
                                       ctx.n_in, g_z, g_act, g_c, None)
        n_in = ctx.n_in
        g_b = (buf.as_strided((g4,), (1,), o_g + g4 * (n_in + hidden)) if needs[7] or needs[8]
               else None)
        return ((gP @ ctx.w_ih.detach()).view(t_len, b, n_in) if needs[0] else None,
                buf.as_strided((b, hidden), (hidden, 1), o_dh) if needs[1] else None,
                (buf.as_strided((b, hidden), (hidden, 1), o_dh + b * hidden) if needs[2]
                 else None), None, None,
                buf.as_strided((g4, n_in), (n_in, 1), o_g),
                buf.as_strided((g4, hidden), (hidden, 1), o_g + g4 * n_in),
                g_b if needs[7] else None, g_b if needs[8] else None)


def _backward(act: torch.Tensor, c: torch.Tensor, tc: torch.Tensor, c0: torch.Tensor,
              w_hh: torch.Tensor, starts: torch.Tensor, fwd_buf: torch.Tensor, n_in: int,
              g_z: torch.Tensor, g_act: torch.Tensor | None, g_c: torch.Tensor | None,
              grad_out: torch.Tensor | None
              ) -> tuple[torch.Tensor, torch.Tensor, int, int]:
    """The C reverse pass and the weight gradients of one forward (``fwd_buf`` from
    :func:`_forward`, ``act``/``c``/``tc`` its views); ``g_z`` (T, B, H) and, both or
    neither, ``g_act`` (T, B, 4H) and ``g_c`` (T, B, H): the gradients on the outputs.

    Returns (buf, gP, o_dh, o_g): one new buffer holding gP (T*B, 4H) = dL/d(gate
    pre-activations), dL/dh0 and dL/dc0 (B, H) each from element ``o_dh`` on, and, when
    ``grad_out`` is None, the weight gradients in the parameters' layout [dL/dW_ih (4H, F),
    dL/dW_hh (4H, H), dL/db (4H)] from element ``o_g`` on; else they are written into
    ``grad_out`` (contiguous, those 4H (F + H + 1) elements)."""
    t_len, b, g4 = act.shape
    hidden = g4 // 4
    n_tb, width = t_len * b, n_in + hidden + 1
    # One allocation: gP (T*B, 4H), dh, dc (B, H), then the weight gradients in the
    # parameters' layout (4H*F + 4H*H + 4H).
    buf = act.new_empty(n_tb * g4 + 2 * b * hidden + (width * g4 if grad_out is None else 0))
    p, item = buf.data_ptr(), buf.element_size()
    o_dh = n_tb * g4
    o_g = o_dh + 2 * b * hidden
    gP = buf.as_strided((n_tb, g4), (g4, 1))
    w_hh, c0 = w_hh.contiguous(), c0.contiguous()
    g_z = g_z.contiguous()
    if g_act is not None:
        g_act, g_c = g_act.contiguous(), g_c.contiguous()
    lib, sfx = _lib(), native.suffix(act.dtype)
    getattr(lib, f"lstm_bwd_{sfx}")(
        t_len, b, hidden, w_hh.data_ptr(), act.data_ptr(), c.data_ptr(), tc.data_ptr(),
        c0.data_ptr(), starts.data_ptr(), g_z.data_ptr(),
        g_act.data_ptr() if g_act is not None else None,
        g_c.data_ptr() if g_c is not None else None, p, p + o_dh * item,
        p + (o_dh + b * hidden) * item)
    # [dL/dW_ih, dL/dW_hh, dL/db]^T (F+H+1, 4H) in one matmul with inp^T (a view of the
    # forward's buffer); this orientation runs ~30% faster in MKL than gP^T @ inp. The
    # C pass transposes it into the parameters' layout: autograd then accumulates into
    # their .grad with plain adds (into a transposed view: ~15 us more per network).
    gw = torch.mm(fwd_buf.as_strided((width, n_tb), (1, width)), gP)
    if grad_out is not None:
        if not grad_out.is_contiguous() or grad_out.numel() != width * g4:
            raise ValueError(f"fused LSTM: grad_out needs {width * g4} contiguous elements")
        getattr(lib, f"lstm_wgrad_{sfx}")(hidden, n_in, gw.data_ptr(), grad_out.data_ptr())
    else:
        getattr(lib, f"lstm_wgrad_{sfx}")(hidden, n_in, gw.data_ptr(), p + o_g * item)
    return buf, gP, o_dh, o_g


@dataclass
class Kept:
    """One forward of :func:`forward_kept`: its buffer and the views the backward and the
    contractive loss read (``z``, ``c``, ``tc`` (T, B, H), ``act`` (T, B, 4H))."""

    buf: torch.Tensor
    act: torch.Tensor
    c: torch.Tensor
    tc: torch.Tensor
    z: torch.Tensor
    c0: torch.Tensor
    starts: torch.Tensor
    n_in: int


def forward_kept(lstm: nn.LSTM, x: torch.Tensor, starts: torch.Tensor, h0: torch.Tensor,
                 c0: torch.Tensor) -> Kept:
    """The update path's forward without autograd (for a caller that runs the backward
    itself, :func:`backward_into`): x (T, B, F), starts (T, B) bool contiguous, h0/c0
    (B, H). The same C pass (and numbers) as :func:`lstm_run`."""
    _check(lstm)
    t_len, b, n_in = x.shape
    hidden = lstm.hidden_size
    c0 = c0.contiguous()
    buf, o_c = _forward(lstm, t_len, b, x.contiguous(), starts, h0.contiguous(), c0,
                        force=True)
    n, shape, stride = t_len * b * hidden, (t_len, b, hidden), (b * hidden, hidden, 1)
    act = buf.as_strided((t_len, b, 4 * hidden), (4 * b * hidden, 4 * hidden, 1),
                         o_c - 4 * n)
    c, tc, z = (buf.as_strided(shape, stride, o_c + k * n) for k in range(3))
    return Kept(buf, act, c, tc, z, c0, starts, n_in)


def backward_into(lstm: nn.LSTM, kept: Kept, g_z: torch.Tensor, g_act: torch.Tensor | None,
                  g_c: torch.Tensor | None, grad_out: torch.Tensor) -> None:
    """Gradients of the weights of ``lstm`` from the gradients on one :func:`forward_kept`
    run's outputs (``g_z`` (T, B, H); ``g_act``, ``g_c`` both or neither), WRITTEN (not
    added) into ``grad_out``: 4H (F + H + 1) contiguous elements laid out as [dL/dW_ih,
    dL/dW_hh, dL/db] (db: the gradient of each of the two biases)."""
    _backward(kept.act, kept.c, kept.tc, kept.c0, _params(lstm)[1], kept.starts, kept.buf,
              kept.n_in, g_z, g_act, g_c, grad_out)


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
    resets = (starts if starts.dtype == torch.bool and starts.is_contiguous()
              else starts.to(torch.bool).contiguous())  # C reads one byte per step and env
    w_ih, w_hh, b_ih, b_hh = _params(lstm)
    if b_ih is None:
        b_ih = b_hh = torch.zeros(4 * lstm.hidden_size, dtype=x.dtype)
    z, act, c, tc = _FusedLSTM.apply(x, h0, c0, resets, lstm, w_ih, w_hh, b_ih, b_hh)
    setattr(z, RUN_ATTR, LSTMRun(act, c, tc, resets, lstm, x, state, starts))
    return z


def lstm_step(lstm: nn.LSTM, x: torch.Tensor, state: tuple[torch.Tensor, torch.Tensor],
              start: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
    """One step without autograd (the rollout path): x (B, F), state (h, c) each (B, H),
    start (B,) bool (state zeroed first) or None. Returns the new (h, c); h is the
    output z. The weights' transposed layout is kept on ``lstm`` between calls (see
    :func:`_prepared`) and rebuilt when a parameter's version or storage changed."""
    _check(lstm)
    if start is None:
        start = torch.zeros(x.shape[0], dtype=torch.bool)
    elif start.dtype != torch.bool:
        start = start.to(torch.bool)
    b, hidden = x.shape[0], lstm.hidden_size
    buf, o_c = _forward(lstm, 1, b, x.contiguous(), start.contiguous(),
                        state[0].contiguous(), state[1].contiguous(), force=False)
    return (buf.as_strided((b, hidden), (hidden, 1), o_c + 2 * b * hidden),
            buf.as_strided((b, hidden), (hidden, 1), o_c))
