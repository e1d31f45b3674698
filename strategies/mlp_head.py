"""The recurrent networks' MLP head ``Linear -> activation -> Linear`` fused: forward and
backward each ONE C call.

:class:`strategies.networks.RecurrentNet` runs its head through here whenever nothing else
is in it: no position encoder and both dropouts inactive (``p == 0`` or ``eval()`` mode),
i.e. the CartPole networks always and the trading networks never in training.

Why: over a PPO minibatch ((256, 64) rows, 64 hidden units, 1-2 outputs) the head's
arithmetic is three (256 x 64) @ (64 x 64) products (~25-30 us each here, MKL or C alike),
but through ``nn.Sequential`` it is 7 module calls, ~20 torch ops and 7 autograd nodes whose
dispatch, bookkeeping and full memory passes (the activation, its derivative, bias sums,
the transposed weight gradients' copies) cost as much again. Here the forward is one pass
(per block of 4 rows: the first product, the activation, the small output product) and
the backward one more (per row the output layer's gradients and dL/d(pre-activation);
then dL/dW1 and dL/dz as two register-blocked products), in one autograd node.

Numbers: the same as the modules up to float rounding (sums in a different order; float32
tanh and silu use the inlined exp/tanh of :mod:`strategies.native`, float32 accuracy), and
the same bits for the same inputs. Without a C compiler, off CPU, for dtypes other than
float32/float64, or with ``TRADELAB_MLP_HEAD_KERNEL=eager`` (``TRADELAB_KERNELS=eager``),
:func:`fused_head` computes the same head with torch ops (three ops forward, the modules'
autograd backward).

Shapes: ``z`` (..., H) any leading shape, ``w1`` (M, H), ``b1`` (M,), ``w2`` (A, M),
``b2`` (A,); output (..., A).
"""

from __future__ import annotations

import ctypes

import torch
from torch import nn
from torch.autograd.function import once_differentiable

from strategies import native

# The activations the fused head knows: module type -> C code (0 relu, 1 tanh, 2 silu).
ACTIVATIONS: dict[type[nn.Module], str] = {nn.ReLU: "relu", nn.Tanh: "tanh", nn.SiLU: "silu"}
_ACT_CODE = {"relu": 0, "tanh": 1, "silu": 2}

