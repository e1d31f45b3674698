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
from strategies.networks import (
    LSTMState,
    NetConfig,
    RecurrentNet,
    Segments,
    build_actor_critic,
    segment_plan,
)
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


_NAN = torch.tensor(math.nan)  # the contractive term of a lambda = 0 run (not computed)
_ZERO = torch.tensor(0.0)


@dataclass
class _Minibatch:
    """One minibatch of whole env sequences (time-major, B of the rollout's N columns)."""

    x: torch.Tensor  # (T, B, F)
    pos: torch.Tensor | None  # (T, B, P)
    starts: torch.Tensor  # (T, B) bool
    segments: Segments
    actor_state: LSTMState  # (B, H) each, before step 0
    critic_state: LSTMState
    actions: torch.Tensor  # (T, B) long
    logp: torch.Tensor  # (T, B) rollout log-probabilities
    advantages: torch.Tensor  # (T, B), normalised when configured
    returns: torch.Tensor  # (T, B)


def _clip_grad_norm(grad: torch.Tensor, max_norm: float) -> torch.Tensor:
    """L2 norm of the flat gradient ``grad`` (0-d tensor); scales it in place to at most
    ``max_norm`` when ``max_norm > 0``. Same rule as ``torch.nn.utils.clip_grad_norm_``
    (factor max_norm / (norm + 1e-6), capped at 1), three ops on one tensor."""
    norm = torch.linalg.vector_norm(grad)
    if max_norm > 0:
        grad.mul_((max_norm / (norm + 1e-6)).clamp_(max=1.0))
    return norm


class FlatGradients:
    """The gradients of ``params`` as views of one flat buffer ``grad``.

    Autograd accumulates into an existing ``.grad`` in place, so after ``zero()`` and
    ``backward()`` the flat buffer holds the whole gradient: zeroing, the norm and the
    clip are one op each instead of one per parameter (16 here). The parameters
    themselves stay ordinary, so the optimizer (which updates them in place, bumping
    their version counters, which cached weight layouts check) and checkpoints see
    nothing new.
    """

    def __init__(self, params: list[torch.nn.Parameter]):
        self.params = params
        self.grad = torch.zeros(sum(p.numel() for p in params), dtype=params[0].dtype)
        self._views = [g.view(p.shape) for p, g in
                       zip(params, self.grad.split([p.numel() for p in params]),
                           strict=True)]
        self.attach()

    def attach(self) -> None:
        """(Re)make every ``.grad`` a view of the buffer, e.g. after something set them to
        None (``zero_grad()``) or replaced them; cheap enough to call once per update."""
        for p, v in zip(self.params, self._views, strict=True):
            if p.grad is None or p.grad.data_ptr() != v.data_ptr():
                p.grad = v

    def zero(self) -> None:
        self.grad.zero_()


