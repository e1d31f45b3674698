"""The closed-form contractive loss against autograd Jacobians of the single LSTM step."""

from __future__ import annotations

import pytest
import torch
from torch import nn
from torch.func import jacfwd, vmap

from strategies.contractive import cell_states, contractive_loss, contractive_norms, lstm_gates
from strategies.networks import lstm_sequence, segment_plan


def _cell(params: dict, x, h, c):
    """One LSTM step, PyTorch gate order (i, f, g, o): the oracle's own implementation."""
    gates = x @ params["weight_ih_l0"].T + h @ params["weight_hh_l0"].T \
        + params["bias_ih_l0"] + params["bias_hh_l0"]
    i, f, g, o = gates.chunk(4, dim=-1)
    c_new = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
    return torch.sigmoid(o) * torch.tanh(c_new), c_new


def _reference_states(lstm, x, h0, c0, starts):
    """Step-by-step states (h_{t-1}, c_{t-1}) after resets, and outputs, with autograd."""
    params = dict(lstm.named_parameters())
    h, c = h0, c0
    hp, cp, outs = [], [], []
    for t in range(x.shape[0]):
        keep = (~starts[t]).to(x.dtype)[:, None]
        h, c = h * keep, c * keep
        hp.append(h)
        cp.append(c)
        h, c = _cell(params, x[t], h, c)
        outs.append(h)
    return torch.stack(hp), torch.stack(cp), torch.stack(outs)


def _oracle_norms(lstm, x, h_prev, c_prev):
    """vmap(jacfwd) of the single step z_t^2 w.r.t. x_t with (h_{t-1}, c_{t-1}) fixed."""
    params = dict(lstm.named_parameters())

    def squared_out(xt, ht, ct):
        return _cell(params, xt, ht, ct)[0] ** 2

    t_len, b, f = x.shape
    jac = vmap(jacfwd(squared_out, argnums=0))(
        x.reshape(-1, f), h_prev.reshape(t_len * b, -1), c_prev.reshape(t_len * b, -1))
    return jac.square().sum(dim=(-2, -1)).sqrt().view(t_len, b)


def _random_case(seed: int, t_len=7, b=5, f=3, hidden=6, scale=1.0):
    torch.manual_seed(seed)
    lstm = nn.LSTM(f, hidden).double()
    with torch.no_grad():
        for p in lstm.parameters():
            p.mul_(scale * 3.0)  # larger weights: saturated and non-trivial gates
    x = torch.randn(t_len, b, f, dtype=torch.float64) * 2
    h0 = torch.randn(b, hidden, dtype=torch.float64) * 0.5
    c0 = torch.randn(b, hidden, dtype=torch.float64) * 2
    starts = torch.rand(t_len, b) < 0.25
    return lstm, x, h0, c0, starts


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_values_and_parameter_gradients_match_vmap_jacfwd(seed):
    lstm, x, h0, c0, starts = _random_case(seed)
    h_prev, c_prev, ref_out = _reference_states(lstm, x, h0, c0, starts)
    z = lstm_sequence(lstm, x, (h0, c0), starts)
    torch.testing.assert_close(z, ref_out)  # replay == step-by-step with resets

    closed = contractive_norms(lstm, x, z, (h0, c0), starts)
    oracle = _oracle_norms(lstm, x, h_prev, c_prev)
    torch.testing.assert_close(closed, oracle, rtol=1e-9, atol=1e-12)

    # Gradients w.r.t. every LSTM parameter (through gates and through h_{t-1}, c_{t-1}).
    params = list(lstm.parameters())
    g_closed = torch.autograd.grad(contractive_loss(lstm, x, z, (h0, c0), starts), params)
    g_oracle = torch.autograd.grad(oracle.mean(), params)
    for gc, go in zip(g_closed, g_oracle, strict=True):
        torch.testing.assert_close(gc, go, rtol=1e-8, atol=1e-11)
    assert any(float(g.abs().max()) > 1e-6 for g in g_closed)


def test_matches_autograd_functional_jacobian_per_step():
    lstm, x, h0, c0, starts = _random_case(3, t_len=4, b=3)
    h_prev, c_prev, _ = _reference_states(lstm, x, h0, c0, starts)
    z = lstm_sequence(lstm, x, (h0, c0), starts)
    closed = contractive_norms(lstm, x, z, (h0, c0), starts)
    params = dict(lstm.named_parameters())
    for t in range(x.shape[0]):
        for b in range(x.shape[1]):
            jac = torch.autograd.functional.jacobian(
                lambda xt, t=t, b=b: _cell(params, xt, h_prev[t, b], c_prev[t, b])[0] ** 2,
                x[t, b])
            assert jac.shape == (lstm.hidden_size, x.shape[-1])
            torch.testing.assert_close(closed[t, b], jac.norm(), rtol=1e-9, atol=1e-12)