_C_TEMPLATE = r"""
typedef real_t vec_SFX __attribute__((vector_size(64)));
#define LD_SFX(v, p) __builtin_memcpy(&(v), (p), 64)  /* unaligned vector load / store */
#define ST_SFX(p, v) __builtin_memcpy((p), &(v), 64)

/* out[r, 0:N] = bias[0:N] (0 if NULL) + sum_k A[r*sai + k*sak] B[k*ldb + 0:N], r < R.
   Blocks of 4 rows x 4 vectors: 16 register accumulators, each B vector loaded once per k
   and used 4 times. */
static inline __attribute__((always_inline)) void gemm_SFX(
    long R, long N, long K, const real_t* restrict A, long sai, long sak,
    const real_t* restrict B, long ldb, const real_t* restrict bias, real_t* restrict out,
    long ldo) {
  const long V = 64 / sizeof(real_t);
  long r = 0;
  for (; r + 4 <= R; r += 4) {
    const real_t* a = A + r * sai;
    long n = 0;
    for (; n + 4 * V <= N; n += 4 * V) {
      vec_SFX c[4][4];
      for (int j = 0; j < 4; j++) {
        vec_SFX b0 = {0};
        if (bias) LD_SFX(b0, bias + n + j * V);
        for (int i = 0; i < 4; i++) c[i][j] = b0;
      }
      for (long k = 0; k < K; k++) {
        vec_SFX b[4];
        for (int j = 0; j < 4; j++) LD_SFX(b[j], B + k * ldb + n + j * V);
        for (int i = 0; i < 4; i++) {
          real_t s = a[i * sai + k * sak];
          for (int j = 0; j < 4; j++) c[i][j] += s * b[j];
        }
      }
      for (int i = 0; i < 4; i++)
        for (int j = 0; j < 4; j++) ST_SFX(out + (r + i) * ldo + n + j * V, c[i][j]);
    }
    for (; n + V <= N; n += V) {
      vec_SFX c[4];
      vec_SFX b0 = {0};
      if (bias) LD_SFX(b0, bias + n);
      for (int i = 0; i < 4; i++) c[i] = b0;
      for (long k = 0; k < K; k++) {
        vec_SFX b;
        LD_SFX(b, B + k * ldb + n);
        for (int i = 0; i < 4; i++) c[i] += a[i * sai + k * sak] * b;
      }
      for (int i = 0; i < 4; i++) ST_SFX(out + (r + i) * ldo + n, c[i]);
    }
    for (; n < N; n++)
      for (int i = 0; i < 4; i++) {
        real_t s = bias ? bias[n] : 0;
        for (long k = 0; k < K; k++) s += a[i * sai + k * sak] * B[k * ldb + n];
        out[(r + i) * ldo + n] = s;
      }
  }
  for (; r < R; r++)
    for (long n = 0; n < N; n++) {
      real_t s = bias ? bias[n] : 0;
      for (long k = 0; k < K; k++) s += A[r * sai + k * sak] * B[k * ldb + n];
      out[r * ldo + n] = s;
    }
}

#include <stdlib.h>

static inline real_t sigm_SFX(real_t x) { return 1 / (1 + EXP(-CLAMP(x))); }

/* act(x) over a row (0 relu, 1 tanh, 2 silu), in place. */
static inline void act_row_SFX(long M, long act, real_t* restrict p) {
  if (act == 0) {
    #pragma omp simd
    for (long m = 0; m < M; m++) p[m] = p[m] > 0 ? p[m] : 0;
  } else if (act == 1) {
    #pragma omp simd
    for (long m = 0; m < M; m++) p[m] = TANH(p[m]);
  } else {
    #pragma omp simd
    for (long m = 0; m < M; m++) p[m] = p[m] * sigm_SFX(p[m]);
  }
}

/* Forward of rows z (N,H): y (N,A) = act(z @ w1^T + b1) @ w2^T + b2. keep (N,M), unless
   NULL (no backward to come), gets act(.) (relu, tanh) or the pre-activation (silu, whose
   derivative needs it). Returns nonzero when out of memory (nothing written). */
static inline __attribute__((always_inline)) int head_fwd_impl_SFX(
    long N, long H, long M, long A, long act, const real_t* restrict z,
    const real_t* restrict w1, const real_t* restrict b1, const real_t* restrict w2,
    const real_t* restrict b2, real_t* restrict keep, real_t* restrict y) {
  /* w1 transposed (the product's B operand) and room for a block of rows + one row. */
  real_t* w1t = malloc(sizeof(real_t) * (H * M + 5 * M));
  if (!w1t) return 1;
  real_t* blk = w1t + H * M;
  real_t* tmp = blk + 4 * M;
  for (long m = 0; m < M; m++)
    for (long k = 0; k < H; k++) w1t[k * M + m] = w1[m * H + k];
  for (long r0 = 0; r0 < N; r0 += 4) {
    long R = N - r0 < 4 ? N - r0 : 4;
    real_t* out = keep ? keep + r0 * M : blk;
    gemm_SFX(R, M, H, z + r0 * H, H, 1, w1t, M, b1, out, M);
    for (long r = 0; r < R; r++) {
      real_t* h = out + r * M;
      if (act == 2 && keep) {  /* keep the pre-activation, the output layer reads act(.) */
        for (long m = 0; m < M; m++) tmp[m] = h[m];
        h = tmp;
      }
      act_row_SFX(M, act, h);
      for (long a = 0; a < A; a++) {
        real_t s = 0;
        #pragma omp simd reduction(+:s)
        for (long m = 0; m < M; m++) s += h[m] * w2[a * M + m];
        y[(r0 + r) * A + a] = s + b2[a];
      }
    }
  }
  free(w1t);
  return 0;
}

/* Backward for gy (N,A) = dL/dy. keep, w1, w2, z as in the forward. Writes (each skipped
   when NULL) gw2 (A,M), gb2 (A), gw1 (M,H), gb1 (M), gz (N,H); ga (N,M) scratch =
   dL/d(pre-activation), needed (and written) when any of gw1, gb1, gz is. Returns nonzero
   when out of memory (nothing written). */
static inline __attribute__((always_inline)) int head_bwd_impl_SFX(
    long N, long H, long M, long A, long act, const real_t* restrict z,
    const real_t* restrict w1, const real_t* restrict w2, const real_t* restrict keep,
    const real_t* restrict gy, real_t* restrict ga, real_t* restrict gw2,
    real_t* restrict gb2, real_t* restrict gw1, real_t* restrict gb1, real_t* restrict gz) {
  int inner = gw1 || gb1 || gz;
  real_t* sg = 0;  /* silu: per row the sigmoid and the output of the pre-activation */
  real_t* hs = 0;
  if (act == 2) {
    sg = malloc(sizeof(real_t) * 2 * M);
    if (!sg) return 1;
    hs = sg + M;
  }
  if (gw2) for (long i = 0; i < A * M; i++) gw2[i] = 0;
  if (gb2) for (long a = 0; a < A; a++) gb2[a] = 0;
  if (gb1) for (long m = 0; m < M; m++) gb1[m] = 0;
  for (long r = 0; r < N; r++) {
    const real_t* p = keep + r * M;
    const real_t* g = gy + r * A;
    const real_t* h = p;
    if (act == 2) {  /* silu: sigmoid and output of the kept pre-activation */
      #pragma omp simd
      for (long m = 0; m < M; m++) { sg[m] = sigm_SFX(p[m]); hs[m] = p[m] * sg[m]; }
      h = hs;
    }
    if (gb2) for (long a = 0; a < A; a++) gb2[a] += g[a];
    if (gw2)
      for (long a = 0; a < A; a++) {
        real_t* o = gw2 + a * M;
        real_t c = g[a];
        #pragma omp simd
        for (long m = 0; m < M; m++) o[m] += c * h[m];
      }
    if (!inner) continue;
    real_t* d = ga + r * M;  /* dL/dh = gy @ w2, then times act'(pre) */
    #pragma omp simd
    for (long m = 0; m < M; m++) d[m] = 0;
    for (long a = 0; a < A; a++) {
      real_t c = g[a];
      #pragma omp simd
      for (long m = 0; m < M; m++) d[m] += c * w2[a * M + m];
    }
    if (act == 0) {  /* h > 0 exactly where the pre-activation is */
      #pragma omp simd
      for (long m = 0; m < M; m++) d[m] = p[m] > 0 ? d[m] : 0;
    } else if (act == 1) {
      #pragma omp simd
      for (long m = 0; m < M; m++) d[m] *= 1 - p[m] * p[m];
    } else {
      #pragma omp simd
      for (long m = 0; m < M; m++) d[m] *= sg[m] * (1 + p[m] * (1 - sg[m]));
    }
    if (gb1) {
      #pragma omp simd
      for (long m = 0; m < M; m++) gb1[m] += d[m];
    }
  }
  if (gw1) gemm_SFX(M, H, N, ga, 1, M, z, H, 0, gw1, H);
  if (gz) gemm_SFX(N, H, M, ga, M, 1, w1, H, 0, gz, H);
  free(sg);
  return 0;
}

/* The exported entry points: compile-time copies for the CartPole head (64 -> 64 -> 2 or
   1), where gcc unrolls the per-row loops, else the run-time sizes. */
int head_fwd_SFX(long N, long H, long M, long A, long act, const real_t* restrict z,
                 const real_t* restrict w1, const real_t* restrict b1,
                 const real_t* restrict w2, const real_t* restrict b2,
                 real_t* restrict keep, real_t* restrict y) {
  if (H == 64 && M == 64 && A == 2)
    return head_fwd_impl_SFX(N, 64, 64, 2, act, z, w1, b1, w2, b2, keep, y);
  if (H == 64 && M == 64 && A == 1)
    return head_fwd_impl_SFX(N, 64, 64, 1, act, z, w1, b1, w2, b2, keep, y);
  return head_fwd_impl_SFX(N, H, M, A, act, z, w1, b1, w2, b2, keep, y);
}

int head_bwd_SFX(long N, long H, long M, long A, long act, const real_t* restrict z,
                 const real_t* restrict w1, const real_t* restrict w2,
                 const real_t* restrict keep, const real_t* restrict gy,
                 real_t* restrict ga, real_t* restrict gw2, real_t* restrict gb2,
                 real_t* restrict gw1, real_t* restrict gb1, real_t* restrict gz) {
  if (H == 64 && M == 64 && A == 2)
    return head_bwd_impl_SFX(N, 64, 64, 2, act, z, w1, w2, keep, gy, ga, gw2, gb2, gw1,
                             gb1, gz);
  if (H == 64 && M == 64 && A == 1)
    return head_bwd_impl_SFX(N, 64, 64, 1, act, z, w1, w2, keep, gy, ga, gw2, gb2, gw1,
                             gb1, gz);
  return head_bwd_impl_SFX(N, H, M, A, act, z, w1, w2, keep, gy, ga, gw2, gb2, gw1, gb1,
                           gz);
}
"""