class _PPOLoss(torch.autograd.Function):
    """PPO loss L_clip + c1 L_vf - c2 H from logits and values, computed together with its
    gradient in one numpy pass over the (T, B) steps; the backward only scales the stored
    gradient. Why numpy: a minibatch is a few hundred steps, where each torch op costs a
    few microseconds of dispatch and each autograd node more; ~25 ops forward and ~25
    nodes backward took ~0.3 ms per gradient step, the numpy pass ~0.05 ms.

    Forward: logits (T, B, A), values (T, B) -> loss (0-d) and the diagnostics
    (policy_loss, value_loss, entropy, approx_kl, clip_fraction) as a (5,) tensor
    (non-differentiable).

    Gradient, with n = T * B, p = softmax(logits), r the ratio, A the advantage:
        dL/dlogp = -r A / n where r A <= clip(r) A, else 0 (the clip branch is flat there;
            at a tie, r inside the clip range, autograd's halves of min() sum to the same)
        dL/dlogits = dL/dlogp (onehot(a) - p) + c2 / n p (log p + H_row)
        dL/dvalues = 2 c1 (values - returns) / n
    """

    @staticmethod
    def forward(ctx, logits, values, actions, logp_old, adv, returns, clip_eps: float,
                c1: float, c2: float):
        n_act = logits.shape[-1]
        # (A, n) views: reductions over the few actions run along the outer axis, which
        # numpy does as elementwise passes (an inner-axis reduction of length 2 is ~10x
        # slower). ufunc.reduce instead of .sum()/.mean(): no Python wrapper.
        lg = logits.detach().numpy().reshape(-1, n_act).T
        adv_ = adv.numpy().reshape(-1)
        ret_, lp_old = returns.numpy().reshape(-1), logp_old.numpy().reshape(-1)
        n = adv_.size
        onehot = actions.numpy().reshape(-1) == np.arange(n_act)[:, None]  # (A, n)
        shifted = lg - np.maximum.reduce(lg, 0)
        e = np.exp(shifted)
        total = np.add.reduce(e, 0)
        log_probs = shifted - np.log(total)
        probs = e / total
        log_ratio = np.add.reduce(log_probs * onehot, 0) - lp_old
        ratio = np.exp(log_ratio)
        surr = ratio * adv_
        surr_clip = np.minimum(np.maximum(ratio, 1 - clip_eps), 1 + clip_eps) * adv_
        unclipped = surr <= surr_clip
        ent_rows = -np.add.reduce(probs * log_probs, 0)
        diff = values.detach().numpy().reshape(-1) - ret_
        rm1 = ratio - 1
        add = np.add.reduce
        stats = np.array([-add(np.minimum(surr, surr_clip)), add(diff * diff), add(ent_rows),
                          add(rm1 - log_ratio), np.count_nonzero(np.abs(rm1) > clip_eps)],
                         dtype=lg.dtype) / n
        loss = stats[0] + c1 * stats[1] - c2 * stats[2]
        g_logp = surr * unclipped * (-1 / n)
        g_logits = (onehot - probs) * g_logp
        if c2 != 0:
            g_logits += (log_probs + ent_rows) * probs * (c2 / n)
        ctx.grads = (torch.from_numpy(np.ascontiguousarray(g_logits.T).reshape(logits.shape)),
                     torch.from_numpy((diff * (2 * c1 / n)).reshape(values.shape)))
        stats_t = torch.from_numpy(stats)
        ctx.mark_non_differentiable(stats_t)
        return torch.from_numpy(np.asarray(loss)), stats_t

    @staticmethod
    def backward(ctx, grad_loss, _grad_stats):
        g_logits, g_values = ctx.grads
        return (g_logits * grad_loss, g_values * grad_loss, None, None, None, None, None,
                None, None)


