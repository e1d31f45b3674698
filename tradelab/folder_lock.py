"""Claim folders for one process: two tradelab processes never train into the same folder.

A claim is ``fcntl.flock(LOCK_EX | LOCK_NB)`` on the folder itself (an open descriptor of
the directory), so it adds no file to the folder and the kernel drops it when its holder
exits, kill -9 included: a crashed run never leaves a stale claim. A folder another
process holds is an error at once (:class:`FolderBusyError`), not a wait: the other
process is training into it and will not hand it over.

:func:`tradelab.runner.run_grid` claims its grid folder for the whole grid, and each
worker claims the run folders it trains; ``tradelab train`` claims its run folder. Where
``fcntl`` does not exist (Windows) claims are no-ops and a warning says so once.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterable, Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path

from tradelab.errors import TradelabError

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None  # type: ignore[assignment]

log = logging.getLogger(__name__)
_warned = False


class FolderBusyError(TradelabError):
    """Another process holds the folder (it is training into it)."""


def _warn_once() -> None:
    global _warned
    if not _warned:
        log.warning("no fcntl on this platform: folders cannot be claimed; run one tradelab "
                    "process per output folder at a time")
        _warned = True


@contextmanager
def claim_folder(path: str | Path, what: str) -> Iterator[Path]:
    """Hold ``path`` (created if missing) for the block; raise :class:`FolderBusyError`
    when another process (or another claim in this one) holds it. ``what`` names the work
    in the message, e.g. 'the grid' or 'the run'."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    if fcntl is None:  # pragma: no cover - Windows
        _warn_once()
        yield path
        return
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0) | getattr(os, "O_CLOEXEC", 0))
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise FolderBusyError(
                f"{path} is in use: another tradelab process is running {what} in it. Wait "
                "for it to finish (or stop it), then rerun this command to resume; or choose "
                "another --out") from None
        yield path
    finally:
        os.close(fd)  # releases the claim


@contextmanager
def claim_folders(paths: Iterable[str | Path], what: str) -> Iterator[list[Path]]:
    """:func:`claim_folder` of each of ``paths`` for the block (all or none)."""
    with ExitStack() as stack:
        yield [stack.enter_context(claim_folder(p, what)) for p in paths]


__all__ = ["FolderBusyError", "claim_folder", "claim_folders"]