_FUNCTIONS = [f"{fn}_{sfx}" for fn in ("head_fwd", "head_bwd") for sfx in ("f32", "f64")]
_NAME = "mlp_head"
_N_PTRS = {"head_fwd": 7, "head_bwd": 11}
_state: dict[str, object] = {}  # "lib": the loaded kernel or None, "fns": by (name, dtype)


def _fns() -> dict | None:
    """{(name, dtype): C function} of the loaded kernel, or None when it is unavailable.

    Cached here with the arguments typed (Python ints and None pass straight through):
    building the source string or ctypes argument objects per call costs more than a
    small head's arithmetic."""
    if "lib" not in _state:
        lib = native.load_kernel(_NAME, native.instantiate(_C_TEMPLATE), _FUNCTIONS)
        fns = None
        if lib is not None:
            fns = {}
            for name, n_ptrs in _N_PTRS.items():
                for dtype in (torch.float32, torch.float64):
                    fn = getattr(lib, f"{name}_{native.suffix(dtype)}")
                    fn.argtypes = [ctypes.c_long] * 5 + [ctypes.c_void_p] * n_ptrs
                    fn.restype = ctypes.c_int  # nonzero: out of memory
                    fns[(name, dtype)] = fn
        _state["lib"], _state["fns"] = lib, fns
    return _state["fns"]


