"""The Adam mechanism: does the contractive penalty shrink the actor's LSTM output because
Adam turns its small, consistent gradient into full-size steps?

Issue 24's audit: the trading actor under RAdam at 5e-5, 2,400 steps of a PPO-style loss
whose advantages are pure noise, ends with mean |z| 0.070 -> 0.068 at lambda 0, 0.055 at
0.01 and 0.039 at 0.3: with no market signal to learn, the policy gradient is zero-mean
noise, Adam normalises each weight's step to about lr whatever the gradient's size, and a
penalty gradient that always points the same way (towards smaller z) wins. Under plain
SGD for the penalty its step is lr * |gradient|, so a small penalty gradient moves the
weights little.

This experiment runs that test for each lam of :attr:`MechanismConfig.lams` and each way
of applying the penalty (``[ppo.regularizer] optimizer``): 'joint' (in J, the run's RAdam:
the paper), 'sgd' and 'adam' (the penalty's gradient on an optimizer of its own,
:class:`strategies.regularizers.split_step.SplitStep`). lam = 0 is one arm (no penalty:
every optimizer is the same update).

Each arm is the project's trainer, :meth:`strategies.ppo.RecurrentPPO.update`, on the
paper's trading network and sizes, fed rollouts with noise in place of a market signal:

* each epoch, ``n_envs`` windows of ``rollout_len`` bars of the panel's training split
  (pair and start drawn at random, every bar available), the same windows in every arm;
* the actor steps through them (dropout off, as a rollout) and samples its actions; the
  position input is the one-hot of the position the last action took (the trading env's
  rule), flat at the start;
* advantages are independent standard normal draws (normalised per minibatch by the
  trainer as usual), value targets and values 0 (the critic has nothing to learn);
* the random numbers (windows, action noise, advantages) come from generators seeded by
  (seed, epoch): the arms see common random numbers.

Reported per arm: mean |z| of the actor's LSTM output over the first epoch's rollout
(before any update) and over a rollout after the last update (the same windows and draws
as a further epoch), and the epoch means of the calibration columns ``ppo_grad_norm``,
``penalty_grad_norm`` and ``grad_ratio`` (:mod:`strategies.regularizers.calibration`).

Run: ``python -m tradelab.experiments.trading.adam_mechanism --help``; the table measured
at the issue's sizes is in docs/regularizers.md ("Calibrated strength").
"""

from __future__ import annotations

import argparse
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from data_pipeline.errors import ConfigError
from strategies.config import PPOConfig, RegularizerConfig
from strategies.ppo import RecurrentPPO
from strategies.rollout import Rollout

log = logging.getLogger(__name__)

__all__ = ["Arm", "MechanismConfig", "format_table", "main", "noise_rollout", "run",
           "windows"]

# the trading env's encoding (tradelab.envs.trading): action a targets (-1, 0, 1)[a];
# the position one-hot is ordered (flat, long, short)
ONEHOT_OF_ACTION = (2, 0, 1)
FLAT = 0


@dataclass(frozen=True)
class MechanismConfig:
    """The experiment's sizes (defaults: the issue's: the paper's trading sizes, 150
    epochs x 4 passes x 4 minibatches = 2,400 steps at RAdam 5e-5).

    Attributes:
        lams: the strengths (lam 0 is run once, without a penalty).
        optimizers: how the penalty is applied: 'joint', 'sgd', 'adam'.
        epochs, n_envs, rollout_len, minibatch_envs, ppo_passes, lr: as
            :class:`strategies.config.PPOConfig` (the run's optimizer is RAdam).
        penalty_lr: the penalty optimizer's learning rate (0: ``lr``).
        seed: seeds the networks, the windows, the action noise and the advantages.
        backend: ``PPOConfig.backend`` of the arms ('auto': the compiled kernels for
            'joint' where built; the split arms run the reference).
    """

    lams: tuple[float, ...] = (0.0, 0.01, 0.3)
    optimizers: tuple[str, ...] = ("joint", "sgd", "adam")
    epochs: int = 150
    n_envs: int = 128
    rollout_len: int = 256
    minibatch_envs: int = 32
    ppo_passes: int = 4
    lr: float = 5e-5
    penalty_lr: float = 0.0
    seed: int = 0
    backend: str = "auto"

    def ppo(self, lam: float, optimizer: str) -> PPOConfig:
        """The PPOConfig of one arm (the paper's other settings)."""
        return PPOConfig(n_envs=self.n_envs, rollout_len=self.rollout_len,
                         epochs=self.epochs, ppo_passes=self.ppo_passes,
                         minibatch_envs=self.minibatch_envs, lr=self.lr, lam=lam,
                         seed=self.seed, backend=self.backend,
                         regularizer=RegularizerConfig(optimizer=optimizer,
                                                       lr=self.penalty_lr))

    def arms(self) -> list[tuple[float, str]]:
        """(lam, optimizer) of every arm: lam 0 once ('joint'), then each lam > 0 with
        each optimizer."""
        out = [(0.0, "joint")] if 0.0 in self.lams else []
        return out + [(lam, opt) for lam in self.lams if lam != 0 for opt in self.optimizers]


