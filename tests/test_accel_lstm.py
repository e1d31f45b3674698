"""strategies.accel.lstm (the fused C LSTM) against the plain PyTorch reference
(strategies.networks.lstm_sequence / lstm_step: nn.LSTM), for every ISA variant this CPU
runs: outputs and the gradients w.r.t. the input, the initial state and every parameter,
float64 to 1e-10 and float32 to float rounding; sizes that hit and miss the compile-time
specialisations, resets at t = 0 and inside sequences, no bias, non-contiguous inputs,
the rollout step and its weight cache, the hand-driven forward/backward."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from strategies import accel, networks
from strategies.accel import _loader
from strategies.accel import lstm as fused

TOL = {torch.float64: dict(rtol=1e-10, atol=1e-12), torch.float32: dict(rtol=2e-5, atol=2e-5)}


def _ref_run(lstm, x, state, starts):
    z = networks.lstm_sequence(lstm, x, state, starts)
    assert not hasattr(z, fused.RUN_ATTR)  # a real reference, not this package's run
    return z


def _case(seed, dtype, t_len, b, f, hidden, p_reset=0.25, bias=True):
    torch.manual_seed(seed)
    lstm = nn.LSTM(f, hidden, bias=bias).to(dtype)
    with torch.no_grad():
        for p in lstm.parameters():
            p.mul_(2.0)  # livelier gates than the default init
    x = (torch.randn(t_len, b, f, dtype=dtype) * 1.5).requires_grad_(True)
    h0 = (torch.randn(b, hidden, dtype=dtype) * 0.5).requires_grad_(True)
    c0 = torch.randn(b, hidden, dtype=dtype).requires_grad_(True)
    starts = torch.rand(t_len, b) < p_reset
    starts[0, 0] = True  # one env reset at t = 0 ...
    if b > 1:
        starts[0, 1] = False  # ... one continuing from the stored state
    if t_len > 2:
        starts[t_len // 2, b - 1] = True  # and a reset inside the sequence
    return lstm, x, h0, c0, starts


def _assert_grads_match(z, ref, inputs, names, dtype):
    w = torch.randn_like(z)
    g_new = torch.autograd.grad((z * w).sum(), inputs)
    g_ref = torch.autograd.grad((ref * w).sum(), inputs)
    for name, a, b in zip(names, g_new, g_ref, strict=True):
        torch.testing.assert_close(a, b, **TOL[dtype], msg=lambda m, n=name: f"{n}: {m}")
    return g_new


# (T, B, F, H): the trading (H 32, F 3) and CartPole (H 64, F 4) specialisations, H 64
# with another F (H alone), and sizes that miss them (H 24, 40, 17, F 5); B 5, 3, 6, 2
# are not multiples of the gemm's 4-row blocks.
SHAPES = [(7, 5, 3, 32), (12, 8, 4, 64), (5, 3, 5, 64), (6, 6, 3, 24), (4, 5, 4, 40),
          (9, 3, 5, 17), (1, 2, 3, 8)]


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["f64", "f32"])
@pytest.mark.parametrize("shape", SHAPES, ids=lambda s: "T{}B{}F{}H{}".format(*s))
def test_run_matches_reference(variant, dtype, shape):
    lstm, x, h0, c0, starts = _case(sum(shape), dtype, *shape)
    z = fused.lstm_run(lstm, x, (h0, c0), starts)
    ref = _ref_run(lstm, x, (h0, c0), starts)
    torch.testing.assert_close(z, ref, **TOL[dtype])
    g = _assert_grads_match(z, ref, [x, h0, c0, *lstm.parameters()],
                            ["x", "h0", "c0", *dict(lstm.named_parameters())], dtype)
    if shape[1] > 1:
        assert float(g[1][1].abs().max()) > 0  # the stored state really gets a gradient
    assert float(g[1][0].abs().max()) == 0  # ... except where it was reset at t = 0


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["f64", "f32"])
@pytest.mark.parametrize("shape", [(7, 5, 3, 32), (6, 3, 4, 64), (5, 4, 5, 24)],
                         ids=lambda s: "T{}B{}F{}H{}".format(*s))
def test_run_without_bias(variant, dtype, shape):
    lstm, x, h0, c0, starts = _case(3, dtype, *shape, bias=False)
    z = fused.lstm_run(lstm, x, (h0, c0), starts)
    ref = _ref_run(lstm, x, (h0, c0), starts)
    torch.testing.assert_close(z, ref, **TOL[dtype])
    _assert_grads_match(z, ref, [x, h0, c0, *lstm.parameters()],
                        ["x", "h0", "c0", *dict(lstm.named_parameters())], dtype)


def test_non_contiguous_inputs_and_starts(variant):
    dtype = torch.float64
    lstm, _, _, _, starts = _case(4, dtype, 6, 5, 3, 32)
    base = torch.randn(3, 5, 6, dtype=dtype, requires_grad=True)
    x = base.permute(2, 1, 0)  # (6, 5, 3), not contiguous
    hb = torch.randn(32, 5, dtype=dtype, requires_grad=True)
    h0, c0 = hb.t(), torch.randn(32, 5, dtype=dtype).t()  # (5, 32), transposed views
    for st in (starts.t().contiguous().t(), starts.to(torch.uint8), starts.to(torch.int64)):
        z = fused.lstm_run(lstm, x, (h0, c0), st)
        ref = _ref_run(lstm, x, (h0, c0), st.to(torch.bool))
        torch.testing.assert_close(z, ref, **TOL[dtype])
        _assert_grads_match(z, ref, [base, hb, *lstm.parameters()],
                            ["x", "h0", *dict(lstm.named_parameters())], dtype)


def test_resets_cut_the_gradient_to_earlier_steps(variant):
    lstm, x, h0, c0, starts = _case(1, torch.float64, 6, 2, 3, 5, p_reset=0.0)
    starts.zero_()
    starts[3, 0] = True
    z = fused.lstm_run(lstm, x, (h0, c0), starts)
    gx, gh0 = torch.autograd.grad(z[3:, 0].sum(), [x, h0])
    assert float(gx[:3, 0].abs().max()) == 0.0 and float(gh0[0].abs().max()) == 0.0
    assert float(gx[:, 1].abs().max()) == 0.0  # envs never mix
    assert float(gx[3:, 0].abs().max()) > 0.0


def test_deterministic_and_no_grad(variant):
    def once():
        lstm, x, h0, c0, starts = _case(2, torch.float32, 16, 8, 4, 64, p_reset=0.1)
        z = fused.lstm_run(lstm, x, (h0, c0), starts)
        with torch.no_grad():
            z_ng = fused.lstm_run(lstm, x, (h0, c0), starts)
        assert z_ng.grad_fn is None and torch.equal(z_ng, z.detach())
        return [z.detach(), *torch.autograd.grad(z.square().sum(), list(lstm.parameters()))]

    for a, b in zip(once(), once(), strict=True):
        assert torch.equal(a, b)


def test_variants_agree_to_float_rounding():
    """Every runnable variant gives the same numbers up to summation order."""
    if not _loader.runnable():
        pytest.skip("strategies.accel is not built")
    outs = {}
    for v in _loader.runnable():
        with accel.using(v):
            lstm, x, h0, c0, starts = _case(5, torch.float32, 16, 8, 4, 64)
            z = fused.lstm_run(lstm, x, (h0, c0), starts)
            outs[v] = [z.detach(), *torch.autograd.grad(z.square().sum(),
                                                        list(lstm.parameters()))]
    first = next(iter(outs.values()))
    for got in outs.values():
        for a, b in zip(got, first, strict=True):
            torch.testing.assert_close(a, b, rtol=2e-5, atol=2e-5)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["f64", "f32"])
@pytest.mark.parametrize("f,hidden,b", [(4, 64, 8), (3, 32, 5), (5, 24, 3), (3, 40, 1)])
def test_step_matches_reference(variant, dtype, f, hidden, b):
    torch.manual_seed(hidden + b)
    lstm = nn.LSTM(f, hidden).to(dtype)
    x = torch.randn(b, f, dtype=dtype)
    state = (torch.randn(b, hidden, dtype=dtype), torch.randn(b, hidden, dtype=dtype))
    start = torch.rand(b) < 0.4
    start[0] = True
    for st in (start, None):
        with torch.no_grad():
            h, c = fused.lstm_step(lstm, x, state, st)
            none = torch.zeros(b, dtype=torch.bool)
            h_r, c_r = networks.lstm_step(lstm, x, state, st if st is not None else none)
        torch.testing.assert_close(h, h_r, **TOL[dtype])
        torch.testing.assert_close(c, c_r, **TOL[dtype])


def _assert_step_matches(lstm, x, state, start):
    with torch.no_grad():
        h, c = fused.lstm_step(lstm, x, state, start)
        h_r, c_r = networks.lstm_step(lstm, x, state, start)
    torch.testing.assert_close(h, h_r, **TOL[torch.float32])
    torch.testing.assert_close(c, c_r, **TOL[torch.float32])
    return h


@pytest.mark.parametrize("f,hidden", [(4, 64), (3, 32), (5, 17)])
def test_step_cache_follows_every_kind_of_weight_change(variant, f, hidden):
    """The rollout step keeps the transposed weights between calls: each way a trainer
    (or a user) changes them must show in the next step; unchanged weights reuse them."""
    torch.manual_seed(hidden)
    lstm = nn.LSTM(f, hidden)
    x, start = torch.randn(6, f), torch.tensor([True, False, False, True, False, False])
    state = (torch.randn(6, hidden), torch.randn(6, hidden))
    h0 = _assert_step_matches(lstm, x, state, start)
    held = lstm.__dict__[fused.PREP_ATTR][1]
    h1 = _assert_step_matches(lstm, x, state, start)  # cached: same buffer, same bits
    assert lstm.__dict__[fused.PREP_ATTR][1] is held and torch.equal(h0, h1)
    opt = torch.optim.SGD(lstm.parameters(), lr=0.5)  # an optimizer step (in place)
    lstm(x[None])[0].square().sum().backward()
    opt.step()
    h2 = _assert_step_matches(lstm, x, state, start)
    assert not torch.equal(h1, h2)
    lstm.load_state_dict(nn.LSTM(f, hidden).state_dict())  # copy_ under no_grad
    _assert_step_matches(lstm, x, state, start)
    with torch.no_grad():  # one weight replaced by another tensor (new storage)
        lstm.weight_hh_l0.data = torch.randn(4 * hidden, hidden) * 0.3
    _assert_step_matches(lstm, x, state, start)
    # A flat-parameter layout (new storage), updated in place through the flat buffer
    # (which leaves the parameters' own version counters alone) and then bumped, as a
    # flat optimizer does after its step.
    params = list(lstm.parameters())
    flat = torch.cat([p.detach().reshape(-1) for p in params])
    for p, d in zip(params, flat.split([p.numel() for p in params]), strict=True):
        p.data = d.view(p.shape)
    _assert_step_matches(lstm, x, state, start)
    with torch.no_grad():
        flat.mul_(0.9)
    torch.autograd.graph.increment_version(params)
    _assert_step_matches(lstm, x, state, start)
    fused.lstm_run(lstm, x[None], state, start[None])  # the update path prepares too
    with torch.no_grad():
        for p in lstm.parameters():
            p.add_(0.05)
    _assert_step_matches(lstm, x, state, start)


def test_weight_gradients_accumulate_into_flat_grad_views(variant):
    lstm, x, h0, c0, starts = _case(9, torch.float32, 16, 8, 4, 64, p_reset=0.1)
    x, h0, c0 = x.detach(), h0.detach(), c0.detach()
    params = list(lstm.parameters())
    grad = torch.zeros(sum(p.numel() for p in params))
    for p, g in zip(params, grad.split([p.numel() for p in params]), strict=True):
        p.grad = g.view(p.shape)
    w = torch.randn(16, 8, 64)
    grad.fill_(0.25)
    (fused.lstm_run(lstm, x, (h0, c0), starts) * w).sum().backward()
    got = grad.clone()
    grad.fill_(0.25)
    (_ref_run(lstm, x, (h0, c0), starts) * w).sum().backward()
    torch.testing.assert_close(got, grad, **TOL[torch.float32])
    assert all(p.grad.data_ptr() == g.data_ptr() for p, g in
               zip(params, grad.split([p.numel() for p in params]), strict=True))


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["f64", "f32"])
def test_forward_kept_and_backward_into_equal_autograd(variant, dtype):
    """The hand-driven pair (what the direct gradient uses) writes the gradients autograd
    of lstm_run gives, with and without extra gradients on the activations and c."""
    lstm, x, h0, c0, starts = _case(11, dtype, 8, 5, 4, 64)
    x, h0, c0 = x.detach(), h0.detach(), c0.detach()
    hidden, f = 64, 4
    kept = fused.forward_kept(lstm, x, starts, h0, c0)
    z = fused.lstm_run(lstm, x, (h0, c0), starts)
    torch.testing.assert_close(kept.z, z.detach(), rtol=0, atol=0)
    run = getattr(z, fused.RUN_ATTR)
    g_z, g_act, g_c = torch.randn_like(z), torch.randn_like(run.act), torch.randn_like(run.c)
    out = torch.full((4 * hidden * (f + hidden + 1),), float("nan"), dtype=dtype)
    for extra in (False, True):
        fused.backward_into(lstm, kept, g_z, g_act if extra else None,
                            g_c if extra else None, out)
        loss = (z * g_z).sum() + ((run.act * g_act).sum() + (run.c * g_c).sum()
                                  if extra else 0)
        gw_ih, gw_hh, gb_ih, gb_hh = torch.autograd.grad(loss, list(lstm.parameters()),
                                                         retain_graph=True)
        torch.testing.assert_close(gb_ih, gb_hh)
        want = torch.cat([gw_ih.reshape(-1), gw_hh.reshape(-1), gb_ih])
        torch.testing.assert_close(out, want, **TOL[dtype])
    with pytest.raises(ValueError, match="grad_out"):
        fused.backward_into(lstm, kept, g_z, None, None, out[1:])


def test_wrong_sizes_dtypes_and_modules_are_refused(variant):
    lstm = nn.LSTM(3, 16).double()
    x = torch.randn(5, 4, 3, dtype=torch.float64)
    h0, c0 = torch.randn(4, 16, dtype=torch.float64), torch.randn(4, 16, dtype=torch.float64)
    starts = torch.zeros(5, 4, dtype=torch.bool)
    with pytest.raises(ValueError, match="fused LSTM"):  # the C pass trusts the sizes
        fused.lstm_run(lstm, x[..., :2], (h0, c0), starts)
    with pytest.raises(ValueError, match="fused LSTM"):
        fused.lstm_step(lstm, x[0], (h0[:3], c0[:3]), None)
    with pytest.raises(ValueError, match="fused LSTM"):
        fused.lstm_run(lstm, x, (h0, c0), starts[:4])
    with pytest.raises(TypeError, match="one dtype"):
        fused.lstm_run(lstm, x.float(), (h0.float(), c0.float()), starts)
    with pytest.raises(TypeError, match="float32 or float64"):
        fused.lstm_step(lstm.half(), x[0].half(), (h0.half(), c0.half()), None)
    with pytest.raises(ValueError, match="single-layer"):
        fused.lstm_run(nn.LSTM(3, 16, num_layers=2).double(), x, (h0, c0), starts)
