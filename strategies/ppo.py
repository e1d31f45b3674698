"""Recurrent PPO with the contractive loss (paper Eq. 5), for any gymnasium env.

An epoch is one rollout of all N envs over T steps (:class:`strategies.rollout
.RolloutWorker`), then ``ppo_passes`` passes over it. Each pass shuffles the envs and
splits them into minibatches of ``minibatch_envs`` whole env sequences (T steps each); a
minibatch is replayed through the actor and critic LSTMs from the states stored at the
start of the rollout, with the state zeroed at episode starts, in ONE LSTM call per network
(:func:`strategies.networks.lstm_sequence`). No Python loop over time in the update.

Loss per minibatch (minimised):

    J = L_clip + c1 * L_vf - c2 * H + lam * L_contractive

with L_clip the clipped surrogate (Eq. 1), L_vf the mean squared error of the critic
against the GAE returns, H the mean policy entropy (:func:`strategies.ppo_loss.ppo_loss`)
and L_contractive Eq. 4 on the actor LSTM (:mod:`strategies.contractive`), summed in one
place for every backend (:func:`strategies.update.total_loss`). The gradient of J over both
networks is clipped to a global norm and applied by RAdam (the paper) or Adam; with
``[ppo.regularizer] optimizer = "sgd" | "adam"`` the penalty's gradient is applied apart,
by an optimizer of its own (:mod:`strategies.regularizers.split_step`).

Dropout: the networks are in ``train()`` mode (dropout on) during the update and in
``eval()`` mode (off) during rollouts and evaluation, so the behaviour policy that produced
``logp_old`` is the deterministic-forward network.

The user-facing surface follows sb3: ``RecurrentPPO(env, config)``, :meth:`learn`,
:meth:`predict`, :meth:`save`, :meth:`load`. ``config.backend`` picks the reference
(PyTorch) or the compiled implementation of the same algorithm (:mod:`strategies.backend`).

See docs/ppo.md.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import gymnasium
import numpy as np
import torch
from gymnasium.vector import VectorEnv

from data_pipeline.errors import ConfigError
from strategies import backend as backends
from strategies import regularizers
from strategies.config import PPOConfig
from strategies.envs import as_vector_env, n_actions
from strategies.networks import NetConfig, RecurrentNet, build_actor_critic
from strategies.regularizers import calibration
from strategies.regularizers.split_step import SplitStep
from strategies.rollout import ObsAdapter, Rollout, RolloutWorker
from strategies.sizes import check_ppo
from strategies.update import Minibatch, NonFiniteLossError, Terms, minibatch_terms

log = logging.getLogger(__name__)

if TYPE_CHECKING:
    from strategies.agent import RecurrentAgent

__all__ = ["EpochMetrics", "NonFiniteLossError", "RecurrentPPO"]


@dataclass
class EpochMetrics:
    """What one epoch reports (all floats, CSV/TensorBoard friendly).

    ``ppo_grad_norm``, ``penalty_grad_norm`` and ``grad_ratio`` calibrate the strength of
    the regularizer (:mod:`strategies.regularizers.calibration`): the L2 norms over the
    actor's parameters of d L_PPO / d theta and of lam * d L_reg / d theta (loss units per
    unit weight, before the clip) and their ratio, measured on the update's first
    minibatch at the weights before its first step, with dropout off, by the reference
    parts; nan where there is no penalty term (lam = 0, input noise, spectral
    normalisation). The measurement changes nothing the run trains.
    """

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
    contractive: float  # L_contractive (Eq. 4); nan when lam = 0 (not computed)
    contractive_ratio: float  # lam * L_contractive / |PPO loss|
    z_abs_mean: float  # mean |z| of the actor LSTM output over the rollout
    approx_kl: float
    clip_fraction: float
    explained_variance: float
    grad_norm: float
    ppo_grad_norm: float  # ||d L_PPO / d theta_actor||, the update's first minibatch
    penalty_grad_norm: float  # ||lam d L_reg / d theta_actor|| there (nan: no penalty)
    grad_ratio: float  # penalty_grad_norm / ppo_grad_norm (nan: no penalty)
    lr: float  # this update's learning rate and clip epsilon (the schedules)
    clip_eps: float
    rollout_seconds: float
    update_seconds: float

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def single_spaces(env) -> tuple:
    """One env's observation and action spaces of a vector env or a single env."""
    if isinstance(env, VectorEnv):
        return env.single_observation_space, env.single_action_space
    if not isinstance(env, gymnasium.Env):
        raise TypeError(f"expected a gymnasium Env or VectorEnv, got {type(env).__name__}")
    return env.observation_space, env.action_space


