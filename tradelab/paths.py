"""Default locations of the store, built features and runs (relative to the working dir).

``TRADELAB_DATA`` overrides the data root (default ``./data``); set, it must name a folder
(or a path one can be made at): an empty value or a file is an error, never a silent
fallback. :func:`check_writable_folder` refuses an output option (``--out``) pointing at a
file or a read-only place before a command starts its work.

See docs/store.md.
"""

from __future__ import annotations

import os
from pathlib import Path

from tradelab.errors import ConfigError

DEFAULT_DATA = "data"


def _file_in_the_way(path: Path) -> Path | None:
    """The nearest existing ancestor of ``path`` (or itself) when it is not a folder."""
    for p in (path, *path.parents):
        if os.path.lexists(p):
            return None if p.is_dir() else p
    return None


def data_root() -> Path:
    """``$TRADELAB_DATA``, or ``./data`` when it is unset.

    Raises:
        ConfigError: ``TRADELAB_DATA`` is set but empty, or it (or a folder above it) is
            a file.
    """
    raw = os.environ.get("TRADELAB_DATA")
    if raw is None:
        return Path(DEFAULT_DATA)
    if not raw.strip():
        raise ConfigError("TRADELAB_DATA is set but empty: set it to a folder, or unset it "
                          f"(`unset TRADELAB_DATA`) for the default ./{DEFAULT_DATA}")
    root = Path(raw)
    culprit = _file_in_the_way(root)
    if culprit is not None:
        where = "" if culprit == root else f" ({culprit} is a file)"
        raise ConfigError(f"TRADELAB_DATA={raw} is not a folder{where}: set TRADELAB_DATA "
                          f"to a folder, or unset it for the default ./{DEFAULT_DATA}")
    return root


def default_store() -> Path:
    """The Parquet candle store."""
    return data_root() / "store"


def default_features() -> Path:
    """Where `tradelab data build` writes market panels."""
    return data_root() / "features"


def default_runs() -> Path:
    """Where training and experiment runs go."""
    return Path("runs")


def check_folder_option(path: str | Path, option: str) -> Path:
    """Refuse ``option PATH`` when PATH or a folder above it is a file (a store or output
    folder cannot be there; a read would report it "empty"). Returns PATH.

    Raises:
        ConfigError: one line naming the option, the path and the fix.
    """
    path = Path(path)
    culprit = _file_in_the_way(path)
    if culprit is not None:
        what = "" if culprit == path else f" ({culprit} is a file)"
        raise ConfigError(f"{option} {path} is not a folder{what}: point {option} at a "
                          "folder, or move the file away")
    return path


def check_writable_folder(path: str | Path, option: str) -> Path:
    """Refuse ``option PATH`` (e.g. ``--out runs/x``) before any work when the folder
    cannot be made or written: PATH or a folder above it is a file, or the nearest
    existing folder is read-only or not writable. Returns PATH.

    Raises:
        ConfigError: one line naming the option, the path and the fix.
    """
    path = check_folder_option(path, option)
    existing = next(p for p in (path, *path.parents, Path(".")) if p.is_dir())
    if not os.access(existing, os.W_OK | os.X_OK):
        try:
            read_only = bool(os.statvfs(existing).f_flag & os.ST_RDONLY)
        except (OSError, AttributeError):
            read_only = False
        why = "is on a read-only file system" if read_only else "is not writable"
        where = "" if existing == path else f" ({existing} {why})"
        raise ConfigError(f"{option} {path} {why if not where else 'cannot be made'}{where}: "
                          f"point {option} at a folder you can write to")
    return path
