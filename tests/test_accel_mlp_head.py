"""strategies.accel.mlp_head (the fused C head Linear -> act -> Linear) against the plain
PyTorch reference nn.Sequential(Linear, act, Linear), for every ISA variant this CPU runs:
outputs and gradients w.r.t. the input and every parameter, float64 tight and float32 to
float rounding, relu / silu / tanh, sizes that hit and miss the compile-time CartPole
specialisations (64 -> 64 -> 2 / 1), row counts that are not multiples of the 4-row
blocks, partial gradients, non-contiguous input, an empty batch, the hand-driven
forward/backward."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from strategies.accel import mlp_head as head

TOL = {torch.float64: dict(rtol=1e-11, atol=1e-12), torch.float32: dict(rtol=2e-5, atol=2e-5)}
ACTS = {"relu": nn.ReLU, "tanh": nn.Tanh, "silu": nn.SiLU}


def _ref(hidden: int, mlp: int, out: int, act: str, dtype, seed: int) -> nn.Sequential:
    torch.manual_seed(seed)
    seq = nn.Sequential(nn.Linear(hidden, mlp), ACTS[act](), nn.Linear(mlp, out)).to(dtype)
    with torch.no_grad():
        for p in seq.parameters():
            p.mul_(3.0)  # pre-activations on both sides of zero, beyond tanh's linear part
    return seq


def _fused(seq: nn.Sequential, z: torch.Tensor, act: str) -> torch.Tensor:
    return head.fused_head(z, seq[0].weight, seq[0].bias, seq[2].weight, seq[2].bias, act)


# (leading shape of z, H, M, A): the CartPole update and rollout shapes (the compile-time
# copies), and odd sizes for the kernels' remainder rows and columns.
SHAPES = [((32, 8), 64, 64, 2), ((7,), 64, 64, 1), ((5, 3), 7, 13, 1), ((9,), 33, 20, 3),
          ((2, 1), 16, 48, 4), ((1,), 3, 1, 1)]


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["f64", "f32"])
@pytest.mark.parametrize("act", list(ACTS))
@pytest.mark.parametrize("shape", SHAPES, ids=lambda s: "N{}H{}M{}A{}".format(
    "x".join(map(str, s[0])), *s[1:]))
def test_values_and_gradients_match_reference(variant, dtype, act, shape):
    lead, hidden, mlp, out = shape
    seq = _ref(hidden, mlp, out, act, dtype, seed=hidden + mlp)
    z = (torch.randn(*lead, hidden, dtype=dtype) * 1.5).requires_grad_(True)
    y = _fused(seq, z, act)
    assert type(y.grad_fn).__name__ == "FusedHeadBackward"
    ref = seq(z)
    torch.testing.assert_close(y, ref, **TOL[dtype])
    w = torch.randn_like(y)
    inputs = [z, *seq.parameters()]
    names = ["z", *dict(seq.named_parameters())]
    for name, a, b in zip(names, torch.autograd.grad((y * w).sum(), inputs),
                          torch.autograd.grad((ref * w).sum(), inputs), strict=True):
        torch.testing.assert_close(a, b, **TOL[dtype], msg=lambda m, n=name: f"{n}: {m}")
    with torch.no_grad():  # the C forward alone: the same bits as with grad
        y_ng = _fused(seq, z, act)
    assert y_ng.grad_fn is None
    assert torch.equal(y_ng, y.detach())


@pytest.mark.parametrize("act", list(ACTS))
def test_partial_gradients(variant, act):
    """Only what autograd asks for is computed, and each part is right on its own."""
    seq = _ref(24, 40, 2, act, torch.float64, seed=3)
    z = torch.randn(6, 5, 24, dtype=torch.float64)
    params = list(seq.parameters())
    w = torch.randn(6, 5, 2, dtype=torch.float64)
    for a, b in zip(torch.autograd.grad((_fused(seq, z, act) * w).sum(), params),
                    torch.autograd.grad((seq(z) * w).sum(), params), strict=True):
        torch.testing.assert_close(a, b, **TOL[torch.float64])
    for p in params:
        p.requires_grad_(False)
    params[2].requires_grad_(True)  # the output layer's weight only, and z
    zg = z.clone().requires_grad_(True)
    gz, gw = torch.autograd.grad((_fused(seq, zg, act) * w).sum(), [zg, params[2]])
    gz_ref, gw_ref = torch.autograd.grad((seq(zg) * w).sum(), [zg, params[2]])
    torch.testing.assert_close(gz, gz_ref, **TOL[torch.float64])
    torch.testing.assert_close(gw, gw_ref, **TOL[torch.float64])
    params[2].requires_grad_(False)
    y = _fused(seq, z, act)  # nothing needs a gradient: a plain forward, no graph
    assert y.grad_fn is None
    torch.testing.assert_close(y, seq(z), **TOL[torch.float64])


def test_backward_accumulates_into_grad_like_the_modules(variant):
    seq = _ref(64, 64, 2, "relu", torch.float32, seed=0)
    z = torch.randn(32, 8, 64, requires_grad=True)
    for _ in range(2):  # the second pass adds to .grad
        _fused(seq, z, "relu").square().sum().backward()
    fused = [p.grad.clone() for p in (*seq.parameters(), z)]
    for p in (*seq.parameters(), z):
        p.grad = None
    for _ in range(2):
        seq(z).square().sum().backward()
    for a, p in zip(fused, (*seq.parameters(), z), strict=True):
        torch.testing.assert_close(a, p.grad, **TOL[torch.float32])


def test_non_contiguous_input_empty_batch_and_determinism(variant):
    seq = _ref(12, 20, 3, "silu", torch.float64, seed=4)
    base = torch.randn(12, 7, 5, dtype=torch.float64, requires_grad=True)
    z = base.permute(2, 1, 0)  # (5, 7, 12), not contiguous
    y = _fused(seq, z, "silu")
    w = torch.randn_like(y)
    inputs = [base, *seq.parameters()]
    for a, b in zip(torch.autograd.grad((y * w).sum(), inputs),
                    torch.autograd.grad((seq(z) * w).sum(), inputs), strict=True):
        torch.testing.assert_close(a, b, **TOL[torch.float64])
    empty = torch.zeros(0, 4, 12, dtype=torch.float64, requires_grad=True)
    y0 = _fused(seq, empty, "silu")
    assert y0.shape == (0, 4, 3)
    grads = torch.autograd.grad(y0.sum(), [empty, *seq.parameters()], allow_unused=True)
    assert grads[0].shape == empty.shape
    assert all(torch.count_nonzero(g) == 0 for g in grads)
    runs = []
    for _ in range(2):
        y = _fused(seq, z, "silu")
        runs.append([y.detach(), *torch.autograd.grad(y.sum(), inputs)])
    for a, b in zip(*runs, strict=True):
        assert torch.equal(a, b)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["f64", "f32"])
@pytest.mark.parametrize("act", list(ACTS))
def test_forward_kept_and_backward_into_equal_autograd(variant, dtype, act):
    seq = _ref(64, 64, 2, act, dtype, seed=5)
    z = torch.randn(16, 5, 64, dtype=dtype, requires_grad=True)
    w1, b1, w2, b2 = (p.detach() for p in seq.parameters())
    y, kept = head.forward_kept(z.detach(), w1, b1, w2, b2, act)
    ref = seq(z)
    torch.testing.assert_close(y, ref.detach(), **TOL[dtype])
    gy = torch.randn_like(y)
    flat = torch.full((64 * 16 * 5 + 64 * 64 + 64 + 2 * 64 + 2,), float("nan"), dtype=dtype)
    gz, gw1, gb1, gw2, gb2 = (v.view(s) for v, s in zip(
        flat.split([z.numel(), 64 * 64, 64, 128, 2]),
        [z.shape, (64, 64), (64,), (2, 64), (2,)], strict=True))
    head.backward_into(z.detach(), w1, w2, kept, gy, act, gz, gw1, gb1, gw2, gb2)
    want = torch.autograd.grad((ref * gy).sum(), [z, *seq.parameters()])
    for a, b in zip((gz, gw1, gb1, gw2, gb2), want, strict=True):
        torch.testing.assert_close(a, b, **TOL[dtype])
    with pytest.raises(ValueError, match="gb2"):
        head.backward_into(z.detach(), w1, w2, kept, gy, act, gz, gw1, gb1, gw2, gb2[:1])


def test_mismatches_are_refused(variant):
    seq = _ref(8, 8, 1, "tanh", torch.float64, seed=1)
    z = torch.randn(4, 8, dtype=torch.float64, requires_grad=True)
    w1, b1, w2, b2 = seq.parameters()
    with pytest.raises(TypeError, match="one dtype"):
        head.fused_head(z.float(), w1, b1, w2, b2, "tanh")
    with pytest.raises(ValueError, match="fused head"):
        head.fused_head(z[:, :5], w1, b1, w2, b2, "tanh")
    with pytest.raises(ValueError, match="activation"):
        head.fused_head(z, w1, b1, w2, b2, "gelu")
    (gz,) = torch.autograd.grad(head.fused_head(z, w1, b1, w2, b2, "tanh").sum(), z,
                                create_graph=True)
    with pytest.raises(RuntimeError):  # once_differentiable: no double backward
        gz.sum().backward()
