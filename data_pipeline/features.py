"""Bars of several pairs -> a :class:`~data_pipeline.panel.MarketPanel` of z-scored features.

Features (paper III-A-1), per pair and bar t, from consecutive bars t-1 and t only:

- ``high_pct = H_t / H_{t-1} - 1``, ``low_pct = L_t / L_{t-1} - 1``,
  ``close_pct = C_t / C_{t-1} - 1``;
- z-scored with a per-pair, per-feature mean and standard deviation fitted on the training
  bars only (bar open time before ``train_end``, default 2021-03-15 00:00 UTC);
- clipped to ``[-clip, +clip]`` standard deviations, default :data:`DEFAULT_CLIP` = 5. Crypto
  returns are heavy-tailed; the bound keeps a single crash bar from dominating the inputs
  of the network while leaving 99.9% of ordinary bars untouched.

The fitted :class:`FeatureStats` are saved next to the panel (JSON) so that shifted series
and test data are normalised with the training statistics of the *unshifted* data.

Alignment: all pairs share one grid of bars from the earliest to the latest bar. A bar is
*available* when bars t-1, t and t+1 of the pair all exist: t-1 because a feature is never
computed across a hole (the bar after a hole or the first bar of a pair is unavailable),
t+1 because the return ``C_{t+1}/C_t - 1`` needs it. Unavailable bars have features and
returns 0 (see :mod:`data_pipeline.panel`).

No look-ahead: feature values at t depend on bars t-1 and t and the (frozen) training
statistics only; returns at t on bars t and t+1. Note that fitting the statistics uses the
whole training period, as in the paper; test bars never influence them.

See docs/market-data.md.
"""

from __future__ import annotations

import json
import logging
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from data_pipeline.atomic import write_text_atomic
from data_pipeline.panel import FEATURE_NAMES, MarketPanel
from data_pipeline.timeframes import timeframe_minutes

log = logging.getLogger(__name__)

DEFAULT_SPLIT = "2021-03-15 00:00"
DEFAULT_CLIP = 5.0
_NS_PER_MIN = 60_000_000_000


def to_datetime64(value) -> np.datetime64:
    """A date (str, datetime, Timestamp, datetime64; naive means UTC) -> datetime64[ns] UTC."""
    ts = pd.Timestamp(value)
    if ts.tzinfo is not None:
        ts = ts.tz_convert("UTC").tz_localize(None)
    return np.datetime64(ts.as_unit("ns").to_datetime64(), "ns")


@dataclass(frozen=True)
class FeatureStats:
    """Per-pair training mean and std of each feature (raw percentage changes, as fractions).

    Attributes:
        pairs: P pair names; rows of ``mean``/``std``.
        features: F feature names (columns).
        mean, std: P x F nested lists of floats.
        n_train: P counts of training bars each pair's statistics were fitted on.
        train_end: ISO timestamp (UTC) of the split: fitted on bars opening before it.
        timeframe, shift_minutes: the bars the statistics were fitted on (shift 0 normally).
        clip: the bound applied to z-scores.
    """

    pairs: tuple[str, ...]
    features: tuple[str, ...]
    mean: list[list[float]]
    std: list[list[float]]
    n_train: list[int]
    train_end: str
    timeframe: str = "1h"
    shift_minutes: int = 0
    clip: float = DEFAULT_CLIP

    def arrays(self, pairs: tuple[str, ...] | list[str]) -> tuple[np.ndarray, np.ndarray]:
        """(mean, std) as (P, F) float64 arrays in the order of ``pairs``."""
        missing = [p for p in pairs if p not in self.pairs]
        if missing:
            raise ValueError(f"feature statistics have no entry for {missing} (fitted on "
                             f"{list(self.pairs)}); rebuild the unshifted features with "
                             "these pairs")
        rows = [self.pairs.index(p) for p in pairs]
        return np.asarray(self.mean)[rows], np.asarray(self.std)[rows]

    def to_dict(self) -> dict:
        d = asdict(self)
        d["pairs"], d["features"] = list(self.pairs), list(self.features)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> FeatureStats:
        return cls(pairs=tuple(d["pairs"]), features=tuple(d["features"]),
                   mean=[list(map(float, r)) for r in d["mean"]],
                   std=[list(map(float, r)) for r in d["std"]],
                   n_train=[int(n) for n in d["n_train"]], train_end=str(d["train_end"]),
                   timeframe=str(d.get("timeframe", "1h")),
                   shift_minutes=int(d.get("shift_minutes", 0)),
                   clip=float(d.get("clip", DEFAULT_CLIP)))

    def save(self, path: str | Path) -> Path:
        """Write JSON atomically (temp file + rename)."""
        return write_text_atomic(path, json.dumps(self.to_dict(), indent=2))

    @classmethod
    def load(cls, path: str | Path) -> FeatureStats:
        path = Path(path)
        if not path.exists():
            raise FileNotFoundError(f"no feature statistics at {path}; build the unshifted "
                                    "features first with `tradelab data build`")
        try:
            return cls.from_dict(json.loads(path.read_text()))
        except (KeyError, TypeError, json.JSONDecodeError) as exc:
            raise ValueError(f"feature statistics file {path} is malformed: {exc}") from exc


