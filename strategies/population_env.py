"""One vector env made of P vector envs, for population training of any env.

:class:`strategies.population.PopulationPPO` steps all members' envs as one vector env of
P x N envs whose ``reset(seed=[...])`` seeds each member's block. The trading env does
that natively (:class:`tradelab.envs.trading.TradingVectorEnv` with ``members=P``: one
numpy pass for all). :class:`ConcatVectorEnv` does it for any P gymnasium vector envs with
SAME_STEP auto-reset (CartPole, a user's env): member p's env is ``envs[p]``, reset with
member p's seed and stepped with member p's actions, so it sees exactly what it would see
alone; the P results are concatenated along the env axis.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium.vector import VectorEnv


def _concat(parts: list) -> Any:
    """Concatenate per-member batches: arrays along axis 0, dicts key by key."""
    if isinstance(parts[0], dict):
        return {k: _concat([p[k] for p in parts]) for k in parts[0]}
    return np.concatenate([np.asarray(p) for p in parts])


class ConcatVectorEnv(VectorEnv):
    """P vector envs as one of ``sum(num_envs)`` envs (see the module docstring).

    Args:
        envs: the members' vector envs, same single observation and action spaces,
            SAME_STEP auto-reset (``info["final_obs"]`` at done steps).
    """

    def __init__(self, envs: Sequence[VectorEnv]):
        if not envs:
            raise ValueError("ConcatVectorEnv needs at least one env")
        self.envs = list(envs)
        first = self.envs[0]
        for env in self.envs[1:]:
            if (env.single_observation_space != first.single_observation_space
                    or env.single_action_space != first.single_action_space):
                raise ValueError("the members' envs must have the same observation and "
                                 "action spaces")
        self.sizes = [int(env.num_envs) for env in self.envs]
        self.num_envs = sum(self.sizes)
        self.members = len(self.envs)
        self.single_observation_space = first.single_observation_space
        self.single_action_space = first.single_action_space
        self.metadata = dict(getattr(first, "metadata", {}))
        self._obs: list = []

    def reset(self, *, seed: int | Sequence[int] | None = None, options: dict | None = None):
        """Reset every member's env; ``seed``: a list of one seed per member (one int is
        given to every member)."""
        seeds: list[int | None]
        if seed is None or isinstance(seed, (int, np.integer)):
            seeds = [None if seed is None else int(seed)] * self.members
        else:
            seeds = [int(s) for s in seed]
        if len(seeds) != self.members:
            raise ValueError(f"reset(seed=...) got {len(seeds)} seeds for {self.members} "
                             "members")
        results = [env.reset(seed=s, options=options) for env, s in zip(self.envs, seeds,
                                                                         strict=True)]
        self._obs = [obs for obs, _ in results]
        return _concat(self._obs), self._merge_info([info for _, info in results])

    def step(self, actions):
        actions = np.asarray(actions)
        bounds = np.cumsum([0, *self.sizes])
        results = [env.step(actions[a:b]) for env, a, b in zip(self.envs, bounds[:-1],
                                                               bounds[1:], strict=True)]
        self._obs = [r[0] for r in results]
        obs = _concat(self._obs)
        reward, term, trunc = (_concat([r[i] for r in results]) for i in (1, 2, 3))
        return obs, reward, term, trunc, self._merge_info([r[4] for r in results])

    def _merge_info(self, infos: list[dict]) -> dict:
        """The members' infos as one: per-env arrays concatenated; ``final_obs`` as a full
        batch (a member without one contributes its current observations, which no one
        reads: only rows of envs that ended are)."""
        out: dict = {}
        keys = {k for info in infos for k in info}
        if "final_obs" in keys:
            parts = []
            for info, obs in zip(infos, self._obs, strict=True):
                final = info.get("final_obs")
                if isinstance(final, np.ndarray) and final.dtype == object:
                    done = info.get("_final_obs", np.zeros(len(final), bool))
                    final = _stack_objects(final, done, obs)
                parts.append(obs if final is None else final)
            out["final_obs"] = _concat(parts)
        for key in keys - {"final_obs"}:
            values = [info.get(key) for info in infos]
            if all(isinstance(v, np.ndarray) and v.shape[:1] == (n,)
                   for v, n in zip(values, self.sizes, strict=True)):
                out[key] = np.concatenate([np.asarray(v) for v in values])
            elif any(v is not None for v in values) and key.startswith("_"):
                out[key] = np.concatenate([np.asarray(v) if v is not None
                                           else np.zeros(n, bool)
                                           for v, n in zip(values, self.sizes, strict=True)])
        return out

    def close(self, **kwargs: Any) -> None:
        for env in self.envs:
            env.close(**kwargs)


def _stack_objects(final: np.ndarray, done: np.ndarray, obs) -> Any:
    """gymnasium's object array of final observations as a batch (rows of envs that did
    not end take the current observation)."""
    rows = []
    for j in range(len(final)):
        if done[j] and final[j] is not None:
            rows.append(final[j])
        else:
            rows.append({k: v[j] for k, v in obs.items()} if isinstance(obs, dict)
                        else obs[j])
    if isinstance(rows[0], dict):
        return {k: np.stack([r[k] for r in rows]) for k in rows[0]}
    return np.stack(rows)
