"""The trading environment over a :class:`~data_pipeline.panel.MarketPanel`: one pair
(:class:`TradingEnv`, registered with gymnasium as ``tradelab/Trading-v0``) or N pairs /
episodes as one numpy batch (:class:`TradingVectorEnv`: random training windows, or one env
per pair over a split with :meth:`TradingVectorEnv.evaluation`).

Per env and step: observation ``Dict`` with ``features`` float32 (F,) of bar t and
``position`` float32 (3,), the one-hot of delta_{t-1} in the order (flat, long, short);
action ``Discrete(3)`` (0 sell, 1 hold, 2 buy); reward float64, Eq. 6 of the step,
``delta_t * p_{t+1} - |delta_t - delta_{t-1}| * c`` with the costs and the return reading of
the config's :class:`~backtests.costs.CostModel`, so an episode's rewards sum to
:func:`backtests.engine.backtest`'s PnL of its positions. Episodes end by time limit only.

``EnvConfig.position_levels`` (default (-1, 0, 1), the paper's env above) makes the
targets fractional sizes: with L levels (sorted, 0 among them) the action is
``Discrete(L)``, action a the target ``levels[a]``, and the position one-hot has L entries,
the levels in order starting at flat (then the levels above it, then those below, from
-1 up): for (-1, 0, 1) that is (flat, long, short) again. Rewards are Eq. 6 of the sizes
(costs on |change|, holding costs on |delta|), the backtester's fractional PnL.

docs/env-and-backtest.md ("The env") is the reference: the timing convention, unavailable
bars, auto-reset modes, ``info`` keys, the size check, rendering."""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import gymnasium
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv

from backtests.costs import GAP_RULES, RETURN_KINDS, CostModel, position_change_cost
from backtests.gaps import gap_returns, split_close_path
from data_pipeline.errors import ConfigError, check_field_types, check_table_types
from data_pipeline.panel import MarketPanel
from tradelab.sizes import check_env

log = logging.getLogger(__name__)

SELL, HOLD, BUY = 0, 1, 2
# obs["position"] one-hot order; row index of delta in np.eye(3) is delta itself (-1 -> 2).
POSITION_NAMES: tuple[str, ...] = ("flat", "long", "short")
# The paper's targets: short, flat, long (EnvConfig.position_levels' default).
DISCRETE_LEVELS: tuple[float, ...] = (-1.0, 0.0, 1.0)


