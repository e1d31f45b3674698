"""The penalties that shrinking z cannot meet (strategies/regularizers/sensitivity.py,
smoothness.py, adversarial.py): each value and its gradient in the actor's weights against
an independent autograd computation, written here with an nn.LSTMCell stepped one column
at a time, the head's layers written out, and torch.autograd.functional.jacobian for the
step Jacobians, in float64 on small sizes; the random perturbations' determinism and
checkpointing; a short training run per kind."""

from __future__ import annotations

import math

import pytest
import torch
from torch.func import functional_call

from strategies.config import PPOConfig, RegularizerConfig
from strategies.networks import NetConfig, RecurrentNet
from strategies.regularizers import Outputs, build
from strategies.update import Minibatch

T_LEN, B, F, H, A = 5, 3, 3, 4, 3


def _reg(kind: str, seed: int = 0, **table):
    return build(PPOConfig(lam=0.3, seed=seed,
                           regularizer=RegularizerConfig(kind=kind, **table)))


def _case(seed: int = 0, pos_dim: int = 3):
    """A float64 actor with dropout in its head (train mode, as in the update), a
    minibatch with a reset mid-sequence in one column and a stored state, and the
    replay's outputs."""
    torch.manual_seed(seed)
    net = RecurrentNet(NetConfig(obs_dim=F, lstm_hidden=H, pos_dim=pos_dim, pos_hidden=2,
                                 mlp_hidden=6), A).double()
    # weights large enough that the policy is far from uniform and the gates not linear
    with torch.no_grad():
        for p in net.parameters():
            p.mul_(3.0)
    x = torch.randn(T_LEN, B, F, dtype=torch.float64)
    starts = torch.zeros(T_LEN, B, dtype=torch.bool)
    starts[2, 1] = True
    state = (0.5 * torch.randn(B, H, dtype=torch.float64),
             0.5 * torch.randn(B, H, dtype=torch.float64))
    pos = (torch.eye(3, dtype=torch.float64)[torch.randint(0, 3, (T_LEN, B))]
           if pos_dim else None)
    zeros = torch.zeros(T_LEN, B, dtype=torch.float64)
    mb = Minibatch(x, pos, starts, state, state, torch.zeros(T_LEN, B, dtype=torch.long),
                   zeros, zeros, zeros, 0.2)
    net.train()
    logits, z = net.forward_sequence(x, pos, state, starts)
    return net, mb, Outputs(logits, z, zeros)


# ----------------------------------------------------------------- the oracle's network
class Oracle:
    """The actor written out independently of strategies/: PyTorch's nn.LSTMCell on the
    actor's LSTM weights (functional_call, so gradients reach the actor's parameters) and
    the head as explicit layers, dropout off."""

    def __init__(self, net: RecurrentNet):
        self.net = net
        self.cell = torch.nn.LSTMCell(F, H).double()
        lstm = net.lstm
        self.weights = {"weight_ih": lstm.weight_ih_l0, "weight_hh": lstm.weight_hh_l0,
                        "bias_ih": lstm.bias_ih_l0, "bias_hh": lstm.bias_hh_l0}

    def step(self, x, h, c):
        """One cell step for one column: x (F,), h, c (H,) -> (h, c)."""
        h, c = functional_call(self.cell, self.weights, (x[None], (h[None], c[None])))
        return h[0], c[0]

    def log_pi(self, z, pos):
        """log pi (A,) of the head on z (H,) and the position one-hot (P,) or None."""
        net = self.net
        u = z
        if pos is not None:
            u = torch.cat([z, torch.nn.functional.linear(pos, net.pos_encoder.weight,
                                                         net.pos_encoder.bias)])
        lin1, lin2 = net.mlp[0], net.head[1]
        hid = torch.nn.functional.silu(torch.nn.functional.linear(u, lin1.weight, lin1.bias))
        return torch.log_softmax(torch.nn.functional.linear(hid, lin2.weight, lin2.bias), -1)

    def columns(self, mb, x=None):
        """For each column b, the steps' (x_t, h_{t-1}, c_{t-1}, z_t) stepping the cell
        from the stored state with the resets, inputs ``x`` (default ``mb.x``); the past
        is a function of the weights (not detached)."""
        x = mb.x if x is None else x
        out = []
        for b in range(x.shape[1]):
            h, c = mb.actor_state[0][b], mb.actor_state[1][b]
            steps = []
            for t in range(x.shape[0]):
                if mb.starts[t, b]:
                    h, c = torch.zeros_like(h), torch.zeros_like(c)
                h_new, c_new = self.step(x[t, b], h, c)
                steps.append((x[t, b], h, c, h_new))
                h, c = h_new, c_new
            out.append(steps)
        return out


