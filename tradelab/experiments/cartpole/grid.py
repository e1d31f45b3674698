"""The paper's CartPole sanity check (section III-B, Table II): one training run and its
evaluations. The grid of runs is ``tradelab cartpole``
(:func:`tradelab.experiments.cartpole.experiment.run_cartpole_grid` on
:func:`tradelab.runner.run_grid`); the table across seeds is
:mod:`tradelab.experiments.cartpole.table_two`;
the sb3-contrib reference runs are :mod:`tradelab.experiments.cartpole.sb3_reference`.

One run (:func:`run_cartpole`) trains the recurrent PPO of :mod:`strategies.ppo` under a protocol
(:mod:`tradelab.experiments.cartpole.protocol`: ``paper``, the paper's III-B-2 settings read
literally, or ``zoo``, RL Baselines3 Zoo's ``ppo_lstm`` CartPoleNoVel-v1 entry, with linear
schedules and :class:`~tradelab.experiments.cartpole.vec_normalize.VecNormalize`) and
evaluates the deterministic policy every ``run.eval_every`` env steps on
``run.eval_episodes`` episodes played side by side as one
:class:`~tradelab.experiments.cartpole.env.BatchedCartPole` batch (a noisy run on the noisy
and on the clean env).

docs/cartpole.md ("Configuration", "Table II under both protocols") is the reference: every
setting and where it comes from, the evaluation, time to 475."""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from data_pipeline.atomic import write_text_atomic
from tradelab.experiments.cartpole.table_two import TARGET, csv_text, method_name

log = logging.getLogger(__name__)

JOB_TARGET = "tradelab.experiments.cartpole.grid:run_cartpole"
EVAL_SEED = 10_000  # evaluation env seed = EVAL_SEED + run seed (disjoint from training)
FINAL_CHECKPOINT = "final.pt"
NORMALIZER_JSON = "normalizer.json"


def paper_ppo_config(lam: float, seed: int, timesteps: int = 100_000,
                     ppo_passes: int = 20):
    """The PPO settings of the paper's CartPole run (the ``paper`` protocol)."""
    from tradelab.experiments.cartpole.protocol import load_protocol

    proto = load_protocol("paper")
    cfg = proto.ppo_config(lam, seed, timesteps)
    return dataclasses.replace(cfg, ppo_passes=ppo_passes)


def as_protocol(protocol):
    """A :class:`CartPoleProtocol` from itself, its ``to_dict()`` form, a shipped name or a
    TOML path; None is the paper protocol."""
    from tradelab.experiments.cartpole.protocol import CartPoleProtocol, load_protocol

    if protocol is None:
        return load_protocol("paper")
    if isinstance(protocol, CartPoleProtocol):
        return protocol
    if isinstance(protocol, dict):
        return CartPoleProtocol.from_dict(protocol)
    return load_protocol(protocol)


def eval_configs(env_config) -> dict:
    """The evaluation envs of a run trained with observation config ``env_config``:
    ``{"clean": ...}``, and for noisy training also ``"noisy"`` (the training env)."""
    clean = dataclasses.replace(env_config, noise=False)
    return {"noisy": env_config, "clean": clean} if env_config.noise else {"clean": clean}


def set_adam_eps(ppo, eps: float) -> None:
    """Set Adam's epsilon of ``ppo``'s optimizer (every backend reads ``group["eps"]`` at
    each step; the update itself only sets ``group["lr"]``)."""
    for group in ppo.step.optimizer.param_groups:
        group["eps"] = float(eps)


# --------------------------------------------------------------------------- evaluation
Policy = Callable[[np.ndarray, np.ndarray], np.ndarray]


def evaluate_policy(policy: Policy, env_config, episodes: int, seed: int) -> np.ndarray:
    """Returns (episodes,) of one episode per env, all envs stepped as one batch.

    ``policy(obs (N, F) float32, start (N,) bool) -> actions (N,)`` is called once per
    step for the whole batch; ``start`` marks each env's first observation. Envs whose
    episode ended keep being stepped (auto-reset) but their rewards no longer count.
    """
    from tradelab.experiments.cartpole.env import BatchedCartPole

    env = BatchedCartPole(episodes, env_config, seed=seed)
    obs, _ = env.reset(seed=seed)
    start = np.ones(episodes, dtype=bool)
    returns = np.zeros(episodes)
    alive = np.ones(episodes, dtype=bool)
    for _ in range(env_config.max_episode_steps):
        actions = policy(obs, start)
        obs, reward, term, trunc, _ = env.step(actions)
        returns += reward * alive
        alive &= ~(term | trunc)
        start = term | trunc
        if not alive.any():
            break
    return returns