@dataclass
class Arm:
    """One arm's result. z_start, z_end: mean |z| before the first and after the last
    update; ppo_grad_norm, penalty_grad_norm, grad_ratio: epoch means (nan without a
    penalty); seconds: its wall time."""

    lam: float
    optimizer: str
    z_start: float
    z_end: float
    ppo_grad_norm: float
    penalty_grad_norm: float
    grad_ratio: float
    seconds: float
    z_by_epoch: list[float] = field(default_factory=list)


def windows(available: np.ndarray, length: int) -> np.ndarray:
    """Every (pair, start) whose ``length`` bars from ``start`` are all available:
    (K, 2) int64, ``available`` (T, P) bool."""
    t_len, _ = available.shape
    if t_len < length:
        raise ConfigError(f"the panel's training split has {t_len} bars; a window needs "
                          f"{length} (lower --rollout-len)")
    run = np.cumsum(np.vstack([np.zeros((1, available.shape[1]), np.int64),
                               available.astype(np.int64)]), axis=0)
    full = (run[length:] - run[:-length]) == length            # (T - length + 1, P)
    starts, pairs = np.nonzero(full)
    if not len(starts):
        raise ConfigError(f"no {length}-bar window of the panel has every bar available")
    return np.stack([pairs, starts], axis=1)


def noise_rollout(model: RecurrentPPO, x: torch.Tensor, generator: torch.Generator
                  ) -> Rollout:
    """A rollout of the model's actor over the feature windows ``x`` (T, N, F), with
    noise advantages (see the module docstring); values, returns and rewards 0."""
    t_len, n, _ = x.shape
    actor = model.actor
    mode = actor.training
    actor.eval()
    gumbel = -torch.log(-torch.log(torch.rand(t_len, n, model.n_actions,
                                              generator=generator).clamp_(1e-12, 1.0)))
    advantages = torch.randn(t_len, n, generator=generator)
    eye = torch.eye(model.net_config.pos_dim)
    onehot_of = torch.tensor(ONEHOT_OF_ACTION)
    pos = eye[torch.full((n,), FLAT)]
    state = actor.initial_state(n)
    start = torch.ones(n, dtype=torch.bool)
    poss, actions, logps, zs, entropies = [], [], [], [], []
    with torch.no_grad():
        for t in range(t_len):
            logits, z, state = actor.forward_step(x[t], pos, state, start)
            log_probs = torch.log_softmax(logits, -1)
            action = (logits + gumbel[t]).argmax(-1)
            poss.append(pos)
            actions.append(action)
            logps.append(log_probs.gather(-1, action[:, None])[:, 0])
            entropies.append(-(log_probs.exp() * log_probs).sum(-1).mean())
            zs.append(z)
            pos = eye[onehot_of[action]]
            start = torch.zeros(n, dtype=torch.bool)
    actor.train(mode)
    zeros = torch.zeros(t_len, n)
    starts = torch.zeros(t_len, n, dtype=torch.bool)
    starts[0] = True
    hidden = model.net_config.lstm_hidden
    state0 = (torch.zeros(n, hidden), torch.zeros(n, hidden))
    return Rollout(x=x, pos=torch.stack(poss), starts=starts, actions=torch.stack(actions),
                   logp=torch.stack(logps), values=zeros, rewards=zeros,
                   advantages=advantages, returns=zeros, actor_state=state0,
                   critic_state=(state0[0].clone(), state0[1].clone()),
                   raw_reward_sum=np.zeros(n), episode_returns=[],
                   z_abs_mean=float(torch.stack(zs).abs().mean()),
                   entropy=float(torch.stack(entropies).mean()))


