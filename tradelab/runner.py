"""Run a grid of independent jobs (e.g. one training run per (lambda, seed)) on a local
process pool or a Ray cluster, each in a folder of its own; resumable.

A job is finished when its folder holds ``done.json`` (written atomically as the job's last
act), so an interrupted grid rerun skips finished jobs and redoes only the others. Jobs run
in separate processes with one torch thread each: tiny LSTMs are fastest that way, and
processes fill the cores.

Populations (:class:`Batching`): jobs that can train together (the same key) run as one
unit in one process, a population of members, each member still in its own folder with its
own ``done.json``. A grid's batchable jobs are split evenly over the workers: ``n``
batchable jobs on ``w`` workers make populations of at most ``ceil(n / w)`` members
(:func:`tradelab.sizes.population_size`; 10 runs on 2 workers: 2 processes of 5; at most
``Batching.max_size``), each one process of the pool or one Ray task (``num_cpus=1``).
A job whose key is None runs alone, as without batching.

See docs/experiments.md.
"""

from __future__ import annotations

import importlib
import json
import logging
import math
import os
from collections.abc import Callable, Hashable, Iterable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from multiprocessing import active_children, get_context
from pathlib import Path

from data_pipeline.atomic import write_text_atomic
from tradelab.folder_lock import claim_folder, claim_folders
from tradelab.sizes import MAX_POPULATION, population_size

log = logging.getLogger(__name__)

DONE = "done.json"


@dataclass(frozen=True)
class Job:
    """One unit of work: ``target`` ('module:function') called as
    ``function(out_dir=Path, **kwargs)``; its return value (JSON-able) goes to done.json."""

    name: str
    target: str
    kwargs: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Batching:
    """How jobs train together in one process (populations; module docstring).

    Attributes:
        key: 'module:function' called in the calling process as
            ``function(out_dir=Path, **job.kwargs)`` for each unfinished job: jobs with
            one key (hashable, not None) may run as one population; None runs the job alone.
        target: 'module:function' called in the worker as
            ``function(out_dirs=[Path, ...], kwargs=[dict, ...], **options)`` for one
            population; returns one JSON-able result per member, in order (each member's
            done.json).
        options: the keyword arguments ``target`` takes beside (e.g. ``device``).
        max_size: the most members of one population.
    """

    key: str
    target: str
    options: dict = field(default_factory=dict)
    max_size: int = MAX_POPULATION


@dataclass(frozen=True)
class Population:
    """Jobs run as one population (one unit of work of the pool)."""

    jobs: tuple[Job, ...]


def job_dir(root: Path, job: Job) -> Path:
    return Path(root) / job.name


def is_done(root: Path, job: Job) -> bool:
    return (job_dir(root, job) / DONE).exists()


def read_result(root: Path, job: Job) -> dict:
    return json.loads((job_dir(root, job) / DONE).read_text())


def _resolve(target: str) -> Callable:
    module, _, name = target.partition(":")
    return getattr(importlib.import_module(module), name)


def _one_thread() -> None:
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass


# prctl(2)'s PR_SET_PDEATHSIG, from the Linux headers
_PR_SET_PDEATHSIG = 1


def end_with_parent(parent: int) -> None:
    """A pool worker's first act (``parent``: the pid that started it): end with it. On
    Linux the kernel sends SIGTERM when the parent dies (SIGTERM, kill -9 or a crash), so
    no worker of a stopped grid goes on writing into its run folders; elsewhere the pool's
    own shutdown ends it."""
    import ctypes
    import signal
    import sys

    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
        except (OSError, AttributeError):  # pragma: no cover - no prctl
            pass
    if os.getppid() != parent:  # the parent died before the request took effect
        os._exit(1)


def execute(job: Job, root: str) -> dict:
    """Run one job in this process and mark it done (atomically)."""
    _one_thread()
    with claim_folder(job_dir(Path(root), job), f"the run {job.name}") as out:
        result = _resolve(job.target)(out_dir=out, **job.kwargs)
        result = {"job": job.name, "result": result}
        write_text_atomic(out / DONE, json.dumps(result, indent=2, default=str))
    return result


def execute_population(batching: Batching, jobs: tuple[Job, ...], root: str
                       ) -> list[dict]:
    """Run a population of jobs in this process (``batching.target``) and mark each member
    done (atomically); one result per job, as :func:`execute` returns it."""
    _one_thread()
    with claim_folders([job_dir(Path(root), job) for job in jobs],
                       f"the population of {jobs[0].name}") as outs:
        found = _resolve(batching.target)(out_dirs=outs,
                                          kwargs=[dict(j.kwargs) for j in jobs],
                                          **batching.options)
        if len(found) != len(jobs):
            raise RuntimeError(f"{batching.target} returned {len(found)} results for "
                               f"{len(jobs)} jobs")
        results = []
        for job, out, result in zip(jobs, outs, found, strict=True):
            result = {"job": job.name, "result": result}
            write_text_atomic(out / DONE, json.dumps(result, indent=2, default=str))
            results.append(result)
    return results


