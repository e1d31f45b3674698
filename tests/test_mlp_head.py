"""The fused MLP head (strategies/mlp_head.py) against the plain nn.Sequential path of
RecurrentNet: outputs and gradients w.r.t. every head parameter and the input, float64
tight and float32 loose, relu/silu/tanh, with and without grad; partial gradients; which
path runs when (dropout active, position encoder); the eager fallback; determinism."""

from __future__ import annotations

import pytest
import torch

from strategies import mlp_head, networks
from strategies.networks import NetConfig, RecurrentNet

needs_c = pytest.mark.skipif(not mlp_head.available(),
                             reason="no C compiler: the fused head is not built")

TOL = {torch.float64: dict(rtol=1e-11, atol=1e-12), torch.float32: dict(rtol=2e-5, atol=2e-5)}
# (leading shape of z, lstm_hidden, mlp_hidden, out): the CartPole update and rollout shapes,
# and odd sizes that exercise the kernels' remainder rows and columns.
SHAPES = [((32, 8), 64, 64, 2), ((8,), 64, 64, 1), ((5, 3), 7, 13, 1), ((9,), 33, 20, 3),
          ((2, 1), 16, 48, 4), ((1,), 3, 1, 1)]


def _net(act: str, hidden: int, mlp: int, out: int, dtype, seed: int) -> RecurrentNet:
    torch.manual_seed(seed)
    cfg = NetConfig(obs_dim=4, lstm_hidden=hidden, pos_dim=0, pos_hidden=0, mlp_hidden=mlp,
                    activation=act, mlp_dropout=0.0, head_dropout=0.0)
    net = RecurrentNet(cfg, out).to(dtype)
    with torch.no_grad():
        for p in (*net.mlp.parameters(), *net.head.parameters()):
            p.mul_(3.0)  # pre-activations on both sides of zero, beyond tanh's linear part
    return net


def _plain(net: RecurrentNet, z: torch.Tensor) -> torch.Tensor:
    return net.head(net.mlp(z))


def _params(net: RecurrentNet) -> list[torch.Tensor]:
    return [*net.mlp.parameters(), *net.head.parameters()]


@needs_c
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("act", ["relu", "silu", "tanh"])
@pytest.mark.parametrize("shape", SHAPES)
def test_values_and_gradients_match_plain_modules(dtype, act, shape):
    lead, hidden, mlp, out = shape
    net = _net(act, hidden, mlp, out, dtype, seed=hidden + mlp)
    net.train()
    z = (torch.randn(*lead, hidden, dtype=dtype) * 1.5).requires_grad_(True)
    y = net._head(z, None)
    assert type(y.grad_fn).__name__ == "FusedHeadBackward"
    ref = _plain(net, z)
    assert ref.grad_fn is not None and type(ref.grad_fn).__name__ != "FusedHeadBackward"
    torch.testing.assert_close(y, ref, **TOL[dtype])
    w = torch.randn_like(y)
    inputs = [z, *_params(net)]
    g_new = torch.autograd.grad((y * w).sum(), inputs)
    g_ref = torch.autograd.grad((ref * w).sum(), inputs)
    names = ["z", *(f"mlp.{n}" for n, _ in net.mlp.named_parameters()),
             *(f"head.{n}" for n, _ in net.head.named_parameters())]
    for name, a, b in zip(names, g_new, g_ref, strict=True):
        torch.testing.assert_close(a, b, **TOL[dtype], msg=lambda m, n=name: f"{n}: {m}")
    with torch.no_grad():  # the C forward alone: the same bits as with grad
        y_ng = net._head(z, None)
    assert y_ng.grad_fn is None
    assert torch.equal(y_ng, y.detach())


