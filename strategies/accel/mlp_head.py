"""The recurrent networks' MLP head ``Linear -> activation -> Linear`` fused: forward and
backward each ONE C call (src/mlp_head_body.h).

Why: over a PPO minibatch the head's arithmetic is three small (N x H) @ (H x M)
products, but through ``nn.Sequential`` it is 7 module calls, about 20 torch ops and 7
autograd nodes whose dispatch, bookkeeping and full memory passes (the activation, its
derivative, bias sums, the transposed weight gradients' copies) cost as much again. Here
the forward is one pass (per block of 4 rows: the first product, the activation, the
small output product) and the backward one more (per row the output layer's gradients
and dL/d(pre-activation); then dL/dW1 and dL/dz as two register-blocked products), in
one autograd node. The reference is ``nn.Sequential(nn.Linear(H, M), act,
nn.Linear(M, A))``: the same numbers up to float rounding (sums in another order;
float32 tanh and silu use the inlined exp/tanh of float32 accuracy).

Shapes: ``z`` (..., H) any leading shape and strides, ``w1`` (M, H), ``b1`` (M,), ``w2``
(A, M), ``b2`` (A,); output (..., A). CPU float32 / float64 tensors of one dtype.

See docs/accel.md.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.autograd.function import once_differentiable

from strategies.accel._loader import active

# The activations the fused head knows: module type -> name.
ACTIVATIONS: dict[type[nn.Module], str] = {nn.ReLU: "relu", nn.Tanh: "tanh", nn.SiLU: "silu"}
_ACT_CODE = {"relu": 0, "tanh": 1, "silu": 2}  # the C kernels' codes


def _ptr(t: torch.Tensor | None) -> int | None:
    return None if t is None else t.data_ptr()


def _code(act: str) -> int:
    try:
        return _ACT_CODE[act]
    except KeyError:
        raise ValueError(f"fused head: activation {act!r} unknown, use one of "
                         f"{', '.join(_ACT_CODE)}") from None


def _c_forward(fn, z: torch.Tensor, w1: torch.Tensor, b1: torch.Tensor, w2: torch.Tensor,
               b2: torch.Tensor, code: int, keep: bool
               ) -> tuple[torch.Tensor, torch.Tensor | None]:
    """(y (..., A), keep (N, M) or None) for contiguous ``z`` (..., H), N = its rows, and
    contiguous weights; ``keep``: also return what the backward needs. Outputs are
    allocated in their final shapes (no view ops: they cost as much as the small call)."""
    shape = z.shape
    hid, m, a = shape[-1], w1.shape[0], w2.shape[0]
    if w1.shape[1] != hid or b1.shape != (m,) or w2.shape[1] != m or b2.shape != (a,):
        raise ValueError(f"fused head: z (..., {hid}), w1 {tuple(w1.shape)}, b1 "
                         f"{tuple(b1.shape)}, w2 {tuple(w2.shape)}, b2 {tuple(b2.shape)}")
    n = z.numel() // hid if hid else 0
    kept = z.new_empty(n, m) if keep else None
    y = z.new_empty(*shape[:-1], a)
    if fn(n, hid, m, a, code, z.data_ptr(), w1.data_ptr(), b1.data_ptr(), w2.data_ptr(),
          b2.data_ptr(), _ptr(kept), y.data_ptr()):
        raise MemoryError("fused head: the C forward could not allocate its scratch")
    return y, kept


class FusedHead(torch.autograd.Function):
    """``act(z @ w1.T + b1) @ w2.T + b2`` over rows of ``z`` (..., H), C forward and
    backward (see the module docstring). Inputs must be contiguous CPU float32/float64
    tensors of one dtype (what :func:`fused_head` makes sure of)."""

    @staticmethod
    def forward(ctx, z: torch.Tensor, w1: torch.Tensor, b1: torch.Tensor, w2: torch.Tensor,
                b2: torch.Tensor, act: str) -> torch.Tensor:
        fns = active().fns(z.dtype)
        code = _code(act)
        y, keep = _c_forward(fns.head_fwd, z, w1, b1, w2, b2, code, True)
        ctx.code, ctx.bwd = code, fns.head_bwd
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
            raise MemoryError("fused head: the C backward could not allocate its scratch")
        return gz, gw1, gb1, gw2, gb2, None


def _checked(z, w1, b1, w2, b2):
    """The five tensors contiguous, after checking one dtype and the CPU."""
    if not (w1.dtype == b1.dtype == w2.dtype == b2.dtype == z.dtype):
        raise TypeError(f"fused head: z {z.dtype} and weights {w1.dtype}/{b1.dtype}/"
                        f"{w2.dtype}/{b2.dtype} must have one dtype")
    if not (z.is_cpu and w1.is_cpu and w2.is_cpu):
        raise ValueError("fused head: the tensors must be on the CPU")
    if not z.is_contiguous():
        z = z.contiguous()
    if not (w1.is_contiguous() and b1.is_contiguous() and w2.is_contiguous()
            and b2.is_contiguous()):
        w1, b1, w2, b2 = w1.contiguous(), b1.contiguous(), w2.contiguous(), b2.contiguous()
    return z, w1, b1, w2, b2


def fused_head(z: torch.Tensor, w1: torch.Tensor, b1: torch.Tensor, w2: torch.Tensor,
               b2: torch.Tensor, act: str) -> torch.Tensor:
    """The head's output (..., A): the C autograd node (:class:`FusedHead`) when a
    gradient is recorded, the C forward alone when not. ``act``: "relu", "tanh" or
    "silu" (:data:`ACTIVATIONS` maps the module types)."""
    z, w1, b1, w2, b2 = _checked(z, w1, b1, w2, b2)
    if torch.is_grad_enabled() and (z.requires_grad or w1.requires_grad or b1.requires_grad
                                    or w2.requires_grad or b2.requires_grad):
        return FusedHead.apply(z, w1, b1, w2, b2, act)
    return _c_forward(active().fns(z.dtype).head_fwd, z, w1, b1, w2, b2, _code(act),
                      False)[0]


def forward_kept(z: torch.Tensor, w1: torch.Tensor, b1: torch.Tensor, w2: torch.Tensor,
                 b2: torch.Tensor, act: str) -> tuple[torch.Tensor, torch.Tensor]:
    """The C forward without autograd, keeping what :func:`backward_into` needs: returns
    (y (..., A), kept (N, M)). For a caller that runs the backward itself; ``z`` and the
    weights contiguous CPU tensors of one dtype."""
    return _c_forward(active().fns(z.dtype).head_fwd, z, w1, b1, w2, b2, _code(act), True)  # type: ignore[return-value]  # keep=True: kept is a tensor


def backward_into(z: torch.Tensor, w1: torch.Tensor, w2: torch.Tensor, kept: torch.Tensor,
                  gy: torch.Tensor, act: str, gz: torch.Tensor, gw1: torch.Tensor,
                  gb1: torch.Tensor, gw2: torch.Tensor, gb2: torch.Tensor) -> None:
    """The C backward of one :func:`forward_kept` call for the output gradient ``gy``
    (..., A): WRITES dL/dz into ``gz`` (z's shape) and the weight and bias gradients into
    ``gw1`` (M, H), ``gb1`` (M,), ``gw2`` (A, M), ``gb2`` (A,) (contiguous, e.g. views of
    a flat gradient buffer)."""
    (n, m), hid, a = kept.shape, z.shape[-1], w2.shape[0]
    for name, t, numel in (("gz", gz, n * hid), ("gw1", gw1, m * hid), ("gb1", gb1, m),
                           ("gw2", gw2, a * m), ("gb2", gb2, a)):
        if not t.is_contiguous() or t.numel() != numel or t.dtype != z.dtype:
            raise ValueError(f"fused head: {name} needs {numel} contiguous {z.dtype} "
                             f"elements")
    gy = gy.contiguous()
    ga = z.new_empty(n, m)
    if active().fns(z.dtype).head_bwd(
            n, hid, m, a, _code(act), z.data_ptr(), w1.data_ptr(), w2.data_ptr(),
            kept.data_ptr(), gy.data_ptr(), ga.data_ptr(), gw2.data_ptr(), gb2.data_ptr(),
            gw1.data_ptr(), gb1.data_ptr(), gz.data_ptr()):
        raise MemoryError("fused head: the C backward could not allocate its scratch")


def head_parts(net) -> tuple | None:
    """(Linear, activation name, Dropout, Dropout, Linear) of a
    :class:`strategies.networks.RecurrentNet` whose head is Linear -> activation ->
    dropout -> dropout -> Linear with no position encoder (what :func:`fused_head`
    computes when both dropouts are inactive); else None."""
    if net.pos_encoder is not None or len(net.mlp) != 3 or len(net.head) != 2:
        return None
    act = ACTIVATIONS.get(type(net.mlp[1]))
    if act is None:
        return None
    return net.mlp[0], act, net.mlp[2], net.head[0], net.head[1]


def fused_head_params(net, parts: tuple | None = None) -> tuple | None:
    """(w1, b1, w2, b2, activation name) when ``net``'s head is, in its current mode, just
    Linear -> activation -> Linear (:func:`head_parts`, both dropouts inactive, plain
    parameters with biases); else None. ``parts``: :func:`head_parts` of ``net`` when
    the caller keeps it."""
    parts = parts if parts is not None else head_parts(net)
    if parts is None:
        return None
    lin1, act, drop1, drop2, lin2 = parts
    if (drop1.training and drop1.p > 0) or (drop2.training and drop2.p > 0):
        return None
    # Straight from _parameters: Module.__getattr__ per lookup is a noticeable part of a
    # rollout step's small head call (parametrized weights take the module path).
    p1, p2 = lin1._parameters, lin2._parameters
    w1, b1, w2, b2 = p1.get("weight"), p1.get("bias"), p2.get("weight"), p2.get("bias")
    if w1 is None or b1 is None or w2 is None or b2 is None:
        return None
    return w1, b1, w2, b2, act

