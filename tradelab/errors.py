"""Exception types the CLI turns into a clear message and exit code 2 (not a traceback).

Defined in :mod:`data_pipeline.errors` (the lowest layer, which must not import tradelab)
and re-exported here. :func:`os_error_line` turns an operating-system error (a read-only
folder, a full disk, a file where a folder should be, permission denied) into one line
naming the path, the option that chose it and the fix.

See docs/bad-input.md.
"""

from __future__ import annotations

import errno
import os
import re
from collections.abc import Sequence
from pathlib import Path

from data_pipeline.errors import ConfigError, DataError, TradelabError

__all__ = ["ConfigError", "DataError", "TradelabError", "ERROR_TYPES", "os_error_line"]

# Builtin types that, raised from our code, also describe a user mistake.
ERROR_TYPES: tuple[type[BaseException], ...] = (TradelabError, FileNotFoundError, ValueError)

_FULL = (errno.ENOSPC, errno.EDQUOT)
_DENIED = (errno.EACCES, errno.EPERM)
_ERRNO_TEXT = re.compile(r"\[Errno (\d+)\]")


def _errno_of(exc: OSError) -> int | None:
    """The errno of ``exc``; pyarrow raises a bare OSError whose message carries it."""
    if exc.errno is not None:
        return exc.errno
    m = _ERRNO_TEXT.search(str(exc))
    return int(m.group(1)) if m else None


def _under(path: Path, root: Path) -> bool:
    try:
        Path(os.path.abspath(path)).relative_to(os.path.abspath(root))
        return True
    except ValueError:
        return False


def _makes_way_for(path: Path, value: Path) -> bool:
    """``path`` is a folder above ``value`` that does not exist yet (``--out new/sub/x.html``
    failing at ``mkdir new/sub``): the option still chose it."""
    return (not os.path.lexists(path) and _under(value, path)
            and os.path.abspath(path) != os.path.abspath(value))


def _chooser(path: Path, argv: Sequence[str], environ) -> str | None:
    """What chose ``path``: ``--store DIR`` (an option of ``argv`` whose value holds the
    path), ``TRADELAB_DATA=DIR``, or None. The longest (most specific) match wins."""
    found: list[tuple[int, str]] = []
    for i, word in enumerate(argv):
        if not word.startswith("--"):
            continue
        name, eq, value = word.partition("=")
        if not eq:
            if i + 1 >= len(argv):
                continue
            value = argv[i + 1]
        if value and not value.startswith("-") and (
                _under(path, Path(value)) or _makes_way_for(path, Path(value))):
            found.append((len(os.path.abspath(value)), f"{name} {value}"))
    data = environ.get("TRADELAB_DATA")
    if data and _under(path, Path(data)):
        found.append((len(os.path.abspath(data)), f"TRADELAB_DATA={data}"))
    return max(found)[1] if found else None


_OURS = ("data_pipeline", "tradelab", "backtests", "strategies", "dashboards")


def _path_from_traceback(exc: BaseException) -> Path | None:
    """The file our innermost frame was writing when ``exc`` came up (its local ``path``):
    pyarrow's "No space left on device" names no file, and the store's writers keep the
    target in ``path``."""
    found = None
    tb = exc.__traceback__
    while tb is not None:
        frame = tb.tb_frame
        parts = Path(frame.f_code.co_filename).parts
        if any(p in _OURS for p in parts[-3:-1]):
            value = frame.f_locals.get("path")
            if isinstance(value, (str, Path)) and str(value):
                found = Path(value)
        tb = tb.tb_next
    return found


# data_pipeline.atomic and the store write '.NAME.<pid>[.<hex>].tmp' beside NAME and rename
# it: an error on that file is an error writing NAME (the name the user chose).
_TEMP = re.compile(r"^\.(?P<name>.+?)\.\d+(?:\.[0-9a-f]{8})?\.tmp$")


def _target_of_temp(path: Path | None) -> Path | None:
    if path is None:
        return None
    match = _TEMP.match(path.name)
    return path.with_name(match["name"]) if match else path


def _same(a: Path | None, b: Path) -> bool:
    return a is not None and os.path.abspath(a) == os.path.abspath(b)


def _file_in_the_way(path: Path) -> Path | None:
    """The nearest existing ancestor of ``path`` (or itself) when it is not a folder."""
    for p in (path, *path.parents):
        if os.path.lexists(p):
            return None if p.is_dir() else p
    return None


def os_error_line(exc: OSError, argv: Sequence[str] | None = None,
                  environ=None) -> str | None:
    """One line for an operating-system error of a write or a folder, naming the path,
    the option or ``TRADELAB_DATA`` that chose it (looked up in ``argv``, default
    ``sys.argv``) and the fix; None for other errors (they keep their traceback)."""
    import sys

    argv = sys.argv[1:] if argv is None else argv
    environ = os.environ if environ is None else environ
    code = _errno_of(exc)
    raw = exc.filename
    if code is None:
        return None
    path = Path(raw) if raw is not None else _path_from_traceback(exc)
    path = _target_of_temp(path)
    who = _chooser(path, argv, environ) if path is not None else None
    name = who.split(" ", 1)[0].split("=", 1)[0] if who else None
    point = (f"point {name} at" if name else
             "point the option that names it (--store, --out, --features) or "
             "TRADELAB_DATA at")
    src = f"{who}: " if who else ""
    shown: Path | str | None = path
    if who and who.startswith("--") and _same(path, Path(who.split(" ", 1)[1])):
        src, shown = "", who  # "--store ro/store is on a read-only file system"
    if code in (errno.ENOTDIR, errno.EEXIST) and path is not None:
        culprit = _file_in_the_way(path)
        if culprit is not None:
            if _same(culprit, path):
                return f"{src}{shown} is a file, not a folder: {point} a folder, or move " \
                       "the file away"
            return (f"{src}{culprit} is a file, not a folder (needed for {path}): {point} a "
                    "folder, or move the file away")
        if code == errno.EEXIST:
            return None
    if code == errno.EISDIR and path is not None:
        return f"{src}{shown} is a folder, not a file: {point} a file"
    if code == errno.EROFS:
        where = shown if path is not None else "the output"
        return (f"{src}{where} is on a read-only file system: {point} a writable folder, or "
                "remount it read-write")
    if code in _DENIED:
        where = shown if path is not None else "the output"
        return (f"{src}permission denied for {where}: {point} a folder you can write to, or "
                "fix its permissions")
    if code in _FULL:
        if path is not None and shown is not path:  # shown is "--out FILE": say it first
            src, shown = f"{shown}: ", path
        where = f" writing {shown}" if path is not None else ""
        return (f"{src}no space left on the device{where}: free some space (df -h) or "
                f"{point} another disk, then rerun")
    if code == errno.ENAMETOOLONG and path is not None:
        return f"{src}the path {str(path)[:80]}... is too long: {point} a shorter path"
    return None