@needs_c
@pytest.mark.parametrize("act", ["relu", "silu", "tanh"])
def test_partial_gradients(act):
    """Only what autograd asks for is computed, and each part is right on its own."""
    net = _net(act, 24, 40, 2, torch.float64, seed=3)
    z = torch.randn(6, 5, 24, dtype=torch.float64)
    params = _params(net)
    w = torch.randn(6, 5, 2, dtype=torch.float64)
    # z needs no gradient (a detached input): only the parameters'.
    g_new = torch.autograd.grad((net._head(z, None) * w).sum(), params)
    g_ref = torch.autograd.grad((_plain(net, z) * w).sum(), params)
    for a, b in zip(g_new, g_ref, strict=True):
        torch.testing.assert_close(a, b, **TOL[torch.float64])
    # Frozen parameters: only z's (and a subset of the parameters).
    for p in params:
        p.requires_grad_(False)
    params[2].requires_grad_(True)  # head weight only
    zg = z.clone().requires_grad_(True)
    y = net._head(zg, None)
    assert y.grad_fn is not None
    gz, gw = torch.autograd.grad((y * w).sum(), [zg, params[2]])
    gz_ref, gw_ref = torch.autograd.grad((_plain(net, zg) * w).sum(), [zg, params[2]])
    torch.testing.assert_close(gz, gz_ref, **TOL[torch.float64])
    torch.testing.assert_close(gw, gw_ref, **TOL[torch.float64])
    # Nothing needs a gradient: a plain forward, no graph.
    params[2].requires_grad_(False)
    y = net._head(z, None)
    assert y.grad_fn is None
    torch.testing.assert_close(y, _plain(net, z), **TOL[torch.float64])


@needs_c
def test_backward_accumulates_into_grad_like_the_modules():
    net = _net("relu", 64, 64, 2, torch.float32, seed=0)
    z = torch.randn(32, 8, 64, requires_grad=True)
    for _ in range(2):  # the second pass adds to .grad
        net._head(z, None).square().sum().backward()
    fused = [p.grad.clone() for p in _params(net)] + [z.grad.clone()]
    for p in [*_params(net), z]:
        p.grad = None
    for _ in range(2):
        _plain(net, z).square().sum().backward()
    for a, p in zip(fused, [*_params(net), z], strict=True):
        torch.testing.assert_close(a, p.grad, **TOL[torch.float32])


@needs_c
def test_double_backward_is_refused():
    net = _net("tanh", 8, 8, 1, torch.float64, seed=1)
    z = torch.randn(4, 8, dtype=torch.float64, requires_grad=True)
    (gz,) = torch.autograd.grad(net._head(z, None).sum(), z, create_graph=True)
    with pytest.raises(RuntimeError):
        gz.sum().backward()


def _count_fused(monkeypatch) -> list[int]:
    calls = [0]
    real = networks.fused_head

    def spy(*args, **kwargs):
        calls[0] += 1
        return real(*args, **kwargs)

    monkeypatch.setattr(networks, "fused_head", spy)
    return calls


def test_general_path_with_active_dropout_or_position_encoder(monkeypatch):
    calls = _count_fused(monkeypatch)
    z = torch.randn(5, 3, 32)
    # Trading network: position encoder -> always the modules (train and eval).
    trading = RecurrentNet(NetConfig.trading(), 3)
    assert trading._fused is None
    pos = torch.eye(3)[torch.randint(0, 3, (5, 3))]
    for mode in (trading.train, trading.eval):
        mode()
        trading._head(z, pos)
    assert calls[0] == 0
    # No position encoder but dropout: the modules while dropout is active (train mode,
    # the masks differ per call), the fused head in eval mode (dropout is the identity).
    cfg = NetConfig(obs_dim=3, lstm_hidden=32, pos_dim=0, pos_hidden=0, mlp_hidden=16,
                    activation="silu", mlp_dropout=0.0, head_dropout=0.3)
    net = RecurrentNet(cfg, 2)
    net.train()
    torch.manual_seed(5)
    a = net._head(z, None)
    torch.manual_seed(5)
    assert torch.equal(a, net.head(net.mlp(z)))  # the same dropout masks: the module path
    assert calls[0] == 0
    net.eval()
    y = net._head(z, None)
    assert calls[0] == 1
    torch.testing.assert_close(y, net.head(net.mlp(z)), **TOL[torch.float32])
    # p == 0 dropouts in train mode (CartPole): fused.
    cart = RecurrentNet(NetConfig.cartpole(4), 2)
    cart.train()
    cart._head(torch.randn(4, 64), None)
    assert calls[0] == 2


def test_forward_step_and_sequence_use_the_fused_head(monkeypatch):
    calls = _count_fused(monkeypatch)
    net = RecurrentNet(NetConfig.cartpole(4), 2)
    state = net.initial_state(3)
    with torch.no_grad():
        net.forward_step(torch.randn(3, 4), None, state)
    net.forward_sequence(torch.randn(6, 3, 4), None, state, torch.zeros(6, 3, dtype=torch.bool))
    assert calls[0] == 2


