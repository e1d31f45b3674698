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

from strategies import native

_C_TEMPLATE = r"""
typedef real_t vec_SFX __attribute__((vector_size(64)));
#define LD_SFX(v, p) __builtin_memcpy(&(v), (p), 64)  /* unaligned vector load / store */
#define ST_SFX(p, v) __builtin_memcpy((p), &(v), 64)

/* out (M,N) += a (M,K, row stride lda) @ w (K,N), rows m with rowkeep[m] == 0 skipped.
   Accumulators stay in registers: blocks of 4 vectors along N (4 independent FMA chains),
   then 2 vectors x 2 k-chains, 1 vector x 4 k-chains (one chain alone would be bound by
   the FMA latency), then scalars. */
static void gemm_SFX(long M, long K, long N, const real_t* restrict a, long lda,
                     const real_t* restrict w, real_t* restrict out,
                     const real_t* restrict rowkeep) {
  const long V = 64 / sizeof(real_t);
  for (long m = 0; m < M; m++) {
    if (rowkeep[m] == 0) continue;
    const real_t* x = a + m * lda;
    real_t* o = out + m * N;
    long n = 0;
    for (; n + 4 * V <= N; n += 4 * V) {
      vec_SFX s0, s1, s2, s3, w0, w1, w2, w3;
      LD_SFX(s0, o + n); LD_SFX(s1, o + n + V); LD_SFX(s2, o + n + 2 * V);
      LD_SFX(s3, o + n + 3 * V);
      const real_t* wk = w + n;
      for (long k = 0; k < K; k++, wk += N) {
        LD_SFX(w0, wk); LD_SFX(w1, wk + V); LD_SFX(w2, wk + 2 * V); LD_SFX(w3, wk + 3 * V);
        real_t v = x[k];
        s0 += v * w0; s1 += v * w1; s2 += v * w2; s3 += v * w3;
      }
      ST_SFX(o + n, s0); ST_SFX(o + n + V, s1); ST_SFX(o + n + 2 * V, s2);
      ST_SFX(o + n + 3 * V, s3);
    }
    for (; n + 2 * V <= N; n += 2 * V) {
      vec_SFX s0, s1, s2, s3, w0, w1, w2, w3;
      LD_SFX(s0, o + n); LD_SFX(s1, o + n + V);
      s2 = s0 - s0; s3 = s2;
      long k = 0;
      for (; k + 2 <= K; k += 2) {
        const real_t* wk = w + k * N + n;
        LD_SFX(w0, wk); LD_SFX(w1, wk + V); LD_SFX(w2, wk + N); LD_SFX(w3, wk + N + V);
        s0 += x[k] * w0; s1 += x[k] * w1; s2 += x[k + 1] * w2; s3 += x[k + 1] * w3;
      }
      for (; k < K; k++) {
        LD_SFX(w0, w + k * N + n); LD_SFX(w1, w + k * N + n + V);
        s0 += x[k] * w0; s1 += x[k] * w1;
      }
      s0 += s2; s1 += s3;
      ST_SFX(o + n, s0); ST_SFX(o + n + V, s1);
    }
    for (; n + V <= N; n += V) {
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
    for (; n < N; n++) {
      real_t s = o[n];
      for (long k = 0; k < K; k++) s += x[k] * w[k * N + n];
      o[n] = s;
    }
  }
}

/* Forward. act (T,B,4H): in x W_ih^T + b_ih + b_hh, out the gate activations (i,f,g,o);
   whhT (H,4H) = W_hh^T; h0, c0 (B,H); keep (T,B) in {0,1}; inp (T,B,F+H+1): writes
   inp[..., F:F+H] = keep * h_{t-1}; c, z (T,B,H) cell states and outputs. */
void lstm_fwd_SFX(long T, long B, long H, long F, real_t* restrict act,
                  const real_t* restrict whhT, const real_t* restrict h0,
                  const real_t* restrict c0, const real_t* restrict keep,
                  real_t* restrict inp, real_t* restrict c, real_t* restrict z) {
  const long G = 4 * H, L = F + H + 1;
  for (long t = 0; t < T; t++) {
    const real_t* kt = keep + t * B;
    for (long b = 0; b < B; b++) {
      const real_t* hs = t ? z + ((t - 1) * B + b) * H : h0 + b * H;
      real_t* hp = inp + (t * B + b) * L + F;
      real_t kp = kt[b];
      #pragma omp simd
      for (long h = 0; h < H; h++) hp[h] = kp * hs[h];
    }
    gemm_SFX(B, H, G, inp + t * B * L + F, L, whhT, act + t * B * G, kt);
    for (long b = 0; b < B; b++) {
      long tb = t * B + b;
      real_t* a = act + tb * G;
      const real_t* cs = t ? c + (tb - B) * H : c0 + b * H;
      real_t kp = kt[b];
      real_t* cc = c + tb * H;
      real_t* zz = z + tb * H;
      #pragma omp simd
      for (long h = 0; h < H; h++) {
        real_t i = 1 / (1 + EXP(-CLAMP(a[h])));
        real_t f = 1 / (1 + EXP(-CLAMP(a[H + h])));
        real_t g = TANH(a[2 * H + h]);
        real_t o = 1 / (1 + EXP(-CLAMP(a[3 * H + h])));
        real_t cn = f * (kp * cs[h]) + i * g;
        cc[h] = cn;
        zz[h] = o * TANH(cn);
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
    long H, const real_t* restrict a, const real_t* restrict cs, const real_t* restrict cc,
    const real_t* restrict dzz, const real_t* restrict ga, const real_t* restrict gcc,
    real_t* restrict p, real_t* restrict dhb, real_t* restrict dcb, real_t kp,
    const int extra) {
  #pragma omp simd
  for (long h = 0; h < H; h++) {
    real_t i = a[h], f = a[H + h], g = a[2 * H + h], o = a[3 * H + h];
    real_t tc = TANH(cc[h]);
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

/* Backward. whh (4H,H) = W_hh; act, c, c0, keep as saved by the forward; dz (T,B,H) the
   gradient on z; gact (T,B,4H) on the activations and gcd (T,B,H) on c: both or neither
   (NULL). Writes gP (T,B,4H) = dL/d(pre-activations). dh, dc (B,H) must be zero on
   entry; on exit they hold dL/dh0, dL/dc0 (through the step-0 reset mask). */
void lstm_bwd_SFX(long T, long B, long H, const real_t* restrict whh,
                  const real_t* restrict act, const real_t* restrict c,
                  const real_t* restrict c0, const real_t* restrict keep,
                  const real_t* restrict dz, const real_t* restrict gact,
                  const real_t* restrict gcd, real_t* restrict gP, real_t* restrict dh,
                  real_t* restrict dc) {
  const long G = 4 * H;
  for (long t = T - 1; t >= 0; t--) {
    const real_t* kt = keep + t * B;
    for (long b = 0; b < B; b++) {
      long tb = t * B + b;
      const real_t* cs = t ? c + (tb - B) * H : c0 + b * H;
      if (gact)
        cell_bwd_SFX(H, act + tb * G, cs, c + tb * H, dz + tb * H, gact + tb * G,
                     gcd + tb * H, gP + tb * G, dh + b * H, dc + b * H, kt[b], 1);
      else
        cell_bwd_SFX(H, act + tb * G, cs, c + tb * H, dz + tb * H, 0, 0, gP + tb * G,
                     dh + b * H, dc + b * H, kt[b], 0);
    }
    gemm_SFX(B, G, H, gP + t * B * G, G, whh, dh, kt);  /* dL/dh_{t-1}, zero at resets */
  }
}
"""

