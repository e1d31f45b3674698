"""Exception types for mistakes in the user's input, data or config. They live in the lowest
layer so every package can raise them; the CLI turns them into one clear line and exit 2."""

from __future__ import annotations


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
