"""The full config of a trading run (``tradelab train``): [ppo], [network], [env], [run].

Read from TOML (``tradelab/configs/ppo_trading.toml`` is the shipped paper config); every
unknown table or key is an error, so a typo is never silently ignored.

See docs/ppo.md.
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path

from backtests.costs import (
    CARRY,
    DEFAULT_RETURNS,
    GAP_RULES,
    PAPER_COMMISSION,
    RETURN_KINDS,
    CostModel,
)
from data_pipeline.errors import ConfigError, check_field_types, reject_unknown_keys
from strategies.config import PPOConfig
from strategies.networks import NetConfig

# Eq. 6's return in every run and command unless configured: log returns. The paper's
# test period "was selected to lead to a zero profit for a buy-and-hold trading strategy";
# on real closes buy-and-hold earns about zero there with summed log returns and about 10
# with simple ones (volatility drag), so its numbers are in log-return units
# (docs/results-real-data.md has the measurements). One constant for the library and the
# CLI: backtests.costs.DEFAULT_RETURNS (imported above, re-exported here).
# A saved config (a run folder, a checkpoint) from before [env] returns existed trained on
# simple returns.
LEGACY_RETURNS = "simple"


@dataclass(frozen=True)
class EnvSettings:
    """Trading env settings used by ``tradelab train`` (passed to
    ``tradelab.envs.trading.EnvConfig``).

    Attributes:
        episode_length: bars per training episode.
        commission: cost per unit of position change, a fraction of the notional traded
            (default :data:`backtests.costs.PAPER_COMMISSION`, the paper's 2e-5); finite
            and >= 0.
        returns: the return Eq. 6 pays in the env's reward, the backtests and every
            report: "log" (log(C_{t+1}/C_t), :data:`DEFAULT_RETURNS`) or "simple"
            (C_{t+1}/C_t - 1). The compounded equity is on simple returns either way.
        gaps: what a position does where a pair cannot be traded (an outage, before its
            listing): "carry" (default) holds it through the gap and earns the return
            across it, "flat" forces it flat (:mod:`backtests.gaps`).
    """

    episode_length: int = 256
    commission: float = PAPER_COMMISSION
    returns: str = DEFAULT_RETURNS
    gaps: str = CARRY

    def __post_init__(self) -> None:
        check_field_types(self, "env")  # wrong types and NaN/inf name the key
        if self.episode_length < 2:
            raise ConfigError(f"env.episode_length must be >= 2, got {self.episode_length}")
        if self.commission < 0:
            raise ConfigError(f"env.commission must be >= 0, got {self.commission}")
        if self.returns not in RETURN_KINDS:
            raise ConfigError(f"env.returns must be one of {', '.join(RETURN_KINDS)}, got "
                              f"{self.returns!r}")
        if self.gaps not in GAP_RULES:
            raise ConfigError(f"env.gaps must be one of {', '.join(GAP_RULES)}, got "
                              f"{self.gaps!r}")

    def cost_model(self) -> CostModel:
        """The :class:`~backtests.costs.CostModel` of these settings (commission, returns,
        gaps)."""
        return CostModel(commission=self.commission, returns=self.returns, gaps=self.gaps)


def with_legacy_returns(config: dict) -> dict:
    """A saved config dict (config.json of a run) with ``env.returns`` filled in as
    :data:`LEGACY_RETURNS` where it predates the key: such runs trained on simple returns."""
    env = dict(config.get("env", {}))
    env.setdefault("returns", LEGACY_RETURNS)
    return {**config, "env": env}


def env_cost_model(env: dict | None) -> CostModel:
    """The cost model of a saved ``[env]`` table (a run's config.json, a checkpoint's
    config): its commission, returns and gaps; a table from before ``returns`` existed
    means simple returns (:data:`LEGACY_RETURNS`), what such runs trained on; one from
    before ``gaps`` existed is evaluated with positions carried through gaps (training
    episodes never hold an unavailable bar, so the rule did not shape the policy)."""
    env = env or {}
    return CostModel(commission=float(env.get("commission", PAPER_COMMISSION)),
                     returns=str(env.get("returns", LEGACY_RETURNS)),
                     gaps=str(env.get("gaps", CARRY)))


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
            except ConfigError as exc:  # the message names the key, e.g. ppo.lam
                raise ConfigError(f"{source}: {exc}") from None
            except (TypeError, ValueError) as exc:
                raise ConfigError(f"{source} [{name}]: {exc}") from None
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
