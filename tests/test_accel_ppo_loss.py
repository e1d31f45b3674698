"""strategies.accel.ppo_loss (the loss and its gradient in one C pass) against the plain
PyTorch reference (autograd of the written-out formula), for every ISA variant this CPU
runs: loss, the five diagnostics and the gradients on the logits and values, float64 to
1e-12 and float32 to float rounding, ties at ratio 1, clipped steps, the entropy term,
inf / NaN inputs."""

from __future__ import annotations

import pytest
import torch

from strategies import ppo_loss as reference
from strategies.accel import ppo_loss as fused

TOL = {torch.float64: dict(rtol=1e-12, atol=1e-12), torch.float32: dict(rtol=1e-5, atol=1e-6)}


def _batch(n_act, dtype, seed, t_len=16, b=6):
    g = torch.Generator().manual_seed(seed)
    logits = torch.randn(t_len, b, n_act, generator=g, dtype=dtype) * 2
    values = torch.randn(t_len, b, generator=g, dtype=dtype)
    actions = torch.randint(0, n_act, (t_len, b), generator=g)
    logp_now = torch.log_softmax(logits, -1).gather(-1, actions[..., None])[..., 0]
    # Ratios spread around the clip range, some exactly 1 (the first pass of an update:
    # ties between the clipped and unclipped branches).
    shift = 0.4 * torch.randn(t_len, b, generator=g, dtype=dtype)
    shift[:4] = 0.0
    adv = torch.randn(t_len, b, generator=g, dtype=dtype)
    ret = torch.randn(t_len, b, generator=g, dtype=dtype)
    return logits, values, actions, logp_now + shift, adv, ret


@pytest.mark.parametrize("n_act,c2", [(2, 0.0), (3, 0.02), (5, 0.5)])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["f64", "f32"])
def test_loss_stats_and_gradients_match_reference(variant, n_act, c2, dtype):
    logits, values, actions, logp_old, adv, ret = _batch(n_act, dtype, seed=n_act)
    args = (actions, logp_old, adv, ret, 0.2, 0.5, c2)
    la, va = logits.clone().requires_grad_(), values.clone().requires_grad_()
    ref, ref_stats = reference.ppo_loss(la, va, *args)
    ref.backward()
    lb, vb = logits.clone().requires_grad_(), values.clone().requires_grad_()
    loss, stats = fused.ppo_loss(lb, vb, *args)
    assert loss.dim() == 0 and stats.shape == (5,) and stats.dtype == dtype
    (2.0 * loss).backward()  # the backward scales by the incoming gradient
    torch.testing.assert_close(loss, ref.detach(), **TOL[dtype])
    torch.testing.assert_close(stats, ref_stats.detach(), **TOL[dtype])
    torch.testing.assert_close(lb.grad, 2.0 * la.grad, **TOL[dtype])
    torch.testing.assert_close(vb.grad, 2.0 * va.grad, **TOL[dtype])
    assert lb.grad.abs().sum() > 0 and 0 < float(stats[4]) < 1  # some steps clipped
    # loss_and_grad: the same numbers without autograd.
    l2, s2, g_logits, g_values = fused.loss_and_grad(logits, values, *args)
    assert torch.equal(l2, loss.detach()) and torch.equal(s2, stats)
    torch.testing.assert_close(g_logits, la.grad, **TOL[dtype])
    torch.testing.assert_close(g_values, va.grad, **TOL[dtype])


@pytest.mark.parametrize("bad_value", [float("nan"), float("inf")])
def test_non_finite_inputs_make_the_loss_nan(variant, bad_value):
    logits, values, actions, logp_old, adv, ret = _batch(3, torch.float32, seed=7)
    args = (actions, logp_old, adv, ret, 0.2, 0.5, 0.01)
    assert torch.isfinite(fused.ppo_loss(logits, values, *args)[0])
    for k in range(5):
        ins = [logits.clone(), values.clone(), logp_old.clone(), adv.clone(), ret.clone()]
        ins[k].view(-1)[5] = bad_value
        loss, _ = fused.ppo_loss(ins[0], ins[1], actions, *ins[2:], 0.2, 0.5, 0.01)
        assert torch.isnan(loss), k


def test_other_action_dtypes_and_mismatches(variant):
    logits, values, actions, logp_old, adv, ret = _batch(2, torch.float64, seed=8)
    args = (logp_old, adv, ret, 0.2, 0.5, 0.01)
    want = fused.ppo_loss(logits, values, actions, *args)
    got = fused.ppo_loss(logits, values, actions.to(torch.int32), *args)
    assert torch.equal(got[0], want[0])
    with pytest.raises(TypeError, match="one dtype"):
        fused.ppo_loss(logits, values.float(), actions, *args)
    with pytest.raises(ValueError, match="elements"):
        fused.ppo_loss(logits, values[:3], actions, *args)
