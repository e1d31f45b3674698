"""Population training: P recurrent PPO agents trained in one process as one batched
computation.

The members differ in ``seed`` and ``lam`` (and, with constant schedules, ``epochs``);
everything else (network shape, env, every other PPO hyperparameter) is one. Each member
keeps what a run alone has: its weights, its optimizer state, its env's random episode
starts, its action noise, its minibatch order and its dropout masks, each drawn from the
member's own generators in the order a run alone draws them. So member p ends with the
numbers of ``RecurrentPPO(env_p, config_p)`` trained alone, to float32 rounding
(tests/test_population.py: weights after N updates, positions, PnL).

What is shared is the work:

* one env pass: the env holds all P x N envs (member p's are rows p*N .. p*N + N - 1) and
  steps them in one call; ``env.reset(seed=[s_0, ..., s_{P-1}])`` seeds each member's
  block (:class:`tradelab.envs.trading.TradingVectorEnv` with ``members=P``, or
  :class:`strategies.population_env.ConcatVectorEnv` around any P vector envs);
* one network call per step and per minibatch for all members
  (:class:`strategies.stacked.StackedNet`: stacked weights, batched matmuls; an update
  step runs in groups of :data:`MEMBER_GROUP` members, whose tensors stay cache-sized);
* the tree's own PPO loss and contractive loss (:func:`strategies.contractive.cell_norms`
  on the gates and cell states the actor's replay ran through), run per member by
  ``torch.func.vmap``, summed per member by :func:`strategies.update.total_loss` (the
  one place J is formed);
* one optimizer step over the stacked weights (RAdam and Adam are elementwise, so member
  p's slice moves as its own optimizer would move it), after each member's gradient was
  clipped to its own global norm.

A member's checkpoint is the state of a run alone (:meth:`member_state` returns
:meth:`strategies.ppo.RecurrentPPO.state_dict`'s format), so a member can continue alone
and a run alone can join a population (:meth:`load_member_state`).

Shapes: the population axis comes first: rollout buffers (P, T, N, ...), minibatches
(P, T, B, ...), one step (P, N, ...).

See docs/population.md.
"""

from __future__ import annotations

import ctypes
import logging
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, fields

import numpy as np
import torch

from data_pipeline.errors import ConfigError
from strategies.config import PPOConfig
from strategies.contractive import cell_norms
from strategies.networks import LSTMState, NetConfig
from strategies.ppo import EpochMetrics, RecurrentPPO, single_spaces
from strategies.ppo_loss import ppo_loss
from strategies.regularizers.calibration import NOT_MEASURED, GradientNorms
from strategies.rollout import Rollout, compute_gae
from strategies.stacked import LSTM_KEYS, StackedNet
from strategies.update import Minibatch, NonFiniteLossError, Terms, check_finite, total_loss

log = logging.getLogger(__name__)

__all__ = ["PopulationPPO", "batch_key", "population_groups", "unavailable_reason"]

# PPOConfig fields that may differ between the members of one population (a regularizer
# other than the paper's trains on the members' own updates).
MEMBER_FIELDS = ("seed", "lam", "regularizer")
UPDATES = ("auto", "batched", "members")
ROLLOUTS = ("batched", "members")


def unavailable_reason(net_class: type | None = None) -> str | None:
    """Why population training would not compute what a run alone computes, or None.

    :class:`strategies.stacked.StackedNet` re-expresses
    :class:`strategies.networks.RecurrentNet`'s forward pass with stacked weights: it runs
    only while ``strategies/networks.py`` holds the code it was tested equal to (the
    digest :data:`strategies.accel.mirrors.VERIFIED` records for it) and for the stock
    network class. Elsewhere the callers train one run per process (``--no-population``).
    """
    from pathlib import Path

    import strategies
    from strategies.accel import mirrors
    from strategies.networks import RecurrentNet

    if net_class is not None and net_class is not RecurrentNet:
        return f"the network {net_class.__qualname__} is not strategies.networks.RecurrentNet"
    entry = "strategies/networks.py"
    root = Path(strategies.__file__).resolve().parent.parent
    try:
        now = mirrors.code_digest(root / entry)
    except (OSError, SyntaxError):
        now = None
    if mirrors.VERIFIED.get(entry) != now:
        return (f"{entry} is not the code strategies/stacked.py was tested equal to (edit "
                "strategies/stacked.py to match, then record it with python -m "
                "strategies.accel.mirrors)")
    return None


