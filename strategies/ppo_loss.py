"""The PPO loss of one minibatch and its gradient with respect to the logits and values,
in one pass (a C kernel; numpy without a compiler or with
``TRADELAB_PPO_LOSS_KERNEL=eager``): :func:`ppo_loss_terms` for autograd callers,
:func:`loss_and_grad` for callers that run the backward themselves
(:mod:`strategies.direct_update`)."""

from __future__ import annotations

import ctypes
import functools
import math

import numpy as np
import torch

from strategies import native

# One pass over the n steps: softmax, ratio, clipped surrogate, entropy, value error, their
# sums (in double) and the gradient of the loss with respect to the logits and values.
# Rows of logits (n, A); actions int64. out (7): loss, policy_loss, value_loss, entropy,
# approx_kl, clip_fraction, and 1 if any input was NaN/inf (tested on the bits: the
# -ffast-math build may not propagate NaNs through comparisons).
_LOSS_C = r"""
static inline int nonfinite_SFX(real_t x) {
  if (sizeof(real_t) == 4) { uint32_t u; memcpy(&u, &x, 4);
                             return (u & 0x7f800000u) == 0x7f800000u; }
  uint64_t u; memcpy(&u, &x, 8);
  return (u & 0x7ff0000000000000ull) == 0x7ff0000000000000ull;
}
static inline real_t log_SFX(real_t x) { return sizeof(real_t) == 4 ? logf(x) : log(x); }

void ppo_loss_SFX(long n, long A, const real_t* restrict logits,
                  const real_t* restrict values, const int64_t* restrict actions,
                  const real_t* restrict logp_old, const real_t* restrict adv,
                  const real_t* restrict ret, double clip_eps, double c1, double c2,
                  real_t* restrict g_logits, real_t* restrict g_values, double* out) {
  double s_pol = 0, s_val = 0, s_ent = 0, s_kl = 0, s_clip = 0;
  int bad = 0;
  const real_t inv_n = (real_t)(1.0 / n), lo = (real_t)(1 - clip_eps);
  const real_t hi = (real_t)(1 + clip_eps), eps = (real_t)clip_eps;
  for (long i = 0; i < n; i++) {
    const real_t* l = logits + i * A;
    real_t* g = g_logits + i * A;
    real_t m = l[0];
    for (long k = 0; k < A; k++) { bad |= nonfinite_SFX(l[k]); m = l[k] > m ? l[k] : m; }
    real_t tot = 0;
    for (long k = 0; k < A; k++) { g[k] = EXP(l[k] - m); tot += g[k]; }
    const real_t log_tot = log_SFX(tot), inv_tot = 1 / tot;
    real_t ent = 0;
    for (long k = 0; k < A; k++) { g[k] *= inv_tot; ent -= g[k] * (l[k] - m - log_tot); }
    const long a = (long)actions[i];
    const real_t log_ratio = l[a] - m - log_tot - logp_old[i];
    const real_t r = EXP(log_ratio), av = adv[i];
    const real_t rc = r < lo ? lo : (r > hi ? hi : r);
    const real_t s1 = r * av, s2 = rc * av;
    const int unclipped = s1 <= s2;
    s_pol += unclipped ? s1 : s2;
    const real_t g_logp = unclipped ? -s1 * inv_n : 0;
    const real_t ce = (real_t)c2 * inv_n;
    for (long k = 0; k < A; k++) {
      const real_t pk = g[k];
      g[k] = -g_logp * pk + ce * pk * (l[k] - m - log_tot + ent);
    }
    g[a] += g_logp;
    const real_t diff = values[i] - ret[i];
    bad |= nonfinite_SFX(values[i]) | nonfinite_SFX(av) | nonfinite_SFX(ret[i])
        | nonfinite_SFX(logp_old[i]);
    s_val += (double)diff * diff;
    g_values[i] = (real_t)(2 * c1) * inv_n * diff;
    s_ent += ent;
    s_kl += (r - 1) - log_ratio;
    s_clip += (r - 1 > eps) || (1 - r > eps);
  }
  const double pol = -s_pol / n, val = s_val / n, ent_m = s_ent / n;
  out[0] = pol + c1 * val - c2 * ent_m;
  out[1] = pol; out[2] = val; out[3] = ent_m; out[4] = s_kl / n; out[5] = s_clip / n;
  out[6] = bad;
}
"""
_LOSS_NAME = "ppo_loss"
_NP_DTYPES = {torch.float32: np.float32, torch.float64: np.float64}


