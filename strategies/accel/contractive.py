"""The contractive penalty (paper Eq. 4) on a fused LSTM run: per step t the Frobenius norm
of the Jacobian of z_t * z_t with respect to x_t, with h_{t-1}, c_{t-1} held fixed, in
closed form (src/contractive_body.h has the formulas).

It reads the gate activations and cell states that :func:`strategies.accel.lstm.lstm_run`
kept, so nothing is recomputed: one C pass for the norms, one for their DIRECT gradients
(on the activations, c_t, c_{t-1}, z_t and ``weight_ih``), which the LSTM's own backward
then carries through the recurrence together with the other losses' gradients, in its
single reverse pass and weight-gradient matmul. The reference is
:func:`strategies.contractive.contractive_norms` (plain tensor ops, autograd).

See docs/accel.md.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.autograd.function import once_differentiable

from strategies.accel._loader import active
from strategies.accel.lstm import RUN_ATTR


def run_norms(act: torch.Tensor, c: torch.Tensor, tc: torch.Tensor, z: torch.Tensor,
              c0: torch.Tensor, starts: torch.Tensor, w_ih: torch.Tensor
              ) -> tuple[torch.Tensor, tuple[torch.Tensor, ...]]:
    """The per-step norms (T, B) from a fused-LSTM run's kept tensors, without autograd:
    ``act`` (T, B, 4H) gate activations, ``c``, ``tc`` (T, B, H) cell states and their
    tanh, ``z`` (T, B, H) outputs, ``c0`` (B, H), ``starts`` (T, B) bool contiguous,
    ``w_ih`` (4H, F) = weight_ih. Returns the norms and what :func:`run_norms_backward`
    needs."""
    t_len, b, hidden = z.shape
    n_in = w_ih.shape[1]
    if (act.shape != (t_len, b, 4 * hidden) or c.shape != z.shape or tc.shape != z.shape
            or c0.shape != (b, hidden) or starts.shape != (t_len, b)
            or w_ih.shape != (4 * hidden, n_in) or starts.dtype != torch.bool):
        raise ValueError(f"contractive norms: act {tuple(act.shape)}, c {tuple(c.shape)}, "
                         f"tc {tuple(tc.shape)}, z {tuple(z.shape)}, c0 {tuple(c0.shape)}, "
                         f"starts {tuple(starts.shape)} {starts.dtype}, w_ih "
                         f"{tuple(w_ih.shape)} do not fit together")
    fns = active().fns(z.dtype)
    act, c, z = act.detach().contiguous(), c.detach().contiguous(), z.detach().contiguous()
    tc = tc.detach().contiguous()
    c0 = c0.detach().contiguous()
    starts = starts.contiguous()
    w = w_ih.detach().view(4, hidden, n_in).permute(2, 0, 1).contiguous()  # (F, 4, H)
    sq = z.new_empty(t_len, b)
    norms = z.new_empty(t_len, b)
    fns.run_fwd(t_len, b, hidden, n_in, *(t.data_ptr() for t in (act, c, tc, c0, starts, z, w,
                                                                 sq, norms)))
    return norms, (act, c, tc, z, c0, starts, w, sq, norms)


def run_norms_backward(saved: tuple[torch.Tensor, ...], grad_n: torch.Tensor
                       ) -> tuple[torch.Tensor, ...]:
    """Gradients of :func:`run_norms` for ``grad_n`` (T, B) on the norms: on act
    (T, B, 4H), c (T, B, H) (including the path through c_{t-1} of the next step), z
    (T, B, H), c0 (B, H) and weight_ih (4H, F), the direct ones only (the LSTM's backward
    chains them through the recurrence)."""
    act, c, tc, z, c0, starts, w, sq, norms = saved
    fns = active().fns(z.dtype)
    t_len, b, hidden = z.shape
    n_in = w.shape[0]
    grad_n = grad_n.to(z.dtype).contiguous()
    if grad_n.shape != (t_len, b):
        raise ValueError(f"contractive norms: grad {tuple(grad_n.shape)} for norms "
                         f"{(t_len, b)}")
    g_act = torch.empty_like(act)
    g_c = torch.empty_like(c)
    g_z = torch.empty_like(z)
    g_c0 = torch.empty_like(c0)
    g_w = torch.zeros_like(w)
    pend = torch.zeros_like(c0)
    fns.run_bwd(t_len, b, hidden, n_in,
                *(t.data_ptr() for t in (act, c, tc, c0, starts, z, w, sq, norms, grad_n,
                                         g_act, g_c, g_z, g_c0, g_w, pend)))
    return g_act, g_c, g_z, g_c0, g_w.permute(1, 2, 0).reshape(4 * hidden, n_in)


class _RunContractive(torch.autograd.Function):
    """Per-step norms (T, B) from what the fused LSTM kept: gate activations ``act``
    (T, B, 4H), cell states ``c`` (T, B, H) and ``tc`` = tanh(c) (no gradient of its own),
    outputs ``z``, ``c0`` (B, H), ``starts`` (T, B) bool and ``weight_ih`` (4H, F). No
    matmul: the backward returns the penalty's direct gradients on act, c, z, c0 and
    weight_ih, and the LSTM Function's backward (which produced act and c) chains them
    through the recurrence."""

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


def contractive_norms(lstm: nn.LSTM, x: torch.Tensor, z: torch.Tensor,
                      state: tuple[torch.Tensor, torch.Tensor], starts: torch.Tensor
                      ) -> torch.Tensor:
    """Per-step norms ||d(z_t * z_t)/dx_t||_F, shape (T, B) (Eq. 4), for ``z`` returned by
    :func:`strategies.accel.lstm.lstm_run` on exactly these ``lstm``, ``x``, ``state``
    (h0, c0) and ``starts`` (the same tensor objects; its kept gates are reused).
    Gradients flow to all LSTM parameters, to ``z``'s run and to the initial state.
    Raises ValueError for any other ``z`` (e.g. from ``nn.LSTM``: use the reference
    :func:`strategies.contractive.contractive_norms` there)."""
    run = getattr(z, RUN_ATTR, None)
    if run is None or not run.matches(lstm, x, state, starts):
        raise ValueError("accel contractive_norms needs z from strategies.accel.lstm."
                         "lstm_run on these lstm, x, state and starts (the same tensor "
                         "objects): it reuses that run's gates" if run is None else
                         "accel contractive_norms: z comes from an lstm_run on other "
                         "inputs (lstm, x, state and starts must be the run's own objects)")
    return _RunContractive.apply(run.act, run.c, run.tc, z, state[1], run.resets,
                                 lstm.weight_ih_l0)