def _pos(mb, t, b):
    return None if mb.pos is None else mb.pos[t, b]


def _grads(value, net):
    params = list(net.parameters())
    grads = torch.autograd.grad(value, params, allow_unused=True, retain_graph=True)
    return [torch.zeros_like(p) if g is None else g for p, g in zip(params, grads,
                                                                    strict=True)]


def _assert_same(got, want, net):
    """The values and the gradients in every actor parameter agree (float64)."""
    assert torch.allclose(got, want, rtol=1e-9, atol=1e-12), (got.item(), want.item())
    g_got, g_want = _grads(got, net), _grads(want, net)
    moved = sum(float(g.abs().sum()) for g in g_want)
    assert moved > 0
    for (name, _), a, b in zip(net.named_parameters(), g_got, g_want, strict=True):
        assert torch.allclose(a, b, rtol=1e-7, atol=1e-10), name


# ----------------------------------------------------------------- sensitivity.py
@pytest.mark.parametrize("pos_dim", [3, 0])
def test_normalized_jacobian_equals_cell_jacobian_over_norm(pos_dim):
    net, mb, out = _case(pos_dim=pos_dim)
    oracle, terms = Oracle(net), []
    from strategies.regularizers.sensitivity import EPS

    for steps in oracle.columns(mb):
        for x_t, h, c, z in steps:
            jac = torch.autograd.functional.jacobian(lambda v, h=h, c=c: oracle.step(v, h, c)[0],
                                                     x_t, create_graph=True)  # (H, F)
            terms.append(jac.norm() / (z.square().sum() + EPS ** 2).sqrt())
    _assert_same(_reg("normalized_jacobian").penalty(net, mb, out), torch.stack(terms).mean(),
                 net)


def test_normalized_jacobian_is_not_met_by_shrinking_z():
    """Closing the output gates shrinks z (34 times here) and Eq. 4's penalty with it
    (to 1 %); |J_z| / |z| does not fall (it rises 1.6 times)."""
    from strategies.contractive import contractive_norms

    net, mb, out = _case()
    reg = _reg("normalized_jacobian")
    before = float(reg.penalty(net, mb, out).detach())
    eq4_before = float(contractive_norms(net.lstm, mb.x, out.z, mb.actor_state,
                                         mb.starts).mean().detach())
    with torch.no_grad():  # the output gates' bias (the last H rows) lowered by 6
        net.lstm.bias_ih_l0[3 * H:] -= 6.0
    _, z = net.forward_sequence(mb.x, mb.pos, mb.actor_state, mb.starts)
    small = Outputs(out.logits, z, out.values)
    assert float(z.abs().mean().detach()) < 0.05 * float(out.z.abs().mean().detach())
    eq4_after = float(contractive_norms(net.lstm, mb.x, z, mb.actor_state,
                                        mb.starts).mean().detach())
    assert eq4_after < 0.02 * eq4_before
    assert float(reg.penalty(net, mb, small).detach()) > before


def test_policy_sensitivity_equals_squared_log_policy_jacobian():
    net, mb, out = _case()
    oracle, terms = Oracle(net), []
    for b, steps in enumerate(oracle.columns(mb)):
        for t, (x_t, h, c, _) in enumerate(steps):
            def log_pi(v, h=h, c=c, t=t, b=b):
                return oracle.log_pi(oracle.step(v, h, c)[0], _pos(mb, t, b))

            jac = torch.autograd.functional.jacobian(log_pi, x_t, create_graph=True)  # (A, F)
            terms.append(jac.square().sum())
    _assert_same(_reg("policy_sensitivity").penalty(net, mb, out), torch.stack(terms).mean(),
                 net)


