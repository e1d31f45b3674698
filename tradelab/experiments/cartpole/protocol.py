"""CartPole training protocols (Table II): the paper's literal configuration and RL
Baselines3 Zoo's ``ppo_lstm`` CartPoleNoVel-v1 entry, as TOML files next to each other
(``tradelab/configs/cartpole_paper.toml``, ``tradelab/configs/cartpole_zoo.toml``).

A protocol file has the tables ``[protocol]`` (``name``, ``description``), ``[ppo]``
(:class:`strategies.config.PPOConfig` keys), ``[optimizer]`` (``adam_eps``), ``[network]``
(:class:`strategies.networks.NetConfig` keys), ``[normalize]``
(:class:`tradelab.experiments.cartpole.vec_normalize.NormalizeConfig` keys) and ``[run]``
(:class:`CartPoleRunSettings` keys). Every table and key is optional: what a file leaves
out is the paper's CartPole configuration (:data:`PAPER_PPO`, Adam eps 1e-5,
``NetConfig.cartpole()``, no normalisation, 100,000 steps evaluated every 10,000 on 10
episodes), so a file holding
only ``[ppo] lr_schedule = "linear"`` is "the paper with a decaying learning rate".
``normalize.gamma`` left out is ``ppo.gamma`` (the zoo passes the agent's discount to
``VecNormalize``). ``ppo.lam``, ``ppo.seed`` and ``ppo.epochs`` are set per run by the grid
(``--lambdas``, ``--seeds``, ``run.timesteps``) and are refused in a file. Unknown tables
and keys, wrong types and bad values are a :class:`~data_pipeline.errors.ConfigError`
naming them.

See docs/cartpole.md.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path

from data_pipeline.errors import ConfigError, check_field_types, reject_unknown_keys
from strategies.config import PPOConfig, RegularizerConfig
from strategies.networks import NetConfig
from tradelab.experiments.cartpole.vec_normalize import NormalizeConfig

SHIPPED = ("paper", "zoo", "zoo-ppo")  # tradelab/configs/cartpole_<name, - as _>.toml

# The paper's CartPole PPO settings (III-B-2) plus, for what it leaves open, RL Baselines3
# Zoo's tuned CartPole values (gamma, GAE lambda) and sb3's defaults (module docs of
# tradelab.experiments.cartpole.grid). lam, seed and epochs are placeholders set per run.
PAPER_PPO = PPOConfig(n_envs=8, rollout_len=32, epochs=1, ppo_passes=20, minibatch_envs=8,
                      lr=1e-3, optimizer="adam", gamma=0.98, gae_lambda=0.8, clip_eps=0.2,
                      c1=0.5, c2=0.0, lam=0.0, max_grad_norm=0.5, normalize_advantages=True,
                      reset_each_epoch=False, reward_scale=1.0, seed=0,
                      lr_schedule="constant", clip_schedule="constant")
PER_RUN_KEYS = ("lam", "seed", "epochs")


@dataclass(frozen=True)
class CartPoleRunSettings:
    """Length and evaluation of one CartPole run.

    Attributes:
        timesteps: env steps of training (rounded up to whole rollouts, as sb3 does).
        eval_every: env steps between deterministic evaluations (at the first rollout
            boundary at or past each multiple; one always at the end).
        eval_episodes: episodes per evaluation (one per env of a batched CartPole).
    """

    timesteps: int = 100_000
    eval_every: int = 10_000
    eval_episodes: int = 10

    def __post_init__(self) -> None:
        check_field_types(self, "run")
        for name in ("timesteps", "eval_every", "eval_episodes"):
            if getattr(self, name) < 1:
                raise ConfigError(f"run.{name} must be >= 1, got {getattr(self, name)}")


@dataclass(frozen=True)
class OptimizerSettings:
    """Adam's settings beyond the learning rate.

    Attributes:
        adam_eps: Adam's epsilon; default sb3's: its policies build Adam with
            ``eps=1e-5`` (``ActorCriticPolicy``: "small values to avoid NaN in Adam
            optimizer"). torch's default, which :class:`strategies.ppo.RecurrentPPO` uses
            unless told otherwise, is 1e-8.
    """

    adam_eps: float = 1e-5

    def __post_init__(self) -> None:
        check_field_types(self, "optimizer")
        if not self.adam_eps > 0:
            raise ConfigError(f"optimizer.adam_eps must be > 0, got {self.adam_eps}")


@dataclass(frozen=True)
class CartPoleProtocol:
    """One way of training the CartPole agent (see the module docstring).

    Attributes:
        name: short label used in job names and tables ('paper', 'zoo', ...).
        description: one line saying where the settings come from.
        ppo: the PPO settings; ``lam``, ``seed`` and ``epochs`` are placeholders
            (:meth:`ppo_config` sets them per run).
        optimizer: Adam's epsilon.
        network: actor and critic architecture (each its own weights).
        normalize: running observation / reward normalisation of the training env
            (sb3's ``VecNormalize``; frozen statistics at evaluation).
        run: timesteps and evaluation schedule.
    """

    name: str = "paper"
    description: str = ""
    ppo: PPOConfig = PAPER_PPO
    optimizer: OptimizerSettings = field(default_factory=OptimizerSettings)
    network: NetConfig = field(default_factory=NetConfig.cartpole)
    normalize: NormalizeConfig = field(default_factory=lambda: NormalizeConfig(gamma=0.98))
    run: CartPoleRunSettings = field(default_factory=CartPoleRunSettings)

    def __post_init__(self) -> None:
        check_field_types(self, "protocol")
        if not self.name or any(not (c.isalnum() or c in "-.") for c in self.name):
            raise ConfigError(f"protocol.name {self.name!r}: use letters, digits, '-' and "
                              "'.' only (it names job folders)")
        if self.network.pos_dim != 0:
            raise ConfigError("network.pos_dim must be 0 for CartPole (no position input)")

    @property
    def rollout_steps(self) -> int:
        return self.ppo.n_envs * self.ppo.rollout_len

    def epochs(self, timesteps: int | None = None) -> int:
        """Rollouts for ``timesteps`` env steps (default ``run.timesteps``): sb3 stops at
        the first rollout boundary at or past the total."""
        steps = self.run.timesteps if timesteps is None else timesteps
        return max(1, math.ceil(steps / self.rollout_steps))

    def ppo_config(self, lam: float, seed: int, timesteps: int | None = None,
                   regularizer: RegularizerConfig | dict | None = None) -> PPOConfig:
        """The PPO config of one run: strength ``lam``, ``seed``, as many epochs as
        ``timesteps`` (default ``run.timesteps``) needs, and the regularizer ``lam``
        weighs (a :class:`RegularizerConfig` or its table; None: the protocol's own
        ``ppo.regularizer``)."""
        reg = self.ppo.regularizer if regularizer is None else \
            RegularizerConfig.from_table(regularizer)
        return dataclasses.replace(self.ppo, lam=lam, seed=seed, epochs=self.epochs(timesteps),
                                   regularizer=reg)

    def run_regularizer(self, lam: float, regularizer: RegularizerConfig | None = None
                        ) -> RegularizerConfig:
        """The regularizer a run of strength ``lam`` trains with: ``regularizer`` (None:
        the protocol's own); at lam 0 the default, since lam 0 is the baseline PPO for
        every kind, so one baseline serves every regularizer of a grid (and keeps the
        compiled kernels)."""
        if lam == 0:
            return RegularizerConfig()
        return self.ppo.regularizer if regularizer is None else regularizer

    def with_settings(self, changes: dict[str, dict]) -> CartPoleProtocol:
        """A copy with ``{table: {key: value}}`` changed (the command line's ``--set``),
        checked by the table (a :class:`ConfigError` naming ``table.key``); a
        changed schedule renames the protocol (``paper`` with ``ppo.lr_schedule =
        'linear'`` becomes ``paper-lrlinear``) so that its runs never mix with the
        unchanged protocol's. ``ppo.lam``, ``ppo.seed`` and ``ppo.epochs`` are set per
        run and refused."""
        name, proto = self.name, self
        for table, values in changes.items():
            part = getattr(proto, table)
            for key, value in values.items():
                if table == "ppo" and key in PER_RUN_KEYS:
                    raise ConfigError(f"ppo.{key} is set per run by the grid (--lambdas, "
                                      "--seeds, run.timesteps)")
                if table == "ppo" and key in ("lr_schedule", "clip_schedule") \
                        and value != getattr(part, key):
                    name += f"-{key.split('_')[0]}{value}"
            try:  # a table's keys together (checked against each other)
                part = dataclasses.replace(part, **values)
            except (ConfigError, TypeError, ValueError) as exc:
                given = " ".join(f"{table}.{k}={v!r}" for k, v in values.items())
                raise ConfigError(f"{given}: {exc}") from None
            proto = dataclasses.replace(proto, **{table: part})
        return dataclasses.replace(proto, name=name)

    def to_dict(self) -> dict:
        """The protocol in the file's form (JSON-able; :meth:`from_dict` reads it back)."""
        d = asdict(self)
        return {"protocol": {"name": self.name, "description": self.description},
                "ppo": {k: v for k, v in d["ppo"].items() if k not in PER_RUN_KEYS},
                **{k: d[k] for k in ("optimizer", "network", "normalize", "run")}}

    @classmethod
    def from_dict(cls, data: dict, source: str = "protocol") -> CartPoleProtocol:
        """The protocol of a parsed TOML file or of :meth:`to_dict` (see the module
        docstring for the defaults)."""
        tables = ("network", "normalize", "optimizer", "ppo", "protocol", "run")
        unknown = set(data) - set(tables)
        if unknown:
            raise ConfigError(f"{source}: unknown table(s) {sorted(unknown)}; expected "
                              f"{list(tables)}")
        head = _table(data, "protocol", source)
        unknown_head = set(head) - {"name", "description"}
        if unknown_head:
            raise ConfigError(f"{source} [protocol]: unknown key(s) {sorted(unknown_head)}; "
                              "known keys: ['description', 'name']")
        ppo_table = _table(data, "ppo", source)
        reject_unknown_keys(PPOConfig, ppo_table, f"{source} [ppo]")
        fixed = sorted(set(ppo_table) & set(PER_RUN_KEYS))
        if isinstance(ppo_table.get("regularizer"), dict) and "coef" in ppo_table["regularizer"]:
            fixed.append("regularizer.coef (= lam)")
        if fixed:
            raise ConfigError(f"{source} [ppo]: {fixed} are set per run by the grid "
                              "(--lambdas, --seeds, run.timesteps); leave them out")
        parts = {}
        for name, klass in (("optimizer", OptimizerSettings), ("network", NetConfig),
                            ("normalize", NormalizeConfig), ("run", CartPoleRunSettings)):
            parts[name] = dict(_table(data, name, source))
            reject_unknown_keys(klass, parts[name], f"{source} [{name}]")
        try:
            ppo = dataclasses.replace(PAPER_PPO, **ppo_table)
            parts["normalize"].setdefault("gamma", ppo.gamma)
            return cls(name=head.get("name", "custom"),
                       description=head.get("description", ""), ppo=ppo,
                       optimizer=OptimizerSettings(**parts["optimizer"]),
                       network=dataclasses.replace(NetConfig.cartpole(), **parts["network"]),
                       normalize=NormalizeConfig(**parts["normalize"]),
                       run=CartPoleRunSettings(**parts["run"]))
        except ConfigError as exc:  # the message names the key, e.g. ppo.lr
            raise ConfigError(f"{source}: {exc}") from None
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"{source}: {exc}") from None


def _table(data: dict, name: str, source: str) -> dict:
    table = data.get(name, {})
    if not isinstance(table, dict):
        raise ConfigError(f"{source}: [{name}] must be a table")
    return table


def shipped_path(name: str) -> Path:
    """The package-data file of a shipped protocol ('paper', 'zoo' or 'zoo-ppo', whose
    file is ``cartpole_zoo_ppo.toml``)."""
    from importlib.resources import files

    return Path(str(files("tradelab") / "configs" / f"cartpole_{name.replace('-', '_')}.toml"))


def load_protocol(spec: str | Path) -> CartPoleProtocol:
    """A shipped protocol by name (:data:`SHIPPED`) or a TOML file by path; a file without
    ``[protocol] name`` is named after its stem."""
    text = str(spec)
    if text in SHIPPED:
        path = shipped_path(text)
    else:
        path = Path(text)
        if path.suffix != ".toml" or not path.exists():
            raise ConfigError(f"protocol {text!r}: use {', '.join(SHIPPED)} or the path of "
                              "an existing .toml protocol file")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML: {exc}") from None
    data.setdefault("protocol", {})
    if isinstance(data["protocol"], dict):
        data["protocol"].setdefault("name", path.stem.removeprefix("cartpole_"))
    return CartPoleProtocol.from_dict(data, source=str(path))
