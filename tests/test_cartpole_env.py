import gymnasium as gym
import numpy as np
import pytest

from tradelab.experiments.cartpole.env import (
    PAPER_SIGMA,
    BatchedCartPole,
    CartPoleConfig,
    corrupt,
    make_cartpole,
)


def test_batched_physics_matches_gymnasium_cartpole():
    """Same start state and actions: the batched env follows gymnasium's CartPole-v1."""
    ref = gym.make("CartPole-v1").unwrapped
    batched = BatchedCartPole(num_envs=3, seed=0)
    batched.reset(seed=0)
    rng = np.random.default_rng(1)
    ref.reset(seed=0)
    ref.state = batched.state[1].copy()
    for _ in range(40):
        actions = rng.integers(0, 2, size=3)
        expected, _, term, _, _ = ref.step(int(actions[1]))
        state_before = batched.state.copy()
        obs, _, terminated, _, _ = batched.step(actions)
        if term:
            break
        np.testing.assert_allclose(obs[1], expected, rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(batched.state[1], batched.physics(state_before, actions)[1])
        assert not terminated[1]
    else:
        pytest.fail("a random policy should fall within 40 steps")


def test_same_step_autoreset_and_truncation():
    env = BatchedCartPole(num_envs=4, config=CartPoleConfig(max_episode_steps=5), seed=3)
    env.reset(seed=3)
    for step in range(5):
        # Alternate pushes keep the pole up for 5 steps: the episodes end by truncation.
        obs, reward, terminated, truncated, info = env.step(np.full(4, step % 2))
    assert truncated.all() and not terminated.any()
    assert info["_final_obs"].all()
    assert np.all(np.abs(env.state) <= 0.05)  # reset in the same step
    assert np.all(env.steps == 0)
    np.testing.assert_allclose(obs, env.state.astype(np.float32))
    assert not np.allclose(info["final_obs"], obs)


def test_noise_statistics_and_clipping():
    rng = np.random.default_rng(0)
    state = np.zeros((20_000, 4))
    obs = corrupt(state, CartPoleConfig(noise=True), rng)
    np.testing.assert_allclose(obs.std(axis=0), PAPER_SIGMA, rtol=0.05)
    far = np.tile([10.0, 0.0, 1.0, 0.0], (10, 1))
    clipped = corrupt(far, CartPoleConfig(noise=True), rng)
    assert clipped[:, 0].max() <= 4.8 and clipped[:, 2].max() <= 0.418 + 1e-7
    assert corrupt(state, CartPoleConfig(no_velocity=True), rng).shape == (20_000, 2)


def test_noise_is_seeded_and_only_affects_observation():
    def run(seed):
        env = make_cartpole(CartPoleConfig(noise=True))
        obs, _ = env.reset(seed=seed)
        out = [obs]
        for i in range(10):
            obs, *_ = env.step(i % 2)
            out.append(obs)
        return np.array(out), env.unwrapped.state

    a, state_a = run(5)
    b, state_b = run(5)
    c, state_c = run(6)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    clean = make_cartpole(CartPoleConfig())
    clean.reset(seed=5)
    for i in range(10):
        clean.step(i % 2)
    np.testing.assert_allclose(clean.unwrapped.state, state_a)  # physics untouched by noise


def test_bad_sigma_is_rejected():
    with pytest.raises(ValueError, match="sigma"):
        CartPoleConfig(sigma=(0.1, 0.2))