@dataclass(frozen=True)
class EnvConfig:
    """Settings of the trading env, and the ``[env]`` table of a run's TOML config
    (:meth:`from_table`, :meth:`to_table`): the one env config of the library, the env, the
    trainer and every loaded agent.

    Attributes:
        episode_length: bars (steps) per training episode; >= 2. 256 bars (~10.7 days of
            hourly bars), what ``tradelab/configs/ppo_trading.toml`` ships: many trades per
            episode and 128 diverse windows per epoch; 512 bars with 64 envs (the same bars
            per epoch) was no better on validation (docs/results-real-data.md, "episode
            length"). Ignored in evaluation mode (whole split).
        cost_model: the trading costs (:class:`~backtests.costs.CostModel`; default the
            paper's commission c = 2e-5 per unit of position change: a flip long -> short
            pays 2c), the return the reward pays (its ``returns``: "log", the default
            :data:`backtests.costs.DEFAULT_RETURNS`, or "simple"; rewards are in the units
            of :attr:`backtests.costs.CostModel.pnl_unit`) and what a position does where
            the pair cannot be traded (its ``gaps``: "carry", held through at no cost, the
            default, or "flat"). In the TOML table its fields are keys of ``[env]`` itself
            (``commission``, ``returns``, ``gaps``, ...).
        hold_keeps_position: False: actions are targets short/flat/long; True: hold keeps
            the current position (with other ``position_levels``: the action of level 0).
        position_levels: the target positions the actions choose from, sorted, in
            [-1, 1], with 0 among them (2 to 21 levels): the default (-1, 0, 1) is the
            paper's env; e.g. (-1, -0.5, 0, 0.5, 1) adds half-size positions (fractional:
            rewards, ``info["position"]`` and :func:`rollout_positions` are then float64;
            the action space and the position one-hot have one entry per level, see the
            module docstring). TOML: ``position_levels = [-1, -0.5, 0, 0.5, 1]``.
        split: 'train', 'test' or 'all': the part of the panel the env runs on (not a TOML
            key: training runs on 'train', evaluations choose theirs).
    """

    episode_length: int = 256
    cost_model: CostModel = field(default_factory=CostModel)
    hold_keeps_position: bool = False
    position_levels: tuple[float, ...] = DISCRETE_LEVELS
    split: str = "train"

    def __post_init__(self) -> None:
        check_field_types(self, "env")
        if self.episode_length < 2:
            raise ConfigError(f"env.episode_length must be >= 2, got {self.episode_length}")
        object.__setattr__(self, "position_levels", _levels(self.position_levels))
        if not isinstance(self.cost_model, CostModel):
            raise TypeError(f"EnvConfig.cost_model must be a backtests.costs.CostModel, got "
                            f"{self.cost_model!r}")
        if self.split not in ("train", "test", "all"):
            raise ValueError(f"EnvConfig.split must be train, test or all, got {self.split!r}")

    @classmethod
    def from_table(cls, table: dict, source: str = "config") -> EnvConfig:
        """The config of a TOML ``[env]`` table (or a saved one, config.json's ``env``):
        keys ``episode_length``, ``hold_keeps_position``, ``position_levels`` and the
        fields of
        :class:`~backtests.costs.CostModel` (``commission``, ``returns``, ``gaps``,
        ``half_spread_bp``, ``range_spread``, ``short_rate``, ``long_rate``); a key left out
        takes its default. An unknown key, a wrong type or a bad value raises
        :class:`~data_pipeline.errors.ConfigError` naming ``source`` (the file; '' for the
        message alone, which ``--set`` prefixes with its items) and the key."""
        unknown = sorted(set(table) - set(TABLE_KEYS))
        if unknown:
            raise ConfigError(f"{source} [env]: unknown key(s) {unknown}; known keys: "
                              f"{sorted(TABLE_KEYS)}")
        costs = {k: v for k, v in table.items() if k in _COST_KEYS}
        own = {k: v for k, v in table.items() if k not in _COST_KEYS}
        try:
            check_table_types(CostModel, costs, "env")
            for name, value in costs.items():
                if name in ("returns", "gaps"):
                    kinds = RETURN_KINDS if name == "returns" else GAP_RULES
                    if value not in kinds:
                        raise ConfigError(f"env.{name} must be one of {', '.join(kinds)}, "
                                          f"got {value!r}")
                elif value < 0:
                    raise ConfigError(f"env.{name} must be >= 0, got {value}")
            return cls(cost_model=CostModel(**costs), **own)
        except ConfigError as exc:  # the message names the key, e.g. env.commission
            raise ConfigError(f"{source}: {exc}" if source else str(exc)) from None

    def to_table(self) -> dict:
        """The ``[env]`` table of this config (what :meth:`from_table` reads back):
        ``episode_length`` and Eq. 6's ``commission``, ``returns`` and ``gaps`` always, the
        other cost parts, ``hold_keeps_position`` and ``position_levels`` where they differ
        from their defaults (so a config that sets none of them is written as it always
        was)."""
        costs = asdict(self.cost_model)
        table = {"episode_length": self.episode_length,
                 **{k: costs[k] for k in ("commission", "returns", "gaps")}}
        default = asdict(CostModel())
        table.update({k: v for k, v in costs.items() if k not in table and v != default[k]})
        if self.hold_keeps_position:
            table["hold_keeps_position"] = True
        if self.position_levels != DISCRETE_LEVELS:
            table["position_levels"] = list(self.position_levels)
        return table

    @property
    def fractional(self) -> bool:
        """Whether the targets include sizes other than -1, 0, 1 (float positions)."""
        return any(v not in DISCRETE_LEVELS for v in self.position_levels)

    def with_table(self, keys: dict, source: str = "option") -> EnvConfig:
        """A copy with some ``[env]`` keys changed (``{"returns": "simple"}``,
        ``{"episode_length": 128}``: CLI overrides), checked as :meth:`from_table` checks
        them."""
        return replace(EnvConfig.from_table({**self.to_table(), **keys}, source),
                       split=self.split)


# The keys of an [env] table: the env's own settings and the cost model's fields.
_COST_KEYS: tuple[str, ...] = tuple(f.name for f in fields(CostModel))
TABLE_KEYS: tuple[str, ...] = ("episode_length", "hold_keeps_position", "position_levels",
                               *_COST_KEYS)
