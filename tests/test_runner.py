import json
from pathlib import Path

import pytest

from tradelab.runner import Job, is_done, run_grid


def _jobs(n, fail_on=None):
    return [Job(f"x{i}", "grid_jobs:square", {"x": i, "fail_on": fail_on})
            for i in range(n)]


def _calls(log):
    return sorted(json.loads(line)["x"] for line in log.read_text().splitlines())


@pytest.mark.slow
def test_local_pool_runs_all_jobs_in_worker_processes(tmp_path, monkeypatch):
    log = tmp_path / "calls.log"
    monkeypatch.setenv("GRID_LOG", str(log))
    results = run_grid(_jobs(4), tmp_path / "grid", workers=2)
    assert {k: v["result"]["square"] for k, v in results.items()} == {
        "x0": 0, "x1": 1, "x2": 4, "x3": 9}
    pids = {v["result"]["pid"] for v in results.values()}
    import os

    assert os.getpid() not in pids
    assert _calls(log) == [0, 1, 2, 3]


def test_interrupted_grid_resumes_and_skips_finished_jobs(tmp_path, monkeypatch):
    log = tmp_path / "calls.log"
    monkeypatch.setenv("GRID_LOG", str(log))
    root = tmp_path / "grid"
    with pytest.raises(RuntimeError, match="job 2 interrupted"):
        run_grid(_jobs(4, fail_on=2), root, workers=1)
    assert [is_done(root, j) for j in _jobs(4)] == [True, True, False, False]
    log.write_text("")
    results = run_grid(_jobs(4), root, workers=1)
    assert _calls(log) == [2, 3]  # finished jobs were not rerun
    assert len(results) == 4 and results["x3"]["result"]["square"] == 9


def test_duplicate_names_and_unknown_engine(tmp_path):
    with pytest.raises(ValueError, match="unique"):
        run_grid([Job("a", "x:y"), Job("a", "x:y")], tmp_path)
    with pytest.raises(ValueError, match="unknown engine"):
        run_grid(_jobs(1), tmp_path, engine="spark")


@pytest.mark.slow
def test_ray_engine_on_a_local_instance(tmp_path, monkeypatch):
    import ray  # the optional extra: pip install 'tradelab[ray]' (the test command installs it)

    log = tmp_path / "calls.log"
    monkeypatch.setenv("GRID_LOG", str(log))
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"GRID_LOG": str(log),
                                         "PYTHONPATH": str(Path(__file__).parent)}})
    try:
        results = run_grid(_jobs(3), tmp_path / "grid", engine="ray")
    finally:
        ray.shutdown()
    assert [results[f"x{i}"]["result"]["square"] for i in range(3)] == [0, 1, 4]
    assert _calls(log) == [0, 1, 2]