# ----------------------------------------------------------------- smoothness.py
def _policies(oracle, mb, x=None):
    """pi (T, B, A) from the oracle's cell loop and head."""
    cols = oracle.columns(mb, x)
    return torch.stack([torch.stack([oracle.log_pi(z, _pos(mb, t, b)).exp()
                                     for t, (_, _, _, z) in enumerate(steps)])
                        for b, steps in enumerate(cols)], 1)


def test_caps_temporal_equals_the_loop_over_pairs_within_episodes():
    net, mb, out = _case()
    pi = _policies(Oracle(net), mb)
    total, pairs = 0.0, 0
    for b in range(B):
        for t in range(T_LEN - 1):
            if not mb.starts[t + 1, b]:  # (t, t+1) of one episode
                total = total + (pi[t + 1, b] - pi[t, b]).square().sum()
                pairs += 1
    assert pairs == B * (T_LEN - 1) - 1
    _assert_same(_reg("caps_temporal").penalty(net, mb, out), total / pairs, net)


def test_caps_temporal_without_pairs_is_zero():
    net, mb, out = _case()
    mb.starts[:] = True
    _, z = net.forward_sequence(mb.x, mb.pos, mb.actor_state, mb.starts)
    got = _reg("caps_temporal").penalty(net, mb, Outputs(out.logits, z, out.values))
    assert got.item() == 0.0


def test_caps_spatial_equals_the_loop_over_the_perturbed_replay():
    net, mb, out = _case()
    reg = _reg("caps_spatial", sigma=0.3)
    gen = torch.Generator()
    gen.set_state(reg.generator.get_state())
    noise = torch.randn(mb.x.shape, generator=gen, dtype=torch.float64)
    got = reg.penalty(net, mb, out)
    assert torch.equal(reg.generator.get_state(), gen.get_state())  # one draw of (T, B, F)
    oracle = Oracle(net)
    pi, pi_noisy = _policies(oracle, mb), _policies(oracle, mb, mb.x + 0.3 * noise)
    want = (pi - pi_noisy).square().sum(-1).mean()
    assert want.item() > 1e-5  # the perturbation moves the policy
    _assert_same(got, want, net)


# ----------------------------------------------------------------- adversarial.py
def _kl_oracle(oracle, mb, delta):
    p, q = _policies(oracle, mb), _policies(oracle, mb, mb.x + delta)
    return (p * (p.log() - q.log())).sum(-1).mean()


@pytest.mark.parametrize("pgd_steps", [0, 3])
def test_sa_ppo_value_at_its_delta_equals_the_direct_kl(pgd_steps):
    """The penalty is the KL at the perturbation the search returns (same generator
    state), its gradient through both distributions; the search leaves the actor's
    .grad alone."""
    net, mb, out = _case()
    reg = _reg("sa_ppo", sigma=0.2, pgd_steps=pgd_steps)
    saved = reg.generator.get_state()
    delta = reg.perturbation(net, mb, out)
    assert not delta.requires_grad
    assert all(p.grad is None for p in net.parameters())
    reg.generator.set_state(saved)
    _assert_same(reg.penalty(net, mb, out), _kl_oracle(Oracle(net), mb, delta), net)


def test_sa_ppo_random_start_is_uniform_in_the_ball():
    net, mb, out = _case()
    reg = _reg("sa_ppo", sigma=0.2)
    gen = torch.Generator()
    gen.set_state(reg.generator.get_state())
    want = (2 * torch.rand(mb.x.shape, generator=gen, dtype=torch.float64) - 1) * 0.2
    assert torch.equal(reg.perturbation(net, mb, out), want)
    # on 400 x 3 x 3 draws: inside the ball, filling it, centred, mean |delta| sigma / 2
    mb.x = torch.randn(400, B, F, dtype=torch.float64)
    big = reg.perturbation(net, mb, out)
    assert big.shape == (400, B, F)
    assert 0.19 < float(big.abs().max()) <= 0.2
    assert abs(float(big.mean())) < 0.01 and abs(float(big.abs().mean()) - 0.1) < 0.01