def actor_policy(actor, obs_transform: Callable[[np.ndarray], np.ndarray] | None = None
                 ) -> Policy:
    """The deterministic (argmax) policy of a recurrent actor, carrying its LSTM state;
    ``obs_transform`` (N, F) -> (N, F) is applied to each observation first (the frozen
    normalisation of a run trained on a normalised env)."""
    import torch

    state = [actor.initial_state(0)]

    @torch.inference_mode()
    def policy(obs: np.ndarray, start: np.ndarray) -> np.ndarray:
        if obs_transform is not None:
            obs = obs_transform(obs)
        x = torch.as_tensor(obs, dtype=torch.float32)
        if state[0][0].shape[0] != x.shape[0]:
            state[0] = actor.initial_state(x.shape[0])
        logits, _, state[0] = actor.forward_step(x, None, state[0], torch.from_numpy(start))
        return logits.argmax(-1).numpy()

    return policy


def evaluate_actor(actor, env_config, episodes: int, seed: int,
                   obs_transform: Callable[[np.ndarray], np.ndarray] | None = None
                   ) -> np.ndarray:
    """Deterministic evaluation of ``actor`` in eval mode (dropout off); (episodes,)."""
    was_training = actor.training
    actor.eval()
    try:
        return evaluate_policy(actor_policy(actor, obs_transform), env_config, episodes, seed)
    finally:
        actor.train(was_training)


# --------------------------------------------------------------------------- one run
@dataclass(frozen=True)
class EvalRow:
    """One evaluation on env ``eval_env`` ('noisy' or 'clean' observations): after
    ``env_steps`` training steps and ``train_seconds`` of training wall time (evaluations
    excluded); mean/std/min/max over the episodes' rewards."""

    epoch: int
    env_steps: int
    train_seconds: float
    eval_env: str
    mean: float
    std: float
    min: float
    max: float


def summarize_evals(evals: list[EvalRow], eval_env: str) -> dict:
    """Final score and first time at 475 of one evaluation env's rows."""
    rows = [e for e in evals if e.eval_env == eval_env]
    reached = next((e for e in rows if e.mean >= TARGET), None)
    return {"final_score": rows[-1].mean, "final_std": rows[-1].std,
            "time_to_475_s": reached.train_seconds if reached else None,
            "steps_to_475": reached.env_steps if reached else None,
            "best_score": max(e.mean for e in rows)}


def cartpole_protocol(protocol=None, timesteps: int | None = None,
                      eval_every: int | None = None, eval_episodes: int | None = None,
                      ppo_passes: int | None = None):
    """``protocol`` (:func:`as_protocol`) with the run's overrides of
    ``run.timesteps``, ``run.eval_every``, ``run.eval_episodes`` and ``ppo.ppo_passes``
    (None: the protocol's)."""
    proto = as_protocol(protocol).with_settings({"run": {k: v for k, v in (
        ("timesteps", timesteps), ("eval_every", eval_every),
        ("eval_episodes", eval_episodes)) if v is not None}})
    if ppo_passes is not None:
        proto = dataclasses.replace(proto, ppo=dataclasses.replace(proto.ppo,
                                                                   ppo_passes=ppo_passes))
    return proto


def training_env(proto, cfg, env_cfg):
    """One run's training env: its own :class:`BatchedCartPole` of ``cfg.n_envs`` envs
    seeded with ``cfg.seed``, wrapped in its own
    :class:`~tradelab.experiments.cartpole.vec_normalize.VecNormalize` where ``proto``
    normalises. Returns (the env to train on, the normaliser or None)."""
    from tradelab.experiments.cartpole.env import BatchedCartPole
    from tradelab.experiments.cartpole.vec_normalize import VecNormalize

    env = BatchedCartPole(cfg.n_envs, env_cfg, seed=cfg.seed)
    normalizer = VecNormalize(env, proto.normalize) if proto.normalize.active else None
    return normalizer or env, normalizer