def ppo_loss_terms(logits: torch.Tensor, values: torch.Tensor, actions: torch.Tensor,
                   logp_old: torch.Tensor, advantages: torch.Tensor, returns: torch.Tensor,
                   clip_eps: float, c1: float, c2: float
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """PPO loss (minimised) and its (5,) diagnostics (policy_loss, value_loss, entropy,
    approx_kl, clip_fraction); logits (T, B, A), the rest (T, B). See :class:`_PPOLoss`."""
    return _PPOLoss.apply(logits, values, actions, logp_old, advantages, returns, clip_eps,
                          c1, c2)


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
        self.flat = FlatGradients(params)
        # Multi-tensor optimizer steps: torch's CPU default is a Python loop over the 16+
        # parameters (~0.5 ms per step for these small networks); fused Adam is one kernel
        # over all of them (~0.1 ms), RAdam (no fused kernel) runs foreach.
        self._opt_kw = {"foreach": True} if config.optimizer == "radam" else {"fused": True}
        opt_class = torch.optim.RAdam if config.optimizer == "radam" else torch.optim.Adam
        self.optimizer = opt_class(params, lr=config.lr, **self._opt_kw)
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
        """The PPO passes over one rollout; returns mean losses and diagnostics.

        Per gradient step this does only tensor work: the loss's diagnostics are kept as
        0-d tensors and turned into floats once per update, and the finiteness checks are
        one ``bool`` of loss + gradient norm (the update is still not applied when either
        is NaN or inf)."""
        cfg = self.config
        self.actor.train()
        self.critic.train()
        n_mb = cfg.n_envs // cfg.minibatch_envs
        self.flat.attach()
        # One minibatch of all envs: the shuffle of the env order would only change the
        # float summation order of the batch means, so it is skipped and the minibatch
        # (inputs out of inference mode, normalised advantages, segment plan) is built once.
        self._whole = (ro, self._gather(ro, None)) if n_mb == 1 else None
        rows: list[tuple[torch.Tensor, ...]] = []
        for _ in range(cfg.ppo_passes):
            if n_mb == 1:
                batches: list = [None]
            else:
                perm = torch.from_numpy(self.np_rng.permutation(cfg.n_envs))
                m = cfg.minibatch_envs
                batches = [perm[k * m:(k + 1) * m] for k in range(n_mb)]
            for idx in batches:
                terms = self._minibatch_loss(ro, idx)
                loss = terms["loss"]
                self.flat.zero()
                loss.backward()
                gn = _clip_grad_norm(self.flat.grad, cfg.max_grad_norm)
                with torch.no_grad():
                    finite = bool(torch.isfinite(loss + gn))
                if not finite:
                    self._raise_non_finite(terms, gn)
                self.optimizer.step()
                rows.append((loss.detach(), terms["stats"], terms["contractive"],
                             terms["contractive_ratio"], gn))
        self._whole = None
        loss_m, stats_m, contr_m, ratio_m, gn_m = (
            torch.stack(col).mean(0).tolist() for col in zip(*rows, strict=True))
        policy_m, value_m, entropy_m, kl_m, clip_m = stats_m
        var = float(ro.returns.var())
        explained = float(1 - (ro.returns - ro.values).var() / var) if var > 0 else math.nan
        return {
            "loss": loss_m, "policy_loss": policy_m, "value_loss": value_m,
            "entropy": entropy_m, "contractive": contr_m, "contractive_ratio": ratio_m,
            "approx_kl": kl_m, "clip_fraction": clip_m, "explained_variance": explained,
            "grad_norm": gn_m,
        }

    def _raise_non_finite(self, terms: dict, gn: torch.Tensor) -> None:
        if not torch.isfinite(terms["loss"]):
            names = ("policy_loss", "value_loss", "entropy", "approx_kl", "clip_fraction")
            bad = {"loss": float(terms["loss"].detach()),
                   **dict(zip(names, terms["stats"].tolist(), strict=True)),
                   "contractive": float(terms["contractive"])}
            raise NonFiniteLossError(
                f"non-finite loss at epoch {self.epoch + 1}: {bad}; the update was "
                "not applied (try a lower learning rate or check the input data)")
        raise NonFiniteLossError(
            f"non-finite gradient norm ({float(gn)}) at epoch {self.epoch + 1}; the update "
            "was not applied (try a lower learning rate)")

    def _gather(self, ro: Rollout, idx: torch.Tensor | None) -> _Minibatch:
        """The minibatch of env columns ``idx`` (None: all envs, the rollout's own
        tensors, cloned out of inference mode so autograd may save them)."""
        def take(t: torch.Tensor) -> torch.Tensor:
            return t.clone() if idx is None else t[:, idx]

        def take_state(s: LSTMState) -> LSTMState:
            return (s[0].clone(), s[1].clone()) if idx is None else (s[0][idx], s[1][idx])

        adv = take(ro.advantages)
        if self.config.normalize_advantages:
            adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        starts = take(ro.starts)
        return _Minibatch(
            x=take(ro.x), pos=take(ro.pos) if ro.pos is not None else None, starts=starts,
            segments=segment_plan(starts), actor_state=take_state(ro.actor_state),
            critic_state=take_state(ro.critic_state), actions=take(ro.actions),
            logp=take(ro.logp), advantages=adv, returns=take(ro.returns))

    def _minibatch_loss(self, ro: Rollout, idx: torch.Tensor | None
                        ) -> dict[str, torch.Tensor]:
        """Loss of the minibatch of env columns ``idx`` (None: all envs) and its
        diagnostics: ``stats`` holds (policy_loss, value_loss, entropy, approx_kl,
        clip_fraction)."""
        cfg = self.config
        whole = self._whole
        mb = whole[1] if idx is None and whole is not None and whole[0] is ro \
            else self._gather(ro, idx)
        logits, z = self.actor.forward_sequence(mb.x, mb.pos, mb.actor_state, mb.starts,
                                                mb.segments)
        values, _ = self.critic.forward_sequence(mb.x, mb.pos, mb.critic_state, mb.starts,
                                                 mb.segments)
        ppo_loss, stats = ppo_loss_terms(logits, values[..., 0], mb.actions, mb.logp,
                                         mb.advantages, mb.returns, cfg.clip_eps, cfg.c1,
                                         cfg.c2)
        if cfg.lam > 0:
            contractive = contractive_loss(self.actor.lstm, mb.x, z, mb.actor_state,
                                           mb.starts)
            loss = ppo_loss + cfg.lam * contractive
            with torch.no_grad():
                ratio_c = cfg.lam * contractive / ppo_loss.abs().clamp_min(1e-12)
            contractive = contractive.detach()
        else:  # baseline PPO: the penalty is not computed (no cost)
            contractive, ratio_c, loss = _NAN, _ZERO, ppo_loss
        return {"loss": loss, "stats": stats, "contractive": contractive,
                "contractive_ratio": ratio_c}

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
        for group in self.optimizer.param_groups:  # this kernel, whichever build saved it
            group.update(self._opt_kw)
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
