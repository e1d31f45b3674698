"""The full config of a trading run (``tradelab train``): [ppo], [network], [env], [run],
[features] (which features the panels carry: docs/features.md).

Read from TOML (``tradelab/configs/ppo_trading.toml`` is the shipped paper config); every
unknown table or key is an error, so a typo is never silently ignored.

See docs/ppo.md.
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from backtests.costs import DEFAULT_RETURNS as DEFAULT_RETURNS  # re-exported
from backtests.costs import CostModel
from data_pipeline.errors import ConfigError, check_field_types, reject_unknown_keys
from data_pipeline.feature_spec import FeatureSpec
from strategies.config import PPOConfig, RegularizerConfig
from strategies.networks import NetConfig
from tradelab.envs.trading import EnvConfig

# Eq. 6's return in every run and command unless configured: log returns. The paper's
# test period "was selected to lead to a zero profit for a buy-and-hold trading strategy";
# on real closes buy-and-hold earns about zero there with summed log returns and about 10
# with simple ones (volatility drag), so its numbers are in log-return units
# (docs/results-real-data.md has the measurements). One constant for the library and the
# CLI: backtests.costs.DEFAULT_RETURNS (imported above, re-exported here).
# A saved config (a run folder, a checkpoint) from before [env] returns existed trained on
# simple returns.
LEGACY_RETURNS = "simple"


def with_legacy_returns(config: dict) -> dict:
    """A saved config dict (config.json of a run) with ``env.returns`` filled in as
    :data:`LEGACY_RETURNS` where it predates the key: such runs trained on simple returns."""
    env = dict(config.get("env", {}))
    env.setdefault("returns", LEGACY_RETURNS)
    return {**config, "env": env}


def saved_env_config(env: dict | None, source: str = "saved config") -> EnvConfig:
    """The :class:`~tradelab.envs.trading.EnvConfig` of a saved ``[env]`` table (a run's
    config.json, a checkpoint's config): a table from before ``returns`` existed means
    simple returns (:data:`LEGACY_RETURNS`), what such runs trained on; one from before
    ``gaps`` existed is evaluated with positions carried through gaps (training episodes
    never hold an unavailable bar, so the rule did not shape the policy)."""
    return EnvConfig.from_table({"returns": LEGACY_RETURNS, **(env or {})}, source)


def env_cost_model(env: dict | None) -> CostModel:
    """The cost model of a saved ``[env]`` table (:func:`saved_env_config`)."""
    return saved_env_config(env).cost_model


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
        check_field_types(self, "run")
        if self.checkpoint_every < 1:
            raise ConfigError(f"run.checkpoint_every must be >= 1, got {self.checkpoint_every}")
        if self.eval_every < 0:
            raise ConfigError(f"run.eval_every must be >= 0, got {self.eval_every}")


@dataclass(frozen=True)
class TrainConfig:
    """Everything ``tradelab train`` needs: [ppo], [network], [env], [run], [features]
    tables. ``features``: the :class:`~data_pipeline.feature_spec.FeatureSpec` the panels
    must carry (default the paper's three); the network's input size follows it."""

    ppo: PPOConfig = field(default_factory=PPOConfig)
    network: NetConfig = field(default_factory=NetConfig.trading)
    env: EnvConfig = field(default_factory=EnvConfig)
    run: RunSettings = field(default_factory=RunSettings)
    features: FeatureSpec = field(default_factory=FeatureSpec)

    def to_dict(self) -> dict:
        """The config as TOML-shaped tables (what config.json and checkpoints hold). The
        [features] table only when it is not the paper's default: a paper config's dict
        is what it was before [features] existed (resumed and recorded folders match)."""
        out = {"ppo": self.ppo.to_dict(), "network": asdict(self.network),
               "env": self.env.to_table(), "run": asdict(self.run)}
        if not self.features.is_paper:
            out["features"] = self.features.to_table()
        return out

    @classmethod
    def from_dict(cls, data: dict, source: str = "config") -> TrainConfig:
        sections = {"ppo": PPOConfig, "network": NetConfig, "env": EnvConfig,
                    "run": RunSettings, "features": FeatureSpec}
        unknown = set(data) - set(sections)
        if unknown:
            raise ConfigError(f"{source}: unknown table(s) {sorted(unknown)}; expected "
                              f"{sorted(sections)}")
        parts: dict[str, Any] = {}
        for name, klass in sections.items():
            table = data.get(name, {})
            if not isinstance(table, dict):
                raise ConfigError(f"{source}: [{name}] must be a table")
            if klass is EnvConfig:  # its cost model's fields are keys of the table itself
                parts[name] = EnvConfig.from_table(table, source)
                continue
            if klass is FeatureSpec:  # a list of kinds, not a table of fields
                parts[name] = FeatureSpec.from_table(table, source)
                continue
            if klass is PPOConfig:
                table = ppo_table(table, source)
            reject_unknown_keys(klass, table, f"{source} [{name}]")
            try:
                parts[name] = klass(**table)
            except ConfigError as exc:  # the message names the key, e.g. ppo.lam
                raise ConfigError(f"{source}: {exc}") from None
            except (TypeError, ValueError) as exc:
                raise ConfigError(f"{source} [{name}]: {exc}") from None
        return cls(**parts)

    def replace(self, **ppo_changes) -> TrainConfig:
        """A copy with some PPO fields changed (CLI overrides)."""
        return dataclasses.replace(self, ppo=dataclasses.replace(self.ppo, **ppo_changes))


def ppo_table(table: dict, source: str = "config") -> dict:
    """A ``[ppo]`` table with its ``[ppo.regularizer]`` sub-table checked and its ``coef``
    (the name of ``ppo.lam`` there) moved to ``lam``; both given must agree."""
    sub = table.get("regularizer")
    if sub is None:
        return table
    if not isinstance(sub, dict):
        raise ConfigError(f"{source}: [ppo.regularizer] must be a table")
    sub, out = dict(sub), dict(table)
    if "coef" in sub:
        coef = sub.pop("coef")
        if "lam" in out and out["lam"] != coef:
            raise ConfigError(f"{source}: ppo.regularizer.coef = {coef!r} and ppo.lam = "
                              f"{out['lam']!r} are the same setting: give one")
        out["lam"] = coef
    try:
        out["regularizer"] = RegularizerConfig.from_table(sub, "[ppo.regularizer]")
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None
    return out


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