_FUNCTIONS = [f"lstm_{d}_{s}" for d in ("fwd", "bwd") for s in ("f32", "f64")]
_NAME = "lstm"
_SOURCE = native.instantiate(_C_TEMPLATE)  # once: the string work costs ~0.1 ms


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


class _FusedLSTM(torch.autograd.Function):
    """(x, h0, c0, keep, weights) -> (z, act, c); see the module docstring."""

    @staticmethod
    def forward(ctx, x, h0, c0, keep, w_ih, w_hh, b_ih, b_hh):
        lib = _lib()
        sfx = native.suffix(x.dtype)
        t_len, b, n_in = x.shape
        hidden = w_hh.shape[1]
        # Rows [x_t, keep * h_{t-1}, 1] (the C pass fills the middle): the backward's one
        # matmul with it gives the W_ih, W_hh and bias gradients together.
        inp = x.new_empty(t_len * b, n_in + hidden + 1)
        x2 = x.detach().reshape(t_len * b, n_in)
        inp[:, :n_in] = x2
        inp[:, -1] = 1.0
        act = torch.addmm(b_ih.detach() + b_hh.detach(), x2, w_ih.detach().T)
        c = x.new_empty(t_len, b, hidden)
        z = x.new_empty(t_len, b, hidden)
        # Every tensor handed to C is held by a local name: a temporary could be freed
        # (and its memory reused) before the call runs.
        h0c, c0c = h0.detach().contiguous(), c0.detach().contiguous()
        whh_t = w_hh.detach().T.contiguous()
        getattr(lib, f"lstm_fwd_{sfx}")(
            *native.dims(t_len, b, hidden, n_in),
            *map(native.ptr, (act, whh_t, h0c, c0c, keep, inp, c, z)))
        act = act.view(t_len, b, 4 * hidden)
        ctx.save_for_backward(inp, act, c, c0c, keep, w_ih, w_hh)
        ctx.set_materialize_grads(False)
        return z, act, c

    @staticmethod
    def backward(ctx, g_z, g_act, g_c):
        inp, act, c, c0, keep, w_ih, w_hh = ctx.saved_tensors
        lib = _lib()
        sfx = native.suffix(act.dtype)
        t_len, b, g4 = act.shape
        hidden, n_in = g4 // 4, w_ih.shape[1]
        gP = act.new_empty(t_len * b, g4)
        dh = act.new_zeros(b, hidden)
        dc = act.new_zeros(b, hidden)
        whh = w_hh.detach().contiguous()
        g_z = torch.zeros_like(c) if g_z is None else g_z.contiguous()
        if g_act is not None or g_c is not None:  # the C pass takes both or neither
            g_act = torch.zeros_like(act) if g_act is None else g_act.contiguous()
            g_c = torch.zeros_like(c) if g_c is None else g_c.contiguous()
        getattr(lib, f"lstm_bwd_{sfx}")(
            *native.dims(t_len, b, hidden),
            *map(native.ptr, (whh, act, c, c0, keep, g_z, g_act, g_c, gP, dh, dc)))
        g_w = gP.T @ inp  # (4H, F+H+1): [dL/dW_ih, dL/dW_hh, dL/db]
        g_b = g_w[:, -1]
        g_x = (gP @ w_ih.detach()).view(t_len, b, n_in) if ctx.needs_input_grad[0] else None
        return g_x, dh, dc, None, g_w[:, :n_in], g_w[:, n_in:-1], g_b, g_b


