"""The steps of ``tradelab data build`` between the candle store and the panels, printing
nothing: the stored timeframe each pair's bars are built from, the split date (given, the
synthetic market's own, or the default) and its check against the bars before anything is
written. See docs/market-data.md (`tradelab data build`)."""

from __future__ import annotations

import pandas as pd

from data_pipeline.errors import ConfigError, DataError
from data_pipeline.panels import coarsest_source
from data_pipeline.timeframes import timeframe_ms


def source_timeframe(candles, pair: str, timeframe: str, shifts: list[int]) -> str:
    """The coarsest stored timeframe of ``pair`` in the store ``candles`` that tiles
    ``timeframe`` bars at every shift (1m always works; 5m for multiples of 5; the
    timeframe itself for shift 0 only); a :class:`DataError` saying what to fetch if none
    does."""
    stored = candles.timeframes(pair)
    if not stored:
        have = ", ".join(candles.pairs()) or "nothing"
        raise DataError(f"the store at {candles.root} has no candles for {pair} (it has: "
                        f"{have}); download, import or synthesise them first")
    found = coarsest_source(stored, timeframe, shifts)
    if found is None:
        need = [k for k in shifts if k]
        raise DataError(
            f"{pair}: no stored timeframe can build {timeframe} bars with shift(s) "
            f"{need or [0]} (stored: {', '.join(stored) or 'none'}); a shift of k minutes "
            "needs candles whose size divides k: download or import 1m candles")
    return found


def parse_split_date(text: str, option: str = "--split-date") -> pd.Timestamp:
    """A split date such as 2021-03-15 (UTC; an offset is converted) as a naive UTC
    timestamp; a :class:`ConfigError` naming ``option`` otherwise."""
    try:
        split = pd.Timestamp(text)
    except ValueError as exc:
        raise ConfigError(f"{option} {text!r} is not a date such as 2021-03-15 "
                          f"({exc})") from None
    if split is pd.NaT:
        raise ConfigError(f"{option} {text!r} is not a date such as 2021-03-15")
    return split.tz_convert("UTC").tz_localize(None) if split.tzinfo else split


def default_split(marker: dict, keys: list[str]) -> tuple[pd.Timestamp, str]:
    """The split date when none is given, and where it comes from: the synthetic market's
    (recorded by `data synth` for the series ``keys`` of the marker; older records: its
    preset's), else the paper's."""
    from data_pipeline.features import DEFAULT_SPLIT
    from data_pipeline.synthetic import PRESETS

    if not keys:
        return pd.Timestamp(DEFAULT_SPLIT), "the default split date"
    found: dict[str, list[str]] = {}
    for key in keys:
        rec = marker[key]
        end = rec.get("train_end") or getattr(PRESETS.get(rec.get("preset")), "train_end",
                                              None)
        if end is None:
            raise DataError(f"the synthetic record of {key} names no split date; pass "
                            "--split-date")
        found.setdefault(str(pd.Timestamp(end))[:16], []).append(key.split()[0])
    if len(found) > 1:
        raise DataError(f"the synthetic pairs have different split dates {found}; pass "
                        "--split-date")
    (end, _), = found.items()
    presets = sorted({str(marker[k].get("preset")) for k in keys})
    return pd.Timestamp(end), f"the synthetic market {'/'.join(presets)}'s split date"


def check_split(bars: dict, split, timeframe: str, why: str, need_train: bool = True
                ) -> None:
    """The split must leave training bars before it and at least two test bars after it;
    else nothing is written (an existing panel is never replaced by a degenerate one).
    ``bars``: ``{pair: bars}``; ``why``: where the split date came from (for the message);
    ``need_train`` False (statistics given): a window entirely after the split is fine."""
    first = min(pd.Timestamp(b["timestamp"].iloc[0]) for b in bars.values())
    last = max(pd.Timestamp(b["timestamp"].iloc[-1]) for b in bars.values())
    first, last = (t.tz_convert(None) if t.tzinfo else t for t in (first, last))
    bar = pd.Timedelta(milliseconds=timeframe_ms(timeframe))
    if first < split <= last - bar or (not need_train and split <= last - bar):
        return
    span = f"the {timeframe} bars open {first:%Y-%m-%d %H:%M} .. {last:%Y-%m-%d %H:%M} UTC"
    side = "training" if split <= first else "test"
    hint = (first + (last - first) * 0.75).floor("D")
    raise DataError(f"split date {split:%Y-%m-%d %H:%M} ({why}) leaves no {side} period: "
                    f"{span}; pass a --split-date inside it, e.g. --split-date "
                    f"{hint:%Y-%m-%d}. Nothing was written")
