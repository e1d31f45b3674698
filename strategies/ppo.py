"""Recurrent PPO with the contractive loss (paper Eq. 5), env-agnostic.

An epoch is one rollout of all envs (:class:`strategies.rollout.RolloutWorker`) followed by
``ppo_passes`` passes over it. Each pass shuffles the envs and splits them into minibatches
of ``minibatch_envs`` whole env sequences (T steps each); a minibatch is replayed through
the actor and critic LSTMs from the states stored at the start of the rollout, with the
state zeroed at episode starts, in ONE LSTM call per network (packed episode segments, see
:func:`strategies.networks.lstm_sequence`). No Python loop over time in the update.

Loss per minibatch (minimised):
    J = L_clip + c1 * L_vf - c2 * H + lam * L_contractive
with L_clip the clipped surrogate (Eq. 1), L_vf the mean squared error of the critic
against the GAE returns, H the mean policy entropy and L_contractive Eq. 4 on the actor
LSTM (:mod:`strategies.contractive`).

Dropout: the networks are in ``train()`` mode (dropout on) during the update and in
``eval()`` mode (off) during rollouts and evaluation, so the behaviour policy that produced
``logp_old`` is the deterministic-forward network.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass

import numpy as np
import torch

from strategies.contractive import contractive_loss
from strategies.networks import NetConfig, RecurrentNet, build_actor_critic, segment_plan
from strategies.ppo_config import PPOConfig
from strategies.rollout import ObsAdapter, Rollout, RolloutWorker

log = logging.getLogger(__name__)


class NonFiniteLossError(FloatingPointError):
    """A loss became NaN or inf; the update that produced it was not applied."""


def seed_everything(seed: int) -> None:
    """Seed torch's global RNG (weight initialisation). Sampling, shuffling, dropout masks
    and the envs have generators of their own, seeded from the same integer."""
    torch.manual_seed(seed)


@dataclass
class EpochMetrics:
    """What one epoch reports (all floats, CSV/TensorBoard friendly)."""

    epoch: int
    env_steps: int
    rollout_reward: float  # mean over envs of the unscaled reward sum of the rollout
    episode_return: float  # mean unscaled return of episodes completed in the rollout (nan)
    episodes: int
    loss: float
    policy_loss: float
    value_loss: float
    entropy: float  # policy entropy in the update (dropout on)
    rollout_entropy: float
    contractive: float  # L_contractive (Eq. 4), computed even when lam = 0
    contractive_ratio: float  # lam * L_contractive / |PPO loss|
    z_abs_mean: float  # mean |z| of the actor LSTM output over the rollout
    approx_kl: float
    clip_fraction: float
    explained_variance: float
    grad_norm: float
    rollout_seconds: float
    update_seconds: float

    def as_dict(self) -> dict:
        return dict(self.__dict__)


class RecurrentPPO:
    """PPO trainer for a SAME_STEP auto-resetting vector env.

    Args:
        env: the batched env (``num_envs`` must equal ``config.n_envs``).
        config: PPO hyperparameters; net: network architecture; n_actions: action count.
        adapter: observation adapter (Dict trading obs or Box obs).
    """

    def __init__(self, env, config: PPOConfig, net: NetConfig, n_actions: int,
                 adapter: ObsAdapter):
        if int(env.num_envs) != config.n_envs:
            raise ValueError(f"env has {env.num_envs} envs but ppo.n_envs = {config.n_envs}")
        self.config, self.net_config, self.n_actions = config, net, n_actions
        seed_everything(config.seed)
        if config.lam > 0:
            from strategies.contractive import use_compiled_kernels

            use_compiled_kernels(config.compile_contractive)  # process-wide switch
        self.actor, self.critic = build_actor_critic(net, n_actions)
        params = list(self.actor.parameters()) + list(self.critic.parameters())
        opt_class = torch.optim.RAdam if config.optimizer == "radam" else torch.optim.Adam
        self.optimizer = opt_class(params, lr=config.lr)
        self.generator = torch.Generator().manual_seed(config.seed)  # action sampling
        self.np_rng = np.random.default_rng([config.seed, 7])  # minibatch shuffling
        self.dropout_rng = np.random.default_rng([config.seed, 11])  # dropout masks
        self.actor.set_dropout_rng(self.dropout_rng)
        self.critic.set_dropout_rng(self.dropout_rng)
        self.worker = RolloutWorker(env, self.actor, self.critic, adapter)
        self.adapter = adapter
        self.epoch = 0  # epochs completed
        self.env_steps = 0

    # ----------------------------------------------------------------- training loop
    def env_seed(self, epoch: int) -> int:
        """Seed of the env reset at ``epoch`` (reset_each_epoch) or at the start."""
        return int(np.random.SeedSequence([self.config.seed, epoch]).generate_state(1)[0])

    def train_epoch(self) -> EpochMetrics:
        """One rollout of all envs and the PPO passes over it."""
        import time

        cfg = self.config
        if cfg.reset_each_epoch or self.worker.obs is None:
            self.worker.reset(self.env_seed(self.epoch if cfg.reset_each_epoch else 0))
        t0 = time.perf_counter()
        rollout = self.worker.collect(cfg.rollout_len, self.generator, cfg.reward_scale,
                                      cfg.gamma, cfg.gae_lambda)
        t1 = time.perf_counter()
        stats = self.update(rollout)
        t2 = time.perf_counter()
        self.epoch += 1
        self.env_steps += cfg.rollout_len * cfg.n_envs
        ep = rollout.episode_returns
        return EpochMetrics(
            epoch=self.epoch, env_steps=self.env_steps,
            rollout_reward=float(rollout.raw_reward_sum.mean()),
            episode_return=float(np.mean(ep)) if ep else math.nan, episodes=len(ep),
            rollout_entropy=rollout.entropy, z_abs_mean=rollout.z_abs_mean,
            rollout_seconds=t1 - t0, update_seconds=t2 - t1, **stats,
        )

    def update(self, ro: Rollout) -> dict:
        """The PPO passes over one rollout; returns mean losses and diagnostics."""
        cfg = self.config
        self.actor.train()
        self.critic.train()
        params = [p for g in self.optimizer.param_groups for p in g["params"]]
        n_mb = cfg.n_envs // cfg.minibatch_envs
        sums: dict[str, float] = {}
        count = 0
        for _ in range(cfg.ppo_passes):
            perm = torch.from_numpy(self.np_rng.permutation(cfg.n_envs))
            for k in range(n_mb):
                idx = perm[k * cfg.minibatch_envs:(k + 1) * cfg.minibatch_envs]
                terms = self._minibatch_loss(ro, idx)
                loss = terms["loss"]
                if not torch.isfinite(loss):
                    bad = {k2: float(v.detach()) for k2, v in terms.items() if torch.is_tensor(v)}
                    raise NonFiniteLossError(
                        f"non-finite loss at epoch {self.epoch + 1}: {bad}; the update was "
                        "not applied (try a lower learning rate or check the input data)")
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                if cfg.max_grad_norm > 0:
                    gn = torch.nn.utils.clip_grad_norm_(params, cfg.max_grad_norm)
                else:
                    gn = torch.sqrt(sum((p.grad.square().sum() for p in params
                                         if p.grad is not None), torch.zeros(())))
                if not torch.isfinite(gn):
                    raise NonFiniteLossError(
                        f"non-finite gradient norm at epoch {self.epoch + 1}; the update "
                        "was not applied (try a lower learning rate)")
                self.optimizer.step()
                terms["grad_norm"] = gn
                for key, val in terms.items():
                    sums[key] = sums.get(key, 0.0) + float(val.detach())
                count += 1
        out = {k: v / count for k, v in sums.items()}
        var = float(ro.returns.var())
        out["explained_variance"] = (float(1 - (ro.returns - ro.values).var() / var)
                                     if var > 0 else math.nan)
        return {
            "loss": out["loss"], "policy_loss": out["policy_loss"],
            "value_loss": out["value_loss"], "entropy": out["entropy"],
            "contractive": out["contractive"], "contractive_ratio": out["contractive_ratio"],
            "approx_kl": out["approx_kl"], "clip_fraction": out["clip_fraction"],
            "explained_variance": out["explained_variance"], "grad_norm": out["grad_norm"],
        }

    def _minibatch_loss(self, ro: Rollout, idx: torch.Tensor) -> dict[str, torch.Tensor]:
        cfg = self.config
        x = ro.x[:, idx]
        pos = ro.pos[:, idx] if ro.pos is not None else None
        starts = ro.starts[:, idx]
        seg = segment_plan(starts)  # shared by actor and critic
        a_state = (ro.actor_state[0][idx], ro.actor_state[1][idx])
        c_state = (ro.critic_state[0][idx], ro.critic_state[1][idx])
        logits, z = self.actor.forward_sequence(x, pos, a_state, starts, seg)
        values, _ = self.critic.forward_sequence(x, pos, c_state, starts, seg)
        values = values[..., 0]
        log_probs = torch.log_softmax(logits, dim=-1)
        logp = log_probs.gather(-1, ro.actions[:, idx, None])[..., 0]
        entropy = -(log_probs.exp() * log_probs).sum(-1).mean()
        adv = ro.advantages[:, idx]
        if cfg.normalize_advantages:
            adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        log_ratio = logp - ro.logp[:, idx]
        ratio = log_ratio.exp()
        surrogate = torch.minimum(ratio * adv,
                                  ratio.clamp(1 - cfg.clip_eps, 1 + cfg.clip_eps) * adv)
        policy_loss = -surrogate.mean()
        value_loss = (values - ro.returns[:, idx]).square().mean()
        ppo_loss = policy_loss + cfg.c1 * value_loss - cfg.c2 * entropy
        if cfg.lam > 0:
            contractive = contractive_loss(self.actor.lstm, x, z, a_state, starts)
            loss = ppo_loss + cfg.lam * contractive
        else:  # baseline PPO: the penalty is not computed (no cost)
            contractive = torch.tensor(math.nan)
            loss = ppo_loss
        with torch.no_grad():
            approx_kl = ((ratio - 1) - log_ratio).mean()
            clip_fraction = ((ratio - 1).abs() > cfg.clip_eps).float().mean()
            ratio_c = (cfg.lam * contractive / ppo_loss.abs().clamp_min(1e-12)
                       if cfg.lam > 0 else torch.tensor(0.0))
        return {"loss": loss, "policy_loss": policy_loss.detach(),
                "value_loss": value_loss.detach(), "entropy": entropy.detach(),
                "contractive": contractive.detach(), "contractive_ratio": ratio_c,
                "approx_kl": approx_kl, "clip_fraction": clip_fraction}

    # ----------------------------------------------------------------- state
    def state_dict(self) -> dict:
        """Everything needed to continue bit-identically (tensors, ints, strings only).

        With ``reset_each_epoch`` the env state at the next epoch follows from the seed and
        the epoch number; otherwise the carried LSTM states and flags are saved and the env
        must offer ``get_state()``/``set_state()``."""
        state = {
            "epoch": self.epoch, "env_steps": self.env_steps,
            "actor": self.actor.state_dict(), "critic": self.critic.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "torch_rng": torch.get_rng_state(), "sample_rng": self.generator.get_state(),
            "numpy_rng": json.dumps(self.np_rng.bit_generator.state),
            "dropout_rng": json.dumps(self.dropout_rng.bit_generator.state),
        }
        if not self.config.reset_each_epoch and self.worker.obs is not None:
            env = self.worker.env
            if not hasattr(env, "get_state"):
                raise NotImplementedError(
                    "checkpointing mid-run with reset_each_epoch = false needs an env with "
                    "get_state()/set_state()")
            state["carry"] = {
                "actor_state": list(self.worker.actor_state),
                "critic_state": list(self.worker.critic_state),
                "start": self.worker.start, "env": env.get_state(),
                "episode_acc": torch.from_numpy(self.worker.episode_acc),
            }
        return state

    def load_state_dict(self, state: dict) -> None:
        self.epoch = int(state["epoch"])
        self.env_steps = int(state["env_steps"])
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.optimizer.load_state_dict(state["optimizer"])
        torch.set_rng_state(state["torch_rng"])
        self.generator.set_state(state["sample_rng"])
        self.np_rng.bit_generator.state = json.loads(state["numpy_rng"])
        if "dropout_rng" in state:
            self.dropout_rng.bit_generator.state = json.loads(state["dropout_rng"])
        if "carry" in state:
            carry = state["carry"]
            self.worker.env.set_state(carry["env"])
            self.worker.obs = self.worker.env.current_obs()
            self.worker.actor_state = tuple(carry["actor_state"])
            self.worker.critic_state = tuple(carry["critic_state"])
            self.worker.start = carry["start"]
            self.worker.episode_acc = carry["episode_acc"].numpy().copy()

    @property
    def networks(self) -> tuple[RecurrentNet, RecurrentNet]:
        return self.actor, self.critic