def stats_path(panel_file: str | Path) -> Path:
    """The statistics JSON stored next to a panel: ``1h_shift+0.npz -> 1h_shift+0.stats.json``."""
    p = Path(panel_file)
    return p.with_name(p.stem + ".stats.json")


def _grid(bars: dict[str, pd.DataFrame], timeframe: str):
    """Common bar grid (epoch minutes) and (T, P) high/low/close arrays, NaN where missing."""
    t = timeframe_minutes(timeframe)
    mins: dict[str, np.ndarray] = {}
    for pair, df in bars.items():
        if len(df) == 0:
            raise ValueError(f"no bars for {pair}: drop the pair or fetch its data")
        ts = pd.to_datetime(df["timestamp"], utc=True).dt.tz_convert(None)
        m = np.asarray(ts.astype("datetime64[ns]")).view("int64") // _NS_PER_MIN
        if len(m) > 1 and (np.diff(m) <= 0).any():
            raise ValueError(f"bars of {pair} are not sorted and unique by timestamp")
        mins[pair] = m
    phases = {p: set(np.unique(m % t).tolist()) for p, m in mins.items()}
    all_phases = set().union(*phases.values())
    if len(all_phases) != 1:
        raise ValueError(f"bars are not on one {timeframe} grid (offsets from the bar "
                         f"boundary in minutes: {phases}); resample all pairs with the same "
                         "timeframe and shift")
    steps = [int(np.diff(m).min()) for m in mins.values() if len(m) > 1]
    if steps and min(steps) != t:
        raise ValueError(f"bars are {min(steps)} minutes apart at the closest, not one "
                         f"{timeframe} bar: pass the bars' timeframe to build_panel")
    start = min(int(m[0]) for m in mins.values())
    stop = max(int(m[-1]) for m in mins.values())
    n_bars = (stop - start) // t + 1
    shape = (n_bars, len(bars))
    high, low, close = (np.full(shape, np.nan) for _ in range(3))
    for j, (pair, df) in enumerate(bars.items()):
        row = (mins[pair] - start) // t
        high[row, j] = np.asarray(df["high"], np.float64)
        low[row, j] = np.asarray(df["low"], np.float64)
        close[row, j] = np.asarray(df["close"], np.float64)
    grid_min = start + np.arange(n_bars, dtype=np.int64) * t
    shift = int(next(iter(all_phases)))
    shift = shift - t if shift > t // 2 else shift  # e.g. 55 -> -5 for hourly bars
    return grid_min, high, low, close, shift


def raw_features(high: np.ndarray, low: np.ndarray, close: np.ndarray):
    """Percentage changes between consecutive bars and their validity.

    Args:
        high, low, close: (T, P) prices, NaN where the bar is missing.

    Returns:
        x: (T, P, F) float64 raw features (NaN where invalid); valid: (T, P) bool, bars t-1
        and t both exist.
    """
    exists = ~np.isnan(close)
    valid = np.zeros_like(exists)
    valid[1:] = exists[1:] & exists[:-1]
    x = np.full(close.shape + (len(FEATURE_NAMES),), np.nan)
    with np.errstate(invalid="ignore"):
        for f, arr in enumerate((high, low, close)):  # order of FEATURE_NAMES
            x[1:, :, f] = arr[1:] / arr[:-1] - 1.0
    x[~valid] = np.nan
    return x, valid


def bar_ranges(high: np.ndarray, low: np.ndarray, close: np.ndarray) -> np.ndarray:
    """(T, P) relative range (H_t - L_t) / C_t of each bar (a fraction: 0.01 = 1 %), known at
    bar t's close; where a pair has no bar (NaN), its last known range, and 0 before its
    first bar (:attr:`MarketPanel.bar_range`). A bar whose high is below its low (bad
    data) counts as range 0."""
    with np.errstate(invalid="ignore", divide="ignore"):
        r = (high - low) / close
    r = np.where(np.isfinite(r), np.maximum(r, 0.0), np.nan)
    missing = np.isnan(r)
    if missing.any():                                  # forward fill along bars, per pair
        idx = np.where(~missing, np.arange(len(r))[:, None], 0)
        np.maximum.accumulate(idx, axis=0, out=idx)
        r = np.take_along_axis(r, idx, axis=0)
        r[np.isnan(r)] = 0.0
    return r