MAX_LEVELS = 21


def _levels(levels) -> tuple[float, ...]:
    """``env.position_levels`` checked: a sorted sequence of distinct numbers in [-1, 1]
    with 0 among them, 2 to :data:`MAX_LEVELS` of them; ConfigError naming the key."""
    fix = "e.g. position_levels = [-1, -0.5, 0, 0.5, 1]"
    if isinstance(levels, (str, bytes)) or not hasattr(levels, "__iter__"):
        raise ConfigError(f"env.position_levels must be a list of numbers in [-1, 1] ({fix}),"
                          f" got {levels!r}")
    out = []
    for v in levels:
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
            raise ConfigError(f"env.position_levels must hold numbers, got {v!r} ({fix})")
        out.append(float(v))
    if not 2 <= len(out) <= MAX_LEVELS:
        raise ConfigError(f"env.position_levels must have 2 to {MAX_LEVELS} levels, got "
                          f"{len(out)} ({fix})")
    if not all(np.isfinite(v) and -1.0 <= v <= 1.0 for v in out):
        raise ConfigError(f"env.position_levels must lie in [-1, 1], got {out} ({fix})")
    if any(b <= a for a, b in zip(out[:-1], out[1:], strict=True)) or 0.0 not in out:
        raise ConfigError(f"env.position_levels must be sorted, distinct and include 0 "
                          f"(flat), got {out} ({fix})")
    return tuple(out)


def autoreset_mode_of(mode: AutoresetMode | str) -> AutoresetMode:
    """``AutoresetMode.SAME_STEP`` / ``NEXT_STEP`` from the enum, its value ("SameStep") or
    its name in any case ("next_step"); ValueError for anything else (DISABLED included)."""
    if isinstance(mode, str) and not isinstance(mode, AutoresetMode):
        key = mode.replace("-", "_").upper()
        by_name = {m.name: m for m in AutoresetMode}
        mode = by_name.get(key) or next((m for m in AutoresetMode if m.value == mode), mode)
    if mode not in (AutoresetMode.SAME_STEP, AutoresetMode.NEXT_STEP):
        raise ValueError(f"autoreset_mode must be SAME_STEP or NEXT_STEP, got {mode!r}")
    return AutoresetMode(mode)


def _observation_space(panel: MarketPanel, n_levels: int = 3) -> spaces.Dict:
    """One env's observation space: the panel's F features per bar and the position
    one-hot (one entry per position level: (3,) for the paper's env)."""
    # Features are z-scores clipped by the pipeline (default +-5); the bound covers the panel.
    bound = max(5.0, float(np.ceil(np.abs(panel.features).max(initial=0.0))))
    n_features = int(panel.features.shape[2])
    return spaces.Dict({
        "features": spaces.Box(-bound, bound, shape=(n_features,), dtype=np.float32),
        "position": spaces.Box(0.0, 1.0, shape=(n_levels,), dtype=np.float32),
    })


def _resolve_panel(panel: MarketPanel | str | Path | None,
                   synthetic: bool | str = False) -> MarketPanel:
    """The env's panel: ``panel`` itself, a panel file, or (only when asked for with
    ``synthetic=True`` or a preset name) the built-in synthetic market."""
    if panel is not None and synthetic:
        raise ValueError("pass either panel=... or synthetic=True, not both")
    if isinstance(panel, MarketPanel):
        return panel
    if panel is None:
        if not synthetic:
            raise ValueError(
                "the trading env needs market data: pass panel=MarketPanel (or the path of "
                "a panel .npz, `tradelab data build` writes one), or synthetic=True to run "
                "on the built-in SYNTHETIC market, e.g. "
                "gymnasium.make('tradelab/Trading-v0', synthetic=True)")
        from data_pipeline.synthetic import synthetic_panel

        preset = "tiny" if synthetic is True else str(synthetic)
        log.warning("trading env on the SYNTHETIC market (preset %r, seed 0): not exchange "
                    "data", preset)
        return synthetic_panel(preset=preset, seed=0)
    return MarketPanel.load(panel)


