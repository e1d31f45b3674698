"""Rollouts of recurrent actor/critic on a batched env, and GAE.

The PPO core is env-agnostic: any vector env with gymnasium's SAME_STEP auto-reset works
(``reset(seed) -> obs, info``; ``step(actions) -> obs, reward, terminated, truncated,
info`` with ``info["final_obs"]`` at done steps). An :class:`ObsAdapter` turns its
observations into LSTM features and an optional position one-hot: a Dict observation
``{"features": (N, F), "position": (N, P)}`` (the trading env) or a Box (N, F) (CartPole).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from strategies.lstm_kernel import RUN_ATTR
from strategies.networks import LSTMState, RecurrentNet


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
    """Steps the env with the current actor/critic, carrying LSTM states (reset at episode
    starts), and keeps the env/LSTM state between rollouts unless told to reset."""

    def __init__(self, env, actor: RecurrentNet, critic: RecurrentNet, adapter: ObsAdapter):
        self.env, self.actor, self.critic, self.adapter = env, actor, critic, adapter
        self.n = int(env.num_envs)
        self.obs = None
        self.start = torch.ones(self.n, dtype=torch.bool)
        self.actor_state = actor.initial_state(self.n)
        self.critic_state = critic.initial_state(self.n)
        self.episode_acc = np.zeros(self.n)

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

        Per step only the actor's LSTM step, one add + argmax for the action and the env
        step run; the sampling noise is drawn for the whole rollout up front, the per-step
        outputs go into preallocated buffers (numpy views for what the env returns) and
        log-probabilities, entropy and |z| are computed once over the whole rollout. The
        critic does not act, so its values are computed after the loop, in one sequence
        pass over all T + 1 observations (:func:`critic_pass`; the same numbers as
        stepping it, up to float rounding of the head's matmul).
        ``no_grad`` rather than ``inference_mode`` so that the update may feed the
        buffers to autograd without copying them.
        """
        if self.obs is None:
            raise RuntimeError("call reset() before collect()")
        self.actor.eval()
        self.critic.eval()
        n, n_act = self.n, self.actor.out_dim
        x0, pos0 = self.adapter(self.obs)
        x = torch.empty(t_len, n, x0.shape[-1])
        pos = torch.empty(t_len, n, pos0.shape[-1]) if pos0 is not None else None
        starts = torch.empty(t_len, n, dtype=torch.bool)
        actions = torch.empty(t_len, n, dtype=torch.long)
        logits = torch.empty(t_len, n, n_act)
        z_all = torch.empty(t_len, n, self.actor.hidden_size)
        starts_np, actions_np = starts.numpy(), actions.numpy()
        rewards_np = np.empty((t_len, n), dtype=np.float32)
        cont_np = np.empty((t_len, n), dtype=np.float32)  # 1 where the episode continues
        next_values = torch.zeros(t_len, n)  # V(final obs) at truncations, else 0 here
        # Gumbel-max sampling: argmax(logits + g) with g = -log(-log(u)) draws from
        # softmax(logits); the noise of all steps from our generator in one call.
        u = torch.rand(t_len, n, n_act, generator=generator).clamp_(1e-12, 1.0)
        gumbel = u.log_().neg_().log_().neg_()
        a_state0, c_state0 = self.actor_state, self.critic_state
        a_state = a_state0
        truncations: list[tuple[int, np.ndarray, torch.Tensor, torch.Tensor | None]] = []
        start = self.start.numpy()
        raw_sum = np.zeros(n)
        episode_returns: list[float] = []
        # numpy views of the buffers: a numpy row store is ~1 us, a torch one ~3.
        x_np, logits_np, z_np = x.numpy(), logits.numpy(), z_all.numpy()
        gumbel_np = gumbel.numpy()
        pos_np = pos.numpy() if pos is not None else None
        for t in range(t_len):
            xt, pt = self.adapter(self.obs)
            x_np[t] = xt.numpy()
            if pos_np is not None:
                pos_np[t] = pt.numpy()
            starts_np[t] = start
            start_t = torch.from_numpy(start)
            lg, z, a_state = self.actor.forward_step(xt, pt, a_state, start_t)
            lg_np = lg.numpy()
            logits_np[t] = lg_np
            act = (lg_np + gumbel_np[t]).argmax(1)
            z_np[t] = z.numpy()
            actions_np[t] = act
            self.obs, reward, term, trunc, info = self.env.step(act)
            reward = np.asarray(reward, dtype=np.float64)
            term = np.asarray(term, dtype=bool)
            trunc = np.asarray(trunc, dtype=bool) & ~term
            done = term | trunc
            rewards_np[t] = reward * reward_scale
            raw_sum += reward
            self.episode_acc += reward
            np.logical_not(done, out=cont_np[t], casting="unsafe")
            if trunc.any():  # time-limit end: bootstrapped from the final obs (below)
                fx, fp = self.adapter(self.adapter.final_obs(info, done))
                truncations.append((t, trunc, fx, fp))
            if done.any():
                episode_returns.extend(self.episode_acc[done].tolist())
                self.episode_acc[done] = 0.0
            # The env may mark more starts than resets (the trading env's fresh stretch of
            # available bars); an LSTM state is reset at either.
            env_start = info.get("episode_start")
            start = done | np.asarray(env_start, dtype=bool) if env_start is not None else done
        # The critic over the T observations and the one after the last step (its value
        # bootstraps the rollout); its carried state is the one after step T - 1.
        xt, pt = self.adapter(self.obs)
        start_t = torch.from_numpy(start)
        all_values, hs, cs = critic_pass(
            self.critic, torch.cat([x, xt[None]]),
            torch.cat([pos, pt[None]]) if pos is not None else None,
            torch.cat([starts, start_t[None]]), c_state0)
        values = all_values[:t_len]
        for t, trunc, fx, fp in truncations:
            # The final observation's value, with the critic state before the reset.
            fv, _, _ = self.critic.forward_step(fx, fp, (hs[t], cs[t]))
            next_values[t] = torch.where(torch.from_numpy(trunc), fv[:, 0], 0.0)
        c_state = (hs[t_len - 1].clone(), cs[t_len - 1].clone())
        self.actor_state, self.critic_state, self.start = a_state, c_state, start_t
        log_probs = torch.log_softmax(logits, dim=-1)
        logp = log_probs.gather(-1, actions[..., None])[..., 0]
        entropy = float(-(log_probs.exp() * log_probs).sum(-1).mean())
        rewards, cont = torch.from_numpy(rewards_np), torch.from_numpy(cont_np)
        # next_values: V(s_{t+1}) where the episode continues, set above for truncations.
        following = all_values[1:]
        next_values = next_values + following * cont
        advantages = compute_gae(rewards, values, next_values, cont, gamma, gae_lambda)
        return Rollout(
            x=x, pos=pos, starts=starts, actions=actions, logp=logp, values=values,
            rewards=rewards, advantages=advantages, returns=advantages + values,
            actor_state=a_state0, critic_state=c_state0, raw_reward_sum=raw_sum,
            episode_returns=episode_returns, z_abs_mean=float(z_all.abs().mean()),
            entropy=entropy,
        )


