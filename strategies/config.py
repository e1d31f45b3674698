"""Typed configuration of recurrent PPO (the algorithm's hyperparameters).

The trading run's full config (PPO + network + env + bookkeeping, read from TOML) is
:class:`tradelab.config.TrainConfig`; its shipped defaults are the paper's (III-A-2).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

from data_pipeline.errors import ConfigError, check_at_least, check_field_types, reject_unknown_keys

OPTIMIZERS = ("radam", "adam")
# The regularizer family (docs/regularizers.md); each kind's class is named in
# strategies.regularizers.KINDS.
REGULARIZER_KINDS = ("contractive", "normalized_jacobian", "policy_sensitivity",
                     "caps_temporal", "caps_spatial", "sa_ppo", "input_noise",
                     "weight_decay", "spectral_norm", "custom")
# The readings of Eq. 4 (kind "contractive"); the first of each is the paper's as the
# project reads it, the default.
TARGETS = ("zz", "z", "logpi")
NORMS = ("frobenius", "squared")
REDUCTIONS = ("mean", "batch", "sum")
JACOBIANS = ("step", "history", "last")
PENALTY_OPTIMIZERS = ("joint", "sgd", "adam")


@dataclass(frozen=True)
class RegularizerConfig:
    """Which regularizer ``lam`` weighs (the ``[ppo.regularizer]`` table); the default is
    the paper's Eq. 4 as the project reads it, which keeps its compiled kernel.

    ``ppo.lam`` is the strength of every kind (``coef`` is its name in this table): the
    weight of the penalty in J, except for ``input_noise`` (lam is the noise's standard
    deviation, in feature units) and ``spectral_norm`` (the LSTM input weights' largest
    singular value is held at most 1 / lam). lam = 0 is the baseline PPO for every kind.

    Attributes:
        kind: one of :data:`REGULARIZER_KINDS` (docs/regularizers.md says what each is).
        target: kind 'contractive': the output whose Jacobian is penalised: 'zz' (z * z,
            the paper), 'z' (the LSTM output), 'logpi' (the policy's log-probabilities).
        norm: kind 'contractive': 'frobenius' (the paper's ||J||_F) or 'squared'
            (||J||_F^2, the contractive autoencoder's).
        reduction: kind 'contractive': 'mean' of the per-step norms (the paper as read
            here), 'batch' (one norm over the minibatch's stacked Jacobians) or 'sum' of
            the per-step norms.
        jacobian: kind 'contractive': 'step' (d/dx_t with the past state fixed), 'history'
            (d/dx_s for every s <= t through the recurrence) or 'last' (only the last
            step of each sequence).
        sigma: kinds 'caps_spatial' and 'sa_ppo': the radius of the input perturbation,
            in feature units.
        pgd_steps: kind 'sa_ppo': projected-gradient steps that make the perturbation
            adversarial (0: random only).
        function: kind 'custom': 'module:function' (a dotted module, or a .py file's path,
            before the colon), called
            ``function(actor, minibatch, outputs)`` and returning a 0-d tensor.
        optimizer: 'joint' (the penalty is in J, one optimizer: the paper), 'sgd' or
            'adam' (the penalty's gradient is applied to the actor by an optimizer of its
            own, so that Adam's normalisation of the PPO gradient does not rescale it).
        lr: the learning rate of the penalty's own optimizer (0: ppo.lr).
    """

    kind: str = "contractive"
    target: str = "zz"
    norm: str = "frobenius"
    reduction: str = "mean"
    jacobian: str = "step"
    sigma: float = 0.1
    pgd_steps: int = 0
    function: str = ""
    optimizer: str = "joint"
    lr: float = 0.0

    def __post_init__(self) -> None:
        check_field_types(self, "ppo.regularizer")
        for name, allowed in (("kind", REGULARIZER_KINDS), ("target", TARGETS),
                              ("norm", NORMS), ("reduction", REDUCTIONS),
                              ("jacobian", JACOBIANS), ("optimizer", PENALTY_OPTIMIZERS)):
            if getattr(self, name) not in allowed:
                raise ConfigError(f"ppo.regularizer.{name} {getattr(self, name)!r} unknown: "
                                  f"use {', '.join(allowed)}")
        default = RegularizerConfig.__dataclass_fields__
        if self.kind != "contractive":
            for name in ("target", "norm", "reduction", "jacobian"):
                if getattr(self, name) != default[name].default:
                    raise ConfigError(f"ppo.regularizer.{name} is a reading of Eq. 4: it "
                                      "applies to kind 'contractive' only")
        if self.pgd_steps and self.kind != "sa_ppo":
            raise ConfigError("ppo.regularizer.pgd_steps applies to kind 'sa_ppo' only")
        if self.pgd_steps < 0:
            raise ConfigError(f"ppo.regularizer.pgd_steps must be >= 0, got {self.pgd_steps}")
        if (self.kind == "custom") != bool(self.function):
            raise ConfigError("ppo.regularizer.function ('module:function') is needed by, "
                              "and only by, kind 'custom'")
        if not self.sigma > 0:
            raise ConfigError(f"ppo.regularizer.sigma must be > 0, got {self.sigma:g}")
        if self.lr < 0:
            raise ConfigError(f"ppo.regularizer.lr must be >= 0, got {self.lr:g}")

    @property
    def is_paper(self) -> bool:
        """The paper's Eq. 4 as the project reads it, in J (the default)."""
        return (self.kind, self.target, self.norm, self.reduction, self.jacobian,
                self.optimizer) == ("contractive", "zz", "frobenius", "mean", "step",
                                    "joint")

    @property
    def label(self) -> str:
        """A short name for tables, e.g. 'contractive', 'contractive(target=z)',
        'sa_ppo(pgd_steps=3)'; the options that differ from the defaults in brackets."""
        default = RegularizerConfig()
        changed = [f"{k}={v}" for k, v in asdict(self).items()
                   if k != "kind" and v != getattr(default, k)]
        return self.kind + (f"({','.join(changed)})" if changed else "")

    @classmethod
    def from_table(cls, table, source: str = "ppo.regularizer") -> RegularizerConfig:
        """A TOML ``[ppo.regularizer]`` table (or an instance); unknown keys are an error.
        ``coef`` (an alias of ``ppo.lam``) must have been taken out by the caller."""
        if isinstance(table, cls):
            return table
        if not isinstance(table, dict):
            raise ConfigError(f"{source} must be a table, got {table!r}")
        reject_unknown_keys(cls, table, source)
        return cls(**table)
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
        lam: the regularizer's strength, the contractive-loss weight lambda of Eq. 5 for
            the default regularizer; 0 is the baseline PPO.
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
        regularizer: which penalty ``lam`` weighs (:class:`RegularizerConfig`; default
            the paper's Eq. 4). Any other than the default runs on the reference backend.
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
    regularizer: RegularizerConfig = field(default_factory=RegularizerConfig)

    def __post_init__(self) -> None:
        # a saved config (config.json, a checkpoint) holds the table as a dict
        object.__setattr__(self, "regularizer",
                           RegularizerConfig.from_table(self.regularizer))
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

    def to_dict(self) -> dict:
        """The TOML-shaped ``[ppo]`` table; ``regularizer`` only when it is not the default,
        so a paper config's table is what it was before regularizers existed."""
        out = asdict(self)
        if self.regularizer == RegularizerConfig():
            del out["regularizer"]
        return out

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
