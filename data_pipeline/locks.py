"""Exclusive locks between processes (and threads) that write one candle store.

A lock is ``fcntl.flock(LOCK_EX)`` on a lock file. The kernel releases it when its holder
closes the file or dies (kill -9 included), so a crashed writer never leaves a stale lock.
Lock files live in the store's ``.locks/`` folder (not a timeframe, so never listed as
data), are empty, and are never deleted (deleting a lock file while another process waits
on it would let two holders in).

Two kinds, both per series (timeframe + pair), so different pairs never wait for each
other:

- the **write lock** (``<tf>-<PAIR-KEY>.lock``) around every read-merge-replace of
  :meth:`data_pipeline.store.CandleStore.write` and around the outage record: held for one
  write (milliseconds to seconds);
- the **download lock** (``<tf>-<PAIR-KEY>.download.lock``) held by ``tradelab data
  download`` (and ``tradelab data repair``) for the whole download of a pair, so a second
  downloader of the same series waits until the first is done and then fetches only what
  is still missing. ``tradelab data build`` takes it **shared** while it reads the series
  (:func:`shared_locks_or_busy`): builds read side by side, a download waits for them, and
  a build never reads a series a download is still writing.

A writer that finds a lock taken **waits** for it (and logs that it does). One thread may
not take the same lock twice (``flock`` would deadlock on itself): that raises
``RuntimeError``. Works on one machine's local file system (POSIX); where ``fcntl`` does
not exist (Windows) the locks are no-ops and a warning says so once.
"""

from __future__ import annotations

import asyncio
import logging
import os
import threading
from collections.abc import AsyncIterator, Iterator
from contextlib import asynccontextmanager, contextmanager
from pathlib import Path

try:
    import fcntl
except ImportError:  # pragma: no cover - Windows
    fcntl = None  # type: ignore[assignment]

log = logging.getLogger(__name__)

LOCK_DIR = ".locks"
_held = threading.local()  # lock paths this thread holds
_warned = False


def lock_path(root: str | Path, name: str) -> Path:
    """The lock file ``name`` (e.g. '1m-BTC-USDT.lock') of the store at ``root``."""
    return Path(root) / LOCK_DIR / name


def _held_set() -> set[str]:
    if not hasattr(_held, "paths"):
        _held.paths = set()
    return _held.paths


def _open(path: Path) -> int:
    path.parent.mkdir(parents=True, exist_ok=True)
    return os.open(path, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o644)


def _no_fcntl() -> bool:
    global _warned
    if fcntl is None:
        if not _warned:
            log.warning("no fcntl on this platform: the candle store cannot lock; run one "
                        "writer per store at a time")
            _warned = True
        return True
    return False


def _try_lock(fd: int) -> bool:
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    return True


@contextmanager
def _lock_file(path: Path) -> Iterator[int | None]:
    """The open lock file ``path`` for the block, as a descriptor (None where there is no
    fcntl: no locking); closing it afterwards releases whatever lock it got."""
    if _no_fcntl():
        yield None
        return
    fd = _open(path)
    try:
        yield fd
    finally:
        os.close(fd)


@contextmanager
def exclusive_lock(path: str | Path, what: str) -> Iterator[None]:
    """Hold an exclusive lock on the file ``path`` for the block; wait while another
    process (or thread) holds it. ``what`` names the locked thing in the log line."""
    path = Path(path)
    key = str(path.resolve())
    if key in _held_set():
        raise RuntimeError(f"this thread already holds the lock {path} ({what})")
    with _lock_file(path) as fd:
        if fd is None:
            yield
            return
        if not _try_lock(fd):
            log.info("%s: another process is writing it; waiting for its lock (%s)", what,
                     path)
            fcntl.flock(fd, fcntl.LOCK_EX)
        _held_set().add(key)
        try:
            yield
        finally:
            _held_set().discard(key)


@asynccontextmanager
async def exclusive_lock_async(path: str | Path, what: str,
                               poll_s: float = 0.2) -> AsyncIterator[None]:
    """:func:`exclusive_lock` for a coroutine: waits by polling (``asyncio.sleep``), so the
    event loop keeps running and Ctrl-C (task cancellation) ends the wait at once."""
    path = Path(path)
    with _lock_file(path) as fd:
        if fd is not None and not _try_lock(fd):
            log.warning("%s: another tradelab process is downloading it; waiting until it "
                        "is done (or until `tradelab data build` has read it; lock %s)", what,
                        path)
            while not _try_lock(fd):
                await asyncio.sleep(poll_s)
            log.info("%s: the other download finished; continuing from what it stored", what)
        yield


@contextmanager
def shared_locks_or_busy(paths: dict[str, Path]) -> Iterator[list[str]]:
    """Take a shared lock on each file of ``paths`` ({name: lock file}) without waiting, and
    hold them all for the block. Yields the names whose lock another process holds
    exclusively (a download of that series is under way): those are not locked, and the
    caller decides (``tradelab data build`` refuses to read them). An empty list: every
    lock is held, so no download can start on those series until the block ends."""
    if _no_fcntl():
        yield []
        return
    fds: list[int] = []
    busy: list[str] = []
    try:
        for name, path in paths.items():
            try:
                fd = _open(Path(path))
            except OSError as exc:  # a read-only store: nobody downloads into it through us
                log.warning("cannot open the lock %s (%s); reading %s without it", path,
                            exc.strerror or exc, name)
                continue
            try:
                fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                busy.append(name)
                continue
            fds.append(fd)
        yield busy
    finally:
        for fd in fds:
            os.close(fd)


def pid_alive(pid: int) -> bool:
    """Whether a process with id ``pid`` exists on this machine."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True
