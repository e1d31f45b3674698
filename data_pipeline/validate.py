"""The candle schema and its validation, shared by the store, the importer and the downloader.

A candle frame has exactly the columns :data:`CANDLE_COLUMNS`:

- ``timestamp``: bar open time, ``datetime64[ns, UTC]``;
- ``open``, ``high``, ``low``, ``close``: prices, float64, finite and > 0;
- ``volume``: base-asset volume, float64, finite and >= 0.

Rows are sorted and unique by timestamp, and every timestamp lies on the timeframe grid
(a multiple of the bar size from 1970-01-01 00:00 UTC; weekly bars from Monday 1970-01-05,
as exchanges open them). Holes in the history (exchange outages, late listings) are allowed:
consecutive bars may be any whole number of bars apart, never less than one bar or off-grid.

This module does not import ``tradelab``: :class:`CandleError` is a ``ValueError``, which the
CLI turns into one red line and exit code 2.

See docs/store.md.
"""

from __future__ import annotations

from collections.abc import Callable
from datetime import date

import numpy as np
import pandas as pd

from data_pipeline.timeframes import timeframe_ms

CANDLE_COLUMNS: tuple[str, ...] = ("timestamp", "open", "high", "low", "close", "volume")
PRICE_COLUMNS: tuple[str, ...] = ("open", "high", "low", "close")
VALUE_COLUMNS: tuple[str, ...] = ("open", "high", "low", "close", "volume")
TIMESTAMP_DTYPE = pd.DatetimeTZDtype(unit="ns", tz="UTC")
# A point in time as the store's API takes it: what ``pd.Timestamp`` parses (an ISO string,
# a datetime or pd.Timestamp, a numpy datetime64); naive means UTC.
TimestampLike = str | date | np.datetime64

_NS_PER_MS = 1_000_000
# Weekly bars open on Mondays; 1970-01-01 was a Thursday, so the weekly grid starts 4 days in.
_WEEK_ORIGIN_NS = 4 * 86_400_000 * _NS_PER_MS
# No crypto exchange traded before 2009 (Bitcoin's first block: 2009-01-03). An earlier
# candle is a time column in another unit or an offset (0, 60, 120, ... read as epoch
# seconds is 1970), so it is refused rather than stored as 1970 data.
EARLIEST = pd.Timestamp("2009-01-01", tz="UTC")
_EARLIEST_NS = int(EARLIEST.value)
# A bar opens at or before the present. Later than now + one bar (at least an hour, for
# clocks that disagree) is a time column in local time, the wrong unit, or made up
# (2099): refused, like the years before 2009.
FUTURE_TOLERANCE = pd.Timedelta(hours=1)
# Prices and volumes no market has: BTC quoted in Indonesian rupiah is ~1.6e9, a meme
# token's volume per bar ~1e13. 1e300 is a corrupt or made-up file (and overflows the
# products of the backtest and the features to inf).
MAX_PRICE = 1e12
MAX_VOLUME = 1e20


class CandleError(ValueError):
    """Bad candle data: names the source (file or pair) and the first offending row."""


def grid_origin_ns(timeframe: str) -> int:
    """Epoch nanoseconds of one bar open on the grid of ``timeframe``."""
    return _WEEK_ORIGIN_NS if timeframe.endswith("w") else 0


def epoch_to_ns(values: np.ndarray) -> np.ndarray:
    """Epoch numbers -> int64 nanoseconds, unit detected per value by magnitude.

    Seconds (< 1e11, i.e. before year 5138), milliseconds (< 1e14), microseconds (< 1e17,
    Binance archives since 2025) or nanoseconds. NaN stays NaN-free only if the input is:
    callers check for NaN first. Shape is preserved.
    """
    v = np.asarray(values, dtype=np.float64)
    a = np.abs(v)
    scale = np.where(a < 1e11, 1e9, np.where(a < 1e14, 1e6, np.where(a < 1e17, 1e3, 1.0)))
    # Integers keep exact arithmetic (float64 loses ns precision past 2^53).
    if np.issubdtype(np.asarray(values).dtype, np.integer):
        return np.asarray(values, dtype=np.int64) * scale.astype(np.int64)
    return np.round(v * scale).astype(np.int64)


