"""tradelab.experiments.cartpole.vec_normalize: sb3's VecNormalize for our batched CartPole,
checked against a
hand computation of the running statistics and against sb3's own VecNormalize fed the same
observation stream."""

from __future__ import annotations

import numpy as np
import pytest

from data_pipeline.errors import ConfigError
from tradelab.experiments.cartpole.env import BatchedCartPole, CartPoleConfig
from tradelab.experiments.cartpole.vec_normalize import (
    NormalizeConfig,
    RunningMeanStd,
    VecNormalize,
    frozen_obs_transform,
)


def test_running_mean_std_equals_the_pooled_moments_with_sb3s_prior():
    """Sequential batch updates give the moments of all data pooled with the prior
    (mean 0, variance 1, weight 1e-4): mean = sum x / (n + c), var = M2 / (n + c) with
    M2 = c * 1 + sum (x - m_d)^2 + m_d^2 * c * n / (n + c)."""
    rng = np.random.default_rng(0)
    batches = [rng.normal(3.0, 2.0, size=(k, 4)) * [1, 10, 0.1, 1] for k in (8, 8, 1, 30)]
    rms = RunningMeanStd((4,))
    for b in batches:
        rms.update(b)
    x = np.concatenate(batches)
    n, c = len(x), 1e-4
    m_d = x.mean(axis=0)
    expected_mean = n * m_d / (n + c)
    m2 = c * 1.0 + ((x - m_d) ** 2).sum(axis=0) + m_d ** 2 * c * n / (n + c)
    np.testing.assert_allclose(rms.mean, expected_mean, rtol=1e-12)
    np.testing.assert_allclose(rms.var, m2 / (n + c), rtol=1e-12)
    assert rms.count == pytest.approx(n + c)
    # The prior is negligible after a few steps: the plain moments to ~1e-5.
    np.testing.assert_allclose(rms.var, x.var(axis=0), rtol=1e-4)


def test_obs_and_reward_normalisation_by_hand():
    """Two steps of 3 envs written out: statistics from the raw observations returned by
    reset and step, observations clipped z-scores, rewards scaled by the running std of
    the discounted return (zeroed at episode ends)."""
    env = BatchedCartPole(3, seed=4)
    cfg = NormalizeConfig(obs=True, reward=True, gamma=0.9, clip_obs=10.0)
    norm = VecNormalize(BatchedCartPole(3, seed=4), cfg)
    raw0, _ = env.reset(seed=4)
    got0, _ = norm.reset(seed=4)
    c = 1e-4
    mean = 3 * raw0.astype(np.float64).mean(0) / (3 + c)
    np.testing.assert_allclose(norm.obs_rms.mean, mean, rtol=1e-6)
    np.testing.assert_allclose(got0, np.clip((raw0 - norm.obs_rms.mean)
                                             / np.sqrt(norm.obs_rms.var + 1e-8), -10, 10),
                               rtol=1e-6)
    actions = np.array([0, 1, 1])
    raw1, r1, *_ = env.step(actions)
    got1, s1, *_ = norm.step(actions)
    pooled = np.concatenate([raw0, raw1]).astype(np.float64)
    np.testing.assert_allclose(norm.obs_rms.mean, 6 * pooled.mean(0) / (6 + c), rtol=1e-5)
    # Returns after one step are 1 for every env: mean 3/(3+c), var of {1,1,1} pooled with
    # the prior; the reward is 1 / sqrt(var + eps).
    ret = np.ones(3)
    m_r = 3 * ret.mean() / (3 + c)
    var_r = (c * 1.0 + 0.0 + 1.0 * c * 3 / (3 + c)) / (3 + c)
    assert norm.ret_rms.mean == pytest.approx(m_r)
    assert norm.ret_rms.var == pytest.approx(var_r)
    np.testing.assert_allclose(s1, np.clip(1.0 / np.sqrt(var_r + 1e-8), -10, 10), rtol=1e-6)
    np.testing.assert_array_equal(r1, np.ones(3))
    np.testing.assert_allclose(norm.returns, [1.0, 1.0, 1.0])
    norm.step(actions)
    np.testing.assert_allclose(norm.returns, [1.9, 1.9, 1.9])  # R = 0.9 * 1 + 1