def _spaces(n_features: int):
    from gymnasium import spaces

    return (spaces.Dict({
        "features": spaces.Box(-np.inf, np.inf, (n_features,), np.float32),
        "position": spaces.Box(0.0, 1.0, (3,), np.float32)}), spaces.Discrete(3))


def _epoch_data(features: np.ndarray, starts: np.ndarray, cfg: MechanismConfig,
                epoch: int) -> tuple[torch.Tensor, torch.Generator]:
    """Epoch ``epoch``'s feature windows (T, N, F) and the generator of its draws."""
    rng = np.random.default_rng([cfg.seed, epoch, 24])
    chosen = starts[rng.integers(0, len(starts), cfg.n_envs)]
    bars = chosen[:, 1][None, :] + np.arange(cfg.rollout_len)[:, None]  # (T, N)
    x = torch.from_numpy(np.ascontiguousarray(features[bars, chosen[:, 0][None, :]]))
    seed = int(np.random.SeedSequence([cfg.seed, epoch, 25]).generate_state(1)[0])
    return x.float(), torch.Generator().manual_seed(seed)


def run_arm(features: np.ndarray, starts: np.ndarray, cfg: MechanismConfig, lam: float,
            optimizer: str) -> Arm:
    """One arm (see the module docstring): ``features`` (T, P, F) of the training split,
    ``starts`` from :func:`windows`."""
    t0 = time.perf_counter()
    model = RecurrentPPO(None, cfg.ppo(lam, optimizer), _spaces=_spaces(features.shape[2]))
    rows, z_by_epoch = [], []
    for epoch in range(cfg.epochs):
        x, gen = _epoch_data(features, starts, cfg, epoch)
        ro = noise_rollout(model, x, gen)
        z_by_epoch.append(ro.z_abs_mean)
        rows.append(model.update(ro))
        model.epoch += 1
    x, gen = _epoch_data(features, starts, cfg, cfg.epochs)
    z_end = noise_rollout(model, x, gen).z_abs_mean

    def mean(key: str) -> float:
        vals = [r[key] for r in rows if not math.isnan(r[key])]
        return float(np.mean(vals)) if vals else math.nan

    arm = Arm(lam, optimizer, z_by_epoch[0], z_end, mean("ppo_grad_norm"),
              mean("penalty_grad_norm"), mean("grad_ratio"), time.perf_counter() - t0,
              z_by_epoch)
    log.info("lam %g %s: |z| %.4f -> %.4f, grad_ratio %.3g (%.0f s, backend %s)", lam,
             optimizer, arm.z_start, arm.z_end, arm.grad_ratio, arm.seconds,
             model.backend.label)
    return arm


def run(features: np.ndarray, available: np.ndarray, cfg: MechanismConfig | None = None,
        progress: Callable[[Arm], None] | None = None) -> list[Arm]:
    """Every arm of ``cfg`` (default: the issue's sizes) on the training-split
    ``features`` (T, P, F) float32 with ``available`` (T, P) bool; ``progress(arm)``
    after each."""
    cfg = cfg or MechanismConfig()
    starts = windows(available, cfg.rollout_len)
    out = []
    for lam, optimizer in cfg.arms():
        out.append(run_arm(features, starts, cfg, lam, optimizer))
        if progress is not None:
            progress(out[-1])
    return out