@dataclass
class LSTMRun:
    """What one :func:`lstm_run` call kept, for the contractive loss to reuse.

    ``act`` (T, B, 4H) gate activations (i, f, g, o), ``c`` (T, B, H) cell states (both
    autograd outputs of the LSTM Function: gradients on them flow into its backward),
    ``keep`` (T, B) the reset mask; ``lstm``, ``x``, ``state``, ``starts`` identify the
    run (:meth:`matches`)."""

    act: torch.Tensor
    c: torch.Tensor
    keep: torch.Tensor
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


def lstm_run(lstm: nn.LSTM, x: torch.Tensor, state: tuple[torch.Tensor, torch.Tensor],
             starts: torch.Tensor) -> torch.Tensor:
    """Outputs z (T, B, H) of single-layer ``lstm`` over ``x`` (T, B, F) from ``state``
    (h0, c0) each (B, H), the state zeroed before every step where ``starts`` (T, B) is
    True. Needs :func:`available`. The returned tensor carries an :class:`LSTMRun` (as
    attribute ``RUN_ATTR``) that :func:`strategies.contractive.contractive_norms` picks
    up."""
    if lstm.num_layers != 1 or lstm.bidirectional or lstm.batch_first or lstm.proj_size:
        raise ValueError("the fused LSTM supports a single-layer, unidirectional, "
                         "time-major nn.LSTM without projections")
    h0, c0 = state
    keep = (~starts).to(x.dtype).contiguous()
    bias_ih = lstm.bias_ih_l0 if lstm.bias else torch.zeros(4 * lstm.hidden_size,
                                                             dtype=x.dtype)
    bias_hh = lstm.bias_hh_l0 if lstm.bias else bias_ih
    z, act, c = _FusedLSTM.apply(x, h0, c0, keep, lstm.weight_ih_l0, lstm.weight_hh_l0,
                                 bias_ih, bias_hh)
    setattr(z, RUN_ATTR, LSTMRun(act, c, keep, lstm, x, state, starts))
    return z


def lstm_step(lstm: nn.LSTM, x: torch.Tensor, state: tuple[torch.Tensor, torch.Tensor],
              keep: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """One step without autograd (the rollout path): x (B, F), state (h, c) each (B, H),
    keep (B,) float 0/1. Returns the new (h, c); h is the output z."""
    lib = _lib()
    b, n_in = x.shape
    hidden = lstm.hidden_size
    w_ih, w_hh = lstm.weight_ih_l0, lstm.weight_hh_l0
    # W_hh^T and the summed bias, re-made only when the weights change (version counter):
    # a rollout runs thousands of steps between two updates.
    key = (w_hh.data_ptr(), w_hh._version, lstm.bias_hh_l0._version, lstm.bias_ih_l0._version,
           x.dtype)
    cached = getattr(lstm, "_tradelab_step_cache", None)
    if cached is None or cached[0] != key:
        cached = (key, w_hh.detach().T.contiguous(),
                  (lstm.bias_ih_l0 + lstm.bias_hh_l0).detach())
        lstm._tradelab_step_cache = cached
    _, whh_t, bias = cached
    inp = x.new_empty(b, n_in + hidden + 1)
    act = torch.addmm(bias, x, w_ih.detach().T)
    c = x.new_empty(b, hidden)
    z = x.new_empty(b, hidden)
    h, c_prev, keep = state[0].contiguous(), state[1].contiguous(), keep.contiguous()
    getattr(lib, f"lstm_fwd_{native.suffix(x.dtype)}")(
        *native.dims(1, b, hidden, n_in),
        *map(native.ptr, (act, whh_t, h, c_prev, keep, inp, c, z)))
    return z, c
