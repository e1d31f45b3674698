"""Shared fixtures. Tests run on one torch thread: tiny LSTMs are fastest that way."""

from __future__ import annotations

import sys
from dataclasses import dataclass

import pytest


@dataclass
class CliResult:
    exit_code: int
    stdout: str
    stderr: str


@pytest.fixture
def cli(capsys, monkeypatch):
    """Run ``tradelab ARGS...`` in-process through the real entry point (error handling
    included) and return its exit code and output."""
    from tradelab.cli import main

    def run(*args: str) -> CliResult:
        capsys.readouterr()
        monkeypatch.setattr(sys, "argv", ["tradelab", *map(str, args)])
        code = 0
        try:
            main()
        except SystemExit as exc:
            code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        out = capsys.readouterr()
        return CliResult(code, out.out, out.err)

    return run


@pytest.fixture(autouse=True, scope="session")
def _sb3_logs_in_a_temp_dir(tmp_path_factory):
    """sb3's default logger makes an empty SB3-<time> folder per learn(); keep them out
    of the system temp dir."""
    import os

    os.environ["SB3_LOGDIR"] = str(tmp_path_factory.mktemp("sb3_logs"))


@pytest.fixture(autouse=True, scope="session")
def _one_torch_thread():
    try:
        import torch
    except ImportError:  # data-only installs
        return
    torch.set_num_threads(1)