class _SB3Replay:
    """A real sb3 VecEnv over our BatchedCartPole (DummyVecEnv semantics: auto-reset, the
    last observation in info['terminal_observation']), so that sb3's VecNormalize sees the
    same raw stream as ours."""

    def __new__(cls, env: BatchedCartPole, seed: int):
        from stable_baselines3.common.vec_env.base_vec_env import VecEnv

        class Replay(VecEnv):
            def __init__(self):
                super().__init__(env.num_envs, env.single_observation_space,
                                 env.single_action_space)
                self.actions = None

            def reset(self):
                obs, _ = env.reset(seed=seed)
                return obs

            def step_async(self, actions):
                self.actions = actions

            def step_wait(self):
                obs, reward, term, trunc, info = env.step(self.actions)
                done = term | trunc
                infos = [{} for _ in range(env.num_envs)]
                for i in np.flatnonzero(done):
                    infos[i]["terminal_observation"] = info["final_obs"][i].copy()
                    infos[i]["TimeLimit.truncated"] = bool(trunc[i] and not term[i])
                return obs, reward.astype(np.float32), done, infos

            def close(self):
                pass

            def get_attr(self, name, indices=None):
                if name == "render_mode":
                    return [None] * env.num_envs
                raise AttributeError(name)

            def set_attr(self, name, value, indices=None):
                raise AttributeError(name)

            def env_method(self, name, *args, indices=None, **kwargs):
                raise AttributeError(name)

            def env_is_wrapped(self, wrapper_class, indices=None):
                return [False] * env.num_envs

        return Replay()


@pytest.mark.parametrize("noise,reward", [(False, True), (True, True), (True, False)])
def test_equals_sb3_vec_normalize_on_the_same_stream(noise, reward):
    pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.vec_env import VecNormalize as SB3VecNormalize

    cfg_env = CartPoleConfig(noise=noise, max_episode_steps=60)
    ours = VecNormalize(BatchedCartPole(8, cfg_env, seed=3),
                        NormalizeConfig(obs=True, reward=reward, gamma=0.98))
    theirs = SB3VecNormalize(_SB3Replay(BatchedCartPole(8, cfg_env, seed=3), seed=3),
                             norm_obs=True, norm_reward=reward, gamma=0.98)
    o_ours, _ = ours.reset(seed=3)
    o_theirs = theirs.reset()
    np.testing.assert_array_equal(o_ours, o_theirs)
    rng = np.random.default_rng(0)
    dones = 0
    for _ in range(300):
        actions = rng.integers(0, 2, size=8)
        o_ours, r_ours, term, trunc, info = ours.step(actions)
        o_theirs, r_theirs, done, infos = theirs.step(actions)
        np.testing.assert_array_equal(term | trunc, done)
        np.testing.assert_array_equal(o_ours, o_theirs)
        np.testing.assert_array_equal(r_ours, r_theirs)
        for i in np.flatnonzero(done):
            np.testing.assert_array_equal(info["final_obs"][i], infos[i]["terminal_observation"])
        dones += int(done.sum())
    assert dones > 20  # episodes ended (terminations and truncations) along the way
    np.testing.assert_array_equal(ours.obs_rms.mean, theirs.obs_rms.mean)
    np.testing.assert_array_equal(ours.obs_rms.var, theirs.obs_rms.var)
    assert ours.obs_rms.count == theirs.obs_rms.count
    np.testing.assert_array_equal(ours.ret_rms.var, theirs.ret_rms.var)
    np.testing.assert_array_equal(ours.returns, theirs.returns)
    # Frozen: sb3's normalize_obs and our saved transform agree on fresh observations and
    # neither changes the statistics.
    fresh = np.random.default_rng(1).normal(size=(5, 4)).astype(np.float32)
    before = ours.obs_rms.mean.copy()
    np.testing.assert_array_equal(frozen_obs_transform(ours.stats_dict())(fresh),
                                  theirs.normalize_obs(fresh))
    np.testing.assert_array_equal(ours.obs_rms.mean, before)


def test_frozen_statistics_state_round_trip_and_errors():
    norm = VecNormalize(BatchedCartPole(4, seed=0), NormalizeConfig(obs=True, reward=True))
    norm.reset(seed=0)
    for i in range(20):
        norm.step(np.full(4, i % 2))
    saved = norm.get_state()
    stats = norm.stats_dict()
    norm.training = False
    mean = norm.obs_rms.mean.copy()
    norm.step(np.zeros(4, np.int64))
    np.testing.assert_array_equal(norm.obs_rms.mean, mean)  # frozen while not training
    other = VecNormalize(BatchedCartPole(4, seed=9), NormalizeConfig(obs=True, reward=True))
    other.set_state(saved)
    assert other.stats_dict() == stats
    np.testing.assert_array_equal(other.current_obs(),
                                  frozen_obs_transform(stats)(saved["env"]["obs"].numpy()))
    with pytest.raises(ConfigError, match="saved with"):
        VecNormalize(BatchedCartPole(4), NormalizeConfig(obs=True)).load_stats(stats)
    with pytest.raises(ConfigError, match="normalize.clip_obs must be > 0"):
        NormalizeConfig(obs=True, clip_obs=0.0)
    with pytest.raises(ConfigError, match="normalize.obs must be true or false"):
        NormalizeConfig(obs="yes")
    assert frozen_obs_transform(None)(np.ones((2, 4)))[0, 0] == 1.0
