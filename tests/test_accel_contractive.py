"""strategies.accel.contractive (the contractive norms on a fused LSTM run) against the
plain PyTorch reference (strategies.contractive: the closed form in tensor ops, autograd
backward, on nn.LSTM's outputs), for every ISA variant this CPU runs: the norms and the
gradients of a loss mixing them with the LSTM outputs w.r.t. the input, the initial state
and every LSTM parameter; sizes on and off the compile-time specialisations; resets at
t = 0 and inside sequences; z that did not come from the fused run is refused."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from strategies import contractive as reference
from strategies import networks
from strategies.accel import contractive as penalty
from strategies.accel import lstm as fused

TOL = {torch.float64: dict(rtol=1e-10, atol=1e-12), torch.float32: dict(rtol=2e-5, atol=2e-5)}


def _ref_norms(lstm, x, state, starts):
    """The reference norms (strategies.contractive, plain torch) on nn.LSTM's outputs."""
    z = networks.lstm_sequence(lstm, x, state, starts)
    assert not hasattr(z, fused.RUN_ATTR)
    return z, reference.contractive_norms(lstm, x, z, state, starts)


def _case(seed, dtype, t_len, b, f, hidden, scale=1.0):
    torch.manual_seed(seed)
    lstm = nn.LSTM(f, hidden).to(dtype)
    with torch.no_grad():
        for p in lstm.parameters():
            p.mul_(scale * 3.0)  # saturated and non-trivial gates
    x = (torch.randn(t_len, b, f, dtype=dtype) * 2).requires_grad_(True)
    h0 = (torch.randn(b, hidden, dtype=dtype) * 0.5).requires_grad_(True)
    c0 = (torch.randn(b, hidden, dtype=dtype) * 2).requires_grad_(True)
    starts = torch.rand(t_len, b) < 0.25
    starts[0, 0] = True
    starts[0, 1] = False
    starts[t_len // 2, b - 1] = True
    return lstm, x, h0, c0, starts


def _close(a, b, dtype, name):
    """Equal to the dtype's tolerance relative to the gradient's largest entry (a sum of
    many products: its small entries carry the rounding of the large ones)."""
    scale = float(b.abs().max())
    assert scale > 0, name
    torch.testing.assert_close(a, b, rtol=TOL[dtype]["rtol"], atol=TOL[dtype]["rtol"] * scale,
                               msg=lambda m: f"{name}: {m}")


# (T, B, F, H): trading (H 32, F 3) and CartPole (H 64, F 4) specialisations, H 64 alone,
# and sizes that miss them; B not a multiple of 4.
SHAPES = [(7, 5, 3, 32), (6, 4, 4, 64), (5, 3, 3, 64), (6, 5, 5, 24), (5, 3, 3, 40),
          (4, 3, 4, 6)]


@pytest.mark.slow
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["f64", "f32"])
@pytest.mark.parametrize("shape", SHAPES, ids=lambda s: "T{}B{}F{}H{}".format(*s))
def test_norms_and_gradients_match_reference(variant, dtype, shape):
    lstm, x, h0, c0, starts = _case(sum(shape), dtype, *shape)
    z = fused.lstm_run(lstm, x, (h0, c0), starts)
    norms = penalty.contractive_norms(lstm, x, z, (h0, c0), starts)
    assert type(norms.grad_fn).__name__.startswith("_RunContractive")
    z_ref, ref = _ref_norms(lstm, x, (h0, c0), starts)
    torch.testing.assert_close(norms, ref, **TOL[dtype])
    assert float(norms.detach().min()) > 0
    # The penalty together with another use of z (the heads' loss), as in the update: the
    # penalty's gradients and z's flow into the one LSTM backward.
    wn, wz = torch.randn_like(norms), torch.randn_like(z)
    inputs = [x, h0, c0, *lstm.parameters()]
    names = ["x", "h0", "c0", *dict(lstm.named_parameters())]
    got = torch.autograd.grad((norms * wn).sum() + 0.3 * (z * wz).sum(), inputs)
    want = torch.autograd.grad((ref * wn).sum() + 0.3 * (z_ref * wz).sum(), inputs)
    for name, a, b in zip(names, got, want, strict=True):
        _close(a, b, dtype, name)
    # The penalty alone (no gradient on z from elsewhere).
    got = torch.autograd.grad(penalty.contractive_norms(
        lstm, x, fused.lstm_run(lstm, x, (h0, c0), starts), (h0, c0), starts).mean(),
        list(lstm.parameters()))
    want = torch.autograd.grad(_ref_norms(lstm, x, (h0, c0), starts)[1].mean(),
                               list(lstm.parameters()))
    for name, a, b in zip(names[3:], got, want, strict=True):
        _close(a, b, dtype, name)


def test_run_norms_backward_equals_the_autograd_function(variant):
    """The hand-driven pair (what the direct gradient uses) gives the Function's numbers."""
    lstm, x, h0, c0, starts = _case(3, torch.float64, 6, 5, 4, 64)
    z = fused.lstm_run(lstm, x, (h0, c0), starts)
    run = getattr(z, fused.RUN_ATTR)
    norms, saved = penalty.run_norms(run.act, run.c, run.tc, z, c0, run.resets,
                                     lstm.weight_ih_l0)
    n_fn = penalty.contractive_norms(lstm, x, z, (h0, c0), starts)
    assert torch.equal(norms, n_fn.detach())
    gn = torch.randn_like(norms)
    g_act, g_c, g_z, g_c0, g_w = penalty.run_norms_backward(saved, gn)
    want = torch.autograd.grad((n_fn * gn).sum(), [run.act, run.c, z, lstm.weight_ih_l0],
                               retain_graph=True)
    # Through the Function the gradients on act, c, z are the penalty's direct ones
    # (autograd sums the other paths into the LSTM node, not into these outputs).
    for a, b in zip((g_act, g_c, g_z), want[:3], strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert g_c0.shape == c0.shape and g_w.shape == lstm.weight_ih_l0.shape
    with pytest.raises(ValueError, match="do not fit"):
        penalty.run_norms(run.act, run.c, run.tc, z, c0[:2], run.resets, lstm.weight_ih_l0)


def test_z_from_elsewhere_is_refused(variant):
    lstm, x, h0, c0, starts = _case(4, torch.float64, 5, 3, 3, 8)
    z_ref = networks.lstm_sequence(lstm, x, (h0, c0), starts)
    with pytest.raises(ValueError, match="lstm_run"):
        penalty.contractive_norms(lstm, x, z_ref, (h0, c0), starts)
    z = fused.lstm_run(lstm, x, (h0, c0), starts)
    for args in ((lstm, x.clone(), z, (h0, c0), starts),       # another x object
                 (lstm, x, z, (h0.clone(), c0), starts),       # another state
                 (lstm, x, z, (h0, c0), starts.clone()),       # other resets
                 (nn.LSTM(3, 8).double(), x, z, (h0, c0), starts)):  # another module
        with pytest.raises(ValueError, match="other inputs"):
            penalty.contractive_norms(*args)
