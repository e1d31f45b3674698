"""Comma lists, integers and periods of the CLI's options, checked the same way everywhere
(the parsers the Python API reads too; the command-line-only list parsers are in
:mod:`tradelab.commands._common`).

``--lambdas 0,,0.3``, ``--seeds 0,``, ``--noise ,0.1``: an empty item is a typo (a value
left out), never "skip this one", so :func:`split_items` refuses it naming the option and
the item. Seeds are integers in 0..:data:`SEED_MAX`, the range numpy's legacy seeding,
gymnasium's ``reset(seed=)`` and ``torch.manual_seed`` all accept. Errors are
:class:`~tradelab.errors.ConfigError` (one red line, exit code 2).
"""

from __future__ import annotations

from tradelab.errors import ConfigError

SEED_MAX = 2**32 - 1


def split_items(text: str, option: str, example: str) -> list[str]:
    """``'0, 0.3'`` -> ``['0', '0.3']`` (items stripped); an empty item anywhere (two
    commas in a row, a comma at either end) raises :class:`ConfigError` naming ``option``
    and which item, with ``example`` as the fix."""
    items = [p.strip() for p in str(text).split(",")]
    for i, item in enumerate(items):
        if not item:
            raise ConfigError(f"{option} {text!r}: item {i + 1} of {len(items)} is empty (two "
                              f"commas in a row, or a comma at an end?); give e.g. {example}")
    return items


def bound_text(hi: int) -> str:
    """An upper bound as shown in messages: 2**32-1 spelled out as such."""
    return f"{hi} (2**32-1)" if hi == SEED_MAX else str(hi)


def check_int(value: int, option: str, lo: int, hi: int) -> int:
    """``value`` if ``lo <= value <= hi``, else :class:`ConfigError`: '``option`` must be
    an integer in lo..hi, got value'."""
    if not lo <= value <= hi:
        raise ConfigError(f"{option} must be an integer in {lo}..{bound_text(hi)}, got "
                          f"{value}")
    return value


def check_seed(value: int, option: str = "--seed") -> int:
    """A seed in 0..2**32-1 (see the module docstring), else :class:`ConfigError`."""
    return check_int(value, option, 0, SEED_MAX)


def parse_period(text: str | None, what: str = "--period"):
    """'2021-01-01..2021-06-01' -> (start, end) as ``datetime64[ns]``, end exclusive; None
    passes; a ``ValueError`` naming ``what`` (the option) otherwise."""
    if text is None:
        return None
    from data_pipeline.features import to_datetime64

    start, sep, end = text.partition("..")
    try:
        if not sep:
            raise ValueError
        period = to_datetime64(start), to_datetime64(end)
    except ValueError:
        raise ValueError(f"{what} {text!r}: use START..END with dates, e.g. "
                         "2021-03-15..2021-06-01") from None
    if period[1] <= period[0]:
        raise ValueError(f"{what} {text!r}: END must be after START")
    return period
