"""The natively batched trading env as a Stable-Baselines3 ``VecEnv`` (:class:`SB3VecEnv`),
so sb3's ``PPO``, sb3-contrib's ``RecurrentPPO`` and sb3's wrappers (``VecMonitor``,
``VecNormalize``, ...) step all N envs as one numpy operation instead of N Python envs.

    from sb3_contrib import RecurrentPPO
    from stable_baselines3.common.vec_env import VecMonitor
    from tradelab.envs.sb3 import SB3VecEnv

    venv = VecMonitor(SB3VecEnv.from_panel(panel, num_envs=64, seed=0))
    model = RecurrentPPO("MultiInputLstmPolicy", venv).learn(50_000)

Semantics are ``DummyVecEnv``'s (SAME_STEP auto-reset, ``terminal_observation``,
``TimeLimit.truncated``); a fresh stretch after a listing or an outage is reported as done,
so a recurrent policy resets where the env's ``info["episode_start"]`` says. Rewards are the
env's Eq. 6 PnL per step, float64, in the env config's return reading (log by default), so
an sb3 agent and a tradelab agent are scored in one unit.

docs/env-and-backtest.md ("With Stable-Baselines3") is the reference."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices

from tradelab.envs.trading import TradingVectorEnv
from tradelab.sizes import check_env


class SB3VecEnv(VecEnv):
    """A :class:`~tradelab.envs.trading.TradingVectorEnv` (SAME_STEP auto-reset) behind sb3's
    ``VecEnv`` API; see the module docstring.

    Args:
        env: the batched env (training or evaluation mode).
        per_env_info: also put ``position``, ``bar`` and ``pair`` into every env's info
            dict (``last_info`` has them batched either way).
    """

    def __init__(self, env: TradingVectorEnv, per_env_info: bool = False) -> None:
        if not isinstance(env, TradingVectorEnv):
            raise TypeError(f"SB3VecEnv wraps a tradelab.envs.trading.TradingVectorEnv, got "
                            f"{type(env).__name__}")
        if env.autoreset_mode != AutoresetMode.SAME_STEP:
            raise ValueError("SB3VecEnv needs a TradingVectorEnv with autoreset_mode SAME_STEP "
                             "(sb3 restarts an env in the step its episode ends)")
        # sb3's per-env lists and info dicts: refused naming num_envs before they exist
        check_env(env.num_envs, env.single_observation_space["features"].shape[0], sb3=True)  # type: ignore[index]  # a Box's shape is set
        self.env = env
        self.per_env_info = bool(per_env_info)
        self.last_info: dict[str, np.ndarray] = {}
        self._actions: np.ndarray | None = None
        super().__init__(env.num_envs, env.single_observation_space, env.single_action_space)

    @classmethod
    def from_panel(cls, panel, num_envs: int = 128, config=None, seed: int | None = None,
                   per_env_info: bool = False, **overrides: Any) -> SB3VecEnv:
        """A training-mode env over ``panel`` (``TradingVectorEnv(panel, num_envs, config,
        seed, **overrides)``) behind the sb3 API; a ``num_envs`` whose per-env arrays and
        info dicts would not fit in the available memory is refused first, naming it."""
        from data_pipeline.panel import MarketPanel

        if isinstance(panel, MarketPanel) and isinstance(num_envs, int) and num_envs >= 1:
            check_env(num_envs, int(panel.features.shape[2]), sb3=True)
        return cls(TradingVectorEnv(panel, num_envs, config, seed, **overrides), per_env_info)

    @classmethod
    def evaluation(cls, panel, split: str = "test", config=None,
                   per_env_info: bool = False) -> SB3VecEnv:
        """One env per pair over the whole ``split`` (``TradingVectorEnv.evaluation``)."""
        return cls(TradingVectorEnv.evaluation(panel, split, config), per_env_info)

    # -- the VecEnv API ------------------------------------------------------------------
    def reset(self) -> dict[str, np.ndarray]:
        seed = self._seeds[0]
        obs, info = self.env.reset(seed=seed)
        self._reset_seeds()
        self._reset_options()
        self.last_info = info
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions).reshape(self.num_envs)

    def step_wait(self):
        if self._actions is None:
            raise RuntimeError("step_wait() without step_async(actions)")
        obs, reward, terminated, truncated, info = self.env.step(self._actions)
        self._actions = None
        self.last_info = info
        dones = info["episode_start"] | terminated | truncated
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        if self.per_env_info:
            for i, (p, b, q) in enumerate(zip(info["position"].tolist(), info["bar"].tolist(),
                                              info["pair"].tolist(), strict=True)):
                infos[i].update(position=p, bar=b, pair=q)
        if dones.any():
            final = info.get("final_obs")
            has_final = info.get("_final_obs", np.zeros(self.num_envs, bool))
            for i in np.flatnonzero(dones).tolist():
                src = final if has_final[i] else obs  # a stretch start: its first obs
                infos[i]["terminal_observation"] = {k: v[i].copy() for k, v in src.items()}
                infos[i]["TimeLimit.truncated"] = not bool(terminated[i])
        return obs, np.asarray(reward, np.float64), dones, infos

    def close(self) -> None:
        self.env.close()

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """The attribute of the batched env, once per selected env (render_mode: None)."""
        value = None if attr_name == "render_mode" else getattr(self.env, attr_name)
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        if len(list(self._get_indices(indices))) != self.num_envs:
            raise ValueError("SB3VecEnv envs share one batched env: set an attribute for all "
                             "envs at once (indices=None)")
        setattr(self.env, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None,
                   **method_kwargs) -> list[Any]:
        out = getattr(self.env, method_name)(*method_args, **method_kwargs)
        return [out for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class, indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        return [None for _ in range(self.num_envs)]


__all__ = ["SB3VecEnv"]
