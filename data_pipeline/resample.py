"""Candles -> bars of a larger timeframe, shifted by k minutes from the hour.

Bars of timeframe T with shift k cover ``[n*T + k, (n+1)*T + k)`` minutes from the epoch,
e.g. ``[HH:00+k, HH:00+k+60min)`` for hourly bars, and are labelled by their open time.
Open/high/low/close/volume are first/max/min/last/sum of the source candles.

**Incomplete bars are dropped**: a bar is kept only when every source candle in it exists
(60 minutes of 1m data, or 12 candles of 5m data, for an hourly bar). A hole in the
history (exchange outage, late listing) therefore removes the bars that touch it; the
feature builder sees those bars as missing and marks them unavailable.

Source bar size rule: the source candles (size s minutes, aligned to multiples of s from the
epoch) must tile the target bars, so s must divide both T and k. 1m data allows any shift,
5m data only multiples of 5; anything else raises ``ValueError`` naming the fix.

:func:`resample_all_shifts` builds many shifts in one pass: the candles are laid on a dense
(rows = T-bars, cols = candles in a bar) grid; running max/min/sum along each row from the
left (prefix) and from the right (suffix) make every shifted bar the combination of one
row's suffix and the next row's prefix, so each extra shift costs O(number of bars).
"""

from __future__ import annotations

import logging
from collections.abc import Iterable

import numpy as np
import pandas as pd

from data_pipeline.timeframes import timeframe_minutes

log = logging.getLogger(__name__)

BAR_COLUMNS: tuple[str, ...] = ("timestamp", "open", "high", "low", "close", "volume")
_NS_PER_MIN = 60_000_000_000


def _timestamps_minutes(df: pd.DataFrame) -> np.ndarray:
    """Epoch minutes (int64) of the ``timestamp`` column (tz-aware UTC or naive UTC)."""
    if "timestamp" not in df.columns:
        raise ValueError("candle frame has no 'timestamp' column "
                         f"(columns: {list(df.columns)})")
    ts = pd.to_datetime(df["timestamp"], utc=True)
    ns = np.asarray(ts.dt.tz_convert(None).astype("datetime64[ns]")).view("int64")
    if (ns % _NS_PER_MIN).any():
        raise ValueError("candle timestamps must be whole minutes")
    return ns // _NS_PER_MIN


def _values(df: pd.DataFrame) -> tuple[np.ndarray, ...]:
    missing = [c for c in BAR_COLUMNS[1:] if c not in df.columns]
    if missing:
        raise ValueError(f"candle frame lacks columns {missing}")
    return tuple(np.asarray(df[c], dtype=np.float64) for c in BAR_COLUMNS[1:])


def source_minutes(minutes: np.ndarray, source_timeframe: str | None = None) -> int:
    """Bar size s (minutes) of sorted epoch-minute timestamps: given, or the gcd of their
    spacing. Checks the timestamps are sorted, unique and on the s-minute grid."""
    if len(minutes) > 1:
        d = np.diff(minutes)
        if (d <= 0).any():
            i = int(np.flatnonzero(d <= 0)[0]) + 1
            raise ValueError(f"candle timestamps must be sorted and unique (row {i})")
    if source_timeframe is not None:
        s = timeframe_minutes(source_timeframe)
    elif len(minutes) > 1:
        s = int(np.gcd.reduce(np.diff(minutes)))
    else:
        s = 1
    if len(minutes) and (minutes % s).any():
        i = int(np.flatnonzero(minutes % s)[0])
        raise ValueError(f"candle row {i} is not on the {s}m grid (timestamps must be multiples "
                         f"of {s} minutes from the epoch)")
    return s


def check_shift(source_min: int, timeframe: str, shift_minutes: int) -> int:
    """Validate that source bars of ``source_min`` minutes can build ``timeframe`` bars shifted
    by ``shift_minutes``; returns the target bar size in minutes."""
    t = timeframe_minutes(timeframe)
    k = int(shift_minutes)
    if abs(k) >= t:
        raise ValueError(f"shift of {k} minutes is not smaller than one {timeframe} bar")
    if t % source_min:
        raise ValueError(f"{timeframe} bars cannot be built from {source_min}m candles: "
                         f"{source_min} does not divide {t} minutes")
    if k % source_min:
        raise ValueError(
            f"a shift of {k} minutes needs candles whose size divides {k}: the data is "
            f"{source_min}m (use 1m data{', or 5m' if k % 5 == 0 else ''} for this shift)")
    return t


def _frame(labels_min: np.ndarray, o, h, lo, c, v) -> pd.DataFrame:
    ts = pd.to_datetime(labels_min.astype(np.int64) * _NS_PER_MIN, utc=True)
    return pd.DataFrame({"timestamp": ts, "open": o, "high": h, "low": lo, "close": c,
                         "volume": v})