class _Market:
    """The split's arrays, flattened to (bar * P + pair) for one-gather lookups.

    The split is ``panel.split(split)``: a 'train' split's last bar is unavailable (its
    return would read the first test close), and the observation after the split's last
    bar (the value bootstrap of an episode that ends there) is all zeros, never the next
    panel bar's features. Returns are the ones the held positions earn under the cost
    model's ``gaps`` rule (:func:`backtests.gaps.gap_returns`, the backtester's own)."""

    def __init__(self, panel: MarketPanel, split: str, costs: CostModel | None = None
                 ) -> None:
        mask = (np.ones(panel.n_bars, bool) if split == "all"
                else panel.train_mask if split == "train" else ~panel.train_mask)
        idx = np.flatnonzero(mask)
        if len(idx) == 0:
            raise ValueError(f"the panel has no bars in the {split!r} split "
                             f"(train_end={panel.train_end})")
        part = panel.split(split)
        self.offset = int(idx[0])  # panel bar of local bar 0
        self.n_bars = part.n_bars
        self.n_pairs = p = part.n_pairs
        avail = np.ascontiguousarray(part.available)
        self.available = avail                                   # (T, P) bool
        self.avail_flat = avail.reshape(-1)
        costs = costs or CostModel()
        self.carries = costs.carries
        ret = gap_returns(part.returns, avail, split_close_path(part.close), costs)
        # The return Eq. 6 pays (simple, or its log1p): the backtester's own computation.
        self.ret_flat = costs.eq6_returns(ret).reshape(-1)
        # Per-bar trading costs u_t of a range-scaled spread (None: one constant).
        self.rate_flat = None
        if costs.uses_range:
            rng = part.bar_range
            self.rate_flat = np.ascontiguousarray(costs.trade_rates(rng)).reshape(-1)
        # One extra row: the observation after the split's last bar, all zeros (after a
        # 'train' split it would be the first test bar's).
        pad = np.zeros((1, p, part.features.shape[2]), np.float32)
        feats = np.concatenate([part.features, pad], axis=0).astype(np.float32)
        avail_pad = np.concatenate([avail, np.zeros((1, p), bool)], axis=0)
        feats[~avail_pad] = 0.0
        self.feat_flat = np.ascontiguousarray(feats.reshape(-1, feats.shape[2]))
        prev = np.concatenate([np.zeros((1, p), bool), avail_pad[:-1]], axis=0)
        self.seg_start_flat = (avail_pad & ~prev).reshape(-1)    # first bar of an available run

    def held(self, target: np.ndarray, flat: np.ndarray, pos: np.ndarray) -> np.ndarray:
        """The positions held after the actions' ``target`` at flat bars ``flat``: the
        target where the pair can be traded, else the position held before (``carry``)
        or flat."""
        ok = self.avail_flat[flat]
        if self.carries:
            return np.where(ok, target, pos).astype(target.dtype)
        return target * ok


