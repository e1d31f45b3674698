"""Typed configuration of recurrent PPO and of a trading run, loadable from TOML.

The shipped defaults (``tradelab/configs/ppo_trading.toml``) are the paper's (III-A-2)
plus documented choices for what the paper leaves open.
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path

from data_pipeline.errors import reject_unknown_keys
from strategies.networks import NetConfig
from tradelab.errors import ConfigError

OPTIMIZERS = ("radam", "adam")


@dataclass(frozen=True)
class PPOConfig:
    """Recurrent PPO with the contractive loss (Eq. 5).

    Attributes:
        n_envs: parallel envs (paper: 128).
        rollout_len: steps per env per rollout; an epoch is one rollout of all envs and
            ``ppo_passes`` passes over it.
        epochs: number of epochs (paper: 2000).
        ppo_passes: passes over each rollout.
        minibatch_envs: env sequences per minibatch (paper "batch size": 32); must divide
            ``n_envs`` so every minibatch has the same shape.
        lr: learning rate (paper: 5e-5).
        optimizer: 'radam' (paper) or 'adam'.
        gamma: discount per step. gae_lambda: GAE lambda.
        clip_eps: PPO clipping epsilon (Eq. 1).
        c1: value-loss weight (mean squared error). c2: entropy-bonus weight.
        lam: contractive-loss weight lambda (Eq. 5); 0 is the baseline PPO.
        max_grad_norm: global gradient-norm clip over actor and critic (<= 0 disables).
        normalize_advantages: z-score advantages per minibatch.
        reset_each_epoch: reset every env at the start of each rollout (seeded by seed and
            epoch) instead of carrying env and LSTM states across rollouts.
        reward_scale: rewards are multiplied by this for learning (logged PnL is unscaled).
        seed: seeds torch, numpy and the envs.
        compile_contractive: run the contractive loss's elementwise stages through
            ``torch.compile`` (needs a C++ compiler; ~10-40 s of compilation at start,
            then a cheaper penalty; same numbers up to float rounding).
    """

    n_envs: int = 128
    rollout_len: int = 256
    epochs: int = 2000
    ppo_passes: int = 4
    minibatch_envs: int = 32
    lr: float = 5e-5
    optimizer: str = "radam"
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip_eps: float = 0.2
    c1: float = 1.0
    c2: float = 0.02
    lam: float = 0.3
    max_grad_norm: float = 0.5
    normalize_advantages: bool = True
    reset_each_epoch: bool = True
    reward_scale: float = 100.0
    seed: int = 0
    compile_contractive: bool = False

    def __post_init__(self) -> None:
        positive = ("n_envs", "rollout_len", "epochs", "ppo_passes", "minibatch_envs")
        for name in positive:
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"ppo.{name} must be >= 1, got {getattr(self, name)}")
        if self.n_envs % self.minibatch_envs:
            raise ConfigError(f"ppo.minibatch_envs ({self.minibatch_envs}) must divide "
                              f"ppo.n_envs ({self.n_envs}) so minibatch shapes stay fixed")
        if self.optimizer not in OPTIMIZERS:
            raise ConfigError(f"ppo.optimizer {self.optimizer!r} unknown: use "
                              f"{', '.join(OPTIMIZERS)}")
        if not self.lr > 0:
            raise ConfigError(f"ppo.lr must be > 0, got {self.lr}")
        for name in ("gamma", "gae_lambda"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"ppo.{name} must be in [0, 1], got {getattr(self, name)}")
        for name in ("clip_eps", "c1", "c2", "lam"):
            if getattr(self, name) < 0:
                raise ConfigError(f"ppo.{name} must be >= 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class EnvSettings:
    """Trading env settings used by ``tradelab train`` (passed to ``tradelab.env.EnvConfig``).

    Attributes:
        episode_length: bars per training episode.
        commission: cost per unit of position change (paper: 2e-5).
    """

    episode_length: int = 256
    commission: float = 2e-5

    def __post_init__(self) -> None:
        if self.episode_length < 2:
            raise ConfigError(f"env.episode_length must be >= 2, got {self.episode_length}")
        if self.commission < 0:
            raise ConfigError(f"env.commission must be >= 0, got {self.commission}")


@dataclass(frozen=True)
class RunSettings:
    """Bookkeeping of a training run.

    Attributes:
        checkpoint_every: epochs between checkpoints (one is always written at the end).
        eval_every: epochs between deterministic evaluations on the train/test periods
            (0 disables; evaluation adds to wall time).
        timeframe: panel timeframe to load. shift_minutes: panel shift to load (0).
    """

    checkpoint_every: int = 50
    eval_every: int = 0
    timeframe: str = "1h"
    shift_minutes: int = 0

    def __post_init__(self) -> None:
        if self.checkpoint_every < 1:
            raise ConfigError(f"run.checkpoint_every must be >= 1, got {self.checkpoint_every}")
        if self.eval_every < 0:
            raise ConfigError(f"run.eval_every must be >= 0, got {self.eval_every}")


@dataclass(frozen=True)
class TrainConfig:
    """Everything ``tradelab train`` needs: [ppo], [network], [env], [run] tables."""

    ppo: PPOConfig = field(default_factory=PPOConfig)
    network: NetConfig = field(default_factory=NetConfig.trading)
    env: EnvSettings = field(default_factory=EnvSettings)
    run: RunSettings = field(default_factory=RunSettings)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict, source: str = "config") -> TrainConfig:
        sections = {"ppo": PPOConfig, "network": NetConfig, "env": EnvSettings,
                    "run": RunSettings}
        unknown = set(data) - set(sections)
        if unknown:
            raise ConfigError(f"{source}: unknown table(s) {sorted(unknown)}; expected "
                              f"{sorted(sections)}")
        parts = {}
        for name, klass in sections.items():
            table = data.get(name, {})
            if not isinstance(table, dict):
                raise ConfigError(f"{source}: [{name}] must be a table")
            reject_unknown_keys(klass, table, f"{source} [{name}]")
            try:
                parts[name] = klass(**table)
            except (TypeError, ValueError) as exc:
                raise ConfigError(f"{source}: [{name}]: {exc}") from exc
        return cls(**parts)

    def replace(self, **ppo_changes) -> TrainConfig:
        """A copy with some PPO fields changed (CLI overrides)."""
        return dataclasses.replace(self, ppo=dataclasses.replace(self.ppo, **ppo_changes))


def default_config_path() -> Path:
    """The shipped paper config (package data of ``tradelab``)."""
    from importlib.resources import files

    return Path(str(files("tradelab") / "configs" / "ppo_trading.toml"))


def load_train_config(path: str | Path | None = None) -> TrainConfig:
    """Read a TOML config (default: the shipped paper config)."""
    path = Path(path) if path is not None else default_config_path()
    if not path.exists():
        raise FileNotFoundError(f"config file {path} not found")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML: {exc}") from exc
    return TrainConfig.from_dict(data, source=str(path))
