"""A fixed-shape single-layer LSTM over (T, B) sequences with episode-start resets, forward
and backward each ONE C pass over time (src/lstm_body.h).

Same parameters and numbers as ``nn.LSTM`` (``weight_ih_l0`` (4H, F), ``weight_hh_l0``
(4H, H), ``bias_ih_l0``, ``bias_hh_l0``, gate order i, f, g, o; bias=False works too), plus
resets: ``starts[t, b]`` True zeroes h and c before step t. No packing, no segment
bookkeeping: every minibatch has the same (T, B) shape whatever its resets. The
reference is :func:`strategies.networks.lstm_sequence` (``nn.LSTM``).

Forward: the C pass first lays the weights out as wT = [W_ih, W_hh]^T (F+H, 4H) and
b_ih + b_hh (register-block transposes), then per step one (B, F+H) @ (F+H, 4H) product
of [x_t, h_{t-1}] with wT (rows in fours, so that each wT vector read serves four envs)
and the gate nonlinearities, keeping the gate activations (T, B, 4H), the cell states c
and tanh(c) (T, B, H) and inp = [x_t, h_{t-1} after the reset, 1] (T*B, F+H+1).
Backward: the C pass runs the reverse recurrence (dL/dh_{t-1} = W_hh^T dL/dP_t,
dL/dc_{t-1} = f_t dL/dc_t, both zeroed at resets) and writes dL/dP (T, B, 4H); the
weight and bias gradients are then ONE matmul inp^T @ dL/dP, which a second C call
transposes into the parameters' own layout (autograd's accumulation into their ``.grad``
is then a plain add). The rollout step (:func:`lstm_step`) keeps wT on the module between
calls, keyed on the parameters' storage and version counters.

The autograd Function also returns the gate activations and the cell states and accepts
gradients on them: that is how the contractive penalty (:mod:`strategies.accel.contractive`)
reuses them without recomputing the gates, its backward folding into this one (see
:func:`lstm_run`).

See docs/accel.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.autograd.function import once_differentiable

from strategies.accel._loader import active

PREP_ATTR = "_tradelab_accel_lstm_prepared"
RUN_ATTR = "_tradelab_accel_lstm_run"


def _params(lstm: nn.LSTM) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None,
                                    torch.Tensor | None]:
    """(w_ih, w_hh, b_ih, b_hh) of ``lstm``; the biases None without bias."""
    d = lstm._parameters  # nn.Module.__getattr__ costs a dict walk per name
    if lstm.bias:
        return d["weight_ih_l0"], d["weight_hh_l0"], d["bias_ih_l0"], d["bias_hh_l0"]  # type: ignore[return-value]  # _parameters is typed Optional; an LSTM's are set
    return d["weight_ih_l0"], d["weight_hh_l0"], None, None  # type: ignore[return-value]  # as above


def _check(lstm: nn.LSTM) -> None:
    if lstm.num_layers != 1 or lstm.bidirectional or lstm.batch_first or lstm.proj_size:
        raise ValueError("the fused LSTM supports a single-layer, unidirectional, "
                         "time-major nn.LSTM without projections")


def _prepared(lstm: nn.LSTM, params: tuple, dtype: torch.dtype, force: bool
              ) -> tuple[torch.Tensor, bool]:
    """The buffer of ``lstm``'s prepared weights (wT (F+H, 4H) then b_ih + b_hh (4H), as
    the C forward lays them out) and whether the C call must (re)write it.

    The buffer lives on the module; it is current while every parameter has the same
    storage and version counter as when it was written (an optimizer step, ``copy_``,
    ``load_state_dict``, a flat-parameter optimizer that bumps the versions after its
    step all change one; an in-place change through ``p.data``, which has a version
    counter of its own, is not seen: make such changes under ``torch.no_grad()`` on ``p``
    itself). ``force``: the caller rewrites it anyway (the update path, where the weights
    change every step). The layout is the same for every ISA variant."""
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


def _forward(fns, lstm: nn.LSTM, t_len: int, b: int, x: torch.Tensor, starts: torch.Tensor,
             h0: torch.Tensor, c0: torch.Tensor, force: bool) -> tuple[torch.Tensor, int]:
    """The C forward pass over ``t_len`` steps of ``b`` envs into one new buffer: inp
    (T*B, F+H+1), act (T, B, 4H), c, tanh(c), z (T, B, H) one after the other; returns it
    and the offset (elements) of c. ``x`` (T*B*F elements), ``starts`` (bool, T*B), ``h0``,
    ``c0`` (B*H) contiguous CPU tensors; ``force``: prepare the weights even when the
    cached layout looks current."""
    hidden, n_in = lstm.hidden_size, lstm.input_size
    params = _params(lstm)
    w_ih = params[0]
    if w_ih.dtype != x.dtype or h0.dtype != x.dtype or c0.dtype != x.dtype:
        raise TypeError(f"fused LSTM: input {x.dtype}, state {h0.dtype}/{c0.dtype} and "
                        f"weights {w_ih.dtype} must have one dtype")
    if not (x.is_cpu and w_ih.is_cpu and h0.is_cpu and c0.is_cpu):
        raise ValueError("fused LSTM: the tensors must be on the CPU")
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
    fns.lstm_fwd(
        t_len, b, hidden, n_in, x.data_ptr(), starts.data_ptr(),
        *(q.data_ptr() if q is not None else None for q in params), int(prepare), p_prep,
        p_prep + (n_in + hidden) * g4 * item, h0.data_ptr(), c0.data_ptr(), p,
        p + o_act * item, p + o_c * item, p + o_tc * item, p + (o_tc + n_tb * hidden) * item)
    return buf, o_c


def _views(buf: torch.Tensor, o_c: int, t_len: int, b: int, hidden: int
           ) -> tuple[torch.Tensor, ...]:
    """act (T, B, 4H), c, tc, z (T, B, H): views of one forward's buffer."""
    n, shape, stride = t_len * b * hidden, (t_len, b, hidden), (b * hidden, hidden, 1)
    act = buf.as_strided((t_len, b, 4 * hidden), (4 * b * hidden, 4 * hidden, 1),
                         o_c - 4 * n)
    c, tc, z = (buf.as_strided(shape, stride, o_c + k * n) for k in range(3))
    return act, c, tc, z


