"""Exception types for mistakes in the user's input, data or config. They live in the lowest
layer so every package can raise them; the CLI turns them into one clear line and exit 2."""

from __future__ import annotations

import numbers
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from _typeshed import DataclassInstance


class TradelabError(Exception):
    """Base for errors caused by the user's input, data or config."""


class ConfigError(TradelabError, ValueError):
    """A malformed or inconsistent config file or option."""


class DataError(TradelabError, ValueError):
    """Bad market data: corrupt file, NaNs, unsorted timestamps, unknown pair, ..."""


def reject_unknown_keys(cls: type, table: dict, where: str) -> None:
    """Raise :class:`ConfigError` naming any key of ``table`` that is not a field of the
    dataclass ``cls`` (a typo in a config file must not be silently ignored)."""
    from dataclasses import fields

    known = {f.name for f in fields(cls)}
    unknown = sorted(set(table) - known)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; known keys: {sorted(known)}")


_SCALARS: dict[str, tuple[type, ...]] = {"int": (numbers.Integral,), "float": (numbers.Real,),
                                         "str": (str,), "bool": (bool,)}
_KIND = {"int": "a whole number", "float": "a number", "str": "a string",
         "bool": "true or false"}


def check_field_types(obj: DataclassInstance, prefix: str) -> None:
    """Raise :class:`ConfigError` naming the key (``prefix.field``) for a field of the
    dataclass ``obj`` whose value does not fit its annotation, or a float field that is not
    finite (``math.isfinite``: NaN and +-inf are never a valid setting).

    Checked annotations: ``int``, ``float``, ``str``, ``bool`` and ``X | None`` of those
    (``bool`` is not accepted as a number, an ``int`` is accepted as a ``float``); other
    annotations are left to the class's own checks. Call it first in ``__post_init__``, so
    that a TOML value such as ``lam = "abc"`` gets a message naming the key instead of a
    comparison error.
    """
    import math
    from dataclasses import fields

    for f in fields(obj):
        ann = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", "")
        options = [a.strip() for a in ann.split("|")]
        optional = "None" in options
        options = [a for a in options if a != "None"]
        if len(options) != 1 or options[0] not in _SCALARS:
            continue
        kind = options[0]
        value = getattr(obj, f.name)
        if value is None and optional:
            continue
        ok = isinstance(value, _SCALARS[kind]) and (kind == "bool" or not isinstance(value,
                                                                                     bool))
        if not ok:
            raise ConfigError(f"{prefix}.{f.name} must be {_KIND[kind]}"
                              f"{' or left out' if optional else ''}, got {value!r} "
                              f"({type(value).__name__})")
        if kind == "float" and not math.isfinite(value):
            raise ConfigError(f"{prefix}.{f.name} must be a finite number, got {value}")


def check_at_least(obj: object, prefix: str, low: float, *names: str) -> None:
    """Raise :class:`ConfigError` ``prefix.name must be >= low, got value`` for the first of
    the fields ``names`` of the config dataclass ``obj`` below ``low`` (a field left None,
    "not set", is skipped). Call it after :func:`check_field_types`, so that every value
    compared is a number."""
    for name in names:
        value = getattr(obj, name)
        if value is not None and not value >= low:
            raise ConfigError(f"{prefix}.{name} must be >= {low}, got {value}")
