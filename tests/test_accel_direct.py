"""strategies.accel.direct (one minibatch's gradient written by hand from the C kernels)
against autograd through the plain PyTorch reference (the networks' forward_sequence, the
reference PPO loss and contractive norms, summed by strategies.update.total_loss, the one
function that assembles J for every backend), for every ISA variant this
CPU runs: loss, diagnostics, contractive term and every parameter's gradient, float64 to
1e-10 and float32 to 2e-5; where the direct path does not apply."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from strategies.accel import direct
from strategies.config import PPOConfig
from strategies.contractive import contractive_norms
from strategies.networks import NetConfig, build_actor_critic
from strategies.ppo_loss import ppo_loss
from strategies.update import Minibatch, minibatch_terms, total_loss

TOL = {torch.float64: 1e-10, torch.float32: 2e-5}


def _flat_grads(nets) -> torch.Tensor:
    """Every parameter's .grad a view of one flat buffer, in the networks' parameter order
    (the trainer's layout); returns the buffer."""
    params = [p for net in nets for p in net.parameters()]
    flat = torch.zeros(sum(p.numel() for p in params), dtype=params[0].dtype)
    for p, g in zip(params, flat.split([p.numel() for p in params]), strict=True):
        p.grad = g.view(p.shape)
    return flat


def _setup(dtype, seed=0, t_len=12, b=5, **net_kw):
    g = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    actor, critic = build_actor_critic(dataclasses.replace(NetConfig.cartpole(4), **net_kw), 2)
    actor.to(dtype)
    critic.to(dtype)
    flat = _flat_grads((actor, critic))
    actor.train()
    critic.train()

    def rand(*shape):
        return torch.randn(*shape, generator=g, dtype=dtype)

    starts = torch.rand(t_len, b, generator=g) < 0.15
    starts[0, 0] = True
    mb = {"x": rand(t_len, b, 4), "starts": starts,
          "actor_state": (rand(b, 64) * 0.5, rand(b, 64) * 0.5),
          "critic_state": (rand(b, 64) * 0.5, rand(b, 64) * 0.5),
          "actions": torch.randint(0, 2, (t_len, b), generator=g),
          "logp": rand(t_len, b) * 0.05 - 0.69, "advantages": rand(t_len, b),
          "returns": rand(t_len, b)}
    return actor, critic, flat, mb


def _reference(actor, critic, flat, mb, lam, clip_eps, c1, c2):
    """J of the minibatch through the plain PyTorch reference: the networks' own
    forward_sequence, ppo_loss and contractive_norms, summed by the one function every
    backend uses (strategies.update.minibatch_terms -> total_loss); autograd into
    ``flat``."""
    flat.zero_()
    batch = Minibatch(x=mb["x"], pos=None, starts=mb["starts"],
                      actor_state=mb["actor_state"], critic_state=mb["critic_state"],
                      actions=mb["actions"], logp=mb["logp"], advantages=mb["advantages"],
                      returns=mb["returns"], clip_eps=clip_eps)
    terms = minibatch_terms(actor, critic, batch, PPOConfig(c1=c1, c2=c2, lam=lam),
                            ppo_loss, contractive_norms)
    terms.loss.backward()
    contr = None if lam == 0 else terms.contractive
    return terms, contr, flat.clone()


@pytest.mark.parametrize("dtype,lam", [(torch.float64, 0.0), (torch.float64, 0.3),
                                       (torch.float32, 0.0), (torch.float32, 0.3)],
                         ids=["f64-lam0", "f64-lam0.3", "f32-lam0", "f32-lam0.3"])
def test_direct_gradient_equals_autograd_through_the_reference(variant, dtype, lam):
    tol = TOL[dtype]
    actor, critic, flat, mb = _setup(dtype, seed=int(lam * 10))
    step = direct.plan(actor, critic, mb["x"], lam, flat.numel())
    assert step is not None
    flat.fill_(float("nan"))  # every element must be written, none accumulated
    loss, stats, contr = step(mb["x"], mb["starts"], mb["actor_state"], mb["critic_state"],
                              mb["actions"], mb["logp"], mb["advantages"], mb["returns"],
                              0.2, 0.5, 0.01)
    got = flat.clone()
    ref, ref_contr, want = _reference(actor, critic, flat, mb, lam, 0.2, 0.5, 0.01)
    assert bool(torch.isfinite(got).all())
    mine = total_loss(loss, stats, contr, lam)  # as FlatStep assembles the direct path's J
    for a, b in ((mine.loss, ref.loss.detach()), (mine.stats, ref.stats),
                 (mine.contractive_ratio, ref.contractive_ratio)):
        torch.testing.assert_close(a, b, rtol=tol, atol=tol)
    if lam > 0:
        torch.testing.assert_close(contr, ref_contr.detach(), rtol=tol, atol=tol)
    else:
        assert contr is None
    scale = float(want.abs().max())
    assert scale > 1e-3  # a real gradient
    torch.testing.assert_close(got, want, rtol=tol, atol=tol * scale)
    n_actor = sum(p.numel() for p in actor.parameters())
    assert not torch.allclose(got[:n_actor][:1000], got[n_actor:][:1000])  # one net's each


def test_plan_falls_back_where_a_part_has_no_direct_path(variant):
    actor, critic, flat, mb = _setup(torch.float32, mlp_dropout=0.2)
    # Active dropout (train mode, p > 0): not the fused head, so no direct path.
    assert direct.plan(actor, critic, mb["x"], 0.0, flat.numel()) is None
    actor.eval()
    critic.eval()
    assert direct.plan(actor, critic, mb["x"], 0.0, flat.numel()) is not None
    # A flat buffer that does not cover exactly these parameters.
    assert direct.plan(actor, critic, mb["x"], 0.0, flat.numel() + 1) is None
    # Gradients that are not views of one buffer.
    actor.lstm.weight_hh_l0.grad = actor.lstm.weight_hh_l0.grad.clone()
    assert direct.plan(actor, critic, mb["x"], 0.0, flat.numel()) is None
    # Networks with a position encoder (the trading networks).
    ta, tc = build_actor_critic(NetConfig.trading().for_inputs(3, 3), 3)
    _flat_grads((ta, tc))
    ta.eval()
    tc.eval()
    assert direct.plan(ta, tc, torch.zeros(4, 2, 3), 0.0, 10**9) is None
    # An input the kernels do not take.
    assert direct.plan(actor, critic, mb["x"].half(), 0.0, flat.numel()) is None
