"""Exception types the CLI turns into a clear message and exit code 2 (not a traceback)."""

from __future__ import annotations


class TradelabError(Exception):
    """Base for errors caused by the user's input, data or config."""


class ConfigError(TradelabError, ValueError):
    """A malformed or inconsistent config file or option."""


class DataError(TradelabError, ValueError):
    """Bad market data: corrupt file, NaNs, unsorted timestamps, unknown pair, ..."""


# Builtin types that, raised from our code, also describe a user mistake.
ERROR_TYPES: tuple[type[BaseException], ...] = (TradelabError, FileNotFoundError, ValueError)
