"""Rollouts of a recurrent actor and critic on a vector env, and GAE.

The PPO core is env-agnostic: any gymnasium vector env with SAME_STEP auto-reset works
(``reset(seed) -> obs, info``; ``step(actions) -> obs, reward, terminated, truncated,
info`` with ``info["final_obs"]`` at done steps; :func:`strategies.envs.as_vector_env`
wraps single envs). An :class:`ObsAdapter` turns its observations into LSTM features and
an optional position one-hot: a Dict observation ``{"features": (N, F), "position": (N,
P)}`` (the trading env) or a Box (N, F) (CartPole).

See docs/ppo.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from gymnasium import spaces

from strategies.networks import LSTMState, RecurrentNet
from strategies.sizes import check_rollout


@dataclass(frozen=True)
class ObsAdapter:
    """Splits observations into (features, position) float32 tensors.

    Attributes:
        features_key: Dict key of the LSTM features; None for Box observations.
        position_key: Dict key of the position one-hot; None for none.
    """

    features_key: str | None = None
    position_key: str | None = None

    @classmethod
    def trading(cls) -> ObsAdapter:
        return cls("features", "position")

    @classmethod
    def box(cls) -> ObsAdapter:
        return cls(None, None)

    @classmethod
    def for_space(cls, space: spaces.Space) -> tuple[ObsAdapter, int, int]:
        """The adapter for a SINGLE env's observation space and the input sizes it yields
        (features F, position one-hot P, 0 for none): a 1-D Box, or a Dict with a 1-D Box
        ``features`` and optionally a 1-D Box ``position``."""
        if isinstance(space, spaces.Box) and len(space.shape) == 1:
            return cls.box(), int(space.shape[0]), 0
        if isinstance(space, spaces.Dict) and "features" in space.spaces:
            feats, pos = space["features"], space.spaces.get("position")
            if (isinstance(feats, spaces.Box) and len(feats.shape) == 1
                    and (pos is None or isinstance(pos, spaces.Box) and len(pos.shape) == 1)):
                return (cls("features", "position" if pos is not None else None),
                        int(feats.shape[0]), int(pos.shape[0]) if pos is not None else 0)
        raise ValueError(f"unsupported observation space {space}: recurrent PPO takes a 1-D "
                         "Box, or a Dict with a 1-D Box 'features' (and optionally a 1-D "
                         "Box 'position')")

    def __call__(self, obs) -> tuple[torch.Tensor, torch.Tensor | None]:
        if self.features_key is None:
            return _as_tensor(obs), None
        x = _as_tensor(obs[self.features_key])
        pos = _as_tensor(obs[self.position_key]) if self.position_key is not None else None
        return x, pos

    def final_obs(self, info: dict, done: np.ndarray):
        """The final observations of the episodes that ended, as a full batch (entries of
        envs that did not end are whatever the env put there)."""
        final = info["final_obs"]
        if isinstance(final, np.ndarray) and final.dtype == object:  # gymnasium Sync/Async
            idx = int(np.flatnonzero(done)[0])
            template = final[idx]
            if isinstance(template, dict):
                return {k: np.stack([final[j][k] if done[j] else template[k]
                                     for j in range(len(done))]) for k in template}
            return np.stack([final[j] if done[j] else template for j in range(len(done))])
        return final


def _as_tensor(a) -> torch.Tensor:
    t = torch.as_tensor(np.asarray(a))
    return t if t.dtype == torch.float32 else t.float()


@dataclass
class Rollout:
    """One rollout of N envs over T steps (time-major).

    Attributes:
        x: (T, N, F) LSTM features; pos: (T, N, P) or None.
        starts: (T, N) bool, obs t is an episode's first (LSTM states reset before it).
        actions: (T, N) long; logp: (T, N) log-probability under the rollout policy.
        values: (T, N) critic values; rewards: (T, N) scaled rewards.
        advantages, returns: (T, N) from :func:`compute_gae`.
        actor_state, critic_state: (h, c) each (N, H), before step 0.
        raw_reward_sum: (N,) unscaled reward sum over the rollout (the PnL for trading).
        episode_returns: unscaled returns of the episodes completed in the rollout.
        z_abs_mean: mean |z| of the actor LSTM's outputs; entropy: mean policy entropy.
    """

    x: torch.Tensor
    pos: torch.Tensor | None
    starts: torch.Tensor
    actions: torch.Tensor
    logp: torch.Tensor
    values: torch.Tensor
    rewards: torch.Tensor
    advantages: torch.Tensor
    returns: torch.Tensor
    actor_state: LSTMState
    critic_state: LSTMState
    raw_reward_sum: np.ndarray
    episode_returns: list[float]
    z_abs_mean: float
    entropy: float


class RolloutWorker:
    """Steps the env with the current actor and critic, carrying their LSTM states (reset
    at episode starts) and the env between rollouts unless told to reset."""

    def __init__(self, env, actor: RecurrentNet, critic: RecurrentNet, adapter: ObsAdapter):
        self.env, self.actor, self.critic, self.adapter = env, actor, critic, adapter
        self.n = int(env.num_envs)
        self.obs = None
        self.start = torch.ones(self.n, dtype=torch.bool)
        self.actor_state = actor.initial_state(self.n)
        self.critic_state = critic.initial_state(self.n)
        self.episode_acc = np.zeros(self.n)
        self._fits = 0  # the longest rollout already checked against the memory

    def reset(self, seed: int | None) -> None:
        """Reset every env (seeded) and the LSTM states."""
        self.obs, _ = self.env.reset(seed=seed)
        self.start = torch.ones(self.n, dtype=torch.bool)
        self.actor_state = self.actor.initial_state(self.n)
        self.critic_state = self.critic.initial_state(self.n)
        self.episode_acc = np.zeros(self.n)

    @torch.no_grad()
    def collect(self, t_len: int, generator: torch.Generator, reward_scale: float,
                gamma: float, gae_lambda: float) -> Rollout:
        """Run ``t_len`` steps of all envs in eval mode (dropout off) and compute GAE.

        Actions are sampled with the Gumbel-max trick, argmax(logits + g) with
        g = -log(-log(u)), which draws from softmax(logits); the noise of the whole rollout
        comes from ``generator`` in one call. A time-limit end (truncation) is bootstrapped
        with the critic's value of the final observation, from the critic's state before
        the reset. ``no_grad`` rather than ``inference_mode`` so that the update may feed
        the buffers to autograd.

        A ``t_len`` whose buffer would not fit in the available memory is refused first,
        naming it (:func:`strategies.sizes.check_rollout`; once per length, not per epoch).
        """
        if self.obs is None:
            raise RuntimeError("call reset() before collect()")
        if t_len > self._fits:
            check_rollout(self.n, t_len, self.actor.config.obs_dim or 1,
                          self.actor.config.lstm_hidden)
            self._fits = t_len
        self.actor.eval()
        self.critic.eval()
        n = self.n
        a_state0, c_state0 = self.actor_state, self.critic_state
        a_state, c_state, start = a_state0, c_state0, self.start
        u = torch.rand(t_len, n, self.actor.out_dim, generator=generator).clamp_(1e-12, 1.0)
        gumbel = -torch.log(-torch.log(u))
        xs, poss, starts, actions, logits_all, values, zs = [], [], [], [], [], [], []
        rewards = np.empty((t_len, n), dtype=np.float32)
        cont = np.empty((t_len, n), dtype=np.float32)       # 1 where the episode goes on
        next_values = torch.zeros(t_len, n)                 # V(final obs) at truncations
        raw_sum = np.zeros(n)
        episode_returns: list[float] = []
        for t in range(t_len):
            x, pos = self.adapter(self.obs)
            logits, z, a_state = self.actor.forward_step(x, pos, a_state, start)
            value, _, c_state = self.critic.forward_step(x, pos, c_state, start)
            action = (logits + gumbel[t]).argmax(-1)
            self.obs, reward, term, trunc, info = self.env.step(action.numpy())
            reward = np.asarray(reward, dtype=np.float64)
            term = np.asarray(term, dtype=bool)
            trunc = np.asarray(trunc, dtype=bool) & ~term
            done = term | trunc
            if trunc.any():  # time-limit end: bootstrap from the final observation
                fx, fpos = self.adapter(self.adapter.final_obs(info, done))
                final_value, _, _ = self.critic.forward_step(fx, fpos, c_state)
                next_values[t] = torch.where(torch.from_numpy(trunc), final_value[:, 0], 0.0)
            rewards[t] = reward * reward_scale
            cont[t] = ~done
            raw_sum += reward
            self.episode_acc += reward
            if done.any():
                episode_returns.extend(self.episode_acc[done].tolist())
                self.episode_acc[done] = 0.0
            xs.append(x)
            poss.append(pos)
            starts.append(start)
            actions.append(action)
            logits_all.append(logits)
            values.append(value[:, 0])
            zs.append(z)
            # The env may mark more starts than resets (the trading env's fresh stretch of
            # available bars); an LSTM state is reset at either.
            env_start = info.get("episode_start")
            start_np = done | np.asarray(env_start, dtype=bool) if env_start is not None \
                else done
            start = torch.from_numpy(start_np)
        # The value of the observation after the last step bootstraps the rollout; the
        # carried critic state stays the one after step T - 1 (the next rollout starts at
        # that observation).
        x, pos = self.adapter(self.obs)
        last_value, _, _ = self.critic.forward_step(x, pos, c_state, start)
        self.actor_state, self.critic_state, self.start = a_state, c_state, start
        values_t = torch.stack(values)
        actions_t = torch.stack(actions)
        log_probs = torch.log_softmax(torch.stack(logits_all), dim=-1)
        logp = log_probs.gather(-1, actions_t[..., None])[..., 0]
        entropy = float(-(log_probs.exp() * log_probs).sum(-1).mean())
        rewards_t, cont_t = torch.from_numpy(rewards), torch.from_numpy(cont)
        following = torch.cat([values_t[1:], last_value[None, :, 0]])  # V(s_{t+1})
        next_values = next_values + following * cont_t
        advantages = compute_gae(rewards_t, values_t, next_values, cont_t, gamma, gae_lambda)
        return Rollout(
            x=torch.stack(xs), pos=torch.stack(poss) if poss[0] is not None else None,
            starts=torch.stack(starts), actions=actions_t, logp=logp, values=values_t,
            rewards=rewards_t, advantages=advantages, returns=advantages + values_t,
            actor_state=a_state0, critic_state=c_state0, raw_reward_sum=raw_sum,
            episode_returns=episode_returns, z_abs_mean=float(torch.stack(zs).abs().mean()),
            entropy=entropy,
        )


def compute_gae(rewards: torch.Tensor, values: torch.Tensor, next_values: torch.Tensor,
                cont: torch.Tensor, gamma: float, gae_lambda: float) -> torch.Tensor:
    """Generalised advantage estimates (T, N).

    ``next_values[t]`` is the value of the state after step t (already 0 at a termination
    and V(final obs) at a truncation); ``cont[t]`` is 0 where an episode ended at step t, so
    advantages never flow across episodes. A backward loop over T rows (cheap: once per
    rollout, not per gradient step).
    """
    deltas = rewards + gamma * next_values - values
    decay = gamma * gae_lambda * cont
    adv = torch.empty_like(deltas)
    acc = torch.zeros_like(deltas[0])
    for t in range(deltas.shape[0] - 1, -1, -1):
        acc = deltas[t] + decay[t] * acc
        adv[t] = acc
    return adv
