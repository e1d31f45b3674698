"""Eq. 4's readings (strategies/regularizers/contractive_readings.py) against an autograd
oracle: for every target x norm x reduction x Jacobian (54 readings), the penalty's value
and its gradient w.r.t. the actor's parameters equal those of the same reading computed
from ``torch.autograd.functional.jacobian`` of an ``nn.LSTMCell`` stepped by hand, on small
float64 sequences with resets inside them.

The oracle shares nothing with the class but the actor's parameters (loaded into the cell
by ``torch.func.functional_call``, so that gradients reach them) and its head: the history
Jacobians are the Jacobian of the whole map x -> y, the step ones the Jacobian of one cell
step in x_t from the (h_{t-1}, c_{t-1}) that the hand-stepped cell replayed.
"""

from __future__ import annotations

import itertools

import pytest
import torch

from strategies.config import JACOBIANS, NORMS, REDUCTIONS, TARGETS, PPOConfig, RegularizerConfig
from strategies.networks import NetConfig, RecurrentNet
from strategies.regularizers import Outputs, build
from strategies.update import Minibatch

T_LEN, BATCH, FEATURES, HIDDEN = 5, 3, 3, 4
READINGS = list(itertools.product(TARGETS, NORMS, REDUCTIONS, JACOBIANS))


def _case(seed: int = 0):
    """A float64 actor (dropout on, as in the update) and a minibatch whose sequences
    reset inside (column 0 at t = 2, column 2 at t = 3) and at t = 0 (column 1: the stored
    state is dropped)."""
    torch.manual_seed(seed)
    net = RecurrentNet(NetConfig(obs_dim=FEATURES, lstm_hidden=HIDDEN, mlp_hidden=4), 3)
    net = net.double().train()
    x = torch.randn(T_LEN, BATCH, FEATURES, dtype=torch.float64)
    starts = torch.zeros(T_LEN, BATCH, dtype=torch.bool)
    starts[2, 0] = starts[0, 1] = starts[3, 2] = True
    state = tuple(torch.randn(BATCH, HIDDEN, dtype=torch.float64) * 0.5 for _ in range(2))
    pos = torch.eye(3, dtype=torch.float64)[torch.randint(0, 3, (T_LEN, BATCH))]
    zeros = torch.zeros(T_LEN, BATCH, dtype=torch.float64)
    mb = Minibatch(x, pos, starts, state, state, torch.zeros(T_LEN, BATCH, dtype=torch.long),
                   zeros, zeros, zeros, 0.2)
    return net, mb


def _cell(net: RecurrentNet):
    """One LSTM step with the actor's parameters: (x, h, c) -> (h', c')."""
    cell = torch.nn.LSTMCell(FEATURES, HIDDEN).double()
    params = {name.replace("_l0", ""): p for name, p in net.lstm.named_parameters()}
    return lambda x, h, c: torch.func.functional_call(cell, params, (x, (h, c)))


def _target(net: RecurrentNet, h: torch.Tensor, pos: torch.Tensor, target: str):
    if target == "zz":
        return h * h
    if target == "z":
        return h
    net.eval()  # the policy without dropout
    try:
        return torch.log_softmax(net.head_out(h, pos), -1)
    finally:
        net.train()


def _replayed_states(net, mb, x):
    """(h_{t-1}, c_{t-1}) after any reset, each (T, B, H), by stepping the cell."""
    cell = _cell(net)
    h, c = mb.actor_state
    prev_h, prev_c = [], []
    for t in range(T_LEN):
        keep = (~mb.starts[t]).double()[:, None]
        h, c = h * keep, c * keep
        prev_h.append(h)
        prev_c.append(c)
        h, c = cell(x[t], h, c)
    return torch.stack(prev_h), torch.stack(prev_c)


def oracle_jacobians(net, mb, target: str, jacobian: str) -> list[torch.Tensor]:
    """Each Jacobian the reading takes, as a list of tensors (differentiable in the
    actor's parameters)."""
    cell = _cell(net)
    if jacobian == "history":
        def whole(x):
            h_prev, c_prev = _replayed_states(net, mb, x)
            h, _ = cell(x.reshape(-1, FEATURES), h_prev.reshape(-1, HIDDEN),
                        c_prev.reshape(-1, HIDDEN))
            return _target(net, h.view(T_LEN, BATCH, HIDDEN), mb.pos, target)

        jac = torch.autograd.functional.jacobian(whole, mb.x, create_graph=True)
        # row (t, b): d y_t / d x over the whole minibatch (zero outside its episode's past)
        return [jac[t, b] for t in range(T_LEN) for b in range(BATCH)]
    h_prev, c_prev = _replayed_states(net, mb, mb.x)

    def local(x):
        h, _ = cell(x.reshape(-1, FEATURES), h_prev.reshape(-1, HIDDEN),
                    c_prev.reshape(-1, HIDDEN))
        return _target(net, h.view(T_LEN, BATCH, HIDDEN), mb.pos, target)

    jac = torch.autograd.functional.jacobian(local, mb.x, create_graph=True)
    steps = [T_LEN - 1] if jacobian == "last" else range(T_LEN)
    return [jac[t, b, :, t, b] for t in steps for b in range(BATCH)]


