"""Helpers for tests of the CLI's error lines and of what a command left on disk: the one
red line, a tree's content, every option of a given type, and ``tradelab ARGS`` run
in-process where the ``cli`` fixture (tests/conftest.py) cannot be used."""

from __future__ import annotations

import hashlib
import inspect
import sys
import typing
from pathlib import Path


def one_red_line(res) -> str:
    """The error line; fails unless the output is exactly one 'error:' line, no traceback."""
    assert "Traceback" not in res.stderr + res.stdout, res.stderr
    errors = [ln for ln in res.stderr.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1, res.stderr
    return errors[0]


def tree_hash(root: Path) -> dict[str, str]:
    """Every file under ``root`` (relative path) with the sha256 of its bytes."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def snapshot(root: Path) -> dict[str, bytes | None]:
    """Every path under ``root`` with its bytes (None for folders)."""
    return {str(p.relative_to(root)): (None if p.is_dir() else p.read_bytes())
            for p in sorted(root.rglob("*"))}


def commands() -> list[tuple[list[str], typing.Callable]]:
    """(command path, function) of every registered command of ``tradelab``, groups
    walked (``[["data", "build"], fn], ...``)."""
    from tradelab.cli import app

    found = []

    def walk(t, path: list[str]) -> None:
        for info in t.registered_commands:
            found.append(([*path, info.name or info.callback.__name__.replace("_", "-")],
                          info.callback))
        for group in t.registered_groups:
            walk(group.typer_instance, [*path, group.name])

    walk(app, [])
    return found


def typed_options(kind: type) -> list[tuple[list[str], str, object]]:
    """(command path, longest option flag, option callback) of every option of every
    command whose annotation includes ``kind`` (float, int): found by walking the command
    tree, so a new option cannot escape the tests that use this."""
    import typer.models

    found = []
    for path, fn in commands():
        hints = typing.get_type_hints(fn)
        for pname, param in inspect.signature(fn).parameters.items():
            if not isinstance(param.default, typer.models.OptionInfo):
                continue
            ann = hints[pname]
            if kind in (set(typing.get_args(ann)) or {ann}):
                found.append((path, max(param.default.param_decls, key=len),
                              param.default.callback))
    return found


def main_exit_code(*args) -> int:
    """``tradelab ARGS`` in-process through the real entry point, its exit code (for
    module-scoped fixtures, where the function-scoped ``cli`` fixture is not available)."""
    from tradelab.cli import main

    argv, sys.argv = sys.argv, ["tradelab", *map(str, args)]
    try:
        main()
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    finally:
        sys.argv = argv
    return 0