def available(z: torch.Tensor | None = None) -> bool:
    """Whether the C head is built and usable (for ``z``: a float32/float64 CPU tensor)."""
    if z is not None and (z.dtype not in (torch.float32, torch.float64)
                          or z.device.type != "cpu"):
        return False
    return _fns() is not None


def use_native_kernel(enabled: bool = True) -> bool:
    """Switch the C head on (default when it builds) or off (:func:`eager_head`); returns
    whether it is in use. For benchmarks and tests."""
    _state.clear()
    native.forget(_NAME)
    if not enabled:
        native._libs[_NAME] = None
    return available()


def _ptr(t: torch.Tensor | None) -> int | None:
    return None if t is None else t.data_ptr()


def _c_forward(fn, z: torch.Tensor, w1: torch.Tensor, b1: torch.Tensor, w2: torch.Tensor,
               b2: torch.Tensor, code: int, keep: bool
               ) -> tuple[torch.Tensor, torch.Tensor | None]:
    """(y (..., A), keep (N, M) or None) for contiguous ``z`` (..., H), N = its rows, and
    contiguous weights; ``keep``: also return what the backward needs. Outputs are
    allocated in their final shapes (no view ops: they cost as much as the small call)."""
    shape = z.shape
    hid, m, a = shape[-1], w1.shape[0], w2.shape[0]
    n = z.numel() // hid if hid else 0
    kept = z.new_empty(n, m) if keep else None
    y = z.new_empty(*shape[:-1], a)
    if fn(n, hid, m, a, code, z.data_ptr(), w1.data_ptr(), b1.data_ptr(), w2.data_ptr(),
          b2.data_ptr(), _ptr(kept), y.data_ptr()):
        raise MemoryError("mlp_head: C forward could not allocate its scratch")
    return y, kept


class FusedHead(torch.autograd.Function):
    """``act(z @ w1.T + b1) @ w2.T + b2`` over rows of ``z`` (..., H), C forward and
    backward (see the module docstring). Inputs must be contiguous CPU float32/float64
    tensors of one dtype (what :func:`fused_head` checks)."""

    @staticmethod
    def forward(ctx, z: torch.Tensor, w1: torch.Tensor, b1: torch.Tensor, w2: torch.Tensor,
                b2: torch.Tensor, act: str) -> torch.Tensor:
        fns = _fns()
        y, keep = _c_forward(fns[("head_fwd", z.dtype)], z, w1, b1, w2, b2, _ACT_CODE[act],
                             True)
        ctx.code, ctx.bwd = _ACT_CODE[act], fns[("head_bwd", z.dtype)]
        ctx.save_for_backward(z, w1, w2, keep)
        return y

    @staticmethod
    @once_differentiable
    def backward(ctx, gy: torch.Tensor):
        z, w1, w2, keep = ctx.saved_tensors
        need_z, need_w1, need_b1, need_w2, need_b2, _ = ctx.needs_input_grad
        (n, m), hid, a = keep.shape, z.shape[-1], w2.shape[0]
        gy = gy.contiguous()
        new = z.new_empty
        gz = new(z.shape) if need_z else None
        gw1 = new(m, hid) if need_w1 else None
        gb1 = new(m) if need_b1 else None
        ga = new(n, m) if need_z or need_w1 or need_b1 else None
        gw2 = new(a, m) if need_w2 else None
        gb2 = new(a) if need_b2 else None
        if ctx.bwd(n, hid, m, a, ctx.code, z.data_ptr(), w1.data_ptr(), w2.data_ptr(),
                   keep.data_ptr(), gy.data_ptr(), _ptr(ga), _ptr(gw2), _ptr(gb2), _ptr(gw1),
                   _ptr(gb1), _ptr(gz)):
            raise MemoryError("mlp_head: C backward could not allocate its scratch")
        return gz, gw1, gb1, gw2, gb2, None