def plan(todo: list[Job], root: Path, batching: Batching | None, workers: int
         ) -> list[Job | Population]:
    """The units of work of ``todo``: populations of the jobs that share a
    ``batching.key`` (at most :func:`tradelab.sizes.population_size` members each, split
    as evenly as possible, in order of first appearance), the other jobs alone. A
    population of one member is a population still (its member trains the way the others
    do)."""
    if batching is None or not todo:
        return list(todo)
    key_of = _resolve(batching.key)
    groups: dict[Hashable, list[Job]] = {}
    slots: list[Job | _Key] = []  # a job alone, or the key of a group (where it began)
    for job in todo:
        key = key_of(out_dir=job_dir(root, job), **job.kwargs)
        if key is None:
            slots.append(job)
            continue
        if key not in groups:
            slots.append(_Key(key))
        groups.setdefault(key, []).append(job)
    size = population_size(sum(len(g) for g in groups.values()), workers, batching.max_size)
    units: list[Job | Population] = []
    for slot in slots:
        if isinstance(slot, Job):
            units.append(slot)
            continue
        members = groups[slot.key]
        parts = math.ceil(len(members) / size)
        base, extra = divmod(len(members), parts)
        start = 0
        for i in range(parts):  # the first ``extra`` parts one member more
            stop = start + base + (i < extra)
            units.append(Population(tuple(members[start:stop])))
            start = stop
    return units


@dataclass(frozen=True)
class _Key:
    key: Hashable


def run_grid(jobs: Iterable[Job], root: str | Path, engine: str = "local",
             workers: int | None = None, address: str | None = None,
             on_done: Callable[[Job, dict], None] | None = None,
             batching: Batching | None = None) -> dict[str, dict]:
    """Run every unfinished job of ``jobs`` under ``root``; return all results by job name.

    Args:
        engine: 'local' (process pool of ``workers`` processes, default: the CPU count) or
            'ray' (a Ray cluster at ``address``, or a local Ray instance when None).
        on_done: called in this process after each job finishes (progress reporting; the
            members of a population one after another when it finishes).
        batching: run the jobs that can train together as populations (module
            docstring), split over ``workers`` (default: the CPU count, on Ray too); None:
            one job per process.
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
    if engine not in ("local", "ray"):
        raise ValueError(f"unknown engine {engine!r}: use local or ray")
    n_workers = workers or os.cpu_count() or 1
    units = plan(todo, root, batching, n_workers)
    if any(isinstance(u, Population) for u in units):
        sizes = [len(u.jobs) for u in units if isinstance(u, Population)]
        log.info("%d jobs as %d populations of %s members%s", sum(sizes), len(sizes),
                 "/".join(map(str, sorted(set(sizes), reverse=True))),
                 f", {len(units) - len(sizes)} alone" if len(units) > len(sizes) else "")
    with claim_folder(root, "a grid"):  # a second grid on this folder stops here
        if engine == "local":
            _run_local(units, root, n_workers, on_done, batching)
        else:
            _run_ray(units, root, address, on_done, batching)
    return {j.name: read_result(root, j) for j in jobs}


def _call(unit: Job | Population, root: str, batching: Batching | None):
    """The function and arguments that run ``unit`` in a worker."""
    if isinstance(unit, Population):
        return execute_population, (batching, unit.jobs, root)
    return execute, (unit, root)


def _report(unit: Job | Population, found, on_done) -> None:
    if on_done is None:
        return
    if isinstance(unit, Population):
        for job, result in zip(unit.jobs, found, strict=True):
            on_done(job, result)
    else:
        on_done(unit, found)


def _run_local(units: list[Job | Population], root: Path, workers: int, on_done,
               batching: Batching | None = None) -> None:
    if not units:
        return
    if workers == 1:
        for unit in units:
            fn, args = _call(unit, str(root), batching)
            _report(unit, fn(*args), on_done)
        return
    # spawn: a fresh interpreter per worker, no inherited torch threads or locks.
    context = get_context("spawn")
    pool = ProcessPoolExecutor(max_workers=min(workers, len(units)), mp_context=context,
                               initializer=end_with_parent, initargs=(os.getpid(),))
    before = set(active_children())
    try:
        pending = {}
        for unit in units:
            fn, args = _call(unit, str(root), batching)
            pending[pool.submit(fn, *args)] = unit
        while pending:
            finished, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in finished:
                unit = pending.pop(fut)
                _report(unit, fut.result(), on_done)
    except BaseException:
        # a failed job or Ctrl-C: end the other workers now rather than wait for
        # them (their checkpoints are written atomically; rerunning the grid resumes them)
        pool.shutdown(wait=False, cancel_futures=True)
        workers_left = [p for p in active_children() if p not in before]
        for process in workers_left:
            process.terminate()
        for process in workers_left:
            process.join(timeout=10)
        raise
    pool.shutdown(wait=True)


def _run_ray(units: list[Job | Population], root: Path, address: str | None, on_done,
             batching: Batching | None = None) -> None:
    try:
        import ray
    except ImportError as exc:
        raise ImportError("the Ray engine needs Ray: pip install 'tradelab[ray]'") from exc
    started = not ray.is_initialized()
    if started:
        ray.init(address=address, include_dashboard=False, log_to_driver=False,
                 configure_logging=False)
    try:
        remotes = {fn: ray.remote(num_cpus=1)(fn) for fn in (execute, execute_population)}
        refs = {}
        for unit in units:
            fn, args = _call(unit, str(root.resolve()), batching)
            refs[remotes[fn].remote(*args)] = unit
        try:
            while refs:
                ready, _ = ray.wait(list(refs), num_returns=1)
                for ref in ready:
                    unit = refs.pop(ref)
                    _report(unit, ray.get(ref), on_done)
        except BaseException:  # as _run_local: end the other tasks rather than wait
            for ref in refs:
                ray.cancel(ref, force=True)
            raise
    finally:
        if started:
            ray.shutdown()