def retain_freed_memory() -> bool:
    """Have the C library's malloc keep freed memory for reuse instead of handing it back
    to the system (glibc's trim and mmap thresholds raised to 1 GiB); False where it is
    not glibc (nothing changes there).

    Why: an update step of a population allocates and frees a few hundred MB of tensors
    (its autograd graph). glibc returns a freed heap top above 64 MB to the system and
    maps blocks above 32 MB anew, so every step faulted its pages in again, which cost
    about a tenth of an epoch in system time (docs/population.md, "Speed of the batched
    update"). The peak memory is the same; the process keeps it between steps.
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return False
    mallopt = getattr(libc, "mallopt", None)
    if mallopt is None:
        return False
    m_trim_threshold, m_mmap_threshold = -1, -3  # glibc's malloc.h
    return bool(mallopt(m_trim_threshold, 1 << 30)) and bool(mallopt(m_mmap_threshold,
                                                                    1 << 30))


def batch_key(config: PPOConfig) -> tuple:
    """What members must share to train together: every PPO field but ``seed``, ``lam``
    and ``regularizer`` (and ``epochs`` where no schedule reads it)."""
    free = set(MEMBER_FIELDS)
    if config.lr_schedule == "constant" and config.clip_schedule == "constant":
        free.add("epochs")
    return tuple((f.name, getattr(config, f.name)) for f in fields(config)
                 if f.name not in free)


def population_groups(configs: Sequence[PPOConfig], max_size: int | None = None
                      ) -> list[list[int]]:
    """The indices of ``configs`` grouped into populations that can train together (same
    :func:`batch_key`), in order of first appearance, each of at most ``max_size``
    members (None: no limit), split as evenly as possible."""
    groups: dict[tuple, list[int]] = {}
    for i, cfg in enumerate(configs):
        groups.setdefault(batch_key(cfg), []).append(i)
    out = []
    for members in groups.values():
        parts = 1 if not max_size else math.ceil(len(members) / max_size)
        out.extend([list(chunk) for chunk in np.array_split(members, parts)])
    return [[int(i) for i in g] for g in out]


@dataclass
class PopulationRollout:
    """One rollout of P members' N envs over T steps (population axis first).

    Attributes:
        x: (P, T, N, F); pos: (P, T, N, Q) or None; starts: (P, T, N) bool.
        actions: (P, T, N) long; logp, values, rewards, advantages, returns: (P, T, N).
        actor_state, critic_state: (h, c) each (P, N, H), before step 0.
        raw_reward_sum: (P, N) unscaled reward sums; episode_returns: per member, the
            unscaled returns of its episodes completed in the rollout.
        z_abs_mean, entropy: (P,) per member.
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
    episode_returns: list[list[float]]
    z_abs_mean: np.ndarray
    entropy: np.ndarray


def member_rollout(ro: PopulationRollout, p: int) -> Rollout:
    """Member p's slice of a population rollout as the :class:`Rollout` of a run alone."""
    return Rollout(
        x=ro.x[p], pos=ro.pos[p] if ro.pos is not None else None, starts=ro.starts[p],
        actions=ro.actions[p], logp=ro.logp[p], values=ro.values[p], rewards=ro.rewards[p],
        advantages=ro.advantages[p], returns=ro.returns[p],
        actor_state=(ro.actor_state[0][p], ro.actor_state[1][p]),
        critic_state=(ro.critic_state[0][p], ro.critic_state[1][p]),
        raw_reward_sum=ro.raw_reward_sum[p], episode_returns=ro.episode_returns[p],
        z_abs_mean=float(ro.z_abs_mean[p]), entropy=float(ro.entropy[p]))


_ppo_loss_per_member = torch.func.vmap(ppo_loss, in_dims=(0, 0, 0, 0, 0, 0, None, None, None))
_cell_norms_per_member = torch.func.vmap(cell_norms)
CONTRACTIVE_CHUNK = 1 << 19  # elements per cell tensor in one call of cell_norms
MEMBER_GROUP = 16  # members whose update step runs as one batch (PopulationPPO.step)


def _members_of(mb: Minibatch, members: slice) -> Minibatch:
    """The fields of a population minibatch (population axis first) of ``members``."""
    if members == slice(None):
        return mb
    def state(s: LSTMState) -> LSTMState:
        return s[0][members], s[1][members]

    return Minibatch(x=mb.x[members], pos=mb.pos[members] if mb.pos is not None else None,
                     starts=mb.starts[members], actor_state=state(mb.actor_state),
                     critic_state=state(mb.critic_state), actions=mb.actions[members],
                     logp=mb.logp[members], advantages=mb.advantages[members],
                     returns=mb.returns[members], clip_eps=mb.clip_eps)


def member_minibatch(mb: Minibatch, p: int) -> Minibatch:
    """Member p's slice of a population minibatch (population axis first) as the
    minibatch of a run alone ((T, B, ...), states (B, H)), on the CPU."""
    def state(s: LSTMState) -> LSTMState:
        return s[0][p].cpu(), s[1][p].cpu()

    return Minibatch(x=mb.x[p].cpu(), pos=mb.pos[p].cpu() if mb.pos is not None else None,
                     starts=mb.starts[p].cpu(), actor_state=state(mb.actor_state),
                     critic_state=state(mb.critic_state), actions=mb.actions[p].cpu(),
                     logp=mb.logp[p].cpu(), advantages=mb.advantages[p].cpu(),
                     returns=mb.returns[p].cpu(), clip_eps=mb.clip_eps)


