"""Recurrent PPO: sequence replay, GAE, dropout modes, learning on CartPole and on a
synthetic market with a planted signal (baseline and lambda = 0.3)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from strategies.config import PPOConfig
from strategies.networks import NetConfig, build_actor_critic, lstm_sequence
from strategies.ppo import RecurrentPPO
from strategies.ppo_loss import ppo_loss
from strategies.rollout import ObsAdapter, compute_gae
from tradelab.config import TrainConfig
from tradelab.envs.trading import EnvConfig

TRADING_NET = NetConfig.trading().for_inputs(3, 3)
CARTPOLE_NET = NetConfig.cartpole(4)


def test_sequence_replay_equals_stepwise_rollout_with_resets():
    torch.manual_seed(0)
    actor, _ = build_actor_critic(TRADING_NET, 3)
    actor.eval()
    t_len, b = 12, 5
    x, pos = torch.randn(t_len, b, 3), torch.eye(3)[torch.randint(0, 3, (t_len, b))]
    starts = torch.rand(t_len, b) < 0.2
    state0 = (torch.randn(b, 32), torch.randn(b, 32))
    state, outs = state0, []
    for t in range(t_len):
        logits, _, state = actor.forward_step(x[t], pos[t], state, starts[t])
        outs.append(logits)
    replay, _ = actor.forward_sequence(x, pos, state0, starts)
    torch.testing.assert_close(replay, torch.stack(outs), rtol=1e-5, atol=1e-6)
    # Without any reset after t = 0 the plain single-call path is taken: same numbers.
    starts[1:] = False
    z_plain = lstm_sequence(actor.lstm, x, state0, starts)
    z_ref, _ = actor.lstm(x, (state0[0][None] * (~starts[0])[None, :, None],
                              state0[1][None] * (~starts[0])[None, :, None]))
    torch.testing.assert_close(z_plain, z_ref)


def test_rollout_values_and_truncation_bootstraps_equal_replaying_the_critic():
    """The rollout's values, its truncation bootstraps (critic on the final observation
    from the state before the reset), its advantages and the carried critic state equal
    replaying the critic step by step over the recorded observations."""
    from tradelab.experiments.cartpole.env import BatchedCartPole, CartPoleConfig

    cfg = PPOConfig(n_envs=4, rollout_len=16, epochs=1, ppo_passes=1, minibatch_envs=4,
                    gamma=0.98, gae_lambda=0.8, reset_each_epoch=False, seed=0)
    env = BatchedCartPole(4, CartPoleConfig(max_episode_steps=5), seed=0)
    ppo = RecurrentPPO(env, cfg, NetConfig.cartpole())
    ppo.train_epoch()  # a carried, non-zero critic state
    steps, env_step = [], env.step

    def recording_step(actions):
        out = env_step(actions)
        steps.append((out[2].copy(), out[3].copy(), out[4].get("final_obs")))
        return out

    env.step = recording_step
    ro = ppo.worker.collect(16, ppo.generator, 1.0, cfg.gamma, cfg.gae_lambda)
    critic, state = ppo.critic, ro.critic_state
    values, next_v = [], torch.zeros(16, 4)
    with torch.no_grad():
        for t in range(16):
            v, _, state = critic.forward_step(ro.x[t], None, state, ro.starts[t])
            values.append(v[:, 0])
            term, trunc, final = steps[t]
            trunc = trunc & ~term
            if trunc.any():
                fv = critic.forward_step(torch.from_numpy(final), None, state)[0][:, 0]
                next_v[t] = torch.where(torch.from_numpy(trunc), fv, 0.0)
        last = critic.forward_step(torch.from_numpy(ppo.worker.obs), None, state,
                                   ppo.worker.start)[0][:, 0]
    values = torch.stack(values)
    assert sum(bool((tr & ~te).any()) for te, tr, _ in steps) >= 2  # truncations happened
    torch.testing.assert_close(ro.values, values, rtol=1e-5, atol=1e-6)
    for got, want in zip(ppo.worker.critic_state, state, strict=True):
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
    cont = torch.from_numpy(np.stack([~(te | tr) for te, tr, _ in steps]).astype(np.float32))
    following = torch.cat([values[1:], last[None]])
    adv = compute_gae(ro.rewards, values, next_v + following * cont, cont, cfg.gamma,
                      cfg.gae_lambda)
    torch.testing.assert_close(ro.advantages, adv, rtol=1e-5, atol=1e-5)


def test_gae_matches_naive_sums():
    rng = np.random.default_rng(0)
    t_len, n, gamma, lam = 9, 3, 0.9, 0.8
    r, v, nv = (torch.tensor(rng.normal(size=(t_len, n)), dtype=torch.float32)
                for _ in range(3))
    cont = torch.tensor(rng.random((t_len, n)) > 0.3, dtype=torch.float32)
    adv = compute_gae(r, v, nv, cont, gamma, lam)
    delta = r + gamma * nv - v
    for j in range(n):
        for t in range(t_len):
            acc, w = 0.0, 1.0
            for k in range(t, t_len):
                acc += w * float(delta[k, j])
                if cont[k, j] == 0:
                    break
                w *= gamma * lam
            assert abs(acc - float(adv[t, j])) < 1e-5


def _ppo_loss_by_steps(logits, values, actions, logp_old, adv, returns, clip_eps, c1, c2):
    """The PPO loss computed step by step in plain Python floats (an independent check)."""
    t_len, b, n_act = logits.shape
    pol = val = ent = 0.0
    for t in range(t_len):
        for j in range(b):
            row = [float(v) for v in logits[t, j]]
            top = max(row)
            log_z = top + np.log(sum(np.exp(v - top) for v in row))
            logp = [v - log_z for v in row]
            r = np.exp(logp[int(actions[t, j])] - float(logp_old[t, j]))
            a = float(adv[t, j])
            pol += -min(r * a, min(max(r, 1 - clip_eps), 1 + clip_eps) * a)
            val += (float(values[t, j]) - float(returns[t, j])) ** 2
            ent += -sum(np.exp(lp) * lp for lp in logp)
    n = t_len * b
    return pol / n + c1 * val / n - c2 * ent / n


@pytest.mark.parametrize("n_act,c2", [(2, 0.0), (3, 0.02), (3, 0.5)])
def test_ppo_loss_value_stats_and_gradient(n_act, c2):
    g = torch.Generator().manual_seed(n_act)
    t_len, b = 6, 4
    logits = torch.randn(t_len, b, n_act, generator=g, dtype=torch.float64)
    values = torch.randn(t_len, b, generator=g, dtype=torch.float64)
    actions = torch.randint(0, n_act, (t_len, b), generator=g)
    logp_now = torch.log_softmax(logits, -1).gather(-1, actions[..., None])[..., 0]
    # Ratios spread around the clip range (away from the kinks, for the numerical check).
    shift = 0.4 * torch.randn(t_len, b, generator=g, dtype=torch.float64)
    logp_old = logp_now + shift
    adv = torch.randn(t_len, b, generator=g, dtype=torch.float64)
    ret = torch.randn(t_len, b, generator=g, dtype=torch.float64)
    args = (actions, logp_old, adv, ret, 0.2, 0.5, c2)
    loss, stats = ppo_loss(logits, values, *args)
    assert float(loss) == pytest.approx(_ppo_loss_by_steps(logits, values, *args), abs=1e-12)
    ratio = shift.neg().exp()
    assert float(stats[3]) == pytest.approx(float(((ratio - 1) + shift).mean()), abs=1e-12)
    clipped = float(((ratio - 1).abs() > 0.2).double().mean())
    assert float(stats[4]) == pytest.approx(clipped) and 0 < clipped < 1
    assert float(stats[1]) == pytest.approx(float((values - ret).square().mean()))
    # The gradient autograd derives equals the numerical one.
    assert torch.autograd.gradcheck(lambda lg, v: ppo_loss(lg, v, *args)[0],
                                    (logits.requires_grad_(), values.requires_grad_()))
    # A NaN anywhere in the inputs makes the loss NaN (the update's finiteness check).
    for bad in (logits.detach().clone(), values.detach().clone()):
        bad.view(-1)[5] = float("nan")
        out, _ = ppo_loss(bad if bad.dim() == 3 else logits.detach(),
                          bad if bad.dim() == 2 else values.detach(), *args)
        assert torch.isnan(out)


def test_update_equals_the_written_out_algorithm():
    """One whole update (5 passes of one minibatch of all envs, lambda 0.3) against PPO
    written out with autograd, torch's clip_grad_norm_ and a per-parameter Adam from the
    same state: the same weights up to float rounding (on every backend)."""
    import copy

    from strategies.contractive import contractive_loss
    from tradelab.experiments.cartpole.env import BatchedCartPole

    cfg = PPOConfig(n_envs=4, rollout_len=16, epochs=3, ppo_passes=5, minibatch_envs=4,
                    lr=1e-3, optimizer="adam", gamma=0.98, gae_lambda=0.8, c1=0.5, c2=0.01,
                    lam=0.3, max_grad_norm=0.5, reset_each_epoch=False, reward_scale=1.0,
                    seed=0)
    ppo = RecurrentPPO(BatchedCartPole(4, seed=0), cfg, NetConfig.cartpole())
    for _ in range(2):
        ppo.train_epoch()
    ro = ppo.worker.collect(16, ppo.generator, 1.0, cfg.gamma, cfg.gae_lambda)
    params = [*ppo.actor.parameters(), *ppo.critic.parameters()]
    start = [p.detach().clone() for p in params]
    opt_state = copy.deepcopy(ppo.step.state_dict())
    ppo.update(ro)
    got = [p.detach().clone() for p in params]

    with torch.no_grad():
        for p, s in zip(params, start, strict=True):
            p.copy_(s)
    ref_opt = torch.optim.Adam(params, lr=cfg.lr)
    ref_opt.load_state_dict(opt_state)
    x, starts = ro.x.clone(), ro.starts.clone()
    a_state = tuple(t.clone() for t in ro.actor_state)
    c_state = tuple(t.clone() for t in ro.critic_state)
    adv = (ro.advantages - ro.advantages.mean()) / (ro.advantages.std() + 1e-8)
    for _ in range(cfg.ppo_passes):
        logits, z = ppo.actor.forward_sequence(x, None, a_state, starts)
        values = ppo.critic.forward_sequence(x, None, c_state, starts)[0][..., 0]
        loss, _ = ppo_loss(logits, values, ro.actions, ro.logp, adv, ro.returns,
                           cfg.clip_eps, cfg.c1, cfg.c2)
        loss = loss + cfg.lam * contractive_loss(ppo.actor.lstm, x, z, a_state, starts)
        for p in params:
            p.grad = None
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
        ref_opt.step()
    diff = sum(float((g - p.detach()).square().sum()) for g, p in zip(got, params,
                                                                       strict=True)) ** 0.5
    moved = sum(float((g - s).square().sum()) for g, s in zip(got, start, strict=True)) ** 0.5
    assert moved > 1e-3 and diff < 1e-5 * moved, (diff, moved)


def test_dropout_on_in_update_off_in_rollout(monkeypatch):
    from data_pipeline.synthetic import synthetic_panel
    from tradelab.training import build_trading_ppo

    cfg = TrainConfig(ppo=PPOConfig(n_envs=4, minibatch_envs=2, rollout_len=16, ppo_passes=1,
                                    epochs=1), env=EnvConfig(episode_length=16))
    ppo = build_trading_ppo(synthetic_panel("tiny", seed=0), cfg)
    seen, phase = [], ["rollout"]  # (phase, network, training) of every forward call
    step = type(ppo.actor).forward_step
    seq = type(ppo.actor).forward_sequence
    update = ppo.update
    monkeypatch.setattr(type(ppo.actor), "forward_step",
                        lambda self, *a, **k: seen.append((phase[0], self, self.training))
                        or step(self, *a, **k))
    monkeypatch.setattr(type(ppo.actor), "forward_sequence",
                        lambda self, *a, **k: seen.append((phase[0], self, self.training))
                        or seq(self, *a, **k))
    monkeypatch.setattr(ppo, "update", lambda ro, *a: phase.__setitem__(0, "update")
                        or update(ro, *a))
    # the gradient-norm measurement replays with dropout off on purpose (it draws no
    # masks: strategies/regularizers/calibration.py); this test is about the training
    from strategies.regularizers import calibration
    monkeypatch.setattr(ppo, "gradient_norms", lambda mb: calibration.NOT_MEASURED)
    ppo.train_epoch()
    modes = {(ph, net is ppo.actor, m) for ph, net, m in seen}
    # Rollout: both networks in eval mode; update: both in train mode.
    assert modes == {("rollout", True, False), ("rollout", False, False),
                     ("update", True, True), ("update", False, True)}, modes
    dropouts = [m for m in ppo.actor.modules() if isinstance(m, torch.nn.Dropout)]
    assert [d.p for d in dropouts] == [0.2, 0.2]
    # Train mode really drops (seeded masks, keep rate 0.8, rescaled); eval mode does not.
    x = torch.ones(2000, 32)
    dropouts[0].train()
    y = dropouts[0](x)
    assert abs(float((y > 0).float().mean()) - 0.8) < 0.01 and float(y.max()) == 1.25
    dropouts[0].eval()
    assert torch.equal(dropouts[0](x), x)


def _cartpole_eval(ppo: RecurrentPPO, n: int = 8, seed: int = 123) -> float:
    """Mean return of the first episode of n envs under the deterministic policy."""
    from strategies.agent import RecurrentAgent
    from tradelab.experiments.cartpole.env import BatchedCartPole

    env = BatchedCartPole(n, seed=seed)
    agent = RecurrentAgent(ppo.actor, None, ObsAdapter.box())
    obs, _ = env.reset(seed=seed)
    state, start = None, np.ones(n, bool)
    returns, alive = np.zeros(n), np.ones(n, bool)
    for _ in range(500):
        act, state = agent.predict(obs, state, start, deterministic=True)
        obs, rew, term, trunc, _ = env.step(act)
        returns += rew * alive
        start = term | trunc
        alive &= ~start
        if not alive.any():
            break
    return float(returns.mean())


@pytest.mark.slow
def test_cartpole_learns():
    """Paper III-B-2 settings (8 envs x 32 steps, Adam 1e-3, c1 0.5, c2 0, lambda 0.3,
    gamma 0.98 / GAE 0.8 as RL-Zoo) for ~20k steps instead of 100k, with 5 passes instead
    of 20 to fit the test budget. A random policy lasts ~22 steps; the threshold of 100
    (4.5x random, a fifth of the maximum) is reached only by a policy that balances."""
    from tradelab.experiments.cartpole.env import BatchedCartPole

    torch.manual_seed(0)
    cfg = PPOConfig(n_envs=8, rollout_len=32, epochs=80, ppo_passes=5, minibatch_envs=8,
                    lr=1e-3, optimizer="adam", gamma=0.98, gae_lambda=0.8, c1=0.5, c2=0.0,
                    lam=0.3, max_grad_norm=0.5, reset_each_epoch=False, reward_scale=1.0,
                    seed=0)
    ppo = RecurrentPPO(BatchedCartPole(8, seed=0), cfg, NetConfig.cartpole())
    before = _cartpole_eval(ppo)
    for _ in range(cfg.epochs):
        m = ppo.train_epoch()
    after = _cartpole_eval(ppo)
    assert np.isfinite(m.contractive) and m.contractive > 0
    assert before < 60
    print(f"CartPole deterministic return {before:.0f} -> {after:.0f} after {m.env_steps} steps")
    assert after >= 100, f"CartPole return {after:.0f} after {m.env_steps} steps"


def _momentum_pnl(panel, split):
    from backtests.engine import backtest_panel

    part = panel.split(split)
    return backtest_panel(panel, np.sign(part.features[:, :, 2]).astype(np.int8), split).total


@pytest.mark.slow
@pytest.mark.parametrize("lam,epochs", [(0.0, 50), (0.3, 80)])
def test_trading_agent_learns_planted_signal(lam, epochs):
    """The tiny synthetic market plants hourly momentum; the rule "long after an up bar,
    short after a down bar" earns ~4.4 on the train split (the flat policy 0). The
    deterministic policy must earn at least 40% of it after a short run."""
    from data_pipeline.synthetic import synthetic_panel
    from tradelab.training import build_trading_ppo, evaluate_pnl

    panel = synthetic_panel("tiny", seed=0)
    target = _momentum_pnl(panel, "train")
    assert target > 2.0  # the planted signal is there
    cfg = TrainConfig(ppo=PPOConfig(n_envs=16, rollout_len=128, epochs=epochs, ppo_passes=4,
                                    minibatch_envs=8, lr=2e-3, lam=lam, seed=1),
                      env=EnvConfig(episode_length=128))
    ppo = build_trading_ppo(panel, cfg)
    for _ in range(epochs):
        m = ppo.train_epoch()
    pnl = evaluate_pnl(ppo, panel, cfg.env)
    assert pnl["train_pnl"] >= 0.4 * target, (pnl, target)
    if lam > 0:
        assert m.contractive > 0 and m.z_abs_mean > 0


def test_agent_predict_save_load_roundtrip(tmp_path):
    from data_pipeline.synthetic import synthetic_panel
    from strategies.agent import RecurrentAgent
    from tradelab.envs.trading import TradingVectorEnv
    from tradelab.policies import agent_positions

    panel = synthetic_panel("tiny", seed=0)
    torch.manual_seed(3)
    from strategies.backend import select

    actor, critic = build_actor_critic(TRADING_NET, 3, select().net_class)  # as load() does
    agent = RecurrentAgent(actor, critic, ObsAdapter.trading())
    env = TradingVectorEnv.evaluation(panel, split="test")
    obs, info = env.reset()
    act, state = agent.predict(obs, None, info["episode_start"], deterministic=True)
    assert act.shape == (panel.n_pairs,) and state[0].shape == (panel.n_pairs, 32)
    obs2, *_ = env.step(act)
    act2, state2 = agent.predict(obs2, state, np.zeros(panel.n_pairs, bool), True)
    # A single unbatched observation works too and matches its row of the batch.
    one, _ = agent.predict({k: v[1] for k, v in obs2.items()},
                           (state[0][1:2], state[1][1:2]), None, True)
    assert int(one) == int(act2[1])

    loaded = RecurrentAgent.load(agent.save(tmp_path / "agent.pt"))
    act3, state3 = loaded.predict(obs2, state, None, deterministic=True)
    assert (act3 == act2).all() and np.array_equal(state3[0], state2[0])
    part = panel.split("test")
    pos = agent_positions(loaded, part)
    assert pos.shape == (part.n_bars, part.n_pairs) and set(np.unique(pos)) <= {-1, 0, 1}
    assert (pos == agent_positions(agent, part)).all()
