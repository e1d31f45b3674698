"""CartPole for the paper's sanity check (section III-B): observation noise and a
velocity-free variant, as a gymnasium wrapper and as a natively batched vector env.

Noise (paper defaults): additive Gaussian noise per dimension at every step with
sigma = (0.1, 0.5, 0.01, 0.5) for (cart position, cart velocity, pole angle, pole angular
velocity), then cart position clipped to [-4.8, 4.8] and pole angle to [-0.418, 0.418].
The noise only corrupts what the agent sees; the physics runs on the true state.

``CartPoleNoVel`` (RL Baselines3 Zoo's name) drops both velocities from the observation,
so the agent must infer them from memory: there an LSTM matters.

See docs/cartpole.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

PAPER_SIGMA: tuple[float, float, float, float] = (0.1, 0.5, 0.01, 0.5)
X_CLIP = 4.8
THETA_CLIP = 0.418
POSITION_DIMS = (0, 2)  # cart position and pole angle: what CartPoleNoVel keeps


@dataclass(frozen=True)
class CartPoleConfig:
    """What the agent observes.

    Attributes:
        noise: add Gaussian observation noise with ``sigma`` (one per state dimension).
        sigma: noise standard deviations for (x, x_dot, theta, theta_dot).
        no_velocity: observe only (x, theta), the ``CartPoleNoVel`` variant.
        max_episode_steps: truncation length (500 as CartPole-v1).
    """

    noise: bool = False
    sigma: tuple[float, float, float, float] = PAPER_SIGMA
    no_velocity: bool = False
    max_episode_steps: int = 500

    def __post_init__(self) -> None:
        if len(self.sigma) != 4 or any(s < 0 for s in self.sigma):
            raise ValueError(f"sigma must be 4 non-negative numbers, got {self.sigma}")

    @property
    def obs_dim(self) -> int:
        return 2 if self.no_velocity else 4

    @property
    def env_id(self) -> str:
        return "CartPoleNoVel" if self.no_velocity else "CartPole-v1"


def corrupt(state: np.ndarray, config: CartPoleConfig, rng: np.random.Generator) -> np.ndarray:
    """The observation of true states ``state`` (..., 4): noise, clipping, velocity removal.

    Returns float32 (..., 4) or (..., 2) for ``no_velocity``.
    """
    obs = np.asarray(state, dtype=np.float64)
    if config.noise:
        obs = obs + rng.normal(size=obs.shape) * np.asarray(config.sigma)
        obs[..., 0] = np.clip(obs[..., 0], -X_CLIP, X_CLIP)
        obs[..., 2] = np.clip(obs[..., 2], -THETA_CLIP, THETA_CLIP)
    if config.no_velocity:
        obs = obs[..., list(POSITION_DIMS)]
    return obs.astype(np.float32)


def _observation_space(config: CartPoleConfig) -> gym.spaces.Box:
    high = np.array([X_CLIP, np.inf, THETA_CLIP, np.inf], dtype=np.float32)
    if config.no_velocity:
        high = high[list(POSITION_DIMS)]
    return gym.spaces.Box(-high, high, dtype=np.float32)


class CartPoleObservation(gym.ObservationWrapper):
    """Wraps one gymnasium CartPole: noisy and/or velocity-free observations, seeded by
    ``reset(seed=...)``."""

    def __init__(self, env: gym.Env, config: CartPoleConfig = CartPoleConfig()):
        super().__init__(env)
        self.config = config
        self.observation_space = _observation_space(config)
        self._rng = np.random.default_rng()

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            # A seed of its own so that noise does not depend on the inner env's RNG use.
            self._rng = np.random.default_rng([seed, 1])
        return super().reset(seed=seed, options=options)

    def observation(self, observation: np.ndarray) -> np.ndarray:
        return corrupt(observation, self.config, self._rng)


def make_cartpole(config: CartPoleConfig = CartPoleConfig()) -> gym.Env:
    """One gymnasium CartPole-v1 with the configured observation (for single-env tools
    such as sb3-contrib)."""
    env = gym.make("CartPole-v1", max_episode_steps=config.max_episode_steps)
    return CartPoleObservation(env, config)


class BatchedCartPole(VectorEnv):
    """N CartPoles stepped as one numpy operation, same physics as gymnasium's CartPole-v1
    (Euler integration, tau = 0.02 s, force 10 N, termination at |x| > 2.4 or
    |theta| > 12 degrees, truncation at ``max_episode_steps``).

    Auto-reset is SAME_STEP: at a done step the returned observation already belongs to the
    new episode; the last observation of the finished one is in ``info["final_obs"]`` (with
    mask ``info["_final_obs"]``). Rewards are 1 per step, as CartPole-v1.
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    gravity, masscart, masspole, length, force_mag, tau = 9.8, 1.0, 0.1, 0.5, 10.0, 0.02
    x_threshold = 2.4
    theta_threshold = 12 * 2 * np.pi / 360

    def __init__(self, num_envs: int, config: CartPoleConfig = CartPoleConfig(),
                 seed: int | None = None):
        self.num_envs = num_envs
        self.config = config
        self.single_observation_space = _observation_space(config)
        self.single_action_space = gym.spaces.Discrete(2)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self._rng = np.random.default_rng(seed)
        self.state = np.zeros((num_envs, 4))
        self.steps = np.zeros(num_envs, dtype=np.int64)
        self._obs = np.zeros((num_envs, config.obs_dim), np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        self.state = self._rng.uniform(-0.05, 0.05, size=(self.num_envs, 4))
        self.steps[:] = 0
        self._obs = corrupt(self.state, self.config, self._rng)
        return self._obs.copy(), {}

    def get_state(self) -> dict:
        """Everything :meth:`set_state` needs to continue exactly (for checkpoints of runs
        that carry the env across rollouts): physics states, step counters, the last
        observation and the generator's state (tensors and JSON only)."""
        import json

        import torch

        return {"state": torch.from_numpy(self.state.copy()),
                "steps": torch.from_numpy(self.steps.copy()),
                "obs": torch.from_numpy(np.asarray(self._obs).copy()),
                "rng": json.dumps(self._rng.bit_generator.state)}

    def set_state(self, saved: dict) -> None:
        import json

        self.state = saved["state"].numpy().copy()
        self.steps = saved["steps"].numpy().copy()
        self._obs = saved["obs"].numpy().copy()
        self._rng = np.random.default_rng()
        self._rng.bit_generator.state = json.loads(saved["rng"])

    def current_obs(self) -> np.ndarray:
        """The observation the last reset()/step() returned."""
        return self._obs.copy()

    def physics(self, state: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """One Euler step of states (N, 4) under actions (N,) in {0 push left, 1 push right}."""
        x, x_dot, theta, theta_dot = state.T
        force = np.where(actions == 1, self.force_mag, -self.force_mag)
        cos, sin = np.cos(theta), np.sin(theta)
        total_mass = self.masspole + self.masscart
        polemass_length = self.masspole * self.length
        temp = (force + polemass_length * theta_dot**2 * sin) / total_mass
        theta_acc = (self.gravity * sin - cos * temp) / (
            self.length * (4.0 / 3.0 - self.masspole * cos**2 / total_mass))
        x_acc = temp - polemass_length * theta_acc * cos / total_mass
        return np.stack([x + self.tau * x_dot, x_dot + self.tau * x_acc,
                         theta + self.tau * theta_dot, theta_dot + self.tau * theta_acc], axis=1)

    def step(self, actions):
        actions = np.asarray(actions)
        self.state = self.physics(self.state, actions)
        self.steps += 1
        x, theta = self.state[:, 0], self.state[:, 2]
        terminated = (np.abs(x) > self.x_threshold) | (np.abs(theta) > self.theta_threshold)
        truncated = ~terminated & (self.steps >= self.config.max_episode_steps)
        reward = np.ones(self.num_envs)
        obs = corrupt(self.state, self.config, self._rng)
        info: dict = {}
        done = terminated | truncated
        if done.any():
            info["final_obs"] = np.where(done[:, None], obs, 0.0).astype(np.float32)
            info["_final_obs"] = done
            n = int(done.sum())
            self.state[done] = self._rng.uniform(-0.05, 0.05, size=(n, 4))
            self.steps[done] = 0
            obs[done] = corrupt(self.state[done], self.config, self._rng)
        self._obs = obs
        return obs.copy(), reward, terminated, truncated, info
