"""Any gymnasium env as the vector env recurrent PPO steps, and what its spaces imply.

PPO collects fixed (T, N) rollouts from a vector env that resets an env in the same step
its episode ends (gymnasium's SAME_STEP auto-reset, with the last observation in
``info["final_obs"]``). :func:`as_vector_env` accepts such a vector env as it is, and makes
one from a single env (N copies through its registered spec, or the env itself when
N = 1). :func:`n_actions` reads the number of discrete actions.

See docs/ppo.md.
"""

from __future__ import annotations

import gymnasium
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv

from data_pipeline.errors import ConfigError


def as_vector_env(env, n_envs: int) -> VectorEnv:
    """``env`` as a SAME_STEP vector env of ``n_envs`` envs (see the module docstring)."""
    if isinstance(env, VectorEnv):
        if int(env.num_envs) != n_envs:
            raise ConfigError(f"the env has {env.num_envs} envs but ppo.n_envs = {n_envs}: "
                              f"pass PPOConfig(n_envs={env.num_envs}, ...) or an env with "
                              f"{n_envs} envs")
        mode = env.metadata.get("autoreset_mode")
        if mode is not None and AutoresetMode(mode) != AutoresetMode.SAME_STEP:
            raise ConfigError(f"the vector env auto-resets in mode {AutoresetMode(mode).name};"
                              " recurrent PPO needs SAME_STEP: create it with "
                              "vector_kwargs={'autoreset_mode': AutoresetMode.SAME_STEP}")
        return env
    if not isinstance(env, gymnasium.Env):
        raise TypeError(f"expected a gymnasium Env or VectorEnv, got {type(env).__name__}")
    kwargs = {"autoreset_mode": AutoresetMode.SAME_STEP}
    if n_envs == 1:
        return gymnasium.vector.SyncVectorEnv([lambda: env],
                                              autoreset_mode=kwargs["autoreset_mode"])
    if env.spec is None:
        raise ConfigError(f"cannot make {n_envs} copies of an unregistered env: pass a "
                          "vector env, register the env, or use n_envs = 1")
    return gymnasium.make_vec(env.spec, num_envs=n_envs, vectorization_mode="sync",
                              vector_kwargs=kwargs)


def single_spaces(env: VectorEnv) -> tuple[spaces.Space, spaces.Space]:
    """One env's observation and action spaces of a vector env."""
    return env.single_observation_space, env.single_action_space


def n_actions(action_space: spaces.Space) -> int:
    """The number of actions of a single env's ``Discrete`` action space."""
    if isinstance(action_space, spaces.Discrete) and int(action_space.start) == 0:
        return int(action_space.n)
    raise ConfigError(f"unsupported action space {action_space}: recurrent PPO here takes "
                      "Discrete(n) actions starting at 0")
