"""Bar sizes as strings ('1m', '5m', '1h', '1d') and their length in milliseconds.

See docs/store.md."""

from __future__ import annotations

import re

_UNIT_MS = {"m": 60_000, "h": 3_600_000, "d": 86_400_000, "w": 604_800_000}
_PATTERN = re.compile(r"^(\d+)([mhdw])$")


def timeframe_ms(timeframe: str) -> int:
    """Length of one bar in milliseconds, e.g. '1h' -> 3_600_000."""
    match = _PATTERN.match(timeframe)
    if not match or int(match.group(1)) == 0:
        raise ValueError(
            f"unknown timeframe {timeframe!r}: use a number and a unit m/h/d/w, e.g. 1m, 5m, 1h"
        )
    return int(match.group(1)) * _UNIT_MS[match.group(2)]


def timeframe_minutes(timeframe: str) -> int:
    """Length of one bar in minutes (a timeframe below a minute is not supported)."""
    return timeframe_ms(timeframe) // 60_000


def periods_per_year(timeframe: str) -> float:
    """Bars in a 365-day year of 24/7 trading: 8,760 for '1h'."""
    return 365 * 86_400_000 / timeframe_ms(timeframe)