@functools.cache
def _loss_source() -> str:
    return native.instantiate(_LOSS_C)


def _loss_kernel():
    """The compiled loss kernel (built once per machine), or None (numpy fallback)."""
    return native.load_kernel(_LOSS_NAME, _loss_source(), ["ppo_loss_f32", "ppo_loss_f64"])


def _loss_and_grad_native(lib, logits, values, actions, logp_old, adv, returns,
                          clip_eps: float, c1: float, c2: float):
    n_act = logits.shape[-1]
    lg, val = logits.detach().contiguous(), values.detach().contiguous()
    ins = [t.contiguous() for t in (actions, logp_old, adv, returns)]
    g_logits, g_values = torch.empty_like(lg), torch.empty_like(val)
    out = torch.empty(7, dtype=torch.float64)
    getattr(lib, f"ppo_loss_{native.suffix(lg.dtype)}")(
        *native.dims(val.numel(), n_act), native.ptr(lg), native.ptr(val),
        *(native.ptr(t) for t in ins), ctypes.c_double(clip_eps), ctypes.c_double(c1),
        ctypes.c_double(c2), native.ptr(g_logits), native.ptr(g_values), native.ptr(out))
    res = out.numpy()
    if res[6] != 0:  # NaN/inf in: the result is NaN, as the reference would give
        res[0] = math.nan
    res = torch.from_numpy(res[:6].astype(_NP_DTYPES[lg.dtype]))
    return res[0], res[1:], g_logits, g_values


def _loss_and_grad_numpy(logits, values, actions, logp_old, adv, returns, clip_eps: float,
                         c1: float, c2: float):
    n_act = logits.shape[-1]
    # (A, n) views: reductions over the few actions run along the outer axis, which numpy
    # does as elementwise passes (an inner-axis reduction of length 2 is ~10x slower).
    # ufunc.reduce instead of .sum()/.mean(): no Python wrapper.
    lg = logits.detach().numpy().reshape(-1, n_act).T
    adv_ = adv.numpy().reshape(-1)
    ret_, lp_old = returns.numpy().reshape(-1), logp_old.numpy().reshape(-1)
    n = adv_.size
    onehot = actions.numpy().reshape(-1) == np.arange(n_act)[:, None]  # (A, n)
    shifted = lg - np.maximum.reduce(lg, 0)
    e = np.exp(shifted)
    total = np.add.reduce(e, 0)
    log_probs = shifted - np.log(total)
    probs = e / total
    log_ratio = np.add.reduce(log_probs * onehot, 0) - lp_old
    ratio = np.exp(log_ratio)
    surr = ratio * adv_
    surr_clip = np.minimum(np.maximum(ratio, 1 - clip_eps), 1 + clip_eps) * adv_
    unclipped = surr <= surr_clip
    ent_rows = -np.add.reduce(probs * log_probs, 0)
    diff = values.detach().numpy().reshape(-1) - ret_
    rm1 = ratio - 1
    add = np.add.reduce
    stats = np.array([-add(np.minimum(surr, surr_clip)), add(diff * diff), add(ent_rows),
                      add(rm1 - log_ratio), np.count_nonzero(np.abs(rm1) > clip_eps)],
                     dtype=lg.dtype) / n
    loss = stats[0] + c1 * stats[1] - c2 * stats[2]
    g_logp = surr * unclipped * (-1 / n)
    g_logits = (onehot - probs) * g_logp
    if c2 != 0:
        g_logits += (log_probs + ent_rows) * probs * (c2 / n)
    return (torch.from_numpy(np.asarray(loss)), torch.from_numpy(stats),
            torch.from_numpy(np.ascontiguousarray(g_logits.T).reshape(logits.shape)),
            torch.from_numpy((diff * (2 * c1 / n)).reshape(values.shape)))