@pytest.mark.parametrize("act", ["relu", "silu", "tanh"])
def test_eager_fallback_equals_the_modules(act):
    """Without the C kernel: torch ops, the same bits as the modules for contiguous input."""
    try:
        assert not mlp_head.use_native_kernel(False)
        net = _net(act, 16, 24, 2, torch.float64, seed=7)
        z = torch.randn(4, 3, 16, dtype=torch.float64, requires_grad=True)
        y = net._head(z, None)
        assert type(y.grad_fn).__name__ != "FusedHeadBackward"
        ref = _plain(net, z)
        assert torch.equal(y, ref)
        inputs = [z, *_params(net)]
        for a, b in zip(torch.autograd.grad(y.sum(), inputs),
                        torch.autograd.grad(ref.sum(), inputs), strict=True):
            assert torch.equal(a, b)
    finally:
        mlp_head.use_native_kernel(True)


@needs_c
@pytest.mark.parametrize("act", ["relu", "silu"])
def test_same_inputs_same_bits(act):
    net = _net(act, 64, 64, 2, torch.float32, seed=11)
    z = torch.randn(32, 8, 64, requires_grad=True)
    w = torch.randn(32, 8, 2)
    runs = []
    for _ in range(2):
        y = net._head(z, None)
        runs.append([y.detach(), *torch.autograd.grad((y * w).sum(), [z, *_params(net)])])
    for a, b in zip(*runs, strict=True):
        assert torch.equal(a, b)


@needs_c
def test_non_contiguous_input_and_empty_batch():
    net = _net("silu", 12, 20, 3, torch.float64, seed=4)
    base = torch.randn(12, 7, 5, dtype=torch.float64, requires_grad=True)
    z = base.permute(2, 1, 0)  # (5, 7, 12), not contiguous
    y = net._head(z, None)
    w = torch.randn_like(y)
    inputs = [base, *_params(net)]
    for a, b in zip(torch.autograd.grad((y * w).sum(), inputs),
                    torch.autograd.grad((_plain(net, z) * w).sum(), inputs), strict=True):
        torch.testing.assert_close(a, b, **TOL[torch.float64])
    empty = torch.zeros(0, 4, 12, dtype=torch.float64, requires_grad=True)
    y0 = net._head(empty, None)
    assert y0.shape == (0, 4, 3)
    grads = torch.autograd.grad(y0.sum(), [empty, *_params(net)], allow_unused=True)
    assert grads[0].shape == empty.shape
    assert all(torch.count_nonzero(g) == 0 for g in grads)


def test_state_dict_and_copies_unchanged_by_the_fused_parts():
    import copy

    net = RecurrentNet(NetConfig.cartpole(4), 2)
    assert sorted(net.state_dict()) == sorted(
        ["lstm.weight_ih_l0", "lstm.weight_hh_l0", "lstm.bias_ih_l0", "lstm.bias_hh_l0",
         "mlp.0.weight", "mlp.0.bias", "head.1.weight", "head.1.bias"])
    twin = copy.deepcopy(net)
    assert twin._fused[0] is twin.mlp[0] and twin._fused[4] is twin.head[1]
    z = torch.randn(3, 64)
    before = net._head(z, None).detach()
    with torch.no_grad():
        twin.head[1].bias.add_(1.0)
    torch.testing.assert_close(twin._head(z, None).detach(), before + 1.0)
    assert torch.equal(net._head(z, None).detach(), before)


def test_parametrized_weight_takes_the_module_path(monkeypatch):
    from torch.nn.utils import parametrize

    class Double(torch.nn.Module):
        def forward(self, w):
            return 2 * w

    calls = _count_fused(monkeypatch)
    net = RecurrentNet(NetConfig.cartpole(4), 2)
    z = torch.randn(3, 64)
    plain = net._head(z, None).detach()
    assert calls[0] == 1
    parametrize.register_parametrization(net.head[1], "weight", Double())
    y = net._head(z, None)
    assert calls[0] == 1  # the module path: the weight is no longer a plain parameter
    torch.testing.assert_close(y - net.head[1].bias, 2 * (plain - net.head[1].bias))