def fit_stats(x: np.ndarray, valid: np.ndarray, train: np.ndarray, pairs: tuple[str, ...],
              train_end: np.datetime64, timeframe: str, shift_minutes: int,
              clip: float) -> FeatureStats:
    """Mean/std of raw features ``x`` (T, P, F) over valid training bars ``train`` (T,)."""
    use = valid & train[:, None]
    n = use.sum(axis=0)
    bad = [p for p, k in zip(pairs, n, strict=True) if k < 2]
    if bad:
        raise ValueError(f"pairs {bad} have fewer than 2 training bars before {train_end}: "
                         "feature statistics cannot be fitted; move the split date "
                         "(--split-date) or drop these pairs")
    xz = np.where(use[..., None], x, 0.0)
    mean = xz.sum(axis=0) / n[:, None]
    var = (np.where(use[..., None], x - mean, 0.0) ** 2).sum(axis=0) / n[:, None]
    std = np.sqrt(var)
    std = np.where(std > 0, std, 1.0)  # a constant feature stays 0 after z-scoring
    return FeatureStats(pairs=tuple(pairs), features=FEATURE_NAMES, mean=mean.tolist(),
                        std=std.tolist(), n_train=[int(k) for k in n],
                        train_end=str(train_end), timeframe=timeframe,
                        shift_minutes=shift_minutes, clip=float(clip))


def build_panel(bars: dict[str, pd.DataFrame], train_end=DEFAULT_SPLIT,
                stats: FeatureStats | None = None, clip: float | None = None, *,
                timeframe: str = "1h", synthetic: bool = False,
                meta: dict | None = None) -> tuple[MarketPanel, FeatureStats]:
    """Align bars of several pairs on one grid and compute z-scored, clipped features.

    Args:
        bars: pair -> bars (timestamp, open, high, low, close, volume), one timeframe and
            shift for all pairs, e.g. from :func:`data_pipeline.resample.resample`.
        train_end: split date; statistics are fitted on bars opening before it.
        stats: training statistics to apply (shifted or test data); fitted here when None.
        clip: z-score bound; default ``stats.clip`` or :data:`DEFAULT_CLIP`.
        timeframe: the bars' size.
        synthetic: mark the panel as coming from the synthetic market.
        meta: extra provenance stored in the panel.

    Returns:
        (panel, stats) where stats are the ones used (fitted or given).
    """
    if not bars:
        raise ValueError("no pairs to build a panel from")
    pairs = tuple(bars)
    end = to_datetime64(train_end)
    grid_min, high, low, close, shift = _grid(bars, timeframe)
    timestamps = (grid_min * _NS_PER_MIN).astype("datetime64[ns]")
    x, valid = raw_features(high, low, close)
    if stats is None:
        stats = fit_stats(x, valid, timestamps < end, pairs, end, timeframe, shift,
                          DEFAULT_CLIP if clip is None else clip)
    bound = stats.clip if clip is None else float(clip)
    mean, std = stats.arrays(pairs)

    exists = ~np.isnan(close)
    available = valid.copy()
    available[:-1] &= exists[1:]
    available[-1] = False
    z = np.clip((x - mean[None]) / std[None], -bound, bound)
    features = np.where(available[..., None], z, 0.0).astype(np.float32)
    with np.errstate(invalid="ignore"):
        nxt = np.empty_like(close)
        nxt[:-1], nxt[-1] = close[1:], np.nan
        returns = np.where(available, nxt / close - 1.0, 0.0)
    panel_meta = {"clip": bound, "stats_train_end": stats.train_end,
                  "stats_shift_minutes": stats.shift_minutes, **(meta or {})}
    panel = MarketPanel(timestamps=timestamps, pairs=pairs, close=close, features=features,
                        returns=returns, available=available, train_end=end,
                        timeframe=timeframe, shift_minutes=shift, synthetic=synthetic,
                        meta=panel_meta, bar_range=bar_ranges(high, low, close))
    log.debug("panel %s shift %+d: %d bars x %d pairs, %.1f%% available", timeframe, shift,
              panel.n_bars, panel.n_pairs, 100 * available.mean())
    return panel, stats