def oracle_penalty(jacs: list[torch.Tensor], norm: str, reduction: str) -> torch.Tensor:
    if reduction == "batch":
        big = torch.cat([j.flatten() for j in jacs]).norm()
        return big if norm == "frobenius" else big**2
    each = torch.stack([j.norm() if norm == "frobenius" else j.norm() ** 2 for j in jacs])
    return each.mean() if reduction == "mean" else each.sum()


def _grads(value: torch.Tensor, net: RecurrentNet) -> list[torch.Tensor]:
    params = list(net.parameters())
    grads = torch.autograd.grad(value, params, allow_unused=True, retain_graph=True)
    return [torch.zeros_like(p) if g is None else g for p, g in zip(params, grads,
                                                                     strict=True)]


def _penalty(net, mb, reading: RegularizerConfig) -> torch.Tensor:
    reg = build(PPOConfig(lam=0.3, regularizer=reading))
    logits, z = net.forward_sequence(mb.x, mb.pos, mb.actor_state, mb.starts)
    return reg.penalty(net, mb, Outputs(logits, z, logits[..., 0]))


@pytest.mark.parametrize("target, norm, reduction, jacobian", READINGS)
def test_reading_value_and_gradient_equal_the_autograd_oracle(target, norm, reduction,
                                                              jacobian):
    net, mb = _case()
    reading = RegularizerConfig(target=target, norm=norm, reduction=reduction,
                                jacobian=jacobian)
    got = _penalty(net, mb, reading)
    want = oracle_penalty(oracle_jacobians(net, mb, target, jacobian), norm, reduction)
    assert got.shape == () and float(want.detach()) > 0
    torch.testing.assert_close(got, want, rtol=1e-10, atol=0)
    for g, w in zip(_grads(got, net), _grads(want, net), strict=True):
        torch.testing.assert_close(g, w, rtol=1e-8, atol=1e-12)


def test_the_papers_reading_is_the_backends_contractive_norms_to_the_bit():
    """Called for the paper's reading when the penalty has its own optimizer."""
    from strategies.contractive import contractive_norms

    net, mb = _case()
    _, z = net.forward_sequence(mb.x, mb.pos, mb.actor_state, mb.starts)
    want = contractive_norms(net.lstm, mb.x, z, mb.actor_state, mb.starts).mean()
    for optimizer in ("joint", "sgd"):
        got = _penalty(net, mb, RegularizerConfig(optimizer=optimizer))
        assert torch.equal(got, want)


@pytest.mark.parametrize("target", TARGETS)
def test_history_is_the_step_where_the_past_is_cut(target):
    """At t = 0 (the stored state held constant) and at a reset, nothing before x_t
    reaches y_t: the history norm is the step norm there, and larger elsewhere."""
    from strategies.regularizers.contractive_readings import squared_norms

    net, mb = _case()
    _, z = net.forward_sequence(mb.x, mb.pos, mb.actor_state, mb.starts)
    step = squared_norms(net, mb, z, target, "step")
    history = squared_norms(net, mb, z, target, "history")
    cut = mb.starts.clone()
    cut[0] = True
    torch.testing.assert_close(history[cut], step[cut], rtol=1e-12, atol=0)
    assert bool((history[~cut] > step[~cut]).all())


def test_training_with_a_reading_logs_its_penalty_on_the_reference_backend():
    """One update of the tiny config with the history Jacobian of log pi, one norm over
    the minibatch: the run is on the reference backend, the logged penalty is the
    reading's on the update's minibatch, and the penalty moves the actor."""
    from data_pipeline.synthetic import synthetic_panel
    from tests._train import tiny_config
    from tradelab.config import TrainConfig
    from tradelab.training import build_trading_ppo

    table = {"target": "logpi", "jacobian": "history", "reduction": "batch"}
    runs = {}
    for lam in (0.0, 0.3):
        raw = tiny_config()
        raw["ppo"].update(lam=lam, regularizer=table, backend="auto")
        cfg = TrainConfig.from_dict(raw)
        ppo = build_trading_ppo(synthetic_panel("tiny", seed=0), cfg)
        assert ppo.backend.label == "reference"
        ppo.worker.reset(ppo.env_seed(0))
        c = cfg.ppo
        ro = ppo.worker.collect(c.rollout_len, ppo.generator, c.reward_scale, c.gamma,
                                c.gae_lambda)
        mb = Minibatch.of(ro, torch.arange(c.n_envs), c.normalize_advantages, c.clip_eps)
        # the LSTM alone: the head would draw dropout masks from the update's stream
        z = ppo.actor.lstm_sequence(mb.x, mb.actor_state, mb.starts)
        want = float(ppo.regularizer.penalty(ppo.actor, mb, Outputs(z, z, z[..., 0])).detach())
        stats = ppo.update(ro)
        runs[lam] = [p.detach().clone() for p in ppo.actor.parameters()]
        if lam:
            assert stats["contractive"] == pytest.approx(want, rel=1e-6) and want > 0
        else:
            assert stats["contractive"] != stats["contractive"]  # nan: not computed
    assert any(not torch.equal(a, b) for a, b in zip(runs[0.0], runs[0.3], strict=True))
