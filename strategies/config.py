"""Typed configuration of recurrent PPO (the algorithm's hyperparameters).

The trading run's full config (PPO + network + env + bookkeeping, read from TOML) is
:class:`tradelab.config.TrainConfig`; its shipped defaults are the paper's (III-A-2).
"""

from __future__ import annotations

from dataclasses import dataclass

from data_pipeline.errors import ConfigError, check_at_least, check_field_types

OPTIMIZERS = ("radam", "adam")
BACKENDS = ("auto", "reference", "native")
SCHEDULES = ("constant", "linear")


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
        lr_schedule, clip_schedule: 'constant', or 'linear' (sb3's semantics: the value
            times the progress remaining, 1 - env steps done / (epochs * n_envs *
            rollout_len), evaluated once per rollout after it is collected, so it reaches
            0 at the last update; RL Baselines3 Zoo's ``lin_0.001``).
        backend: which implementation computes the networks, losses and gradients:
            'reference' (plain PyTorch + autograd, the definition), 'native' (the compiled
            kernels of :mod:`strategies.accel`; an error where they are not built) or
            'auto' (native where available, else reference). The environment variable
            ``TRADELAB_BACKEND`` overrides it. Both give the same numbers up to float
            rounding; a run is bit-reproducible on one backend.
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
    lr_schedule: str = "constant"
    clip_schedule: str = "constant"
    backend: str = "auto"

    def __post_init__(self) -> None:
        check_field_types(self, "ppo")  # names the key of e.g. lam = "abc"
        check_at_least(self, "ppo", 1, "n_envs", "rollout_len", "epochs", "ppo_passes",
                       "minibatch_envs")
        if self.n_envs % self.minibatch_envs:
            raise ConfigError(f"ppo.minibatch_envs ({self.minibatch_envs}) must divide "
                              f"ppo.n_envs ({self.n_envs}) so minibatch shapes stay fixed")
        if self.optimizer not in OPTIMIZERS:
            raise ConfigError(f"ppo.optimizer {self.optimizer!r} unknown: use "
                              f"{', '.join(OPTIMIZERS)}")
        for name in ("lr_schedule", "clip_schedule"):
            if getattr(self, name) not in SCHEDULES:
                raise ConfigError(f"ppo.{name} {getattr(self, name)!r} unknown: use "
                                  f"{', '.join(SCHEDULES)}")
        if self.backend not in BACKENDS:
            raise ConfigError(f"ppo.backend {self.backend!r} unknown: use "
                              f"{', '.join(BACKENDS)}")
        # Adam/RAdam move each weight by about lr per step: above 1 the first update
        # wrecks the network (lr = 1e308 is a non-finite loss at epoch 1), so it is
        # refused with the config, before any run folder is written.
        if not 0 <= self.seed <= 2**32 - 1:  # numpy's, gymnasium's and torch's common range
            raise ConfigError(f"ppo.seed must be an integer in 0..4294967295 (2**32-1), got "
                              f"{self.seed}")
        if not 0 < self.lr <= 1:
            raise ConfigError(f"ppo.lr must be in (0, 1] (paper: 5e-5), got {self.lr:g}")
        for name in ("gamma", "gae_lambda"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"ppo.{name} must be in [0, 1], got {getattr(self, name)}")
        check_at_least(self, "ppo", 0, "clip_eps", "c1", "c2", "lam")

    def progress_remaining(self, env_steps: int) -> float:
        """sb3's progress remaining after ``env_steps`` env steps of this run: 1 at the
        start, 0 at the end of ``epochs`` epochs."""
        total = self.epochs * self.n_envs * self.rollout_len
        return min(1.0, max(0.0, 1.0 - env_steps / total))

    def scheduled(self, env_steps: int) -> tuple[float, float]:
        """(learning rate, clip epsilon) for the update after ``env_steps`` steps."""
        remaining = self.progress_remaining(env_steps)
        lr = self.lr * remaining if self.lr_schedule == "linear" else self.lr
        clip = self.clip_eps * remaining if self.clip_schedule == "linear" else self.clip_eps
        return lr, clip