def test_sa_ppo_search_stays_in_the_ball_and_raises_the_kl():
    net, mb, out = _case()
    start = _reg("sa_ppo", sigma=0.2)              # the same seed: the same random start
    found = _reg("sa_ppo", sigma=0.2, pgd_steps=4)
    d0, d4 = start.perturbation(net, mb, out), found.perturbation(net, mb, out)
    assert float(d4.abs().max()) <= 0.2 + 1e-12
    assert not torch.equal(d0, d4)
    oracle = Oracle(net)
    kl0, kl4 = _kl_oracle(oracle, mb, d0).item(), _kl_oracle(oracle, mb, d4).item()
    assert kl4 > 1.5 * kl0 > 0, (kl0, kl4)


# ----------------------------------------------------------------- randomness
@pytest.mark.parametrize("kind, table", [("caps_spatial", {}), ("sa_ppo", {}),
                                         ("sa_ppo", {"pgd_steps": 2})])
def test_perturbations_follow_the_seed(kind, table):
    net, mb, out = _case()
    a, b, c = (_reg(kind, seed, **table) for seed in (0, 0, 1))
    first = [r.penalty(net, mb, out).item() for r in (a, b, c)]
    assert first[0] == first[1] and first[0] != first[2]
    # the next minibatch draws afresh, the same way for the same seed
    second = [r.penalty(net, mb, out).item() for r in (a, b)]
    assert second[0] == second[1] != first[0]


# ----------------------------------------------------------------- training
KINDS = ["normalized_jacobian", "policy_sensitivity", "caps_temporal", "caps_spatial",
         "sa_ppo"]


def _ppo(kind: str, epochs: int = 2, **table):
    from data_pipeline.synthetic import synthetic_panel
    from tests._train import tiny_config
    from tradelab.config import TrainConfig
    from tradelab.training import build_trading_ppo

    cfg = tiny_config()
    cfg["ppo"].update(epochs=epochs, lam=0.3, regularizer={"kind": kind, **table})
    return build_trading_ppo(synthetic_panel("tiny", seed=0), TrainConfig.from_dict(cfg))


def _weights(ppo):
    return torch.cat([p.detach().flatten() for p in ppo.actor.parameters()])


@pytest.mark.parametrize("kind", KINDS)
def test_training_runs_and_is_deterministic(kind):
    table = {"pgd_steps": 1} if kind == "sa_ppo" else {}
    runs = []
    for _ in range(2):
        ppo = _ppo(kind, **table)
        metrics = [ppo.train_epoch() for _ in range(2)]
        runs.append((_weights(ppo), [m.contractive for m in metrics]))
    (w0, pen0), (w1, pen1) = runs
    assert torch.equal(w0, w1) and pen0 == pen1
    assert all(math.isfinite(p) and p > 0 for p in pen0), pen0


@pytest.mark.parametrize("kind", ["caps_spatial", "sa_ppo"])
def test_resume_equals_uninterrupted(kind):
    """The generator's state round-trips through RecurrentPPO.state_dict: training one
    epoch, restoring the state into a fresh model and training one more equals two
    epochs at once; without the generator's state it does not."""
    whole = _ppo(kind)
    for _ in range(2):
        whole.train_epoch()
    first = _ppo(kind)
    first.train_epoch()
    state = first.state_dict()
    assert "regularizer" in state
    resumed, fresh = _ppo(kind), _ppo(kind)
    resumed.load_state_dict(state)
    fresh.load_state_dict({k: v for k, v in state.items() if k != "regularizer"})
    resumed.train_epoch()
    fresh.train_epoch()
    assert torch.equal(_weights(resumed), _weights(whole))
    assert torch.equal(resumed.regularizer.generator.get_state(),
                       whole.regularizer.generator.get_state())
    assert not torch.equal(_weights(fresh), _weights(whole))
