"""Checks shared by the CLI's options: NaN and infinity are never a valid number.

Click parses ``--lambda nan`` and ``--lambda inf`` as floats; every float option of the CLI
passes :func:`finite` as its ``callback`` (``tests/test_bad_input.py`` walks the command
tree and fails for a float option that lets them through). The error is a
:class:`~tradelab.errors.ConfigError`: one red line, exit code 2.
"""

from __future__ import annotations

import math

import typer

from tradelab.errors import ConfigError
from tradelab.items import SEED_MAX, check_int


def finite(ctx: typer.Context, param: typer.CallbackParam, value: float | None):
    """Typer callback: reject NaN and +-inf for a float option (None passes)."""
    if value is not None and not math.isfinite(value):
        name = max(param.opts, key=len) if param.opts else param.name
        raise ConfigError(f"{name} must be a finite number, got {value}")
    return value


def finite_non_negative(ctx: typer.Context, param: typer.CallbackParam,
                        value: float | None):
    """Typer callback: :func:`finite`, and >= 0 (a commission), named by the option."""
    value = finite(ctx, param, value)
    if value is not None and value < 0:
        name = max(param.opts, key=len) if param.opts else param.name
        raise ConfigError(f"{name} must be >= 0, got {value:g}")
    return value


def finite_list(text: str, values: list[float], option: str) -> list[float]:
    """Raise :class:`ConfigError` when a parsed list option holds NaN or +-inf."""
    bad = [v for v in values if not math.isfinite(v)]
    if bad:
        raise ConfigError(f"{option} {text!r}: every value must be a finite number, got "
                          f"{bad[0]}")
    return values


def timeframe(ctx: typer.Context, param: typer.CallbackParam, value: str | None):
    """Typer callback of every ``--timeframe``: a bar size such as 1m, 5m, 1h (None
    passes), refused in one line naming the option before any file is read."""
    if value is not None:
        from data_pipeline.timeframes import timeframe_ms

        try:
            timeframe_ms(str(value))
        except ValueError:
            name = max(param.opts, key=len) if param.opts else param.name
            raise ConfigError(f"{name} {value!r} is not a bar size: use a number and a unit "
                              "m/h/d/w, e.g. 1m, 5m, 1h") from None
    return value


SCHEDULES = ("constant", "linear")


def schedule(ctx: typer.Context, param: typer.CallbackParam, value: str | None):
    """Typer callback of ``--lr-schedule`` / ``--clip-schedule``: 'constant' or 'linear'
    (None passes: the config's)."""
    if value is not None and value not in SCHEDULES:
        name = max(param.opts, key=len) if param.opts else param.name
        raise ConfigError(f"{name} {value!r}: use {' or '.join(SCHEDULES)}")
    return value


def int_range(lo: int, hi: int):
    """Typer callback factory for an integer option: ``lo <= value <= hi`` or one red
    line '--name must be an integer in lo..hi, got value' (None passes). Every integer
    option of the CLI has one (``tests/test_door.py`` walks the command tree): without
    it, -1 or 2**64 reach numpy/torch/C and end in their messages ('expected non-negative
    integer', 'Overflow when unpacking long long')."""
    def check(ctx: typer.Context, param: typer.CallbackParam, value: int | None):
        if value is not None:
            check_int(value, max(param.opts, key=len) if param.opts else param.name, lo, hi)
        return value

    check.bounds = (lo, hi)  # type: ignore[attr-defined]  # an attribute of the function, read by the tests
    return check


seed = int_range(0, SEED_MAX)
"""Callback of every seed option: 0..2**32-1."""

# Upper bounds of the counts, far above any real use, below where C and numpy overflow.
MAX_EPOCHS = 10**7
MAX_WORKERS = 4096
MAX_STEPS = 10**12
MAX_SEEDS = 10**6  # a seed list's length: each seed is a training run
