"""The batched trading env behind sb3's VecEnv API (tradelab.envs.sb3): real sb3 PPO and
sb3-contrib RecurrentPPO train on it, its rewards are the backtester's Eq. 6 PnL, dones /
terminal observations / episode starts follow sb3's semantics."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
sb3_contrib = pytest.importorskip("sb3_contrib")

from stable_baselines3 import PPO  # noqa: E402
from stable_baselines3.common.callbacks import BaseCallback  # noqa: E402
from stable_baselines3.common.vec_env import VecMonitor  # noqa: E402

from backtests.costs import CostModel  # noqa: E402
from backtests.engine import backtest  # noqa: E402
from tests._panels import random_panel  # noqa: E402
from tradelab.envs.sb3 import SB3VecEnv  # noqa: E402
from tradelab.envs.trading import EnvConfig, TradingVectorEnv  # noqa: E402

EPISODE = 48


@pytest.fixture(scope="module")
def panel():
    # Pair 2 has an outage at bars 300..309 (in the test split): a fresh stretch after it.
    return random_panel(n_bars=500, n_pairs=3, seed=4, outage=(2, 300, 309))


class _Record(BaseCallback):
    """Every step's rewards, dones, infos and the env's batched info, as sb3 saw them."""

    def __init__(self, venv: SB3VecEnv):
        super().__init__()
        self.venv, self.steps = venv, []

    def _on_step(self) -> bool:
        loc = self.locals
        self.steps.append({"rewards": np.array(loc["rewards"]), "dones": np.array(loc["dones"]),
                           "infos": loc["infos"], "new_obs": loc["new_obs"],
                           "last": dict(self.venv.last_info)})
        return True


def _check_steps(steps, panel, n_envs, commission):
    """sb3's view of every step: Eq. 6 rewards, a done every EPISODE steps, terminal
    observations exactly at dones, fresh (flat) observations after them."""
    prev = np.zeros(n_envs, np.int8)
    since = np.zeros(n_envs, int)
    train = panel.split("train")        # its last bar is unavailable: features 0 there
    for s in steps:
        info = s["last"]
        pos, bar, pair = info["position"], info["bar"], info["pair"]
        # Log returns: SB3VecEnv's default reading is the CLI's and tradelab train's.
        want = pos * np.log1p(panel.returns[bar, pair]) - np.abs(pos - prev) * commission
        np.testing.assert_allclose(s["rewards"], want, rtol=0, atol=1e-15)
        since += 1
        np.testing.assert_array_equal(s["dones"], since == EPISODE)
        for i, inf in enumerate(s["infos"]):
            assert ("terminal_observation" in inf) == bool(s["dones"][i])
            if s["dones"][i]:
                assert inf["TimeLimit.truncated"] is True
                np.testing.assert_array_equal(inf["terminal_observation"]["features"],
                                              train.features[bar[i] + 1, pair[i]])
                np.testing.assert_array_equal(inf["terminal_observation"]["position"],
                                              np.eye(3)[{0: 0, 1: 1, -1: 2}[pos[i]]])
        done = s["dones"]
        assert (s["new_obs"]["position"][done] == [1, 0, 0]).all()
        since[done] = 0
        prev = np.where(done, 0, pos).astype(np.int8)


def test_sb3_ppo_trains_on_the_batched_env(panel):
    venv = SB3VecEnv.from_panel(panel, num_envs=16, seed=0, episode_length=EPISODE)
    rec = _Record(venv)
    model = PPO("MultiInputPolicy", VecMonitor(venv), n_steps=64, batch_size=256, n_epochs=2,
                seed=0, device="cpu", policy_kwargs={"net_arch": [16]})
    model.learn(3072, callback=rec)
    assert model.num_timesteps == 3072 and len(rec.steps) == 3072 // 16
    _check_steps(rec.steps, panel, 16, CostModel().commission)
    # VecMonitor's episode returns are the sums of the env's rewards over each episode
    # (all envs start together and run EPISODE steps: 4 rounds of 16 episodes, logged
    # round by round in env order).
    rewards = np.array([s["rewards"] for s in rec.steps])           # (steps, N)
    per_episode = rewards.reshape(-1, EPISODE, 16).sum(axis=1).ravel()
    assert [e["l"] for e in model.ep_info_buffer] == [EPISODE] * per_episode.size
    np.testing.assert_allclose([e["r"] for e in model.ep_info_buffer], per_episode,
                               rtol=0, atol=1e-6)


@pytest.mark.slow
def test_sb3_contrib_recurrent_ppo_trains_and_backtests_equal(panel):
    venv = SB3VecEnv.from_panel(panel, num_envs=8, seed=1, episode_length=EPISODE)
    rec = _Record(venv)
    model = sb3_contrib.RecurrentPPO(
        "MultiInputLstmPolicy", VecMonitor(venv), n_steps=96, batch_size=192, n_epochs=2,
        seed=0, device="cpu", policy_kwargs={"lstm_hidden_size": 16, "net_arch": [16]})
    model.learn(2304, callback=rec)
    assert model.num_timesteps == 2304
    _check_steps(rec.steps, panel, 8, CostModel().commission)
    # The rollout buffer's episode starts are the previous step's dones (sb3's next-step
    # reset of the LSTM state).
    # (After training the buffer is flattened env-major: (N * n_steps, 1).)
    starts = model.rollout_buffer.episode_starts.reshape(8, 96).T      # (n_steps, N)
    dones = np.array([s["dones"] for s in rec.steps[-96:]], dtype=np.float32)
    np.testing.assert_array_equal(starts[1:], dones[:-1])
    assert dones.sum() == 2 * 8  # 96 steps: two episode ends per env

    # The trained policy on the test split, one env per pair, LSTM state reset where sb3
    # sees a done (the split start and the first bar after pair 2's outage): the adapter's
    # rewards are the backtester's Eq. 6 PnL of the same positions, bar for bar.
    costs = CostModel(commission=5e-4)
    ev = SB3VecEnv.evaluation(panel, "test", EnvConfig(cost_model=costs))
    part, off = panel.split("test"), ev.env.market.offset
    obs, state = ev.reset(), None
    starts = np.ones(ev.num_envs, bool)
    positions = np.zeros(part.returns.shape, np.int8)
    rewards = np.zeros(part.returns.shape)
    done_at = []
    for _ in range(part.n_bars):
        actions, state = model.predict(obs, state, episode_start=starts, deterministic=True)
        obs, reward, dones, _ = ev.step(actions)
        info = ev.last_info
        positions[info["bar"] - off, info["pair"]] = info["position"]
        rewards[info["bar"] - off, info["pair"]] = reward
        done_at.append(dones.copy())
        starts = dones
    res = backtest(positions, part.returns, costs, available=part.available)
    np.testing.assert_allclose(rewards, res.pnl, rtol=0, atol=1e-15)
    assert np.abs(positions).sum() > 0  # the policy trades, so the check means something
    done_at = np.array(done_at)
    outage_end = 310 - off  # the step whose returned obs is pair 2's first bar after it
    assert done_at[outage_end - 1, 2] and done_at[:, 2].sum() == 2  # there and at the end
    assert done_at[-1].all() and done_at[:, :2].sum() == 2


def test_adapter_refuses_a_next_step_env(panel):
    env = TradingVectorEnv(panel, 4, EnvConfig(episode_length=16), autoreset_mode="next_step")
    with pytest.raises(ValueError, match="SAME_STEP"):
        SB3VecEnv(env)
    with pytest.raises(TypeError, match="TradingVectorEnv"):
        SB3VecEnv(object())


def test_seed_is_used_at_the_next_reset(panel):
    a = SB3VecEnv.from_panel(panel, 4, episode_length=16)
    a.seed(11)
    b = SB3VecEnv.from_panel(panel, 4, seed=11, episode_length=16)
    a.reset(), b.reset()
    np.testing.assert_array_equal(a.last_info["bar"], b.last_info["bar"])
    assert a.get_attr("num_envs") == [4] * 4 and a.get_attr("render_mode") == [None] * 4