class RecurrentPPO:
    """Recurrent PPO (separate LSTM actor and critic) with the contractive loss.

    Args:
        env: a gymnasium vector env with SAME_STEP auto-reset and ``config.n_envs`` envs,
            or a single gymnasium env (``config.n_envs`` copies are made from its spec).
            Its observation space decides the input handling (a 1-D Box, or a Dict with
            ``features`` and optionally a ``position`` one-hot), its action space the
            number of actions (``Discrete``). None: a model for :meth:`predict` only.
        config: PPO hyperparameters (``config.backend`` picks the implementation).
        net: the network architecture; ``obs_dim`` and the position input are taken from
            the env (default: the paper's trading network, :meth:`NetConfig.trading`).
        net_class, ppo_loss, contractive_norms: your own network class (e.g. a subclass of
            :class:`RecurrentNet`), PPO loss or regularizer, with the signatures of the
            stock ones (None: the stock one). Anything but the stock parts runs on the
            reference backend (:mod:`strategies.backend`), as does a subclass that
            overrides :meth:`minibatch_terms`.

    Sizes whose memory estimate (:func:`strategies.sizes.train_parts`: the rollout
    buffer, both networks with gradients and optimiser state, a minibatch's activations,
    the envs' state) exceeds what this machine has available are refused before anything
    is allocated, in one :class:`~data_pipeline.errors.ConfigError` (a ``ValueError``)
    naming the field to lower (``PPOConfig.n_envs``, ``NetConfig.lstm_hidden``, ...).
    """

    def __init__(self, env, config: PPOConfig | None = None, net: NetConfig | None = None,
                 *, net_class: type[RecurrentNet] | None = None,
                 ppo_loss: Callable | None = None, contractive_norms: Callable | None = None,
                 _spaces: tuple | None = None):
        self.config = config = config or PPOConfig()
        obs_space, act_space = (_spaces if _spaces is not None else single_spaces(env))
        self.adapter, obs_dim, pos_dim = ObsAdapter.for_space(obs_space)
        self.n_actions = n_actions(act_space)
        self.net_config = (net or NetConfig.trading()).for_inputs(obs_dim, pos_dim)
        # Before the env copies, the networks and the optimiser: an estimate above the
        # available memory is one line naming the PPOConfig / NetConfig field.
        check_ppo(config, self.net_config, obs_dim, with_env=env is not None)
        self.env = as_vector_env(env, config.n_envs) if env is not None else None
        self.backend = backends.select(config.backend, backends.Parts(
            net_class, ppo_loss, contractive_norms, type(self).minibatch_terms,
            config.regularizer))
        self.regularizer = regularizers.build(config)
        torch.manual_seed(config.seed)  # weight initialisation
        self.actor, self.critic = build_actor_critic(self.net_config, self.n_actions,
                                                     self.backend.net_class)
        # the penalty on an optimizer of its own: the reference backend (is_paper is False)
        step_class = (SplitStep if config.regularizer.optimizer != "joint"
                      else self.backend.gradient_step)
        self.step = step_class(self.actor, self.critic, config, self.minibatch_terms)
        # Separate generators, all from the one seed: action sampling, minibatch
        # shuffling, dropout masks (the envs get theirs at reset).
        self.generator = torch.Generator().manual_seed(config.seed)
        self.np_rng = np.random.default_rng([config.seed, 7])
        self.dropout_rng = np.random.default_rng([config.seed, 11])
        self.actor.set_dropout_rng(self.dropout_rng)
        self.critic.set_dropout_rng(self.dropout_rng)
        self.worker = (RolloutWorker(self.env, self.actor, self.critic, self.adapter)
                       if self.env is not None else None)
        self.epoch = 0  # epochs completed
        self.env_steps = 0
        self._agent: RecurrentAgent | None = None
        log.debug("RecurrentPPO: backend %s, networks %s", self.backend.label,
                  self.net_config)

    # ------------------------------------------------------------------ training
    def env_seed(self, epoch: int) -> int:
        """Seed of the env reset at ``epoch`` (reset_each_epoch) or at the start."""
        return int(np.random.SeedSequence([self.config.seed, epoch]).generate_state(1)[0])

    def train_epoch(self) -> EpochMetrics:
        """One rollout of all envs and the PPO passes over it."""
        if self.worker is None:
            raise ConfigError("this model has no env: pass one to RecurrentPPO(env, ...) or "
                              "RecurrentPPO.load(path, env=...) to train it")
        cfg = self.config
        if cfg.reset_each_epoch or self.worker.obs is None:
            self.worker.reset(self.env_seed(self.epoch if cfg.reset_each_epoch else 0))
        t0 = time.perf_counter()
        rollout = self.worker.collect(cfg.rollout_len, self.generator, cfg.reward_scale,
                                      cfg.gamma, cfg.gae_lambda)
        t1 = time.perf_counter()
        steps = cfg.rollout_len * cfg.n_envs
        lr, clip_eps = cfg.scheduled(self.env_steps + steps)  # after this rollout, as sb3
        stats = self.update(rollout, lr, clip_eps)
        t2 = time.perf_counter()
        self.epoch += 1
        self.env_steps += steps
        ep = rollout.episode_returns
        return EpochMetrics(
            epoch=self.epoch, env_steps=self.env_steps,
            rollout_reward=float(rollout.raw_reward_sum.mean()),
            episode_return=float(np.mean(ep)) if ep else math.nan, episodes=len(ep),
            rollout_entropy=rollout.entropy, z_abs_mean=rollout.z_abs_mean, lr=lr,
            clip_eps=clip_eps, rollout_seconds=t1 - t0, update_seconds=t2 - t1, **stats,
        )

    def learn(self, total_timesteps: int, callback: Callable[[EpochMetrics], bool | None]
              | None = None, progress_bar: bool = True) -> RecurrentPPO:
        """Train for at least ``total_timesteps`` more env steps (whole epochs of
        ``n_envs * rollout_len`` steps each).

        ``callback(metrics)`` runs after every epoch; returning False stops training.
        ``progress_bar`` shows a tqdm bar over env steps (on stderr)."""
        per_epoch = self.config.n_envs * self.config.rollout_len
        epochs = max(1, math.ceil(int(total_timesteps) / per_epoch))
        bar = None
        if progress_bar:
            from tqdm.auto import tqdm

            bar = tqdm(total=epochs * per_epoch, unit="step", desc="RecurrentPPO")
        try:
            for _ in range(epochs):
                m = self.train_epoch()
                if bar is not None:
                    bar.update(per_epoch)
                    bar.set_postfix(reward=f"{m.rollout_reward:.3g}", refresh=False)
                if callback is not None and callback(m) is False:
                    break
        finally:
            if bar is not None:
                bar.close()
        return self

    def update(self, ro: Rollout, lr: float | None = None, clip_eps: float | None = None
               ) -> dict:
        """The PPO passes over one rollout with learning rate ``lr`` and clip epsilon
        ``clip_eps`` (default: the config's); returns the mean losses and diagnostics,
        and the gradient norms of the first minibatch (:meth:`gradient_norms`)."""
        cfg = self.config
        clip_eps = cfg.clip_eps if clip_eps is None else clip_eps
        for group in self.step.optimizer.param_groups:
            group["lr"] = cfg.lr if lr is None else lr
        self.actor.train()
        self.critic.train()
        n_mb = cfg.n_envs // cfg.minibatch_envs
        rows = []
        norms = None
        for _ in range(cfg.ppo_passes):
            # One minibatch of all envs needs no shuffle (it would only reorder sums).
            order = (torch.from_numpy(self.np_rng.permutation(cfg.n_envs)) if n_mb > 1
                     else torch.arange(cfg.n_envs))
            for idx in order.split(cfg.minibatch_envs):
                mb = Minibatch.of(ro, idx, cfg.normalize_advantages, clip_eps)
                if norms is None:  # the first minibatch, before its step
                    norms = self.gradient_norms(mb)
                terms, grad_norm = self.step(mb, self.epoch + 1)
                if cfg.lam != 0:
                    self.regularizer.after_step(self.actor)
                rows.append(torch.cat([terms.loss.detach()[None], terms.stats,
                                       terms.contractive[None], terms.contractive_ratio[None],
                                       grad_norm.detach()[None]]))
        means = dict(zip(("loss", "policy_loss", "value_loss", "entropy", "approx_kl",
                          "clip_fraction", "contractive", "contractive_ratio", "grad_norm"),
                         torch.stack(rows).mean(0).tolist(), strict=True))
        var = float(ro.returns.var())
        means["explained_variance"] = (float(1 - (ro.returns - ro.values).var() / var)
                                       if var > 0 else math.nan)
        means.update((norms or calibration.NOT_MEASURED).as_dict())
        return means

    def gradient_norms(self, mb: Minibatch) -> calibration.GradientNorms:
        """The PPO loss's and the penalty's gradient norms on the actor for the minibatch
        ``mb`` (:func:`strategies.regularizers.calibration.gradient_norms`): by this
        run's parts, or by the reference ones where the native backend runs. Changes
        nothing the run trains."""
        native = self.backend.name == "native"
        return calibration.gradient_norms(
            self.actor, self.critic, mb, self.config, self.regularizer,
            ppo_loss=None if native else self.backend.ppo_loss,
            contractive_norms=None if native else self.backend.contractive_norms,
            stock_networks=native)

    def minibatch_terms(self, mb: Minibatch) -> Terms:
        """J = PPO loss + lam * contractive loss of one minibatch, with diagnostics
        (:func:`strategies.update.minibatch_terms`). A subclass that overrides this runs
        on the reference backend (:mod:`strategies.backend`)."""
        return minibatch_terms(self.actor, self.critic, mb, self.config,
                               self.backend.ppo_loss, self.backend.contractive_norms,
                               self.regularizer)

    # ------------------------------------------------------------------ inference
    def agent(self):
        """The trained actor (and critic) as a :class:`strategies.agent.RecurrentAgent`
        (sharing this model's networks; its sampling generator is its own)."""
        if self._agent is None:
            from strategies.agent import RecurrentAgent

            modes = self.actor.training, self.critic.training
            self._agent = RecurrentAgent(self.actor, self.critic, self.adapter,
                                         {"ppo": self.config.to_dict()}, seed=self.config.seed)
            self.actor.train(modes[0])
            self.critic.train(modes[1])
        return self._agent

    def predict(self, obs, state: tuple[np.ndarray, np.ndarray] | None = None,
                episode_start: np.ndarray | None = None, deterministic: bool = False):
        """sb3's ``predict``: actions for a batch of observations and the new LSTM state;
        see :meth:`strategies.agent.RecurrentAgent.predict` (dropout off)."""
        agent, modes = self.agent(), (self.actor.training, self.critic.training)
        self.actor.eval()
        self.critic.eval()
        try:
            return agent.predict(obs, state, episode_start, deterministic)
        finally:
            self.actor.train(modes[0])
            self.critic.train(modes[1])

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict:
        """Everything needed to continue bit-identically (tensors, ints, strings only).

        With ``reset_each_epoch`` the env state at the next epoch follows from the seed and
        the epoch number; otherwise the carried LSTM states and flags are saved and the env
        must offer ``get_state()``/``set_state()``."""
        state = {
            "epoch": self.epoch, "env_steps": self.env_steps,
            "actor": self.actor.state_dict(), "critic": self.critic.state_dict(),
            "optimizer": self.step.state_dict(), "backend": self.backend.label,
            "torch_rng": torch.get_rng_state(), "sample_rng": self.generator.get_state(),
            "numpy_rng": json.dumps(self.np_rng.bit_generator.state),
            "dropout_rng": json.dumps(self.dropout_rng.bit_generator.state),
        }
        if not self.config.regularizer.is_paper:  # the paper's draws nothing
            state["regularizer"] = self.regularizer.state_dict()
        if not self.config.reset_each_epoch and self.worker is not None \
                and self.worker.obs is not None:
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
        self.step.load_state_dict(state["optimizer"])
        saved = state.get("backend")
        if saved is not None and saved != self.backend.label:
            log.warning("this training state was saved by the %s backend and continues on "
                        "%s: the numbers agree only up to float rounding", saved,
                        self.backend.label)
        torch.set_rng_state(state["torch_rng"])
        self.generator.set_state(state["sample_rng"])
        self.np_rng.bit_generator.state = json.loads(state["numpy_rng"])
        self.dropout_rng.bit_generator.state = json.loads(state["dropout_rng"])
        if "regularizer" in state:
            self.regularizer.load_state_dict(state["regularizer"])
        if "carry" in state and self.worker is not None:
            carry = state["carry"]
            self.worker.env.set_state(carry["env"])
            self.worker.obs = self.worker.env.current_obs()
            self.worker.actor_state = tuple(carry["actor_state"])
            self.worker.critic_state = tuple(carry["critic_state"])
            self.worker.start = carry["start"]
            self.worker.episode_acc = carry["episode_acc"].numpy().copy()

    def save(self, path: str | Path) -> Path:
        """Write the whole model (config, networks, optimizer and RNG state) atomically, in
        the one checkpoint format (:mod:`strategies.checkpoint`); :meth:`load` restores it,
        and training continues bit-identically. An env with a config that has an ``[env]``
        table (tradelab's trading env: ``config.to_table()``) has it saved too, so the model
        is evaluated in the env it trained in."""
        from strategies.checkpoint import checkpoint_payload, save_checkpoint

        config = {"ppo": self.config.to_dict()}
        to_table = getattr(getattr(self.env, "config", None), "to_table", None)
        if callable(to_table):
            config["env"] = to_table()
        return save_checkpoint(path, checkpoint_payload(
            config=config, network=self.net_config.to_dict(), n_actions=self.n_actions,
            adapter=[self.adapter.features_key, self.adapter.position_key],
            trainer=self.state_dict(), epoch=self.epoch, trained_on=self._trained_on()))

    def _trained_on(self) -> dict | None:
        """What the env trains on, for an env over a market panel (tradelab's trading env
        has ``panel`` and ``config.cost_model.returns``); None for any other env."""
        from strategies.checkpoint import trained_on

        panel = getattr(self.env, "panel", None)
        if panel is None or not hasattr(panel, "fingerprint"):
            return None
        costs = getattr(getattr(self.env, "config", None), "cost_model", None)
        return trained_on(panel, returns=getattr(costs, "returns", None))

    @classmethod
    def load(cls, path: str | Path, env=None) -> RecurrentPPO:
        """A model written by :meth:`save`, or a training run's checkpoint (``env``: the env
        to continue training on; None: for :meth:`predict` only). A file without a training
        state this version continues (an agent's weights, a v1 run) is refused, naming its
        format."""
        from strategies.checkpoint import load_checkpoint, resumable, source_format

        payload = load_checkpoint(path)
        if not resumable(payload):
            raise ConfigError(f"{path} is a {source_format(payload)!r} file with no "
                              "training state this version continues: load it for inference "
                              "with RecurrentAgent.load()")
        config = PPOConfig(**json.loads(payload["config_json"])["ppo"])
        net = NetConfig(**payload["network"])
        spaces_ = None
        if env is None:
            spaces_ = _spaces_for(ObsAdapter(*payload["adapter"]), net,
                                  int(payload["n_actions"]))
        model = cls(env, config, net, _spaces=spaces_)
        model.load_state_dict(payload["trainer"])
        return model

    @property
    def networks(self) -> tuple[RecurrentNet, RecurrentNet]:
        return self.actor, self.critic


def _spaces_for(adapter: ObsAdapter, net: NetConfig, n_act: int) -> tuple:
    """Observation and action spaces matching a saved model (when loaded without env)."""
    from gymnasium import spaces

    box = spaces.Box(-np.inf, np.inf, (net.obs_dim,), np.float32)  # type: ignore[arg-type]  # a saved net's obs_dim is set
    obs: spaces.Space
    if adapter.features_key is None:
        obs = box
    else:
        parts: dict[str, spaces.Space] = {adapter.features_key: box}
        if adapter.position_key is not None:
            parts[adapter.position_key] = spaces.Box(0.0, 1.0, (net.pos_dim,), np.float32)
        obs = spaces.Dict(parts)
    return obs, spaces.Discrete(n_act)
