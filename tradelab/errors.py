"""Exception types the CLI turns into a clear message and exit code 2 (not a traceback).

Defined in :mod:`data_pipeline.errors` (the lowest layer, which must not import tradelab)
and re-exported here.
"""

from __future__ import annotations

from data_pipeline.errors import ConfigError, DataError, TradelabError

__all__ = ["ConfigError", "DataError", "TradelabError", "ERROR_TYPES"]

# Builtin types that, raised from our code, also describe a user mistake.
ERROR_TYPES: tuple[type[BaseException], ...] = (TradelabError, FileNotFoundError, ValueError)