class _FusedLSTM(torch.autograd.Function):
    """(x, h0, c0, starts, weights) -> (z, act, c, tanh(c)); see the module docstring.
    ``lstm`` rides along (not differentiated): the C pass reads its parameters."""

    @staticmethod
    def forward(ctx, x, h0, c0, starts, lstm, w_ih, w_hh, b_ih, b_hh):
        t_len, b, _ = x.shape
        fns = active().fns(x.dtype)
        buf, o_c = _forward(fns, lstm, t_len, b, x.contiguous(), starts, h0.contiguous(),
                            c0.contiguous(), force=True)
        act, c, tc, z = _views(buf, o_c, t_len, b, lstm.hidden_size)
        ctx.save_for_backward(act, c, c0, w_hh)
        # Not autograd outputs (no reference cycle): the buffer (inp is read from it in the
        # backward), tanh(c) (non-differentiable), the resets, the kernels used.
        ctx.buf, ctx.tc, ctx.starts, ctx.n_in, ctx.fns = buf, tc, starts, x.shape[2], fns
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
        buf, gP, o_dh, o_g = _backward(ctx.fns, act, c, ctx.tc, c0, w_hh, ctx.starts,
                                       ctx.buf, ctx.n_in, g_z, g_act, g_c, None)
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


def _backward(fns, act: torch.Tensor, c: torch.Tensor, tc: torch.Tensor, c0: torch.Tensor,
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
    if grad_out is not None and (not grad_out.is_contiguous() or grad_out.numel() != width * g4
                                 or grad_out.dtype != act.dtype):
        raise ValueError(f"fused LSTM: grad_out needs {width * g4} contiguous "
                         f"{act.dtype} elements")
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
        g_act, g_c = g_act.contiguous(), g_c.contiguous()  # type: ignore[union-attr]  # both or neither
    fns.lstm_bwd(
        t_len, b, hidden, w_hh.data_ptr(), act.data_ptr(), c.data_ptr(), tc.data_ptr(),
        c0.data_ptr(), starts.data_ptr(), g_z.data_ptr(),
        g_act.data_ptr() if g_act is not None else None,
        g_c.data_ptr() if g_c is not None else None, p, p + o_dh * item,
        p + (o_dh + b * hidden) * item)
    # [dL/dW_ih, dL/dW_hh, dL/db]^T (F+H+1, 4H) in one matmul with inp^T (a view of the
    # forward's buffer); this orientation runs faster in MKL than gP^T @ inp. The C pass
    # transposes it into the parameters' layout: autograd then accumulates into their
    # .grad with plain adds instead of adds into a transposed view.
    gw = torch.mm(fwd_buf.as_strided((width, n_tb), (1, width)), gP)
    fns.lstm_wgrad(hidden, n_in, gw.data_ptr(),
                   grad_out.data_ptr() if grad_out is not None else p + o_g * item)
    return buf, gP, o_dh, o_g


@dataclass
class Kept:
    """One forward of :func:`forward_kept`: its buffer and the views the backward and the
    contractive penalty read (``z``, ``c``, ``tc`` (T, B, H), ``act`` (T, B, 4H)), the
    state's ``c0`` and the ``starts`` it ran with, and the kernels it ran on (``fns``)."""

    buf: torch.Tensor
    act: torch.Tensor
    c: torch.Tensor
    tc: torch.Tensor
    z: torch.Tensor
    c0: torch.Tensor
    starts: torch.Tensor
    n_in: int
    fns: object = None


def forward_kept(lstm: nn.LSTM, x: torch.Tensor, starts: torch.Tensor, h0: torch.Tensor,
                 c0: torch.Tensor) -> Kept:
    """The update path's forward without autograd (for a caller that runs the backward
    itself, :func:`backward_into`): x (T, B, F), starts (T, B) bool contiguous, h0/c0
    (B, H). The same C pass (and numbers) as :func:`lstm_run`."""
    _check(lstm)
    t_len, b, _ = x.shape
    fns = active().fns(x.dtype)
    c0 = c0.contiguous()
    buf, o_c = _forward(fns, lstm, t_len, b, x.contiguous(), starts, h0.contiguous(), c0,
                        force=True)
    act, c, tc, z = _views(buf, o_c, t_len, b, lstm.hidden_size)
    return Kept(buf, act, c, tc, z, c0, starts, x.shape[2], fns)


def backward_into(lstm: nn.LSTM, kept: Kept, g_z: torch.Tensor, g_act: torch.Tensor | None,
                  g_c: torch.Tensor | None, grad_out: torch.Tensor) -> None:
    """Gradients of the weights of ``lstm`` from the gradients on one :func:`forward_kept`
    run's outputs (``g_z`` (T, B, H); ``g_act`` (T, B, 4H), ``g_c`` (T, B, H) both or
    neither), WRITTEN (not added) into ``grad_out``: 4H (F + H + 1) contiguous elements
    laid out as [dL/dW_ih, dL/dW_hh, dL/db] (db: the gradient of each of the two
    biases)."""
    fns = kept.fns if kept.fns is not None else active().fns(kept.act.dtype)
    _backward(fns, kept.act, kept.c, kept.tc, kept.c0, _params(lstm)[1], kept.starts,
              kept.buf, kept.n_in, g_z, g_act, g_c, grad_out)


@dataclass
class LSTMRun:
    """What one :func:`lstm_run` call kept, for the contractive penalty to reuse.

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


def lstm_run(lstm: nn.LSTM, x: torch.Tensor, state: tuple[torch.Tensor, torch.Tensor],
             starts: torch.Tensor) -> torch.Tensor:
    """Outputs z (T, B, H) of single-layer ``lstm`` over ``x`` (T, B, F) from ``state``
    (h0, c0) each (B, H), the state zeroed before every step where ``starts`` (T, B, bool)
    is True; differentiable (autograd) in x, h0, c0 and every parameter. The returned
    tensor carries an :class:`LSTMRun` (as attribute :data:`RUN_ATTR`) that
    :func:`strategies.accel.contractive.contractive_norms` picks up."""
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
    buf, o_c = _forward(active().fns(x.dtype), lstm, 1, b, x.contiguous(),
                        start.contiguous(), state[0].contiguous(), state[1].contiguous(),
                        force=False)
    return (buf.as_strided((b, hidden), (hidden, 1), o_c + 2 * b * hidden),
            buf.as_strided((b, hidden), (hidden, 1), o_c))