def forward_kept(z: torch.Tensor, w1: torch.Tensor, b1: torch.Tensor, w2: torch.Tensor,
                 b2: torch.Tensor, act: str) -> tuple[torch.Tensor, torch.Tensor]:
    """The C forward without autograd, keeping what :func:`backward_into` needs: returns
    (y (..., A), kept (N, M)). For a caller that runs the backward itself; needs
    :func:`available` and contiguous tensors of one dtype."""
    return _c_forward(_fns()[("head_fwd", z.dtype)], z, w1, b1, w2, b2, _ACT_CODE[act],
                      True)


def backward_into(z: torch.Tensor, w1: torch.Tensor, w2: torch.Tensor, kept: torch.Tensor,
                  gy: torch.Tensor, act: str, gz: torch.Tensor, gw1: torch.Tensor,
                  gb1: torch.Tensor, gw2: torch.Tensor, gb2: torch.Tensor) -> None:
    """The C backward of one :func:`forward_kept` call for the output gradient ``gy``
    (..., A): WRITES dL/dz into ``gz`` (z's shape) and the weight and bias gradients into
    ``gw1`` (M, H), ``gb1`` (M,), ``gw2`` (A, M), ``gb2`` (A,) (contiguous, e.g. views of
    a flat gradient buffer)."""
    (n, m), hid, a = kept.shape, z.shape[-1], w2.shape[0]
    gy = gy.contiguous()
    ga = z.new_empty(n, m)
    if _fns()[("head_bwd", z.dtype)](
            n, hid, m, a, _ACT_CODE[act], z.data_ptr(), w1.data_ptr(), w2.data_ptr(),
            kept.data_ptr(), gy.data_ptr(), ga.data_ptr(), gw2.data_ptr(), gb2.data_ptr(),
            gw1.data_ptr(), gb1.data_ptr(), gz.data_ptr()):
        raise MemoryError("mlp_head: C backward could not allocate its scratch")


_TORCH_ACT = {"relu": torch.relu_, "tanh": torch.tanh_, "silu": torch.nn.functional.silu}


def eager_head(z: torch.Tensor, w1: torch.Tensor, b1: torch.Tensor, w2: torch.Tensor,
               b2: torch.Tensor, act: str) -> torch.Tensor:
    """The same head with torch ops (autograd-able): two addmm and the activation in place
    on the rows of ``z`` (what ``nn.Linear`` does for contiguous input, fewer calls)."""
    pre = torch.addmm(b1, z.reshape(-1, z.shape[-1]), w1.t())
    return torch.addmm(b2, _TORCH_ACT[act](pre), w2.t()).view(*z.shape[:-1], w2.shape[0])


def fused_head(z: torch.Tensor, w1: torch.Tensor, b1: torch.Tensor, w2: torch.Tensor,
               b2: torch.Tensor, act: str) -> torch.Tensor:
    """The head's output (..., A): the C node (:class:`FusedHead`) when a gradient is
    recorded, the C forward alone when not, :func:`eager_head` where C is unavailable
    (no compiler, not a CPU float32/float64 tensor, mixed dtypes)."""
    fns = _fns()
    fwd = fns.get(("head_fwd", z.dtype)) if fns is not None and z.is_cpu else None
    if fwd is None or not (w1.dtype == b1.dtype == w2.dtype == b2.dtype == z.dtype):
        return eager_head(z, w1, b1, w2, b2, act)
    if not z.is_contiguous():
        z = z.contiguous()
    if not (w1.is_contiguous() and b1.is_contiguous() and w2.is_contiguous()
            and b2.is_contiguous()):
        w1, b1, w2, b2 = w1.contiguous(), b1.contiguous(), w2.contiguous(), b2.contiguous()
    if torch.is_grad_enabled() and (z.requires_grad or w1.requires_grad or b1.requires_grad
                                    or w2.requires_grad or b2.requires_grad):
        return FusedHead.apply(z, w1, b1, w2, b2, act)
    return _c_forward(fwd, z, w1, b1, w2, b2, _ACT_CODE[act], False)[0]
