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
