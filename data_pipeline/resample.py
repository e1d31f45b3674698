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
grid (candle-in-bar x bar); running max/min/sum over each bar from its start (prefix) and
to its end (suffix) make every shifted bar the combination of one bar's suffix and the next
bar's prefix, so each extra shift costs O(number of bars).

See docs/market-data.md.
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
    ts = df["timestamp"]
    if isinstance(ts.dtype, pd.DatetimeTZDtype):
        ns = ts.to_numpy(dtype="datetime64[ns]").view("int64")  # UTC epoch, no copy
    else:
        ts = pd.to_datetime(ts, utc=True)
        ns = np.asarray(ts.dt.tz_convert(None).astype("datetime64[ns]")).view("int64")
    m = ns // _NS_PER_MIN
    if (m * _NS_PER_MIN != ns).any():
        raise ValueError("candle timestamps must be whole minutes")
    return m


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
    if s > 1 and len(minutes) and (minutes % s).any():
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
    # From datetime64 directly: converting int64 through to_datetime is far slower.
    ts = pd.DatetimeIndex((labels_min.astype(np.int64) * _NS_PER_MIN).view("datetime64[ns]"))
    ts = ts.tz_localize("UTC")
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


def _running(op: np.ufunc, g: np.ndarray, keep_cols, reverse: bool = False) -> dict:
    """Running ``op`` over the candles of every bar, ``g`` being (n candles, bars): from
    column 0 forward, or from column n-1 backward when ``reverse``; returns {c: (bars,)} at
    the columns in ``keep_cols``. A loop over the n columns of a bar, each step vectorised
    over all bars (faster than ``op.accumulate(axis=0)``, which numpy does not vectorise
    well)."""
    keep = sorted(set(keep_cols))
    if not keep:
        return {}
    n = g.shape[0]
    order = range(n - 1, keep[0] - 1, -1) if reverse else range(keep[-1] + 1)
    # One buffer for all kept columns: many separate ~MB arrays would each be a fresh mmap
    # (page faults) and cost more than the reductions themselves.
    buf = np.empty((len(keep), g.shape[1]), g.dtype)
    slot = {c: i for i, c in enumerate(keep)}
    acc = g[order[0]].copy()
    for c in order:
        if c != order[0]:
            op(acc, g[c], out=acc)
        if c in slot:
            buf[slot[c]] = acc
    return {c: buf[i] for c, i in slot.items()}


def resample_all_shifts(df: pd.DataFrame, timeframe: str = "1h",
                        shifts: Iterable[int] = range(-15, 16),
                        source_timeframe: str | None = None) -> dict[int, pd.DataFrame]:
    """All shifted bar series of ``df`` in one pass (same result as :func:`resample` per k).

    Cost: a scatter onto a dense grid and running max/min/sum over the candles of each bar,
    then O(number of bars) per shift. Volumes are sums in a different order than a left-to-right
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
    n = t // s  # candles per bar
    m0 = (m[0] // t) * t
    rows = int((m[-1] // t) * t - m0) // t + 2  # one spare bar: shifted bars reach into it
    # Column-major grid (n, rows): grid[c, r] is candle c of bar r. Running reductions then
    # go along axis 0 over contiguous rows of length `rows` (vectorised across bars).
    off = m - m0
    row = off // t
    col = off - row * t
    idx = (col if s == 1 else col // s) * rows + row
    size = rows * n

    def grid(values: np.ndarray, fill: float) -> np.ndarray:
        g = np.full(size, fill)
        g[idx] = values
        return g.reshape(n, rows)

    g_open, g_close = grid(o, np.nan), grid(c, np.nan)
    g_high, g_low = grid(h, -np.inf), grid(lo, np.inf)
    g_vol = grid(v, 0.0)
    present = np.zeros(size, bool)
    present[idx] = True
    miss_col, miss_row = np.divmod(np.flatnonzero(~present), rows)

    # Prefix (bar start .. c) and suffix (c .. bar end) reductions, kept only at the columns
    # the requested shifts need: the bar opening at column j is suffix(j) of bar r plus
    # prefix(j-1) of bar r+1.
    cols = sorted({(k // s) % n for k in shifts})
    pre_cols = {j - 1 for j in cols if j > 0}
    pre_h, suf_h = _running(np.maximum, g_high, pre_cols), _running(np.maximum, g_high, cols, True)
    pre_l, suf_l = _running(np.minimum, g_low, pre_cols), _running(np.minimum, g_low, cols, True)
    pre_v, suf_v = _running(np.add, g_vol, pre_cols), _running(np.add, g_vol, cols, True)

    row_start = m0 + np.arange(rows, dtype=np.int64) * t
    out: dict[int, pd.DataFrame] = {}
    for k in shifts:
        j = (k // s) % n  # column where the shifted bar opens
        if j == 0:
            hi, low, vol = suf_h[0], suf_l[0], suf_v[0]
            op, cl = g_open[0], g_close[n - 1]
            lab, n_bars = row_start, rows
            bad = miss_row
        else:
            hi = np.maximum(suf_h[j][:-1], pre_h[j - 1][1:])
            low = np.minimum(suf_l[j][:-1], pre_l[j - 1][1:])
            vol = suf_v[j][:-1] + pre_v[j - 1][1:]
            op, cl = g_open[j, :-1], g_close[j - 1, 1:]
            lab, n_bars = row_start[:-1] + j * s, rows - 1
            bad = miss_row - (miss_col < j)  # a missing candle before j spoils the bar before
        keep = np.ones(n_bars, bool)
        bad = bad[(bad >= 0) & (bad < n_bars)]
        keep[bad] = False  # incomplete bars are dropped
        out[k] = _frame(lab[keep], op[keep], hi[keep], low[keep], cl[keep], vol[keep])
    return out