def resample(df: pd.DataFrame, timeframe: str = "1h", shift_minutes: int = 0,
             source_timeframe: str | None = None) -> pd.DataFrame:
    """Bars of ``timeframe`` shifted by ``shift_minutes`` from candles ``df``.

    Args:
        df: candles with columns timestamp (UTC), open, high, low, close, volume, sorted.
        timeframe: target bar size, e.g. '1h'.
        shift_minutes: k; bars are ``[n*T + k, (n+1)*T + k)``. Must be a multiple of the
            source bar size (any k for 1m data).
        source_timeframe: bar size of ``df``; inferred from the spacing when None.

    Returns:
        Complete bars only (incomplete ones are dropped), columns :data:`BAR_COLUMNS`,
        timestamp = bar open time (datetime64[ns, UTC]).
    """
    m = _timestamps_minutes(df)
    s = source_minutes(m, source_timeframe)
    t = check_shift(s, timeframe, shift_minutes)
    k = int(shift_minutes)
    if len(m) == 0:
        return _frame(np.zeros(0, np.int64), *([np.zeros(0)] * 5))
    o, h, lo, c, v = _values(df)
    bar = (m - k) // t
    starts = np.flatnonzero(np.r_[True, bar[1:] != bar[:-1]])
    ends = np.r_[starts[1:], len(m)]
    keep = (ends - starts) == t // s
    out = _frame((bar[starts] * t + k)[keep], o[starts][keep],
                 np.maximum.reduceat(h, starts)[keep], np.minimum.reduceat(lo, starts)[keep],
                 c[ends - 1][keep], np.add.reduceat(v, starts)[keep])
    log.debug("resample %s k=%+d: %d bars, %d incomplete dropped", timeframe, k, len(out),
              int((~keep).sum()))
    return out


def resample_all_shifts(df: pd.DataFrame, timeframe: str = "1h",
                        shifts: Iterable[int] = range(-15, 16),
                        source_timeframe: str | None = None) -> dict[int, pd.DataFrame]:
    """All shifted bar series of ``df`` in one pass (same result as :func:`resample` per k).

    Cost: one scatter onto a dense grid plus six running reductions over the candles, then
    O(number of bars) per shift. Volumes are sums in a different order than a left-to-right
    sum, so they agree with :func:`resample` to ~1e-15 relative, prices exactly.

    Returns:
        ``{k: bars}`` for every k in ``shifts``.
    """
    shifts = [int(k) for k in shifts]
    m = _timestamps_minutes(df)
    s = source_minutes(m, source_timeframe)
    t = 0
    for k in shifts:
        t = check_shift(s, timeframe, k)
    if len(m) == 0 or not shifts:
        return {k: resample(df, timeframe, k, source_timeframe) for k in shifts}
    o, h, lo, c, v = _values(df)
    n = t // s  # candles per bar = grid columns
    m0 = (m[0] // t) * t
    rows = int((m[-1] // t) * t - m0) // t + 2  # one spare row: shifted bars reach into it
    idx = (m - m0) // s
    size = rows * n

    def grid(values: np.ndarray, fill: float) -> np.ndarray:
        g = np.full(size, fill)
        g[idx] = values
        return g.reshape(rows, n)

    g_open, g_close = grid(o, np.nan), grid(c, np.nan)
    g_high, g_low = grid(h, -np.inf), grid(lo, np.inf)
    g_vol = grid(v, 0.0)
    g_cnt = np.zeros(size, np.int32)
    g_cnt[idx] = 1
    g_cnt = g_cnt.reshape(rows, n)

    # Prefix (from the row start) and suffix (to the row end) running reductions.
    pre_h = np.maximum.accumulate(g_high, axis=1)
    suf_h = np.maximum.accumulate(g_high[:, ::-1], axis=1)[:, ::-1]
    pre_l = np.minimum.accumulate(g_low, axis=1)
    suf_l = np.minimum.accumulate(g_low[:, ::-1], axis=1)[:, ::-1]
    pre_v = np.cumsum(g_vol, axis=1)
    suf_v = np.cumsum(g_vol[:, ::-1], axis=1)[:, ::-1]
    pre_n = np.cumsum(g_cnt, axis=1)
    suf_n = np.cumsum(g_cnt[:, ::-1], axis=1)[:, ::-1]

    row_start = m0 + np.arange(rows, dtype=np.int64) * t
    out: dict[int, pd.DataFrame] = {}
    for k in shifts:
        j = (k // s) % n  # column where the shifted bar opens
        if j == 0:
            cnt, hi, low = suf_n[:, 0], suf_h[:, 0], suf_l[:, 0]
            vol, op, cl = suf_v[:, 0], g_open[:, 0], g_close[:, n - 1]
            lab = row_start
        else:  # suffix of row r from column j + prefix of row r+1 up to column j-1
            cnt = suf_n[:-1, j] + pre_n[1:, j - 1]
            hi = np.maximum(suf_h[:-1, j], pre_h[1:, j - 1])
            low = np.minimum(suf_l[:-1, j], pre_l[1:, j - 1])
            vol = suf_v[:-1, j] + pre_v[1:, j - 1]
            op, cl = g_open[:-1, j], g_close[1:, j - 1]
            lab = row_start[:-1] + j * s
        keep = cnt == n
        out[k] = _frame(lab[keep], op[keep], hi[keep], low[keep], cl[keep], vol[keep])
    return out
