"""A stopped or failed grid leaves no worker running, and two processes never train into
one folder (tradelab.runner, tradelab.folder_lock)."""

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from tests._train import write_small_toml
from tradelab.folder_lock import FolderBusyError, claim_folder
from tradelab.runner import Job, run_grid

TESTS = Path(__file__).parent


def _beats(root: Path, names) -> dict[str, str]:
    return {n: (root / n / "beat.txt").read_text() for n in names
            if (root / n / "beat.txt").exists()}


def _wait_for_beats(root: Path, names, proc=None, timeout=60.0) -> None:
    deadline = time.monotonic() + timeout
    while len(_beats(root, names)) < len(names):
        assert proc is None or proc.poll() is None, proc.stderr.read() if proc else ""
        assert time.monotonic() < deadline, "the workers never started"
        time.sleep(0.05)


def _still_beating(root: Path, names, wait=1.0) -> bool:
    first = _beats(root, names)
    time.sleep(wait)
    return _beats(root, names) != first


def _grid_process(root: Path, seconds: float = 120.0) -> subprocess.Popen:
    """A grid of two heartbeat jobs on two workers, in a process of its own."""
    code = textwrap.dedent(f"""
        from tradelab.runner import Job, run_grid
        jobs = [Job(f"h{{i}}", "grid_jobs:heartbeat", {{"x": i, "seconds": {seconds}}})
                for i in range(2)]
        run_grid(jobs, {str(root)!r}, workers=2)
    """)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(TESTS), str(TESTS.parent)])}
    return subprocess.Popen([sys.executable, "-c", code], env=env, stderr=subprocess.PIPE,
                            text=True)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL])
def test_workers_end_with_their_parent(tmp_path, sig):
    root = tmp_path / "grid"
    proc = _grid_process(root)
    try:
        _wait_for_beats(root, ["h0", "h1"], proc)
        assert _still_beating(root, ["h0", "h1"], wait=0.3)
        proc.send_signal(sig)
        proc.wait(timeout=30)
        time.sleep(2.0)  # the kernel's death signal, then the workers' exit
        assert not _still_beating(root, ["h0", "h1"]), "a worker outlived its grid"
        assert not any(root.rglob("done.json"))
    finally:
        proc.kill()


def test_a_failed_job_ends_the_other_workers_at_once(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(TESTS))
    root = tmp_path / "grid"
    jobs = [Job("long", "grid_jobs:heartbeat", {"x": 0, "seconds": 120.0}),
            Job("bad", "grid_jobs:heartbeat", {"x": 1, "fail_after": 1.0})]
    start = time.monotonic()
    with pytest.raises(RuntimeError, match="job 1 failed on purpose"):
        run_grid(jobs, root, workers=2)
    assert time.monotonic() - start < 60, "the grid waited for the long job"
    assert not _still_beating(root, ["long"]), "the long job's worker was left running"


def test_a_second_grid_on_a_busy_folder_is_refused(tmp_path, monkeypatch):
    monkeypatch.syspath_prepend(str(TESTS))
    root = tmp_path / "grid"
    proc = _grid_process(root)
    try:
        _wait_for_beats(root, ["h0", "h1"], proc)
        jobs = [Job(f"h{i}", "grid_jobs:heartbeat", {"x": i, "seconds": 0.1})
                for i in range(2)]
        with pytest.raises(FolderBusyError, match="another tradelab process is running a "
                                                  "grid in it"):
            run_grid(jobs, root, workers=1)
        assert _still_beating(root, ["h0", "h1"])  # the first grid was not disturbed
    finally:
        proc.kill()
        proc.wait()
    # once its workers have gone too, the same folder is free again (the kernel dropped
    # their claims)
    jobs = [Job(f"h{i}", "grid_jobs:heartbeat", {"x": i, "seconds": 0.05}) for i in range(2)]
    deadline = time.monotonic() + 20
    while True:
        try:
            assert set(run_grid(jobs, root, workers=1)) == {"h0", "h1"}
            break
        except FolderBusyError:
            assert time.monotonic() < deadline, "the dead grid's workers kept their folders"
            time.sleep(0.2)


@pytest.mark.parametrize("workers", [1, 2])
def test_a_run_folder_held_elsewhere_is_refused_by_name(tmp_path, monkeypatch, workers):
    """E.g. a worker of another grid in a folder beside: the job stops with the folder's
    name, and nothing is written into it."""
    monkeypatch.syspath_prepend(str(TESTS))
    root = tmp_path / "grid"
    jobs = [Job(f"h{i}", "grid_jobs:heartbeat", {"x": i, "seconds": 0.05}) for i in range(2)]
    with claim_folder(root / "h1", "the run h1"):
        with pytest.raises(FolderBusyError, match=r"grid/h1 is in use"):
            run_grid(jobs, root, workers=workers)
    assert not (root / "h1" / "beat.txt").exists()


def test_train_refuses_a_run_folder_in_use(cli, tmp_path, tiny_features):
    config = write_small_toml(tmp_path / "small.toml")
    out = tmp_path / "run"
    with claim_folder(out, "a training run"):
        res = cli("train", "--config", config, "--features", tiny_features, "--out", out,
                  "--epochs", "1")
    assert res.exit_code == 2, res.stdout
    from tests._cli import one_red_line

    line = one_red_line(res)
    assert f"{out} is in use: another tradelab process is running a training run" in line
    assert list(out.iterdir()) == []  # nothing written into the other process's folder
