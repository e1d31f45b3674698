"""Nothing half-made is left behind: a command that fails removes the folders it created,
unless they hold something worth resuming from.

Commands check their inputs before they write (that is the rule); this is the net under
the checks that cannot run first (a config that diverges at the first update, a window
longer than the data found only when the data is read). A folder the command did not
create is never touched; one it created is removed on failure unless it holds a file
matching ``keep`` (a checkpoint, by default: a run that trained some epochs is resumable
and stays).

See docs/bad-input.md.
"""

from __future__ import annotations

import logging
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

log = logging.getLogger(__name__)

KEEP = ("*.pt",)


def _first_missing(path: Path) -> Path | None:
    """The outermost folder of ``path`` (itself or a parent) that does not exist yet: the
    one the command would create, and the one to remove."""
    path = Path(path).absolute()
    if path.exists():
        return None
    top = path
    while not top.parent.exists():
        top = top.parent
    return top


@contextmanager
def removed_on_failure(*paths: Path | None, keep: tuple[str, ...] = KEEP) -> Iterator[None]:
    """Run the block; if it raises (any exception, Ctrl-C too), remove each of ``paths``
    (and the parents) that did not exist before it and holds no file matching ``keep``."""
    created = [m for m in (_first_missing(p) for p in paths if p is not None) if m]
    try:
        yield
    except BaseException:
        for top in created:
            if not top.exists() or any(next(top.rglob(g), None) for g in keep):
                continue
            log.debug("removing %s: the command failed before it held anything", top)
            shutil.rmtree(top, ignore_errors=True)
        raise