class _PPOLoss(torch.autograd.Function):
    """PPO loss L_clip + c1 L_vf - c2 H from logits and values, computed together with its
    gradient in one pass over the (T, B) steps (a C kernel, :data:`_LOSS_C`; numpy without
    a compiler or with ``TRADELAB_PPO_LOSS_KERNEL=eager``); the backward only scales the
    stored gradient. Why: a minibatch is a few hundred steps, where each torch op costs
    microseconds of dispatch and each autograd node more: ~25 ops forward and ~25 nodes
    backward took ~0.3 ms per gradient step, the numpy pass ~0.08 ms, the C pass ~0.01.

    Forward: logits (T, B, A), values (T, B) -> loss (0-d) and the diagnostics
    (policy_loss, value_loss, entropy, approx_kl, clip_fraction) as a (5,) tensor
    (non-differentiable).

    Gradient, with n = T * B, p = softmax(logits), r the ratio, A the advantage:
        dL/dlogp = -r A / n where r A <= clip(r) A, else 0 (the clip branch is flat there;
            at a tie, r inside the clip range, autograd's halves of min() sum to the same)
        dL/dlogits = dL/dlogp (onehot(a) - p) + c2 / n p (log p + H_row)
        dL/dvalues = 2 c1 (values - returns) / n
    """

    @staticmethod
    def forward(ctx, logits, values, actions, logp_old, adv, returns, clip_eps: float,
                c1: float, c2: float):
        loss, stats, g_logits, g_values = loss_and_grad(logits, values, actions, logp_old,
                                                        adv, returns, clip_eps, c1, c2)
        ctx.grads = (g_logits, g_values)
        ctx.mark_non_differentiable(stats)
        return loss, stats

    @staticmethod
    def backward(ctx, grad_loss, _grad_stats):
        g_logits, g_values = ctx.grads
        return (g_logits * grad_loss, g_values * grad_loss, None, None, None, None, None,
                None, None)


def ppo_loss_terms(logits: torch.Tensor, values: torch.Tensor, actions: torch.Tensor,
                   logp_old: torch.Tensor, advantages: torch.Tensor, returns: torch.Tensor,
                   clip_eps: float, c1: float, c2: float
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """PPO loss (minimised) and its (5,) diagnostics (policy_loss, value_loss, entropy,
    approx_kl, clip_fraction); logits (T, B, A), the rest (T, B). See :class:`_PPOLoss`."""
    return _PPOLoss.apply(logits, values, actions, logp_old, advantages, returns, clip_eps,
                          c1, c2)


def loss_and_grad(logits: torch.Tensor, values: torch.Tensor, actions: torch.Tensor,
                  logp_old: torch.Tensor, advantages: torch.Tensor, returns: torch.Tensor,
                  clip_eps: float, c1: float, c2: float):
    """(loss 0-d, diagnostics (5,), dL/dlogits (T, B, A), dL/dvalues (T, B)) without
    autograd; the same numbers as :func:`ppo_loss_terms` and its backward."""
    args = (logits, values, actions, logp_old, advantages, returns, clip_eps, c1, c2)
    lib = _loss_kernel()
    return (_loss_and_grad_native(lib, *args) if _native_ok(lib, *args[:6])
            else _loss_and_grad_numpy(*args))


def _native_ok(lib, logits, values, actions, logp_old, adv, returns) -> bool:
    return (lib is not None and actions.dtype == torch.int64
            and all(t.dtype == logits.dtype and t.device.type == "cpu"
                    for t in (values, logp_old, adv, returns))
            and logits.dtype in (torch.float32, torch.float64))
