"""Run a grid of independent jobs (e.g. one training run per (lambda, seed)) on a local
process pool or a Ray cluster, each in a folder of its own; resumable.

A job is finished when its folder holds ``done.json`` (written atomically as the job's last
act), so an interrupted grid rerun skips finished jobs and redoes only the others. Jobs run
in separate processes with one torch thread each: tiny LSTMs are fastest that way, and
processes fill the cores.

See docs/experiments.md.
"""

from __future__ import annotations

import importlib
import json
import logging
import os
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path

from data_pipeline.atomic import write_text_atomic

log = logging.getLogger(__name__)

DONE = "done.json"


@dataclass(frozen=True)
class Job:
    """One unit of work: ``target`` ('module:function') called as
    ``function(out_dir=Path, **kwargs)``; its return value (JSON-able) goes to done.json."""

    name: str
    target: str
    kwargs: dict = field(default_factory=dict)


def job_dir(root: Path, job: Job) -> Path:
    return Path(root) / job.name


def is_done(root: Path, job: Job) -> bool:
    return (job_dir(root, job) / DONE).exists()


def read_result(root: Path, job: Job) -> dict:
    return json.loads((job_dir(root, job) / DONE).read_text())


def _resolve(target: str) -> Callable:
    module, _, name = target.partition(":")
    return getattr(importlib.import_module(module), name)


def execute(job: Job, root: str) -> dict:
    """Run one job in this process and mark it done (atomically)."""
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass
    out = job_dir(Path(root), job)
    out.mkdir(parents=True, exist_ok=True)
    return write_done(out, job.name, _resolve(job.target)(out_dir=out, **job.kwargs))


def write_done(out: Path, name: str, result) -> dict:
    """Mark the job ``name`` in folder ``out`` finished with ``result`` (atomically, its
    last act); also for a job that finishes other jobs' folders besides its own (a
    population training several runs, each in its own folder)."""
    record = {"job": name, "result": result}
    write_text_atomic(Path(out) / DONE, json.dumps(record, indent=2, default=str))
    return record


def run_grid(jobs: Iterable[Job], root: str | Path, engine: str = "local",
             workers: int | None = None, address: str | None = None,
             on_done: Callable[[Job, dict], None] | None = None) -> dict[str, dict]:
    """Run every unfinished job of ``jobs`` under ``root``; return all results by job name.

    Args:
        engine: 'local' (process pool of ``workers`` processes, default: the CPU count) or
            'ray' (a Ray cluster at ``address``, or a local Ray instance when None).
        on_done: called in this process after each job finishes (progress reporting).
    """
    root = Path(root)
    jobs = list(jobs)
    names = [j.name for j in jobs]
    if len(set(names)) != len(names):
        raise ValueError("job names must be unique")
    todo = [j for j in jobs if not is_done(root, j)]
    skipped = len(jobs) - len(todo)
    if skipped:
        log.info("resuming: %d of %d jobs already finished, skipped", skipped, len(jobs))
    if engine == "local":
        _run_local(todo, root, workers or os.cpu_count() or 1, on_done)
    elif engine == "ray":
        _run_ray(todo, root, address, on_done)
    else:
        raise ValueError(f"unknown engine {engine!r}: use local or ray")
    return {j.name: read_result(root, j) for j in jobs}


def _run_local(todo: list[Job], root: Path, workers: int, on_done) -> None:
    if not todo:
        return
    if workers == 1:
        for job in todo:
            result = execute(job, str(root))
            if on_done:
                on_done(job, result)
        return
    # spawn: a fresh interpreter per worker, no inherited torch threads or locks.
    with ProcessPoolExecutor(max_workers=min(workers, len(todo)),
                             mp_context=get_context("spawn")) as pool:
        pending = {pool.submit(execute, job, str(root)): job for job in todo}
        while pending:
            finished, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in finished:
                job = pending.pop(fut)
                result = fut.result()
                if on_done:
                    on_done(job, result)


def _run_ray(todo: list[Job], root: Path, address: str | None, on_done) -> None:
    try:
        import ray
    except ImportError as exc:
        raise ImportError("the Ray engine needs Ray: pip install 'tradelab[ray]'") from exc
    started = not ray.is_initialized()
    if started:
        ray.init(address=address, include_dashboard=False, log_to_driver=False,
                 configure_logging=False)
    try:
        remote = ray.remote(num_cpus=1)(execute)
        refs = {remote.remote(job, str(root.resolve())): job for job in todo}
        while refs:
            ready, _ = ray.wait(list(refs), num_returns=1)
            for ref in ready:
                job = refs.pop(ref)
                result = ray.get(ref)
                if on_done:
                    on_done(job, result)
    finally:
        if started:
            ray.shutdown()
