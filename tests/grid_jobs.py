"""Tiny jobs for the runner tests (importable by spawned workers and Ray)."""

import json
import os
from pathlib import Path


def square(out_dir: Path, x: int, fail_on: int | None = None) -> dict:
    log = Path(os.environ["GRID_LOG"])
    with open(log, "a") as fh:
        fh.write(json.dumps({"x": x, "pid": os.getpid()}) + "\n")
    if fail_on is not None and x == fail_on:
        raise RuntimeError(f"job {x} interrupted")
    (out_dir / "value.txt").write_text(str(x * x))
    return {"square": x * x, "pid": os.getpid()}


def parity(out_dir: Path, x: int, fail_on: int | None = None) -> int | None:
    """A population key of :func:`square` jobs: even and odd x batch apart; x < 0 alone."""
    return None if x < 0 else x % 2


def square_population(out_dirs: list[Path], kwargs: list[dict], tag: str = "") -> list[dict]:
    """:func:`square` of several jobs in one call (one process), logged as one line."""
    log = Path(os.environ["GRID_LOG"])
    xs = [kw["x"] for kw in kwargs]
    with open(log, "a") as fh:
        fh.write(json.dumps({"population": xs, "tag": tag, "pid": os.getpid()}) + "\n")
    for out, x in zip(out_dirs, xs, strict=True):
        (out / "value.txt").write_text(str(x * x))
    return [{"square": x * x, "pid": os.getpid(), "members": len(xs)} for x in xs]


def heartbeat(out_dir: Path, x: int, seconds: float = 60.0,
              fail_after: float | None = None) -> dict:
    """Write the time to ``out_dir/beat.txt`` every 20 ms for ``seconds`` (a long job that
    shows whether it still runs); raise after ``fail_after`` seconds if given."""
    import time

    start = time.monotonic()
    while time.monotonic() - start < seconds:
        (out_dir / "beat.txt").write_text(repr(time.time()))
        if fail_after is not None and time.monotonic() - start > fail_after:
            raise RuntimeError(f"job {x} failed on purpose")
        time.sleep(0.02)
    return {"x": x}