class TradingVectorEnv(VectorEnv):
    """N trading envs stepped as one numpy operation (see the module docstring).

    ``step(actions)`` takes int (N,) actions in {0 sell, 1 hold, 2 buy} (with other
    ``EnvConfig.position_levels``: 0 .. L - 1, the index of the target level) and returns
    ``obs`` (dict of float32 arrays: ``features`` (N, F), ``position`` (N, 3), or (N, L)),
    ``reward`` float64 (N,), ``terminated`` and ``truncated`` bool (N,), ``info`` with:
        ``position`` int8 (N,): delta_t in {-1, 0, 1} after the action (float64, the
            level, with fractional ``position_levels``; of the finished episode for envs
            that just auto-reset);
        ``bar`` int64 (N,): panel bar index t of the step just taken (``returns[t]`` earned);
        ``pair`` int64 (N,): panel pair index of the step just taken;
        ``episode_start`` bool (N,): the returned obs starts a fresh stretch (reset it);
        ``final_obs`` dict like ``obs`` with rows valid where ``_final_obs`` (N,) is True:
            the last observation of an episode that ended at this step (same-step autoreset:
            the returned obs of those rows is already the next episode's first).
    With ``autoreset_mode=NEXT_STEP`` there is no ``final_obs``; instead ``autoreset`` bool
    (N,) marks the envs this call restarted (reward 0, ``bar`` -1, action ignored).
    ``reset()`` info has ``bar``/``pair`` of the first observation, ``position`` zeros and
    ``episode_start`` all True.
    """

    metadata = {"autoreset_mode": AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(self, panel: MarketPanel | str | Path | None = None, num_envs: int = 128,
                 config: EnvConfig | None = None, seed: int | None = None,
                 *, autoreset_mode: AutoresetMode | str = AutoresetMode.SAME_STEP,
                 synthetic: bool | str = False, members: int = 1, _eval: bool = False,
                 **overrides: Any) -> None:
        mode = autoreset_mode_of(autoreset_mode)
        self.autoreset_mode = mode
        self.metadata = {**type(self).metadata, "autoreset_mode": mode}
        panel = _resolve_panel(panel, synthetic)
        config = config or EnvConfig()
        if overrides:  # gymnasium.make_vec(..., episode_length=...) style keyword overrides
            config = replace(config, **overrides)
        self.config = config
        self.panel = panel
        self.market = m = _Market(panel, config.split, config.cost_model)
        self.eval_mode = _eval
        if _eval:
            num_envs = m.n_pairs
        if int(num_envs) < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        # Before the batched spaces and per-env arrays: num_envs=10**12 is one line
        # naming num_envs (a ConfigError, a ValueError), not an allocation traceback.
        check_env(int(num_envs), int(panel.features.shape[2]))
        self.num_envs = int(num_envs)
        levels = config.position_levels
        n_levels = len(levels)
        self.single_observation_space: spaces.Dict = _observation_space(panel, n_levels)
        self.single_action_space = spaces.Discrete(n_levels)
        self.observation_space = gymnasium.vector.utils.batch_space(
            self.single_observation_space, self.num_envs)
        self.action_space = spaces.MultiDiscrete(np.full(self.num_envs, n_levels))
        self.render_mode = None
        self._costs = config.cost_model
        self._eye = np.eye(n_levels, dtype=np.float32)
        # Other levels: the targets are the levels (float64 if fractional), the one-hot row
        # of level k is (k - k_flat) mod L (flat first, as (flat, long, short) for -1, 0, 1).
        self._paper = levels == DISCRETE_LEVELS
        self._fractional = config.fractional
        self._dtype = np.dtype(np.float64 if self._fractional else np.int8)
        self._levels = np.asarray(levels, np.float64)
        self._targets = self._levels.astype(self._dtype)
        self._hold = levels.index(0.0)                     # the action of level 0
        self._rows = (np.arange(n_levels) - self._hold) % n_levels
        self._length = m.n_bars if _eval else int(config.episode_length)
        if not _eval:
            self._starts = self._valid_starts(m, self._length)
        # A population's members (strategies.population): member k's envs are the rows
        # k*N .. k*N + N - 1, with a generator of their own, so member k's episode starts
        # are those of an env of N alone seeded with member k's seed.
        if int(members) < 1 or self.num_envs % int(members):
            raise ValueError(f"members ({members}) must be >= 1 and divide num_envs "
                             f"({self.num_envs})")
        self.members = int(members)
        self._member_rngs = [np.random.default_rng(seed) for _ in range(self.members)]
        self._np_random: np.random.Generator = self._member_rngs[0]  # never None here
        self._np_random_seed = seed
        n = self.num_envs
        self._pair = np.arange(n, dtype=np.int64) % (n // self.members) % m.n_pairs
        self._bar = np.zeros(n, np.int64)      # local bar of the next decision
        self._t = np.zeros(n, np.int64)        # steps taken in the episode
        self._pos = np.zeros(n, self._dtype)   # delta_{t-1}
        self._pending = np.zeros(n, bool)      # NEXT_STEP: envs to restart at the next step
        self._ready = False

    @classmethod
    def evaluation(cls, panel: MarketPanel, split: str = "test",
                   config: EnvConfig | None = None, **kwargs: Any) -> TradingVectorEnv:
        """One env per pair over the whole ``split``, all pairs as one batch (env i = pair
        i); ``env.market.offset`` is the panel bar of the split's first bar, so the
        positions of bar ``info["bar"]`` belong at row ``info["bar"] - offset``.
        ``kwargs``: ``autoreset_mode``."""
        config = replace(config or EnvConfig(), split=split)
        return cls(panel, config=config, _eval=True, **kwargs)

    @staticmethod
    def _valid_starts(m: _Market, length: int) -> np.ndarray:
        avail = m.available
        if length > m.n_bars:
            raise ValueError(f"episode_length={length} is longer than the split "
                             f"({m.n_bars} bars): lower EnvConfig.episode_length")
        cs = np.concatenate([np.zeros((1, m.n_pairs), np.int64),
                             np.cumsum(avail, axis=0, dtype=np.int64)], axis=0)
        full = (cs[length:] - cs[:-length]) == length        # (T - L + 1, P)
        starts = np.flatnonzero(full.reshape(-1))             # flat bar * P + pair
        if len(starts) == 0:
            raise ValueError(f"no pair is available for {length} consecutive bars in the "
                             "split: lower EnvConfig.episode_length")
        return starts

    # -- gymnasium API ------------------------------------------------------------------
    def reset(self, *, seed: int | list[int] | None = None, options: dict | None = None):
        """Reset (all envs, or ``options["reset_mask"]``'s); ``seed``: one seed, or with
        ``members`` > 1 a list of one seed per member (its block of envs)."""
        if seed is not None:
            seeds = list(seed) if isinstance(seed, (list, tuple, np.ndarray)) else [seed]
            if len(seeds) == 1:
                seeds = seeds * self.members
            if len(seeds) != self.members:
                raise ValueError(f"reset(seed=...) got {len(seeds)} seeds for "
                                 f"{self.members} members")
            self._member_rngs = [np.random.default_rng(s) for s in seeds]
            self._np_random = self._member_rngs[0]
            self._np_random_seed = seeds[0]  # gymnasium's record: the first member's
        which = np.ones(self.num_envs, bool)
        mask = (options or {}).get("reset_mask")
        if mask is not None:
            if not self._ready:
                raise RuntimeError("reset(options={'reset_mask': ...}) restarts some envs of "
                                   "a running batch: call reset() once first")
            which = np.asarray(mask, bool).reshape(self.num_envs)
        self._begin(which)
        self._pending = self._pending & ~which
        self._ready = True
        obs = self._obs()
        info = {"bar": self._bar + self.market.offset, "pair": self._pair.copy(),
                "position": self._pos.copy(), "episode_start": which}
        return obs, info

    def step(self, actions):
        if not self._ready:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(actions)
        if a.shape != (self.num_envs,):
            a = a.reshape(self.num_envs)
        if a.min() < 0 or a.max() >= len(self._levels):
            what = ("{0 sell, 1 hold, 2 buy}" if self._paper else
                    f"0..{len(self._levels) - 1} (the index of a level of "
                    f"{tuple(self.config.position_levels)})")
            raise ValueError(f"actions must be in {what}, got min {a.min()} max {a.max()}")
        if self.autoreset_mode == AutoresetMode.NEXT_STEP:
            return self._step_next(a)
        m = self.market
        flat = self._bar * m.n_pairs + self._pair
        target = self._target(a)
        target = m.held(target, flat, self._pos)           # no trade where unavailable
        reward = self._reward(target, flat)
        bar_taken = self._bar + m.offset
        pair_taken = self._pair.copy()  # info arrays are the caller's to keep
        self._pos = target
        self._bar = self._bar + 1
        self._t = self._t + 1
        done = self._t >= self._length
        terminated = np.zeros(self.num_envs, bool)
        info: dict[str, Any] = {"position": target, "bar": bar_taken, "pair": pair_taken}
        if done.any():
            info["final_obs"] = self._obs()
            info["_final_obs"] = done
            self._begin(done)
            start = done | m.seg_start_flat[self._bar * m.n_pairs + self._pair]
        else:
            start = m.seg_start_flat[self._bar * m.n_pairs + self._pair]
        info["episode_start"] = start
        return self._obs(), reward, terminated, done, info

    def _step_next(self, a: np.ndarray):
        """``step`` with NEXT_STEP auto-reset: envs that finished at the previous step are
        restarted now (their action ignored, reward 0, ``bar`` -1) and the others step;
        a finished episode returns its last observation."""
        m = self.market
        pending = self._pending
        if pending.any():
            self._begin(pending)
        active = ~pending
        flat = self._bar * m.n_pairs + self._pair
        target = self._target(a)
        target = (m.held(target, flat, self._pos) * active).astype(self._dtype)
        reward = np.where(active, self._reward(target, flat), 0.0)
        bar_taken = np.where(active, self._bar + m.offset, -1)
        pair_taken = self._pair.copy()
        self._pos = target
        self._bar = self._bar + active
        self._t = self._t + active
        done = active & (self._t >= self._length)
        self._pending = done
        start = pending | (active & m.seg_start_flat[self._bar * m.n_pairs + self._pair])
        info: dict[str, Any] = {"position": target, "bar": bar_taken, "pair": pair_taken,
                                "episode_start": start, "autoreset": pending}
        return self._obs(), reward, np.zeros(self.num_envs, bool), done, info

    def _target(self, a: np.ndarray) -> np.ndarray:
        """The target positions of actions ``a`` (before the gap rule): int8 a - 1 for the
        paper's levels, else the levels (float64 if fractional); the flat level's action
        keeps the position with ``hold_keeps_position``."""
        if self._paper:
            target = a.astype(np.int8) - np.int8(1)
        else:
            target = self._targets[a]
        if self.config.hold_keeps_position:
            target = np.where(a == self._hold, self._pos, target)
        return target

    def _reward(self, target: np.ndarray, flat: np.ndarray) -> np.ndarray:
        """Eq. 6 of the step: gross, minus the trade cost, minus any holding cost (the
        backtester's order of operations, so rewards and PnL agree bit for bit)."""
        m = self.market
        rates = None if m.rate_flat is None else m.rate_flat[flat]
        reward = target * m.ret_flat[flat] - position_change_cost(target, self._pos,
                                                                  self._costs, rates)
        if self._costs.holds:
            reward -= self._costs.holding_cost(target)
        return reward

    # -- internals ----------------------------------------------------------------------
    def _begin(self, which: np.ndarray) -> None:
        """Start new episodes in the envs ``which`` (bool (N,))."""
        k = int(which.sum())
        if self.eval_mode:
            self._bar = np.where(which, 0, self._bar)
        elif self.members == 1:
            flat = self._starts[self._np_random.integers(0, len(self._starts), size=k)]
            bar = self._bar.copy()
            pair = self._pair.copy()
            bar[which] = flat // self.market.n_pairs
            pair[which] = flat % self.market.n_pairs
            self._bar, self._pair = bar, pair
        else:  # each member's block draws from its own generator, as an env alone
            bar, pair = self._bar.copy(), self._pair.copy()
            size = self.num_envs // self.members
            for rng, block in zip(self._member_rngs, range(0, self.num_envs, size),
                                  strict=True):
                part = which[block:block + size]
                flat = self._starts[rng.integers(0, len(self._starts), size=int(part.sum()))]
                rows = np.flatnonzero(part) + block
                bar[rows] = flat // self.market.n_pairs
                pair[rows] = flat % self.market.n_pairs
            self._bar, self._pair = bar, pair
        self._t = np.where(which, 0, self._t)
        self._pos = np.where(which, 0, self._pos).astype(self._dtype)

    def _obs(self) -> dict[str, np.ndarray]:
        flat = self._bar * self.market.n_pairs + self._pair
        if self._paper:
            onehot = self._eye[self._pos]
        else:                  # the held position is always one of the levels
            onehot = self._eye[self._rows[np.searchsorted(self._levels, self._pos)]]
        return {"features": self.market.feat_flat[flat], "position": onehot}


class TradingEnv(gymnasium.Env):
    """One trading env over one pair (see the module docstring for obs/actions/reward).

    ``pair``: a pair index or name to trade, or None to draw a pair at every reset.
    ``evaluation=True`` runs the pair over the whole split from its first bar instead of
    random windows of ``episode_length`` bars. After ``truncated`` call ``reset()``.
    ``synthetic=True`` (or a preset name) with no panel: the SYNTHETIC market (see the
    module docstring). ``render_mode="rgb_array"``: ``render()`` returns an (H, W, 3) uint8
    picture of the episode so far (price over the positions, :mod:`tradelab.envs.render`).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(self, panel: MarketPanel | str | Path | None = None,
                 config: EnvConfig | None = None, pair: int | str | None = None,
                 evaluation: bool = False, render_mode: str | None = None,
                 synthetic: bool | str = False, **overrides: Any) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode {render_mode!r}: the trading env renders "
                             f"{self.metadata['render_modes']} or None")
        panel = _resolve_panel(panel, synthetic)
        config = config or EnvConfig()
        if overrides:
            config = replace(config, **overrides)
        if isinstance(pair, str):
            if pair not in panel.pairs:
                raise ValueError(f"pair {pair!r} is not in the panel: {list(panel.pairs)}")
            pair = panel.pairs.index(pair)
        if pair is not None:
            if not 0 <= int(pair) < panel.n_pairs:
                raise ValueError(f"pair index {pair} out of range 0..{panel.n_pairs - 1}")
            pidx = int(pair)
            panel = MarketPanel(
                timestamps=panel.timestamps, pairs=(panel.pairs[pidx],),
                close=panel.close[:, [pidx]], features=panel.features[:, [pidx]],
                returns=panel.returns[:, [pidx]], available=panel.available[:, [pidx]],
                train_end=panel.train_end, timeframe=panel.timeframe,
                shift_minutes=panel.shift_minutes, synthetic=panel.synthetic,
                meta=dict(panel.meta), bar_range=None if panel.bar_range is None
                else panel.bar_range[:, [pidx]])
        self._pair_offset = 0 if pair is None else int(pair)
        self._vec = (TradingVectorEnv.evaluation(panel, config.split, config) if evaluation
                     else TradingVectorEnv(panel, 1, config))
        if evaluation and self._vec.num_envs != 1:
            raise ValueError("TradingEnv(evaluation=True) needs a pair")
        self.config = config
        self.observation_space = _observation_space(panel, len(config.position_levels))
        self.action_space = spaces.Discrete(len(config.position_levels))
        self.render_mode = render_mode
        self._history: tuple[int, int, list[float]] = (0, 0, [])  # first bar, pair, positions

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        # Each episode's draw comes from gymnasium's (seeded) generator: same seed, same
        # episodes.
        self._vec._np_random = np.random.default_rng(int(self.np_random.integers(2**63 - 1)))
        obs, info = self._vec.reset()
        self._history = (int(info["bar"][0]) - self._vec.market.offset, int(info["pair"][0]),
                         [])
        return self._one(obs), self._one_info(info)

    def step(self, action):
        a = np.asarray([int(action)])
        obs, reward, terminated, truncated, info = self._vec.step(a)
        if truncated[0]:
            obs = info.pop("final_obs")
            info.pop("_final_obs")
        self._history[2].append(info["position"][0].item())
        info = self._one_info(info)
        return self._one(obs), float(reward[0]), bool(terminated[0]), bool(truncated[0]), info

    def render(self) -> np.ndarray | None:
        """``render_mode="rgb_array"``: (160, 480, 3) uint8, the close price of the episode's
        bars so far over a background coloured by the side of the position held after each
        bar (green long, red short, white flat); None without a render mode."""
        if self.render_mode is None:
            return None
        from tradelab.envs.render import draw_episode

        first, pair, held = self._history
        m = self._vec.market
        start = m.offset + first
        n = max(len(held), 1)
        close = self._vec.panel.close[start:start + n, pair]
        pos = np.sign(np.asarray(held if held else [0])).astype(np.int8)[:len(close)]
        return draw_episode(close, pos)

    @staticmethod
    def _one(obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {k: v[0] for k, v in obs.items()}

    def _one_info(self, info: dict) -> dict:
        out = {k: (v[0].item() if isinstance(v, np.ndarray) else v) for k, v in info.items()}
        out["pair"] = out["pair"] + self._pair_offset
        return out


def rollout_positions(env: TradingVectorEnv,
                      policy: Callable[[dict, dict], np.ndarray]) -> np.ndarray:
    """Run an evaluation env once over its split and return the positions (T_split, P) int8
    (float64 with fractional ``EnvConfig.position_levels``; row = split bar, column =
    pair), ready for :func:`backtests.engine.backtest` with
    ``panel.split(split).returns``. ``policy(obs, info) -> actions (P,)`` sees the info
    of the previous call (``episode_start`` tells where to reset a recurrent state).

    Loops over bars (a policy is sequential) but not over pairs.
    """
    if not env.eval_mode:
        raise ValueError("rollout_positions needs TradingVectorEnv.evaluation(...)")
    m = env.market
    positions = np.zeros((m.n_bars, m.n_pairs),
                         np.float64 if env.config.fractional else np.int8)
    obs, info = env.reset()
    for _ in range(m.n_bars):
        obs, _, _, trunc, info = env.step(policy(obs, info))
        positions[info["bar"] - m.offset, info["pair"]] = info["position"]
        if trunc.all():
            break
    return positions


def _register() -> None:
    if "tradelab/Trading-v0" not in gymnasium.registry:
        gymnasium.register(id="tradelab/Trading-v0", entry_point="tradelab.envs.trading:TradingEnv",
                           vector_entry_point="tradelab.envs.trading:TradingVectorEnv")


_register()
