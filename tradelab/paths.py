"""Default locations of the store, built features and runs (relative to the working dir).

``TRADELAB_DATA`` overrides the data root (default ``./data``).
"""

from __future__ import annotations

import os
from pathlib import Path


def data_root() -> Path:
    return Path(os.environ.get("TRADELAB_DATA", "data"))


def default_store() -> Path:
    """The Parquet candle store."""
    return data_root() / "store"


def default_features() -> Path:
    """Where `tradelab data build` writes market panels."""
    return data_root() / "features"


def default_runs() -> Path:
    """Where training and experiment runs go."""
    return Path("runs")