class RunLog:
    """One run's evaluations and per-epoch metrics while it trains (alone or as a member
    of a population), and the result and files it ends with.

    Args:
        proto: the run's protocol (:func:`cartpole_protocol`); cfg: its PPO config
            (``proto.ppo_config(lam, seed)``); env_cfg: its training observations;
            normalizer: its training env's normaliser (None: none).
    """

    def __init__(self, proto, cfg, env_cfg, normalizer=None):
        self.proto, self.cfg, self.env_cfg, self.normalizer = proto, cfg, env_cfg, normalizer
        self.targets = eval_configs(env_cfg)
        self.eval_seed = EVAL_SEED + cfg.seed
        self.evals: list[EvalRow] = []
        self.metrics: list[dict] = []
        self.train_s = self.rollout_s = self.update_s = self.eval_s = 0.0
        self.next_eval = proto.run.eval_every

    def epoch_done(self, m, seconds: float, actor) -> None:
        """Record epoch metrics ``m`` (:class:`strategies.ppo.EpochMetrics`) that took
        ``seconds`` of training; evaluate ``actor`` when ``run.eval_every`` steps have
        passed since the last evaluation, and after the last epoch."""
        from tradelab.experiments.cartpole.vec_normalize import frozen_obs_transform

        self.train_s += seconds
        self.rollout_s += m.rollout_seconds
        self.update_s += m.update_seconds
        self.metrics.append(m.as_dict())
        if m.env_steps >= self.next_eval or m.epoch == self.cfg.epochs:
            t1 = time.perf_counter()
            transform = (frozen_obs_transform(self.normalizer.stats_dict())
                         if self.normalizer else None)
            for name, target in self.targets.items():
                scores = evaluate_actor(actor, target, self.proto.run.eval_episodes,
                                        self.eval_seed, transform)
                self.evals.append(EvalRow(m.epoch, m.env_steps, self.train_s, name,
                                          float(scores.mean()), float(scores.std()),
                                          float(scores.min()), float(scores.max())))
            self.eval_s += time.perf_counter() - t1
            while self.next_eval <= m.env_steps:
                self.next_eval += self.proto.run.eval_every
            log.debug("%s %s seed %d: %d steps, eval %s", self.proto.name,
                      method_name(self.cfg.lam, self.cfg.regularizer), self.cfg.seed,
                      m.env_steps,
                      [round(e.mean) for e in self.evals[-len(self.targets):]])

    def result(self, env_steps: int, backend: dict) -> dict:
        """The run's JSON-able result (:func:`run_cartpole`'s)."""
        import torch

        cfg, run, env_cfg = self.cfg, self.proto.run, self.env_cfg
        by_env = {name: summarize_evals(self.evals, name) for name in self.targets}
        own = by_env["noisy" if env_cfg.noise else "clean"]
        return {
            "env": env_cfg.env_id, "protocol": self.proto.name,
            "method": method_name(cfg.lam, cfg.regularizer), "lam": cfg.lam,
            "regularizer": cfg.regularizer.label, "seed": cfg.seed, "noise": env_cfg.noise,
            "no_velocity": env_cfg.no_velocity, "timesteps": run.timesteps,
            "eval_every": run.eval_every, "eval_episodes": run.eval_episodes,
            "ppo_passes": cfg.ppo_passes, "epochs": cfg.epochs, "env_steps": env_steps, **own,
            "by_eval_env": by_env, "train_seconds": self.train_s,
            "rollout_seconds": self.rollout_s, "update_seconds": self.update_s,
            "eval_seconds": self.eval_s, "steps_per_s": env_steps / self.train_s,
            "torch_threads": torch.get_num_threads(), "backend": backend,
            "protocol_config": self.proto.to_dict(),
            "evals": [asdict(e) for e in self.evals],
        }

    def write(self, out_dir: str | Path, save: Callable[[Path], object]) -> None:
        """``evals.csv``, ``metrics.csv``, ``final.pt`` (``save(path)``:
        :meth:`strategies.ppo.RecurrentPPO.save` of the run) and, for a normalised
        protocol, ``normalizer.json`` into ``out_dir``."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        write_text_atomic(out / "evals.csv", csv_text([asdict(e) for e in self.evals]))
        write_text_atomic(out / "metrics.csv", csv_text(self.metrics))
        save(out / FINAL_CHECKPOINT)
        if self.normalizer is not None:
            write_text_atomic(out / NORMALIZER_JSON,
                              json.dumps(self.normalizer.stats_dict(), indent=2))


def run_cartpole(out_dir: str | Path | None, lam: float, seed: int, noise: bool = False,
                 no_velocity: bool = False, timesteps: int | None = None,
                 eval_every: int | None = None, eval_episodes: int | None = None,
                 ppo_passes: int | None = None, protocol=None,
                 regularizer: dict | None = None) -> dict:
    """Train one agent with ``protocol`` (default: the paper's); evaluate every
    ``run.eval_every`` steps on the clean env and, for noisy training, the noisy one.
    ``regularizer`` is the ``[ppo.regularizer]`` table that ``lam`` weighs (None: the
    protocol's own).

    ``timesteps``, ``eval_every``, ``eval_episodes`` and ``ppo_passes`` override the
    protocol's values. Writes ``evals.csv`` (one row per evaluation and eval env),
    ``metrics.csv`` (one row per epoch), ``final.pt`` (:meth:`RecurrentPPO.save`, with the
    env's normalisation statistics) and, for a normalised protocol, ``normalizer.json`` (the
    statistics the evaluations used, frozen) into ``out_dir`` (None: write nothing).

    Returns a JSON-able dict: the settings (``protocol`` by name, ``protocol_config`` in
    full, ``method`` and ``regularizer``: :func:`~tradelab.experiments.cartpole.table_two
    .method_name` and the regularizer's label), the evaluations, per evaluation env
    ``by_eval_env[env]`` = ``final_score`` (mean reward of the last evaluation, always
    made at the end of training),
    ``final_std``, ``best_score``, ``time_to_475_s`` / ``steps_to_475`` (None if never
    reached); the same keys at the top level for the training env's observation config;
    the wall-time split (``rollout_seconds``, ``update_seconds``, ``eval_seconds``); and
    the ``backend`` that trained it (:meth:`strategies.backend.Backend.record`).
    """
    from strategies.ppo import RecurrentPPO
    from tradelab.experiments.cartpole.env import CartPoleConfig

    proto = cartpole_protocol(protocol, timesteps, eval_every, eval_episodes, ppo_passes)
    env_cfg = CartPoleConfig(noise=noise, no_velocity=no_velocity)
    cfg = proto.ppo_config(lam, seed, regularizer=regularizer)
    env, normalizer = training_env(proto, cfg, env_cfg)
    ppo = RecurrentPPO(env, cfg, proto.network)
    set_adam_eps(ppo, proto.optimizer.adam_eps)
    run = RunLog(proto, cfg, env_cfg, normalizer)
    for _ in range(cfg.epochs):
        t0 = time.perf_counter()
        m = ppo.train_epoch()
        run.epoch_done(m, time.perf_counter() - t0, ppo.actor)
    if out_dir is not None:
        run.write(out_dir, ppo.save)
    return run.result(ppo.env_steps, ppo.backend.record())


def evaluate_saved(run_dir: str | Path, noise: bool, no_velocity: bool = False,
                   episodes: int = 10, seed: int = EVAL_SEED) -> np.ndarray:
    """Deterministic evaluation of a finished run's ``final.pt`` with the normalisation
    statistics saved next to it (``normalizer.json``, frozen); (episodes,) rewards."""
    from strategies.ppo import RecurrentPPO
    from tradelab.experiments.cartpole.env import CartPoleConfig
    from tradelab.experiments.cartpole.vec_normalize import frozen_obs_transform

    run_dir = Path(run_dir)
    model = RecurrentPPO.load(run_dir / FINAL_CHECKPOINT)
    stats_file = run_dir / NORMALIZER_JSON
    stats = json.loads(stats_file.read_text()) if stats_file.exists() else None
    return evaluate_actor(model.actor, CartPoleConfig(noise=noise, no_velocity=no_velocity),
                          episodes, seed, frozen_obs_transform(stats))
