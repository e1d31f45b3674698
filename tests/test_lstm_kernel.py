"""The fused fixed-shape C LSTM against nn.LSTM run step by step with resets: outputs and
gradients w.r.t. every parameter, the input and the initial state; float64 and float32;
the eager fallback; determinism."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from strategies import lstm_kernel, native
from strategies.networks import NetConfig, RecurrentNet, lstm_sequence

pytestmark = pytest.mark.skipif(not lstm_kernel.available(),
                                reason="no C compiler: the fused LSTM is not built")


def _stepwise(lstm: nn.LSTM, x, h0, c0, starts):
    """Reference: nn.LSTM one step at a time, state zeroed where ``starts``."""
    h, c = h0[None], c0[None]
    outs = []
    for t in range(x.shape[0]):
        keep = (~starts[t]).to(x.dtype)[None, :, None]
        out, (h, c) = lstm(x[t:t + 1], (h * keep, c * keep))
        outs.append(out[0])
    return torch.stack(outs)


def _case(seed, dtype, t_len, b, f, hidden, p_reset):
    torch.manual_seed(seed)
    lstm = nn.LSTM(f, hidden).to(dtype)
    with torch.no_grad():
        for p in lstm.parameters():
            p.mul_(2.0)  # livelier gates than the default init
    x = (torch.randn(t_len, b, f, dtype=dtype) * 1.5).requires_grad_(True)
    h0 = (torch.randn(b, hidden, dtype=dtype) * 0.5).requires_grad_(True)
    c0 = torch.randn(b, hidden, dtype=dtype).requires_grad_(True)
    starts = torch.rand(t_len, b) < p_reset
    return lstm, x, h0, c0, starts


SHAPES = [(7, 5, 3, 6), (32, 8, 4, 64), (20, 4, 3, 32), (9, 3, 5, 17), (1, 2, 3, 8)]


@pytest.mark.parametrize("dtype,rtol,atol", [(torch.float64, 1e-10, 1e-12),
                                             (torch.float32, 2e-5, 2e-5)])
@pytest.mark.parametrize("shape", SHAPES)
def test_outputs_and_gradients_match_nn_lstm(dtype, rtol, atol, shape):
    lstm, x, h0, c0, starts = _case(sum(shape), dtype, *shape, p_reset=0.25)
    starts[0, 0], starts[0, 1] = True, False  # one env reset at t = 0, one continuing
    z = lstm_kernel.lstm_run(lstm, x, (h0, c0), starts)
    ref = _stepwise(lstm, x, h0, c0, starts)
    torch.testing.assert_close(z, ref, rtol=rtol, atol=atol)
    w = torch.randn_like(z)
    inputs = [x, h0, c0, *lstm.parameters()]
    g_new = torch.autograd.grad((z * w).sum(), inputs)
    g_ref = torch.autograd.grad((ref * w).sum(), inputs)
    for name, a, b in zip(["x", "h0", "c0", *dict(lstm.named_parameters())], g_new, g_ref,
                          strict=True):
        torch.testing.assert_close(a, b, rtol=rtol, atol=atol,
                                   msg=lambda m, n=name: f"{n}: {m}")
    assert float(g_new[1][1].abs().max()) > 0  # the stored state really gets a gradient
    assert float(g_new[1][0].abs().max()) == 0  # ... except where it was reset


def test_resets_cut_the_gradient_to_earlier_steps():
    lstm, x, h0, c0, starts = _case(1, torch.float64, 6, 2, 3, 5, p_reset=0.0)
    starts[3, 0] = True
    z = lstm_kernel.lstm_run(lstm, x, (h0, c0), starts)
    gx, gh0 = torch.autograd.grad(z[3:, 0].sum(), [x, h0])
    assert float(gx[:3, 0].abs().max()) == 0.0 and float(gh0[0].abs().max()) == 0.0
    assert float(gx[:, 1].abs().max()) == 0.0  # envs never mix
    assert float(gx[3:, 0].abs().max()) > 0.0


def test_deterministic():
    def once():
        lstm, x, h0, c0, starts = _case(2, torch.float32, 32, 8, 4, 64, p_reset=0.1)
        z = lstm_kernel.lstm_run(lstm, x, (h0, c0), starts)
        return [z.detach(), *torch.autograd.grad(z.square().sum(), list(lstm.parameters()))]

    for a, b in zip(once(), once(), strict=True):
        assert torch.equal(a, b)


def test_no_grad_forward():
    lstm, x, h0, c0, starts = _case(3, torch.float32, 5, 3, 3, 16, p_reset=0.3)
    with torch.no_grad():
        z = lstm_kernel.lstm_run(lstm, x, (h0, c0), starts)
    torch.testing.assert_close(z, _stepwise(lstm, x, h0, c0, starts).detach())


def test_recurrent_net_uses_it_and_the_eager_fallback_agrees(monkeypatch):
    torch.manual_seed(4)
    net = RecurrentNet(NetConfig.cartpole(), 2)
    x = torch.randn(32, 8, 4)
    starts = torch.rand(32, 8) < 0.1
    state = (torch.randn(8, 64), torch.randn(8, 64))
    out, z = net.forward_sequence(x, None, state, starts)
    assert hasattr(z, lstm_kernel.RUN_ATTR)
    grads = torch.autograd.grad(out.sum(), list(net.parameters()))
    monkeypatch.setenv("TRADELAB_LSTM_KERNEL", "eager")
    native.forget("lstm")
    try:
        assert not lstm_kernel.available()
        out_e, z_e = net.forward_sequence(x, None, state, starts)
        assert not hasattr(z_e, lstm_kernel.RUN_ATTR)
        grads_e = torch.autograd.grad(out_e.sum(), list(net.parameters()))
    finally:
        monkeypatch.delenv("TRADELAB_LSTM_KERNEL")
        native.forget("lstm")
    torch.testing.assert_close(out, out_e, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(z, lstm_sequence(net.lstm, x, state, starts),
                               rtol=1e-5, atol=1e-6)
    for a, b in zip(grads, grads_e, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
    assert lstm_kernel.available()


def test_state_dict_is_nn_lstm_s():
    net = RecurrentNet(NetConfig.trading(), 3)
    assert {k for k in net.state_dict() if k.startswith("lstm.")} == {
        "lstm.weight_ih_l0", "lstm.weight_hh_l0", "lstm.bias_ih_l0", "lstm.bias_hh_l0"}


def test_forward_step_without_grad_matches_nn_lstm_and_follows_weight_updates():
    torch.manual_seed(5)
    net = RecurrentNet(NetConfig.cartpole(), 2)
    x = torch.randn(8, 4)
    state = (torch.randn(8, 64), torch.randn(8, 64))
    start = torch.tensor([True, False] * 4)
    for _ in range(2):
        with torch.no_grad():
            out, z, (h, c) = net.forward_step(x, None, state, start)  # C step
        out_r, z_r, (h_r, c_r) = net.forward_step(x, None, state, start)  # nn.LSTM
        for a, b in ((out, out_r), (z, z_r), (h, h_r), (c, c_r)):
            torch.testing.assert_close(a, b.detach(), rtol=1e-5, atol=1e-6)
        with torch.no_grad():  # an optimizer-like in-place update: the cache must follow
            for p in net.lstm.parameters():
                p.add_(0.1)


def _step_ref(lstm: nn.LSTM, x, state, start):
    """nn.LSTM one step from (h, c) zeroed where ``start``."""
    keep = (~start).to(x.dtype)[:, None]
    with torch.no_grad():
        _, (h, c) = lstm(x[None], ((state[0] * keep)[None], (state[1] * keep)[None]))
    return h[0], c[0]


def _assert_step_matches(lstm, x, state, start):
    with torch.no_grad():
        h, c = lstm_kernel.lstm_step(lstm, x, state, start)
    h_r, c_r = _step_ref(lstm, x, state, start)
    torch.testing.assert_close(h, h_r, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(c, c_r, rtol=1e-5, atol=1e-6)
    return h, c


@pytest.mark.parametrize("f,hidden", [(4, 64), (3, 32), (5, 17)])
def test_step_cache_follows_every_kind_of_weight_change(f, hidden):
    """The rollout step keeps the transposed weights between calls: each way the trainer
    (or a user) changes them must show in the next step; unchanged weights reuse them."""
    from strategies.ppo import FlatParameters

    torch.manual_seed(hidden)
    lstm = nn.LSTM(f, hidden)
    x, start = torch.randn(6, f), torch.tensor([True, False, False, True, False, False])
    state = (torch.randn(6, hidden), torch.randn(6, hidden))
    h0, _ = _assert_step_matches(lstm, x, state, start)
    held = lstm.__dict__[lstm_kernel.PREP_ATTR][1]
    h1, _ = _assert_step_matches(lstm, x, state, start)  # cached: same buffer, same bits
    assert lstm.__dict__[lstm_kernel.PREP_ATTR][1] is held and torch.equal(h0, h1)
    opt = torch.optim.SGD(lstm.parameters(), lr=0.5)  # an optimizer step (in place)
    lstm(x[None])[0].square().sum().backward()
    opt.step()
    h2, _ = _assert_step_matches(lstm, x, state, start)
    assert not torch.equal(h1, h2)
    other = nn.LSTM(f, hidden)
    lstm.load_state_dict(other.state_dict())  # copy_ under no_grad
    _assert_step_matches(lstm, x, state, start)
    with torch.no_grad():  # one weight replaced by another tensor (new storage)
        lstm.weight_hh_l0.data = torch.randn(4 * hidden, hidden) * 0.3
    _assert_step_matches(lstm, x, state, start)
    flat = FlatParameters(list(lstm.parameters()))  # the trainer's layout: new storage
    _assert_step_matches(lstm, x, state, start)
    with torch.no_grad():  # the fused optimizer updates the flat buffer in place ...
        flat.param.mul_(0.9)
    flat.stepped()  # ... and the trainer bumps the parameters' versions after each step
    _assert_step_matches(lstm, x, state, start)
    lstm_kernel.lstm_run(lstm, x[None], state, start[None])  # the update path prepares too
    with torch.no_grad():
        for p in lstm.parameters():
            p.add_(0.05)
    _assert_step_matches(lstm, x, state, start)


def test_step_without_start_and_float64():
    torch.manual_seed(8)
    lstm = nn.LSTM(3, 12).double()
    x = torch.randn(4, 3, dtype=torch.float64)
    state = (torch.randn(4, 12, dtype=torch.float64), torch.randn(4, 12, dtype=torch.float64))
    with torch.no_grad():
        h, c = lstm_kernel.lstm_step(lstm, x, state, None)
    h_r, c_r = _step_ref(lstm, x, state, torch.zeros(4, dtype=torch.bool))
    torch.testing.assert_close(h, h_r, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(c, c_r, rtol=1e-10, atol=1e-12)


def test_weight_gradients_accumulate_into_existing_grads():
    """Backward adds into the .grad views of one flat buffer (the trainer's layout) the
    same numbers nn.LSTM gives, and leaves the state gradients alone when not needed."""
    from strategies.ppo import FlatParameters

    lstm, x, h0, c0, starts = _case(9, torch.float32, 32, 8, 4, 64, p_reset=0.1)
    x, h0, c0 = x.detach(), h0.detach(), c0.detach()
    flat = FlatParameters(list(lstm.parameters()))
    w = torch.randn(32, 8, 64)
    flat.grad.fill_(0.25)
    (lstm_kernel.lstm_run(lstm, x, (h0, c0), starts) * w).sum().backward()
    got = flat.grad.clone()
    flat.grad.fill_(0.25)
    (_stepwise(lstm, x, h0, c0, starts) * w).sum().backward()
    torch.testing.assert_close(got, flat.grad, rtol=2e-5, atol=2e-5)
    assert all(p.grad.data_ptr() == v.data_ptr()
               for p, v in zip(flat.params, flat._grad_views, strict=True))


def test_without_bias_and_wrong_sizes():
    torch.manual_seed(10)
    lstm = nn.LSTM(3, 16, bias=False).double()
    x = torch.randn(5, 4, 3, dtype=torch.float64, requires_grad=True)
    h0, c0 = torch.randn(4, 16, dtype=torch.float64), torch.randn(4, 16, dtype=torch.float64)
    starts = torch.rand(5, 4) < 0.3
    z = lstm_kernel.lstm_run(lstm, x, (h0, c0), starts)
    ref = _stepwise(lstm, x, h0, c0, starts)
    torch.testing.assert_close(z, ref, rtol=1e-10, atol=1e-12)
    inputs = [x, *lstm.parameters()]
    for a, b in zip(torch.autograd.grad(z.sum(), inputs), torch.autograd.grad(ref.sum(), inputs),
                    strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)
    with pytest.raises(ValueError, match="fused LSTM"):  # the C pass trusts the sizes
        lstm_kernel.lstm_run(lstm, x[..., :2], (h0, c0), starts)
    with pytest.raises(ValueError, match="fused LSTM"):
        lstm_kernel.lstm_step(lstm, x[0].detach(), (h0[:3], c0[:3]), None)


def test_without_a_compiler_it_warns_and_falls_back(monkeypatch, tmp_path, caplog):
    monkeypatch.setenv("CC", str(tmp_path / "no-such-cc"))
    monkeypatch.setenv("PATH", str(tmp_path))  # no gcc, no cc
    monkeypatch.setenv("TRADELAB_CACHE", str(tmp_path / "cache"))  # nothing built yet
    native.forget("lstm")
    try:
        with caplog.at_level("WARNING"):
            assert not lstm_kernel.available()
        assert "native kernel unavailable" in caplog.text
        torch.manual_seed(6)
        net = RecurrentNet(NetConfig.cartpole(), 2)
        x, starts = torch.randn(6, 3, 4), torch.rand(6, 3) < 0.3
        state = (torch.zeros(3, 64), torch.zeros(3, 64))
        _, z = net.forward_sequence(x, None, state, starts)  # nn.LSTM
        torch.testing.assert_close(z, _stepwise(net.lstm, x, *state, starts))
    finally:
        monkeypatch.undo()
        native.forget("lstm")
    assert lstm_kernel.available()
