"""The hand-written backward of strategies/stacked.py (LSTMRecurrence, StackedNet.lstm_replay)
against autograd through the plain step loop it replaces (StackedNet.lstm_sequence), and the
cells it returns against those strategies.contractive recomputes."""

from __future__ import annotations

import pytest
import torch

from strategies.contractive import contractive_norms, lstm_gates
from strategies.networks import NetConfig, RecurrentNet
from strategies.stacked import StackedNet

P, T, B, F, H = 3, 24, 5, 4, 32


@pytest.fixture
def case():
    torch.manual_seed(0)
    stacked = StackedNet([RecurrentNet(NetConfig(obs_dim=F), 3) for _ in range(P)])
    x = torch.randn(P, T, B, F, requires_grad=True)
    h0 = torch.randn(P, B, H, requires_grad=True)
    c0 = torch.randn(P, B, H, requires_grad=True)
    starts = torch.rand(P, T, B) < 0.1
    starts[0, 0] = True      # a reset at step 0 (a rollout's first step) and later ones
    starts[2, 7, 1] = True
    return stacked, x, (h0, c0), starts


class _MemberLSTM:
    """Member p's slice of the stacked LSTM weights under nn.LSTM's attribute names (what
    lstm_gates reads), so that gradients reach the stacked parameters."""

    num_layers, bidirectional, batch_first, proj_size, bias = 1, False, False, 0, True

    def __init__(self, stacked: StackedNet, p: int):
        for name in ("weight_ih_l0", "weight_hh_l0", "bias_ih_l0", "bias_hh_l0"):
            setattr(self, name, stacked.params[f"lstm.{name}"][p])


def _grads(stacked, inputs, outputs, weights):
    """Gradients of sum(output * weight) with respect to the inputs and every weight."""
    leaves = [*inputs, *stacked.parameters()]
    loss = sum((o * w).sum() for o, w in zip(outputs, weights, strict=True))
    return torch.autograd.grad(loss, leaves, allow_unused=True)


def _assert_close(mine, expected):
    for a, b in zip(mine, expected, strict=True):
        if b is None:   # the plain loop never reads a parameter: nor may the replay
            assert a is None or not a.any()
            continue
        torch.testing.assert_close(a, b, atol=2e-6 * max(1.0, float(b.abs().max())),
                                   rtol=1e-5)


def test_the_replay_and_its_backward_equal_autograd_through_the_step_loop(case):
    stacked, x, state, starts = case
    z_ref = stacked.lstm_sequence(x, state, starts)
    z, cells = stacked.lstm_replay(x, state, starts, members=())
    assert cells == {}
    torch.testing.assert_close(z, z_ref, atol=1e-6, rtol=1e-5)
    weight = torch.randn_like(z)
    _assert_close(_grads(stacked, (x, *state), [z], [weight]),
                  _grads(stacked, (x, *state), [z_ref], [weight]))


@pytest.mark.parametrize("members", [None, [0, 2]])
def test_the_cells_are_those_the_contractive_loss_recomputes(case, members):
    """lstm_gates recomputes i, f, g, o, c, c_prev from z: the replay's cells are the same
    numbers, and gradients through them (as the contractive loss takes them) are the
    same as through the recomputation and the plain loop."""
    stacked, x, state, starts = case
    chosen = list(range(P)) if members is None else members
    names = ("i", "f", "g", "o", "c", "c_prev")
    z_ref = stacked.lstm_sequence(x, state, starts)
    ref = []
    for p in chosen:
        ref.append(lstm_gates(_MemberLSTM(stacked, p), x[p], z_ref[p], (state[0][p], state[1][p]),
                              starts[p]))
    ref_cells = {k: torch.stack([r[k] for r in ref]) for k in names}
    z, cells = stacked.lstm_replay(x, state, starts, members=members)
    assert sorted(cells) == sorted((*names, "z"))
    torch.testing.assert_close(cells["z"], z_ref[chosen], atol=1e-6, rtol=1e-5)
    for k in names:
        torch.testing.assert_close(cells[k], ref_cells[k], atol=1e-6, rtol=1e-5)
    weights = [torch.randn_like(z)] + [torch.randn_like(cells[k]) for k in names]
    _assert_close(_grads(stacked, (x, *state), [z] + [cells[k] for k in names], weights),
                  _grads(stacked, (x, *state), [z_ref] + [ref_cells[k] for k in names],
                         weights))


def test_contractive_norms_of_the_cells_equal_the_trees_contractive_norms(case):
    from strategies.contractive import cell_norms

    stacked, x, state, starts = case
    z, cells = stacked.lstm_replay(x, state, starts)
    for p in range(P):
        net = stacked.member(p)
        mine = cell_norms({k: v[p] for k, v in cells.items()}, z[p],
                          stacked.params["lstm.weight_ih_l0"][p])
        expected = contractive_norms(net.lstm, x[p].detach(), z[p].detach(),
                                     (state[0][p].detach(), state[1][p].detach()),
                                     starts[p])
        torch.testing.assert_close(mine, expected, atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize("out", [1, 3, 32])
def test_the_batched_linear_and_its_backward_equal_autograd_through_baddbmm(out):
    from strategies.stacked import BatchedLinear

    torch.manual_seed(1)
    x = torch.randn(4, 50, 7, requires_grad=True)
    weight = torch.randn(4, out, 7, requires_grad=True)
    bias = torch.randn(4, out, requires_grad=True)
    grad = torch.randn(4, 50, out)
    mine = BatchedLinear.apply(x, weight, bias)
    expected = torch.baddbmm(bias[:, None, :], x, weight.transpose(1, 2))
    torch.testing.assert_close(mine, expected)
    for a, b in zip(torch.autograd.grad(mine, (x, weight, bias), grad),
                    torch.autograd.grad(expected, (x, weight, bias), grad,
                                        retain_graph=True), strict=True):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)
    # an input that needs no gradient gets none (the position one-hot, the features)
    (dw,) = torch.autograd.grad(BatchedLinear.apply(x.detach(), weight, bias), (weight,),
                                grad)
    torch.testing.assert_close(dw, torch.autograd.grad(expected, (weight,), grad)[0],
                               atol=1e-5, rtol=1e-5)
