"""Running normalisation of a vector env's observations and rewards, as stable-baselines3's
``VecNormalize`` (what RL Baselines3 Zoo's ``normalize: True`` wraps the training env in).

:class:`RunningMeanStd` keeps the running mean and (population) variance of a stream of
batches with the parallel update of Chan et al., starting from mean 0, variance 1 and a
count of 1e-4, exactly as ``stable_baselines3.common.running_mean_std.RunningMeanStd``.

:class:`VecNormalize` wraps a gymnasium SAME_STEP vector env (e.g.
:class:`tradelab.experiments.cartpole.env.BatchedCartPole`), with sb3's semantics step by step:

* observations: while ``training``, the statistics are first updated with the batch of
  raw observations that ``reset()`` / ``step()`` returned (N, F); then every observation
  is returned as ``clip((obs - mean) / sqrt(var + epsilon), -clip_obs, clip_obs)`` in
  float32. ``info["final_obs"]`` (the last observation of a finished episode) is
  normalised with the same, already updated, statistics but never counted in them;
* rewards: while ``training`` (also when rewards are not scaled, as sb3 does), a running
  discounted return ``R = gamma * R + r`` per env (the raw reward, zeroed after every
  episode end, termination or truncation) updates a second :class:`RunningMeanStd`; with
  ``reward`` on, the reward returned is
  ``clip(r / sqrt(var_R + epsilon), -clip_reward, clip_reward)`` in float32;
* ``training = False`` freezes both statistics (evaluation); :meth:`normalize_obs` is the
  frozen transform on its own, for evaluating a policy on another env.

The statistics are part of :meth:`get_state` (so a :class:`strategies.ppo.RecurrentPPO`
checkpoint of a run that carries its env holds them) and of :meth:`stats_dict`
(JSON-able), and come back with :meth:`set_state` / :meth:`from_stats`.

See docs/cartpole.md.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from gymnasium.vector import VectorEnv, VectorWrapper
from gymnasium.vector.utils import batch_space

from data_pipeline.errors import ConfigError, check_field_types


class RunningMeanStd:
    """Running mean and population variance of batches of shape (B, *shape), float64."""

    def __init__(self, shape: tuple[int, ...] = (), epsilon: float = 1e-4):
        self.mean = np.zeros(shape, np.float64)
        self.var = np.ones(shape, np.float64)
        self.count = float(epsilon)

    def update(self, batch: np.ndarray) -> None:
        """Fold in the rows of ``batch`` (B, *shape); the batch moments are computed in
        the batch's own dtype (float32 observations: float32 moments), as sb3 does."""
        batch = np.asarray(batch)
        self.update_from_moments(batch.mean(axis=0), batch.var(axis=0), batch.shape[0])

    def update_from_moments(self, mean: np.ndarray, var: np.ndarray, count: float) -> None:
        delta = mean - self.mean
        total = self.count + count
        m2 = self.var * self.count + var * count + np.square(delta) * self.count * count / total
        self.mean = self.mean + delta * count / total
        self.var = m2 / total
        self.count = total

    def to_dict(self) -> dict:
        return {"mean": self.mean.tolist(), "var": self.var.tolist(), "count": self.count}

    @classmethod
    def from_dict(cls, data: dict) -> RunningMeanStd:
        out = cls(np.shape(data["mean"]))
        out.mean = np.asarray(data["mean"], np.float64)
        out.var = np.asarray(data["var"], np.float64)
        out.count = float(data["count"])
        return out


@dataclass(frozen=True)
class NormalizeConfig:
    """What :class:`VecNormalize` normalises (defaults: sb3's ``VecNormalize`` defaults,
    which RL Baselines3 Zoo's ``normalize: True`` uses, with ``gamma`` set to the agent's).

    Attributes:
        obs: normalise observations with their running mean and variance.
        reward: scale rewards by the running std of the discounted return.
        clip_obs: bound of the normalised observations (+-, in std units).
        clip_reward: bound of the scaled rewards.
        epsilon: added to the variances before the square root.
        gamma: discount of the running return that scales the rewards (the zoo passes the
            agent's gamma).
    """

    obs: bool = False
    reward: bool = False
    clip_obs: float = 10.0
    clip_reward: float = 10.0
    epsilon: float = 1e-8
    gamma: float = 0.99

    def __post_init__(self) -> None:
        check_field_types(self, "normalize")
        for name in ("clip_obs", "clip_reward", "epsilon"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"normalize.{name} must be > 0, got {getattr(self, name)}")
        if not 0.0 <= self.gamma <= 1.0:
            raise ConfigError(f"normalize.gamma must be in [0, 1], got {self.gamma}")

    @property
    def active(self) -> bool:
        return self.obs or self.reward