def test_whole_sequence_autograd_is_not_the_same_thing():
    """The trap the closed form avoids: autograd through the whole sequence lets later
    outputs z_{t+k} leak into the derivative w.r.t. x_t; Eq. 4 holds h_{t-1}, c_{t-1} fixed
    and differentiates z_t only."""
    lstm, x, h0, c0, _ = _random_case(4, t_len=5, b=2)
    starts = torch.zeros(5, 2, dtype=torch.bool)
    x = x.clone().requires_grad_(True)
    z = lstm_sequence(lstm, x, (h0, c0), starts)
    leaky = torch.autograd.grad((z ** 2).sum(), x, retain_graph=True)[0][0]
    own = torch.autograd.grad((z[0] ** 2).sum(), x)[0][0]
    assert not torch.allclose(leaky, own)


def test_cell_states_match_nn_lstm_and_float32_is_close():
    torch.manual_seed(5)
    lstm = nn.LSTM(3, 32)
    x = torch.randn(50, 8, 3)
    starts = torch.zeros(50, 8, dtype=torch.bool)
    starts[0] = True
    z, (hn, cn) = lstm(x)
    p = lstm_gates(lstm, x, z, (torch.zeros(8, 32), torch.zeros(8, 32)), starts)
    torch.testing.assert_close(p["c"][-1], cn[0], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(p["o"] * torch.tanh(p["c"]), z, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("t_len", [1, 2, 3, 5, 6, 8, 33, 256])
def test_cell_state_scan_equals_the_recurrence_and_its_gradient(t_len):
    g = torch.Generator().manual_seed(t_len)
    a = torch.rand(t_len, 3, 4, generator=g, dtype=torch.float64).requires_grad_()
    u = torch.randn(t_len, 3, 4, generator=g, dtype=torch.float64).requires_grad_()
    c0 = torch.randn(3, 4, generator=g, dtype=torch.float64).requires_grad_()
    prev, loop = c0, []
    for t in range(t_len):
        prev = a[t] * prev + u[t]
        loop.append(prev)
    loop = torch.stack(loop)
    scan = cell_states(a, u, c0)
    torch.testing.assert_close(scan, loop, rtol=1e-12, atol=1e-12)
    w = torch.randn(t_len, 3, 4, generator=g, dtype=torch.float64)
    for got, want in zip(torch.autograd.grad((scan * w).sum(), (a, u, c0)),
                         torch.autograd.grad((loop * w).sum(), (a, u, c0)), strict=True):
        torch.testing.assert_close(got, want, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("seed", [6, 7])
def test_segment_plan_covers_every_step_once(seed):
    torch.manual_seed(seed)
    starts = torch.rand(9, 4) < 0.3
    seg = segment_plan(starts)
    assert sorted(seg.dst.tolist()) == sorted(set(seg.dst.tolist()))  # injective
    assert torch.equal(seg.src.reshape(-1)[seg.dst], torch.arange(9 * 4))  # src o dst = id
    n_segments = int(starts[1:].sum()) + 4
    assert seg.src.shape[1] == n_segments == seg.col.numel()
    # A column's first segment carries the stored state unless step 0 is a reset itself.
    first = torch.zeros(n_segments, dtype=torch.bool)
    first[[int((seg.col == c).nonzero()[0]) for c in range(4)]] = True
    assert torch.equal(seg.carry, first & ~starts[0][seg.col])


def test_float32_close_to_float64():
    lstm, x, h0, c0, starts = _random_case(7, t_len=16, b=4, f=3, hidden=32, scale=0.4)
    z = lstm_sequence(lstm, x, (h0, c0), starts)
    n64 = contractive_norms(lstm, x, z, (h0, c0), starts)
    g64 = torch.autograd.grad(n64.mean(), list(lstm.parameters()))
    lstm32 = lstm.float()
    x32, s32 = x.float(), (h0.float(), c0.float())
    z32 = lstm_sequence(lstm32, x32, s32, starts)
    n32 = contractive_norms(lstm32, x32, z32, s32, starts)
    g32 = torch.autograd.grad(n32.mean(), list(lstm32.parameters()))
    torch.testing.assert_close(n32.double(), n64, rtol=1e-5, atol=1e-6)
    for a, b in zip(g32, g64, strict=True):
        torch.testing.assert_close(a.double(), b, rtol=1e-4, atol=1e-5)