class _MemberNets:
    """The members' own networks behind :class:`StackedNet`'s step interface (rollout
    'members'): member p's rows through member p's network, the call its run alone's
    rollout makes."""

    def __init__(self, nets: Sequence):
        self.nets = list(nets)

    def eval(self) -> _MemberNets:
        for net in self.nets:
            net.eval()
        return self

    def forward_step(self, x: torch.Tensor, pos: torch.Tensor | None, state: LSTMState,
                     start: torch.Tensor | None = None
                     ) -> tuple[torch.Tensor, torch.Tensor, LSTMState]:
        """(P, N, ...) in, (P, N, ...) out, as :meth:`StackedNet.forward_step`."""
        outs = [net.forward_step(x[p], None if pos is None else pos[p],
                                 (state[0][p], state[1][p]),
                                 None if start is None else start[p])
                for p, net in enumerate(self.nets)]
        return (torch.stack([o[0] for o in outs]), torch.stack([o[1] for o in outs]),
                (torch.stack([o[2][0] for o in outs]), torch.stack([o[2][1] for o in outs])))


class PopulationPPO:
    """P recurrent PPO agents trained together (see the module docstring).

    Args:
        env: a vector env of P x N envs, member p's the rows p*N .. p*N + N - 1, whose
            ``reset(seed=...)`` takes a list of P seeds (one per member's block).
        configs: the members' PPO configs (P of them, one :func:`batch_key`).
        net: the network architecture (as :class:`strategies.ppo.RecurrentPPO`'s).
        device: where the networks and buffers live ('cpu' default; 'cuda' where torch
            sees a GPU). The env and the generators stay on the CPU, so the numbers drawn
            are the same on every device.
        update: how the PPO passes run. 'batched': all members at once on the stacked
            weights (:class:`strategies.stacked.StackedNet`, batched PyTorch). 'members':
            each member's own update, by the backend a run alone would pick
            (:mod:`strategies.backend`: the compiled kernels where they run), on its slice
            of the shared rollout. 'auto' (default): 'members' where that backend is the
            native one on the CPU (faster here: docs/population.md), or where a member's
            regularizer is not the paper's Eq. 4 in J, else 'batched'.
        rollout: how the rollout's network steps run. 'batched' (default): one call of
            the stacked networks for all members. 'members' (with update 'members'): each
            member's own networks step its envs, the calls its run alone makes, so that
            the member's numbers are the run alone's bit for bit, in a population of any
            size (the envs are still stepped together): where training amplifies float
            rounding (CartPole's 20 Adam passes per rollout: docs/cartpole.md,
            "Population training").
    """

    def __init__(self, env, configs: Sequence[PPOConfig], net: NetConfig | None = None, *,
                 device: str = "cpu", update: str = "auto", rollout: str = "batched"):
        configs = list(configs)
        if not configs:
            raise ConfigError("a population needs at least one member config")
        keys = {batch_key(c) for c in configs}
        if len(keys) > 1:
            raise ConfigError("population members may differ only in seed, lam and "
                              "regularizer: group them with "
                              "strategies.population.population_groups")
        self.configs, self.size = configs, len(configs)
        self.config = configs[0]
        self.device = torch.device(device)
        if self.device.type == "cuda" and not torch.cuda.is_available():
            raise ConfigError("--device cuda: torch sees no CUDA GPU here (use --device cpu)")
        n = self.config.n_envs
        if int(env.num_envs) != self.size * n:
            raise ConfigError(f"the population env has {env.num_envs} envs; {self.size} "
                              f"members x ppo.n_envs {n} = {self.size * n} expected")
        self.env = env
        obs_space, act_space = single_spaces(env)
        # Each member is built by RecurrentPPO itself (seeded initialisation, generators,
        # backend): an env-less shell whose networks, optimizer and generators are the
        # member's.
        self.members: list[RecurrentPPO] = []
        self._torch_rng: list[torch.Tensor] = []
        for cfg in configs:
            shell = RecurrentPPO(None, cfg, net, _spaces=(obs_space, act_space))
            self._torch_rng.append(torch.get_rng_state())  # as a run alone saves it
            self.members.append(shell)
        first = self.members[0]
        if update not in UPDATES:
            raise ConfigError(f"population update {update!r} unknown: use "
                              f"{', '.join(UPDATES)}")
        others = [c.regularizer.label for c in configs if not c.regularizer.is_paper]
        if others and update == "batched":
            raise ConfigError(f"the batched population update computes the paper's Eq. 4 "
                              f"only; the regularizer {others[0]} needs update 'members'")
        if update == "auto":
            update = ("members" if (first.backend.name == "native" or others)
                      and self.device.type == "cpu" else "batched")
        if update == "members" and self.device.type != "cpu":
            raise ConfigError("the members' own updates run on the CPU: use update "
                              "'batched' with --device cuda")
        self.update_path = update
        if rollout not in ROLLOUTS:
            raise ConfigError(f"population rollout {rollout!r} unknown: use "
                              f"{', '.join(ROLLOUTS)}")
        if rollout == "members" and update != "members":
            raise ConfigError("population rollout 'members' (each member's own networks) "
                              "needs update 'members'")
        self.rollout_path = rollout
        # the batched update allocates and frees its large autograd graph every step
        if update == "batched" and self.device.type == "cpu" and retain_freed_memory():
            log.debug("population: malloc keeps freed memory for reuse")
        self.adapter, self.n_actions, self.net_config = (first.adapter, first.n_actions,
                                                         first.net_config)
        self.actor = StackedNet([m.actor for m in self.members], self.device)
        self.critic = StackedNet([m.critic for m in self.members], self.device)
        self.actor.dropout_rngs = self.critic.dropout_rngs = [m.dropout_rng
                                                              for m in self.members]
        self.params = [*self.actor.parameters(), *self.critic.parameters()]
        opt = torch.optim.RAdam if self.config.optimizer == "radam" else torch.optim.Adam
        self.optimizer = opt(self.params, lr=self.config.lr)
        self.epoch = 0
        self.env_steps = 0
        self.obs: np.ndarray | dict | None = None
        self.start = torch.ones(self.size, n, dtype=torch.bool)
        self.actor_state = self.actor.initial_state(n)
        self.critic_state = self.critic.initial_state(n)
        self.episode_acc = np.zeros(self.size * n)

    # ------------------------------------------------------------------ training
    def env_seeds(self, epoch: int) -> list[int]:
        """Each member's env seed at ``epoch`` (:meth:`RecurrentPPO.env_seed`)."""
        return [m.env_seed(epoch) for m in self.members]

    def reset(self, epoch: int) -> None:
        """Reset every member's envs (seeded as a run alone at ``epoch``) and LSTM states."""
        n = self.config.n_envs
        self.obs, _ = self.env.reset(seed=self.env_seeds(epoch))
        self.start = torch.ones(self.size, n, dtype=torch.bool)
        self.actor_state = self.actor.initial_state(n)
        self.critic_state = self.critic.initial_state(n)
        self.episode_acc = np.zeros(self.size * n)

    def train_epoch(self) -> list[EpochMetrics]:
        """One rollout of every member's envs and the PPO passes; one row per member."""
        cfg = self.config
        if cfg.reset_each_epoch or self.obs is None:
            self.reset(self.epoch if cfg.reset_each_epoch else 0)
        t0 = time.perf_counter()
        if self.update_path == "members":  # the members' updates moved their own weights
            self.actor.copy_from([m.actor for m in self.members])
            self.critic.copy_from([m.critic for m in self.members])
        ro = self.collect()
        t1 = time.perf_counter()
        steps = cfg.rollout_len * cfg.n_envs
        lr, clip_eps = cfg.scheduled(self.env_steps + steps)
        stats = self.update(ro, lr, clip_eps)
        t2 = time.perf_counter()
        self.epoch += 1
        self.env_steps += steps
        rows = []
        for p in range(self.size):
            ep = ro.episode_returns[p]
            rows.append(EpochMetrics(
                epoch=self.epoch, env_steps=self.env_steps,
                rollout_reward=float(ro.raw_reward_sum[p].mean()),
                episode_return=float(np.mean(ep)) if ep else math.nan, episodes=len(ep),
                rollout_entropy=float(ro.entropy[p]), z_abs_mean=float(ro.z_abs_mean[p]),
                lr=lr, clip_eps=clip_eps, rollout_seconds=(t1 - t0) / self.size,
                update_seconds=(t2 - t1) / self.size, **stats[p]))
        return rows

    def learn(self, epochs: int, callback: Callable[[list[EpochMetrics]], bool | None]
              | None = None, progress_bar: bool = True) -> PopulationPPO:
        """Train ``epochs`` more epochs; ``callback(rows)`` after each (False stops)."""
        bar = None
        if progress_bar:
            from tqdm.auto import tqdm

            bar = tqdm(total=epochs, unit="epoch", desc=f"population of {self.size}")
        try:
            for _ in range(int(epochs)):
                rows = self.train_epoch()
                if bar is not None:
                    bar.update(1)
                if callback is not None and callback(rows) is False:
                    break
        finally:
            if bar is not None:
                bar.close()
        return self

    def _to(self, a) -> torch.Tensor:
        t = torch.as_tensor(np.asarray(a))
        return (t if t.dtype == torch.float32 else t.float()).to(self.device)

    def _split(self, obs) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(P x N, ...) observations -> features (P, N, F) and position (P, N, Q) or None."""
        k, n = self.size, self.config.n_envs
        if self.adapter.features_key is None:
            return self._to(obs).view(k, n, -1), None
        x = self._to(obs[self.adapter.features_key]).view(k, n, -1)
        key = self.adapter.position_key
        return x, (self._to(obs[key]).view(k, n, -1) if key is not None else None)

    @torch.no_grad()
    def collect(self) -> PopulationRollout:
        """One rollout of T steps of all members' envs (networks in eval mode), as
        :meth:`strategies.rollout.RolloutWorker.collect` runs it for one member: Gumbel-max
        action sampling from each member's generator, truncations bootstrapped from the
        final observation, GAE per member."""
        cfg, k, n, dev = self.config, self.size, self.config.n_envs, self.device
        t_len = cfg.rollout_len
        actor, critic = self._rollout_nets()
        actor.eval()
        critic.eval()
        a_state0, c_state0 = self.actor_state, self.critic_state
        a_state, c_state, start = a_state0, c_state0, self.start.to(dev)
        u = torch.stack([torch.rand(t_len, n, self.n_actions, generator=m.generator)
                         for m in self.members]).clamp_(1e-12, 1.0)   # (P, T, N, A)
        gumbel = (-torch.log(-torch.log(u))).to(dev)
        xs, poss, starts, actions, logits_all, values, zs = [], [], [], [], [], [], []
        rewards = np.empty((t_len, k * n), dtype=np.float32)
        cont = np.empty((t_len, k * n), dtype=np.float32)
        next_values = torch.zeros(t_len, k, n, device=dev)
        raw_sum = np.zeros(k * n)
        episode_returns: list[list[float]] = [[] for _ in range(k)]
        for t in range(t_len):
            x, pos = self._split(self.obs)
            logits, z, a_state = actor.forward_step(x, pos, a_state, start)
            value, _, c_state = critic.forward_step(x, pos, c_state, start)
            action = (logits + gumbel[:, t]).argmax(-1)                # (P, N)
            self.obs, reward, term, trunc, info = self.env.step(action.reshape(-1).cpu()
                                                                .numpy())
            reward = np.asarray(reward, dtype=np.float64)
            term = np.asarray(term, dtype=bool)
            trunc = np.asarray(trunc, dtype=bool) & ~term
            done = term | trunc
            if trunc.any():
                fx, fpos = self._split(self.adapter.final_obs(info, done))
                final_value, _, _ = critic.forward_step(fx, fpos, c_state)
                mask = torch.from_numpy(trunc).to(dev).view(k, n)
                next_values[t] = torch.where(mask, final_value[..., 0], 0.0)
            rewards[t] = reward * cfg.reward_scale
            cont[t] = ~done
            raw_sum += reward
            self.episode_acc += reward
            if done.any():  # each member's block of envs, in env order as a run alone
                for p, (acc, ended) in enumerate(zip(self.episode_acc.reshape(k, n),
                                                     done.reshape(k, n), strict=True)):
                    episode_returns[p].extend(acc[ended].tolist())
                self.episode_acc[done] = 0.0
            xs.append(x)
            poss.append(pos)
            starts.append(start)
            actions.append(action)
            logits_all.append(logits)
            values.append(value[..., 0])
            zs.append(z)
            env_start = info.get("episode_start")
            start_np = done | np.asarray(env_start, dtype=bool) if env_start is not None \
                else done
            start = torch.from_numpy(start_np).to(dev).view(k, n)
        x, pos = self._split(self.obs)
        last_value, _, _ = critic.forward_step(x, pos, c_state, start)
        self.actor_state, self.critic_state, self.start = a_state, c_state, start

        def time_major(items: list) -> torch.Tensor:     # per-step (P, N, ...) -> (T, P, N, ...)
            return torch.stack(items)

        def member_major(t: torch.Tensor) -> torch.Tensor:  # (T, P, ...) -> (P, T, ...)
            return t.transpose(0, 1).contiguous()

        values_t, actions_t = time_major(values), time_major(actions)
        log_probs = torch.log_softmax(time_major(logits_all), dim=-1)
        logp = log_probs.gather(-1, actions_t[..., None])[..., 0]
        entropy = -(log_probs.exp() * log_probs).sum(-1).mean(dim=(0, 2))
        rewards_t = torch.from_numpy(rewards).to(dev).view(t_len, k, n)
        cont_t = torch.from_numpy(cont).to(dev).view(t_len, k, n)
        following = torch.cat([values_t[1:], last_value[None, ..., 0]])
        next_values = next_values + following * cont_t
        adv = compute_gae(rewards_t, values_t, next_values, cont_t, cfg.gamma,
                          cfg.gae_lambda)
        return PopulationRollout(
            x=member_major(time_major(xs)),
            pos=member_major(time_major(poss)) if poss[0] is not None else None,
            starts=member_major(time_major(starts)), actions=member_major(actions_t),
            logp=member_major(logp), values=member_major(values_t),
            rewards=member_major(rewards_t), advantages=member_major(adv),
            returns=member_major(adv + values_t), actor_state=a_state0,
            critic_state=c_state0, raw_reward_sum=raw_sum.reshape(k, n),
            episode_returns=episode_returns,
            z_abs_mean=time_major(zs).abs().mean(dim=(0, 2, 3)).cpu().numpy(),
            entropy=entropy.cpu().numpy())

    def minibatch(self, ro: PopulationRollout, idx: torch.Tensor, clip_eps: float
                  ) -> Minibatch:
        """Member p's env columns ``idx[p]`` (``idx`` (P, B) long) of ``ro``, advantages
        normalised per member as :meth:`strategies.update.Minibatch.of` does; the fields
        have the population axis first ((P, T, B, ...), states (P, B, H))."""
        idx = idx.to(self.device)

        def columns(t: torch.Tensor) -> torch.Tensor:     # (P, T, N, ...) -> (P, T, B, ...)
            index = idx[:, None, :].expand(t.shape[0], t.shape[1], idx.shape[1])
            index = index.reshape(*index.shape, *([1] * (t.dim() - 3)))
            return torch.take_along_dim(t, index, dim=2)

        def rows(state: LSTMState) -> LSTMState:          # (P, N, H) -> (P, B, H)
            return tuple(torch.take_along_dim(s, idx[..., None], dim=1)  # type: ignore[return-value]  # a pair
                         for s in state)

        adv = columns(ro.advantages)
        if self.config.normalize_advantages:
            adv = ((adv - adv.mean(dim=(1, 2), keepdim=True))
                   / (adv.std(dim=(1, 2), keepdim=True) + 1e-8))
        return Minibatch(x=columns(ro.x), pos=columns(ro.pos) if ro.pos is not None else None,
                         starts=columns(ro.starts), actor_state=rows(ro.actor_state),
                         critic_state=rows(ro.critic_state), actions=columns(ro.actions),
                         logp=columns(ro.logp), advantages=adv, returns=columns(ro.returns),
                         clip_eps=clip_eps)

    def minibatch_terms(self, mb: Minibatch, members: slice = slice(None)) -> list[Terms]:
        """Each member's J and diagnostics on its minibatch, as
        :func:`strategies.update.minibatch_terms` forms them for a run alone: both
        networks replayed, the tree's ``ppo_loss`` and (for members with lam != 0) the
        mean of its contractive norms (``cell_norms`` on the cells of the actor's replay,
        which ``contractive_norms`` would recompute), per member by ``vmap``, summed by
        ``total_loss``. ``members``: of these members only (``mb`` is still the whole
        population's)."""
        cfg = self.config
        configs = self.configs[members]
        actor, critic = self.actor.part(members), self.critic.part(members)
        mb = _members_of(mb, members)
        penalised = [p for p, c in enumerate(configs) if c.lam != 0]
        z, cells = actor.lstm_replay(mb.x, mb.actor_state, mb.starts, penalised)
        logits = actor.head_out(z, mb.pos)
        values, _ = critic.forward_sequence(mb.x, mb.pos, mb.critic_state, mb.starts)
        loss, stats = _ppo_loss_per_member(logits, values[..., 0], mb.actions, mb.logp,
                                           mb.advantages, mb.returns, mb.clip_eps, cfg.c1,
                                           cfg.c2)
        contractive: dict[int, torch.Tensor] = {}
        if penalised:
            # the tree's contractive norms on the cells the replay ran through (the ones
            # contractive_norms recomputes), for the members with lam != 0 only
            w_ih = actor.params[LSTM_KEYS[0]]
            if len(penalised) < actor.size:
                w_ih = w_ih.index_select(0, torch.as_tensor(penalised, device=z.device))
            # in time chunks of ~2 MB per tensor: the ~50 elementwise ops of cell_norms
            # then run on tensors nearer the cache size (faster than on whole tensors);
            # the norms of each step are the same numbers either way
            chosen, _, b, hidden = cells["z"].shape
            steps = max(1, CONTRACTIVE_CHUNK // (chosen * b * hidden))
            parts = {k: v.split(steps, dim=1) for k, v in cells.items()}
            norms = torch.cat([_cell_norms_per_member(part, part["z"], w_ih)  # (P', T', B)
                               for part in (dict(zip(parts, chunk, strict=True))
                                            for chunk in zip(*parts.values(), strict=True))],
                              dim=1)
            contractive = dict(zip(penalised, norms.mean(dim=(1, 2)).unbind(), strict=True))
        return [total_loss(loss[p], stats[p], contractive.get(p), c.lam)
                for p, c in enumerate(configs)]

    def step(self, mb: Minibatch, epoch: int) -> tuple[list[Terms], torch.Tensor]:
        """One gradient step of every member: backward of the sum of the members' J (each
        member's gradient is its own J's), each member's gradient clipped to its global
        norm (the rule of ``clip_grad_norm_``), then one optimizer step. Nothing is applied
        when any member's loss or gradient norm is not finite."""
        self.optimizer.zero_grad(set_to_none=False)
        terms: list[Terms] = []
        # in groups of MEMBER_GROUP members: each group's per-step tensors stay small
        # enough for the cache (a group of 32 runs slower per member than two groups of
        # 16); each member's gradient is its own J's either way
        for start in range(0, self.size, MEMBER_GROUP):
            group = self.minibatch_terms(mb, slice(start, start + MEMBER_GROUP))
            torch.stack([t.loss for t in group]).sum().backward()
            terms.extend(group)
        grads = [p.grad for p in self.params if p.grad is not None]  # backward made each
        norms = torch.stack([g.reshape(self.size, -1).square().sum(1)
                             for g in grads]).sum(0).sqrt()                   # (P,)
        max_norm = self.config.max_grad_norm
        for p, t in enumerate(terms):
            try:
                check_finite(t, norms[p], epoch)
            except NonFiniteLossError as exc:
                raise NonFiniteLossError(f"population member {p} (seed "
                                         f"{self.configs[p].seed}, lam "
                                         f"{self.configs[p].lam:g}): {exc}") from exc
        if max_norm > 0:
            scale = (max_norm / (norms + 1e-6)).clamp(max=1.0)
            for g in grads:
                g.mul_(scale.view(-1, *([1] * (g.dim() - 1))))
        self.optimizer.step()
        return terms, norms

    def update(self, ro: PopulationRollout, lr: float, clip_eps: float) -> list[dict]:
        """The PPO passes over one rollout; each member's mean losses and diagnostics."""
        if self.update_path == "members":
            out = []
            for p, shell in enumerate(self.members):
                try:
                    out.append(shell.update(member_rollout(ro, p), lr, clip_eps))
                except NonFiniteLossError as exc:
                    raise NonFiniteLossError(f"population member {p} (seed "
                                             f"{self.configs[p].seed}, lam "
                                             f"{self.configs[p].lam:g}): {exc}") from exc
            return out
        cfg = self.config
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        self.actor.train()
        self.critic.train()
        n_mb = cfg.n_envs // cfg.minibatch_envs
        rows: list[torch.Tensor] = []
        calibrated: list[dict] = []
        for _ in range(cfg.ppo_passes):
            order = torch.stack([torch.from_numpy(m.np_rng.permutation(cfg.n_envs))
                                 if n_mb > 1 else torch.arange(cfg.n_envs)
                                 for m in self.members])              # (P, N)
            for idx in order.split(cfg.minibatch_envs, dim=1):
                mb = self.minibatch(ro, idx, clip_eps)
                if not calibrated:  # the first minibatch, before its step
                    calibrated = [self.member_gradient_norms(p, mb).as_dict()
                                  for p in range(self.size)]
                terms, norms = self.step(mb, self.epoch + 1)
                rows.append(torch.stack([
                    torch.cat([t.loss.detach()[None], t.stats, t.contractive[None],
                               t.contractive_ratio[None], norms[p].detach()[None]])
                    for p, t in enumerate(terms)]))
        means = torch.stack(rows).mean(0).cpu().tolist()             # (P, 9)
        names = ("loss", "policy_loss", "value_loss", "entropy", "approx_kl",
                 "clip_fraction", "contractive", "contractive_ratio", "grad_norm")
        out = []
        for p in range(self.size):
            row = dict(zip(names, means[p], strict=True))
            returns, values = ro.returns[p], ro.values[p]
            var = float(returns.var())
            row["explained_variance"] = (float(1 - (returns - values).var() / var)
                                         if var > 0 else math.nan)
            row.update(calibrated[p] if calibrated else NOT_MEASURED.as_dict())
            out.append(row)
        return out

    def member_gradient_norms(self, p: int, mb: Minibatch) -> GradientNorms:
        """Member p's gradient norms (:meth:`strategies.ppo.RecurrentPPO.gradient_norms`)
        on its share of the population minibatch ``mb`` at the stacked weights as they
        are, computed on the CPU by the member's own networks (loaded with those
        weights: in the batched update they hold nothing else)."""
        shell = self.members[p]
        shell.actor.load_state_dict(self.actor.member_state_dict(p))
        shell.critic.load_state_dict(self.critic.member_state_dict(p))
        return shell.gradient_norms(member_minibatch(mb, p))

    # ------------------------------------------------------------------ members
    def _member_optimizer_state(self, p: int) -> dict:
        """Member p's slice of the optimizer state, in ``torch.optim``'s per-parameter
        format for ``[*actor.parameters(), *critic.parameters()]`` (a run alone's)."""
        full = self.optimizer.state_dict()
        state = {}
        for i, entry in full["state"].items():
            state[i] = {k: (v[p].clone() if torch.is_tensor(v) and v.dim() > 0 else
                            v.clone() if torch.is_tensor(v) else v)
                        for k, v in entry.items()}
        state = {i: {k: v.cpu() if torch.is_tensor(v) else v for k, v in s.items()}
                 for i, s in state.items()}
        return {"state": state, "param_groups": full["param_groups"]}

    def member_state(self, p: int) -> dict:
        """Member p's training state in the format of
        :meth:`strategies.ppo.RecurrentPPO.state_dict` (a run alone continues from it),
        with the carried rollout state (``carry``) where the envs carry across rollouts."""
        state = self._member_weights_state(p)
        if not self.config.reset_each_epoch and self.obs is not None:
            state["carry"] = self.member_carry(p)
        return state

    def _member_weights_state(self, p: int) -> dict:
        """:meth:`member_state` without the carried rollout state."""
        shell = self.members[p]
        if self.update_path == "batched":
            shell.actor.load_state_dict(self.actor.member_state_dict(p))
            shell.critic.load_state_dict(self.critic.member_state_dict(p))
            shell.step.load_state_dict(self._member_optimizer_state(p))
        shell.epoch, shell.env_steps = self.epoch, self.env_steps
        state = shell.state_dict()
        # copies: the shell's networks are reused for the next member_state call
        state["actor"] = {k: v.clone() for k, v in state["actor"].items()}
        state["critic"] = {k: v.clone() for k, v in state["critic"].items()}
        state["torch_rng"] = self._torch_rng[p]
        state["backend"] = self.label
        return state

    @property
    def label(self) -> str:
        """The path that runs, one line (for logs and the run's records)."""
        if self.update_path == "members":
            return f"population: update {self.members[0].backend.label} per member"
        return f"population: update batched reference on {self.device.type}"

    def load_member_state(self, p: int, state: dict) -> None:
        """Continue member p from a training state (:meth:`member_state`, or a run alone's
        :meth:`strategies.ppo.RecurrentPPO.state_dict`). Every member must be at the same
        epoch: load them all before training."""
        shell = self.members[p]
        rng = torch.get_rng_state()
        shell.load_state_dict(state)      # weights, optimizer, generators, counters
        self._torch_rng[p] = state["torch_rng"]
        torch.set_rng_state(rng)
        if self.update_path == "batched":
            self.actor.load_member_state_dict(p, shell.actor.state_dict())
            self.critic.load_member_state_dict(p, shell.critic.state_dict())
            self._load_optimizer_slice(p, shell.step.state_dict())
        self.epoch, self.env_steps = shell.epoch, shell.env_steps
        if "carry" in state:
            self.load_member_carry(p, state["carry"])

    def _load_optimizer_slice(self, p: int, member: dict) -> None:
        """Write member p's per-parameter optimizer state into its slice of the stacked
        state (creating the stacked state, zeros, on the first member that has one)."""
        if not member["state"]:
            return
        for i, param in enumerate(self.params):
            entry = member["state"][i]
            stacked = self.optimizer.state[param]
            for key, value in entry.items():
                if torch.is_tensor(value) and value.dim() > 0:
                    if key not in stacked:
                        stacked[key] = torch.zeros_like(param.detach())
                    stacked[key][p].copy_(value)
                else:
                    stacked[key] = value.clone() if torch.is_tensor(value) else value

    def member_model(self, p: int) -> RecurrentPPO:
        """Member p as a run alone (an env-less :class:`RecurrentPPO` with its weights,
        optimizer state and generators' states) for ``predict``, ``save`` or evaluation."""
        rng = torch.get_rng_state()
        model = RecurrentPPO(None, self.configs[p], self.net_config,
                             _spaces=single_spaces(self.env))
        state = self._member_weights_state(p)
        state["backend"] = model.backend.label  # a copy to evaluate, not a resumption
        model.load_state_dict(state)
        torch.set_rng_state(rng)
        return model

    def _rollout_nets(self) -> tuple:
        """The networks the rollout steps (``rollout``): the stacked ones, or the
        members' own behind the stacked step interface."""
        if self.rollout_path == "batched":
            return self.actor, self.critic
        return (_MemberNets([m.actor for m in self.members]),
                _MemberNets([m.critic for m in self.members]))

    # ------------------------------------------------------------------ carried rollouts
    # With reset_each_epoch = false (the CartPole protocols, sb3's way) each member's envs,
    # LSTM states, episode-start flags and running episode returns carry from one rollout
    # to the next; a member's checkpoint holds its share as RecurrentPPO.state_dict()
    # writes a run alone's ``carry``, so either continues from the other's.
    def member_env(self, p: int):
        """Member p's own vector env (:class:`strategies.population_env.ConcatVectorEnv`'s
        ``envs[p]``), or None where the population env keeps no env per member."""
        envs = getattr(self.env, "envs", None)
        return envs[p] if envs is not None and len(envs) == self.size else None

    def _carrying_env(self, p: int):
        env = self.member_env(p)
        if env is None or not hasattr(env, "get_state") or not hasattr(env, "current_obs"):
            raise NotImplementedError(
                "checkpointing a population mid-run with reset_each_epoch = false needs a "
                "ConcatVectorEnv of envs with get_state()/set_state()/current_obs()")
        return env

    def member_carry(self, p: int) -> dict:
        """Member p's carried rollout state, the ``carry`` entry of
        :meth:`strategies.ppo.RecurrentPPO.state_dict`: LSTM states [h, c] each (N, H),
        ``start`` (N,) bool, its env's ``get_state()``, ``episode_acc`` (N,) float64
        (copies on the CPU)."""
        n = self.config.n_envs
        return {"actor_state": [s[p].detach().cpu().clone() for s in self.actor_state],
                "critic_state": [s[p].detach().cpu().clone() for s in self.critic_state],
                "start": self.start[p].cpu().clone(),
                "env": self._carrying_env(p).get_state(),
                "episode_acc": torch.from_numpy(self.episode_acc[p * n:(p + 1) * n].copy())}

    def load_member_carry(self, p: int, carry: dict) -> None:
        """Continue member p's rollouts from ``carry`` (:meth:`member_carry`'s format)."""
        env, n, dev = self._carrying_env(p), self.config.n_envs, self.device
        env.set_state(carry["env"])

        def put(stacked: torch.Tensor, row: torch.Tensor) -> torch.Tensor:
            out = stacked.clone()
            out[p] = row.to(out.device, out.dtype)
            return out

        self.actor_state = tuple(put(s, r) for s, r in zip(self.actor_state,  # type: ignore[assignment]  # a pair
                                                           carry["actor_state"], strict=True))
        self.critic_state = tuple(put(s, r) for s, r in zip(self.critic_state,  # type: ignore[assignment]  # a pair
                                                            carry["critic_state"], strict=True))
        self.start = put(self.start.to(dev), carry["start"])
        self.episode_acc[p * n:(p + 1) * n] = carry["episode_acc"].numpy()
        envs = [self._carrying_env(q) for q in range(self.size)]
        obs = [e.current_obs() for e in envs]
        self.obs = (np.concatenate(obs) if not isinstance(obs[0], dict) else
                    {k: np.concatenate([o[k] for o in obs]) for k in obs[0]})

    def record(self) -> dict:
        """What a run records of the population it trained in."""
        return {"size": self.size, "update": self.update_path,
                "rollout": self.rollout_path, "label": self.label,
                "device": str(self.device),
                "members": [asdict(c) for c in self.configs]}