def critic_pass(critic: RecurrentNet, x: torch.Tensor, pos: torch.Tensor | None,
                starts: torch.Tensor, state: LSTMState
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The critic (no grad, its current mode) over whole sequences from ``state``.

    Args: x (T, N, F), pos (T, N, P) or None, starts (T, N) bool (state zeroed before step
    t), state (h, c) each (N, H) before step 0.
    Returns: values (T, N) and the LSTM states after each step, h and c (T, N, H).

    One fused sequence pass (:func:`strategies.lstm_kernel.lstm_run` keeps the cell
    states) when the C LSTM is available: ~10x cheaper than T one-step calls; else the
    one-step loop.
    """
    out, z = critic.forward_sequence(x, pos, state, starts)
    run = getattr(z, RUN_ATTR, None)
    if run is not None:
        return out[..., 0], z, run.c
    values, hs, cs = [], [], []
    for t in range(x.shape[0]):
        v, _, state = critic.forward_step(x[t], pos[t] if pos is not None else None, state,
                                          starts[t])
        values.append(v[:, 0])
        hs.append(state[0])
        cs.append(state[1])
    return torch.stack(values), torch.stack(hs), torch.stack(cs)


def compute_gae(rewards: torch.Tensor, values: torch.Tensor, next_values: torch.Tensor,
                cont: torch.Tensor, gamma: float, gae_lambda: float) -> torch.Tensor:
    """Generalised advantage estimates (T, N).

    ``next_values[t]`` is the value of the state after step t (already 0 at a termination
    and V(final obs) at a truncation); ``cont[t]`` is 0 where an episode ended at step t, so
    advantages never flow across episodes.
    """
    deltas = (rewards + gamma * next_values - values).numpy()
    decay = (gamma * gae_lambda * cont).numpy()
    adv = np.empty_like(deltas)
    acc = np.zeros_like(deltas[0])
    for t in range(deltas.shape[0] - 1, -1, -1):  # numpy: ~1 us per row op, torch ~5
        acc = deltas[t] + decay[t] * acc
        adv[t] = acc
    return torch.from_numpy(adv)