def normalize_candles(df: pd.DataFrame, source: str = "data") -> pd.DataFrame:
    """Return a copy of ``df`` in the candle schema (columns in order, dtypes fixed).

    ``timestamp`` may be tz-aware datetimes (converted to UTC), naive datetimes (taken as
    UTC) or epoch numbers (s/ms/us/ns, detected by magnitude). Extra columns are dropped,
    the index is kept (error messages name rows by index label). Does not validate values.
    """
    missing = [c for c in CANDLE_COLUMNS if c not in df.columns]
    if missing:
        raise CandleError(
            f"{source}: missing column(s) {', '.join(missing)}; candles need columns "
            f"{', '.join(CANDLE_COLUMNS)}"
        )
    out = pd.DataFrame(index=df.index)
    ts = df["timestamp"]
    if isinstance(ts.dtype, pd.DatetimeTZDtype):
        out["timestamp"] = ts.dt.tz_convert("UTC").astype(TIMESTAMP_DTYPE)
    elif pd.api.types.is_datetime64_dtype(ts.dtype):
        out["timestamp"] = ts.dt.tz_localize("UTC").astype(TIMESTAMP_DTYPE)
    elif pd.api.types.is_numeric_dtype(ts.dtype) and not pd.api.types.is_bool_dtype(ts.dtype):
        raw = ts.to_numpy()
        bad = ~np.isfinite(raw.astype(np.float64))
        if bad.any():
            i = int(np.argmax(bad))
            raise CandleError(f"{source}: row {df.index[i]}: timestamp is missing (NaN)")
        out["timestamp"] = pd.to_datetime(epoch_to_ns(raw), unit="ns", utc=True).astype(
            TIMESTAMP_DTYPE
        )
    else:
        raise CandleError(
            f"{source}: column 'timestamp' has dtype {ts.dtype}; expected datetimes or epoch "
            "numbers (the importer parses text timestamps)"
        )
    for col in VALUE_COLUMNS:
        try:
            out[col] = pd.to_numeric(df[col], errors="raise").astype(np.float64)
        except (ValueError, TypeError) as exc:
            raise CandleError(f"{source}: column {col!r} is not numeric: {exc}") from None
    return out


def _span(ns: int) -> str:
    """Nanoseconds -> a short duration such as '30s' or '1h5m'."""
    c = pd.Timedelta(int(ns), "ns").components
    parts = [f"{v}{u}" for v, u in ((c.days, "d"), (c.hours, "h"), (c.minutes, "m"),
                                    (c.seconds, "s"), (c.milliseconds, "ms")) if v]
    return "".join(parts) or f"{int(ns)}ns"


def _first(mask: np.ndarray) -> int | None:
    return int(np.argmax(mask)) if mask.any() else None