def format_table(arms: list[Arm]) -> str:
    """The result as a Markdown table."""
    lines = ["| lam | penalty applied by | mean abs z before | after | ppo_grad_norm | "
             "penalty_grad_norm | grad_ratio | seconds |",
             "|---|---|---|---|---|---|---|---|"]
    for a in arms:
        how = "(no penalty)" if a.lam == 0 else {
            "joint": "joint RAdam (in J)", "sgd": "its own SGD",
            "adam": "its own Adam"}[a.optimizer]
        lines.append(f"| {a.lam:g} | {how} | {a.z_start:.4f} | {a.z_end:.4f} | "
                     f"{a.ppo_grad_norm:.3g} | {a.penalty_grad_norm:.3g} | "
                     f"{a.grad_ratio:.3g} | {a.seconds:.0f} |")
    return "\n".join(lines)


def _parser() -> argparse.ArgumentParser:
    d = MechanismConfig()
    p = argparse.ArgumentParser(
        prog="python -m tradelab.experiments.trading.adam_mechanism",
        description="Issue 24's Adam-mechanism test: the trading actor on PPO updates "
                    "with pure-noise advantages, the contractive penalty in J (RAdam) or "
                    "on its own SGD / Adam; prints mean |z| and the gradient ratio.")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--features", type=Path,
                     help="a panel file (.npz) or features folder; its training split is "
                          "used (default: the synthetic market, --synthetic)")
    src.add_argument("--synthetic", default="small",
                     help="synthetic preset when no --features (default: small)")
    p.add_argument("--lams", default=",".join(f"{v:g}" for v in d.lams),
                   help=f"comma-separated strengths (default: {','.join(map(str, d.lams))})")
    p.add_argument("--optimizers", default=",".join(d.optimizers),
                   help="comma-separated: joint, sgd, adam (default: all)")
    for name in ("epochs", "n_envs", "rollout_len", "minibatch_envs", "ppo_passes", "seed"):
        p.add_argument(f"--{name.replace('_', '-')}", type=int, default=getattr(d, name),
                       help=f"default {getattr(d, name)}")
    p.add_argument("--lr", type=float, default=d.lr, help=f"default {d.lr:g}")
    p.add_argument("--penalty-lr", type=float, default=d.penalty_lr,
                   help="the penalty optimizer's lr (default 0: --lr)")
    p.add_argument("--backend", default=d.backend, choices=("auto", "reference", "native"))
    return p


def _panel(args):
    from data_pipeline.panel import load_panel
    from data_pipeline.synthetic import synthetic_panel

    if args.features is not None:
        return load_panel(args.features).split("train")
    return synthetic_panel(args.synthetic, seed=0).split("train")


def main(argv: list[str] | None = None) -> int:
    """The command line (prints the table); exit code 2 with one line on bad input."""
    args = _parser().parse_args(argv)
    try:
        cfg = replace(MechanismConfig(),
                      lams=tuple(float(v) for v in args.lams.split(",")),
                      optimizers=tuple(args.optimizers.split(",")), epochs=args.epochs,
                      n_envs=args.n_envs, rollout_len=args.rollout_len,
                      minibatch_envs=args.minibatch_envs, ppo_passes=args.ppo_passes,
                      lr=args.lr, penalty_lr=args.penalty_lr, seed=args.seed,
                      backend=args.backend)
        for lam, opt in cfg.arms():
            cfg.ppo(lam, opt)  # every arm's config checked before any runs
        panel = _panel(args)
    except (ConfigError, ValueError, FileNotFoundError) as exc:
        print(f"error: {exc}")
        return 2
    torch.set_num_threads(1)
    steps = cfg.epochs * cfg.ppo_passes * (cfg.n_envs // cfg.minibatch_envs)
    source = f"features {args.features}" if args.features else f"synthetic {args.synthetic}"
    print(f"{len(cfg.arms())} arms, {steps} steps each, on {source} (training split: "
          f"{panel.n_bars} bars x {panel.n_pairs} pairs)", flush=True)
    arms = run(panel.features, panel.available, cfg,
               lambda a: print(f"  lam {a.lam:g} {a.optimizer}: |z| {a.z_start:.4f} -> "
                               f"{a.z_end:.4f}, grad_ratio {a.grad_ratio:.3g} "
                               f"({a.seconds:.0f} s)", flush=True))
    print(format_table(arms))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