class VecNormalize(VectorWrapper):
    """sb3's ``VecNormalize`` for a gymnasium SAME_STEP vector env (module docstring).

    Args:
        env: the vector env; its single observation space must be a 1-D Box.
        config: what to normalise and how.
        training: update the statistics on every reset/step (False: frozen).
    """

    def __init__(self, env: VectorEnv, config: NormalizeConfig = NormalizeConfig(obs=True,
                                                                                  reward=True),
                 training: bool = True):
        super().__init__(env)
        space = env.single_observation_space
        if not isinstance(space, gym.spaces.Box) or len(space.shape) != 1:
            raise ConfigError(f"VecNormalize needs a 1-D Box observation space, got {space}")
        self.config = config
        self.training = training
        self.obs_rms = RunningMeanStd(space.shape)
        self.ret_rms = RunningMeanStd(())
        self.returns = np.zeros(self.num_envs)
        if config.obs:
            bound = np.full(space.shape, config.clip_obs, np.float32)
            self.single_observation_space = gym.spaces.Box(-bound, bound, dtype=np.float32)
            self.observation_space = batch_space(self.single_observation_space, self.num_envs)

    # ------------------------------------------------------------------ transforms
    def normalize_obs(self, obs: np.ndarray) -> np.ndarray:
        """``obs`` (..., F) with the current statistics, no update; float32."""
        if not self.config.obs:
            return np.asarray(obs, np.float32)
        return normalize_with(self.obs_rms, obs, self.config)

    def normalize_reward(self, reward: np.ndarray) -> np.ndarray:
        """``reward`` (N,) scaled with the current return statistics, no update; float32."""
        reward = np.asarray(reward, np.float64)
        if self.config.reward:
            c = self.config
            reward = np.clip(reward / np.sqrt(self.ret_rms.var + c.epsilon), -c.clip_reward,
                             c.clip_reward)
        return reward.astype(np.float32)

    # ------------------------------------------------------------------ env API
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self.returns = np.zeros(self.num_envs)
        if self.training and self.config.obs:
            self.obs_rms.update(obs)
        return self.normalize_obs(obs), info

    def step(self, actions):
        obs, reward, terminated, truncated, info = self.env.step(actions)
        if self.training and self.config.obs:
            self.obs_rms.update(obs)
        out = self.normalize_obs(obs)
        if self.training:  # sb3 keeps the return statistics even when not scaling rewards
            self.returns = self.returns * self.config.gamma + np.asarray(reward, np.float64)
            self.ret_rms.update(self.returns)
        scaled = self.normalize_reward(reward)
        done = np.asarray(terminated, bool) | np.asarray(truncated, bool)
        if "final_obs" in info:
            info = dict(info)
            mask = np.asarray(info.get("_final_obs", done), bool)
            final = np.asarray(info["final_obs"], np.float32).copy()
            final[mask] = self.normalize_obs(final[mask])
            info["final_obs"] = final
        self.returns[done] = 0.0
        return out, scaled, terminated, truncated, info

    # ------------------------------------------------------------------ state
    def stats_dict(self) -> dict:
        """The statistics and settings as JSON-able lists and numbers."""
        return {"config": {k: getattr(self.config, k) for k in
                           ("obs", "reward", "clip_obs", "clip_reward", "epsilon", "gamma")},
                "obs_rms": self.obs_rms.to_dict(), "ret_rms": self.ret_rms.to_dict(),
                "returns": self.returns.tolist()}

    def load_stats(self, stats: dict) -> None:
        """Restore what :meth:`stats_dict` wrote (the settings must agree)."""
        saved = NormalizeConfig(**stats["config"])
        if saved != self.config:
            raise ConfigError(f"normalisation statistics saved with {saved}, this env "
                              f"normalises with {self.config}")
        self.obs_rms = RunningMeanStd.from_dict(stats["obs_rms"])
        self.ret_rms = RunningMeanStd.from_dict(stats["ret_rms"])
        self.returns = np.asarray(stats["returns"], np.float64)

    def get_state(self) -> dict:
        """The wrapped env's :meth:`get_state` plus the statistics (for checkpoints of runs
        that carry the env across rollouts)."""
        if not hasattr(self.env, "get_state"):
            raise NotImplementedError("the wrapped env has no get_state()")
        return {"env": self.env.get_state(), "normalize": json.dumps(self.stats_dict())}

    def set_state(self, saved: dict) -> None:
        self.env.set_state(saved["env"])  # type: ignore[attr-defined]  # the wrapped env's own, as get_state
        self.load_stats(json.loads(saved["normalize"]))

    def current_obs(self) -> np.ndarray:
        """The normalised observation the last reset()/step() returned."""
        return self.normalize_obs(self.env.current_obs())  # type: ignore[attr-defined]  # the wrapped env's own


def normalize_with(obs_rms: RunningMeanStd, obs: np.ndarray, config: NormalizeConfig
                   ) -> np.ndarray:
    """``clip((obs - mean) / sqrt(var + epsilon), +-clip_obs)`` as float32 (frozen)."""
    z = (np.asarray(obs, np.float64) - obs_rms.mean) / np.sqrt(obs_rms.var + config.epsilon)
    return np.clip(z, -config.clip_obs, config.clip_obs).astype(np.float32)


def frozen_obs_transform(stats: dict | None):
    """The evaluation-time observation transform of :meth:`VecNormalize.stats_dict` output
    (None or observation normalisation off: the identity); ``(N, F) -> (N, F)`` float32."""
    if stats is None or not stats["config"]["obs"]:
        return lambda obs: np.asarray(obs, np.float32)
    config = NormalizeConfig(**stats["config"])
    rms = RunningMeanStd.from_dict(stats["obs_rms"])
    return lambda obs: normalize_with(rms, obs, config)