def validate_candles(
    df: pd.DataFrame,
    timeframe: str,
    source: str = "data",
    *,
    offset_ms: int = 0,
    row_label: str = "row",
    now: pd.Timestamp | None = None,
) -> None:
    """Check ``df`` against the candle schema and rules; raise :class:`CandleError` if not.

    Args:
        df: candle frame with columns :data:`CANDLE_COLUMNS` (extra columns are ignored);
            ``timestamp`` must be tz-aware UTC datetimes (any resolution).
        timeframe: bar size, e.g. '1m', '1h'; timestamps must lie on its grid.
        source: what the data is (file path, 'BTC/USDT 1m'), named in the message.
        offset_ms: grid offset, for bars deliberately shifted from the hour.
        row_label: how rows are named in the message ('row', or 'line' for file lines);
            the row is named by ``df``'s index label.
        now: the present (default: the clock), for the rule on future timestamps.

    The message names the first bad row (index label and timestamp), the rule it breaks
    and how many rows break that rule. Rules: no NaN/inf; prices > 0 and at most
    :data:`MAX_PRICE`; volume >= 0 and at most :data:`MAX_VOLUME`; high >= max(open,
    close); low <= min(open, close); no timestamp before :data:`EARLIEST` (2009: a unit
    mix-up) or after ``now`` + max(one bar, :data:`FUTURE_TOLERANCE`); timestamps strictly
    increasing (sorted, no duplicates); each timestamp on the grid (holes of whole bars
    are fine).

    This is the one validator of every way candles enter: the importer (each file and the
    files combined), the store's writes and reads, the Binance archive and the
    downloader's answers (through the store's write).
    """
    bar_ns = timeframe_ms(timeframe) * _NS_PER_MS
    missing = [c for c in CANDLE_COLUMNS if c not in df.columns]
    if missing:
        raise CandleError(
            f"{source}: missing column(s) {', '.join(missing)}; candles need columns "
            f"{', '.join(CANDLE_COLUMNS)}"
        )
    ts_col = df["timestamp"]
    if not isinstance(ts_col.dtype, pd.DatetimeTZDtype) or str(ts_col.dtype.tz) != "UTC":
        raise CandleError(
            f"{source}: column 'timestamp' has dtype {ts_col.dtype}; expected tz-aware UTC "
            "datetimes, e.g. datetime64[ns, UTC] (data_pipeline.validate.normalize_candles "
            "converts epoch numbers and naive datetimes)"
        )
    n = len(df)
    if n == 0:
        return
    nat = ts_col.isna().to_numpy()
    ts = ts_col.astype(TIMESTAMP_DTYPE).to_numpy(dtype="datetime64[ns]").view(np.int64)
    values = np.empty((n, len(VALUE_COLUMNS)), dtype=np.float64)
    for j, col in enumerate(VALUE_COLUMNS):
        try:
            values[:, j] = df[col].to_numpy(dtype=np.float64, na_value=np.nan)
        except (ValueError, TypeError):
            raise CandleError(f"{source}: column {col!r} is not numeric") from None
    o, h, lo, c, v = values.T

    nonfinite = ~np.isfinite(values)
    # Each rule: (mask of bad rows, description of the first bad row at position i).
    def describe_nan(i: int) -> str:
        if nat[i]:
            return "timestamp is missing (NaT)"
        cols = [VALUE_COLUMNS[j] for j in np.flatnonzero(nonfinite[i])]
        return f"{', '.join(cols)} is NaN or infinite"

    rules: list[tuple[np.ndarray, Callable[[int], str]]] = [
        (nat | nonfinite.any(axis=1), describe_nan),
    ]
    finite = ~(nat | nonfinite.any(axis=1))
    with np.errstate(invalid="ignore"):
        nonpos = finite & (values[:, :4] <= 0).any(axis=1)
        rules.append((nonpos, lambda i: f"non-positive price (open={o[i]:g}, high={h[i]:g}, "
                      f"low={lo[i]:g}, close={c[i]:g})"))
        huge = finite & (values[:, :4] > MAX_PRICE).any(axis=1) & ~nonpos
        rules.append((huge, lambda i: f"a price above {MAX_PRICE:g}, which no market has "
                      f"(open={o[i]:g}, high={h[i]:g}, low={lo[i]:g}, close={c[i]:g}): a "
                      "corrupt or made-up file"))
        rules.append((finite & (v < 0), lambda i: f"negative volume {v[i]:g}"))
        rules.append((finite & (v > MAX_VOLUME), lambda i: (
            f"volume {v[i]:g} is above {MAX_VOLUME:g}, which no market trades: a corrupt or "
            "made-up file")))
        rules.append((finite & (h < np.maximum(o, c)),
                      lambda i: f"high {h[i]:g} is below max(open={o[i]:g}, close={c[i]:g})"))
        rules.append((finite & (lo > np.minimum(o, c)),
                      lambda i: f"low {lo[i]:g} is above min(open={o[i]:g}, close={c[i]:g})"))

    ok_ts = ~nat
    early = ok_ts & (ts < _EARLIEST_NS)
    rules.append((early, lambda i: (
        f"timestamp is before {EARLIEST:%Y-%m-%d}, when no crypto exchange traded: the time "
        "column is probably in another unit (seconds vs milliseconds) or an offset rather "
        "than an epoch time; give epoch seconds, milliseconds or microseconds since "
        "1970-01-01 UTC, or ISO dates")))
    present = pd.Timestamp.now(tz="UTC") if now is None else pd.Timestamp(now)
    present = present.tz_localize("UTC") if present.tzinfo is None else present
    latest = present + max(pd.Timedelta(bar_ns, "ns"), FUTURE_TOLERANCE)
    late = ok_ts & (ts > int(latest.value))
    rules.append((late, lambda i: (
        f"timestamp is in the future (now is {present:%Y-%m-%d %H:%M} UTC): a bar opens at "
        "or before the present; the time column is probably local time, in another unit, "
        "or made up. Give bar open times in UTC")))
    step = np.zeros(n, dtype=bool)
    step[1:] = ok_ts[1:] & ok_ts[:-1] & (ts[1:] <= ts[:-1])

    def describe_order(i: int) -> str:
        prev = pd.Timestamp(int(ts[i - 1]), tz="UTC")
        what = "the same as" if ts[i] == ts[i - 1] else "earlier than"
        return (f"timestamp is {what} the previous row's {prev} "
                f"(timestamps must be sorted and unique)")

    rules.append((step, describe_order))
    phase = (ts - grid_origin_ns(timeframe) - offset_ms * _NS_PER_MS) % bar_ns
    off = ok_ts & (phase != 0)

    def describe_grid(i: int) -> str:
        spacing = ""
        if i > 0 and ok_ts[i - 1] and ts[i] > ts[i - 1]:
            spacing = f"; {_span(ts[i] - ts[i - 1])} after the previous row"
        return (f"timestamp is not on the {timeframe} grid (off by "
                f"{_span(phase[i])}{spacing}); bars must be whole "
                f"{timeframe} bars apart, opening at multiples of {timeframe}")

    rules.append((off, describe_grid))

    firsts = [(i, k) for k, (mask, _) in enumerate(rules) if (i := _first(mask)) is not None]
    if not firsts:
        return
    i, k = min(firsts)
    mask, describe = rules[k]
    count = int(mask.sum())
    stamp = "NaT" if nat[i] else str(pd.Timestamp(int(ts[i]), tz="UTC"))
    more = f" ({count - 1} more row(s) with this problem)" if count > 1 else ""
    raise CandleError(
        f"{source}: {row_label} {df.index[i]} (timestamp {stamp}): {describe(i)}{more}"
    )
