"""The CartPole grid of Table II (``tradelab cartpole``): the jobs of every protocol,
train-noise setting, lambda and seed (and the sb3-contrib reference runs), the result
folder's ``config.json`` and ``provenance.json``, the runs on a process pool (resumable:
finished runs are skipped) and the summary tables.

By default our runs train as populations (:mod:`tradelab.experiments.cartpole.population`):
the runner (:class:`tradelab.runner.Batching`) splits the unfinished runs of one
protocol and train-noise setting into populations, enough of them to give every worker
one, each population one unit of the process pool; ``population=False``
(``--no-population``) keeps one process per run. The sb3-contrib reference runs are
always one process each.

Runs of one protocol name with other settings never mix in one folder
(:func:`merged_protocols`); the zoo protocol of the sb3 reference runs is recorded as
``sb3-<name>``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from strategies.config import RegularizerConfig
from tradelab.errors import ConfigError
from tradelab.experiments.cartpole.protocol import CartPoleProtocol, load_protocol

if TYPE_CHECKING:
    from tradelab.runner import Job

log = logging.getLogger(__name__)

JOBS_DIR = "jobs"


def job_name(env_id: str, noise: bool, lam: float, seed: int, protocol: str = "paper",
             regularizer: RegularizerConfig | None = None) -> str:
    """The folder of one of our runs: ``CartPole-v1_paper_clean_lam0.3_seed2``; a
    regularizer other than the default (the paper's Eq. 4) is named before the lambda:
    ``CartPole-v1_zoo_clean_weight_decay_lam0.3_seed2`` (:func:`regularizer_slug`)."""
    reg = "" if regularizer is None or regularizer == RegularizerConfig() else \
        f"_{regularizer_slug(regularizer)}"
    return f"{env_id}_{protocol}_{'noise' if noise else 'clean'}{reg}_lam{lam:g}_seed{seed}"


def regularizer_slug(regularizer: RegularizerConfig) -> str:
    """The regularizer's label as a folder name part: ``contractive(optimizer=sgd)`` ->
    ``contractive-optimizer-sgd`` (letters, digits, '.', '_' and '-' only)."""
    return re.sub(r"[^A-Za-z0-9._]+", "-", regularizer.label).strip("-")


def sb3_job_name(env_id: str, noise: bool, seed: int, protocol: str = "zoo") -> str:
    """The folder of one sb3-contrib reference run: ``CartPole-v1_sb3-zoo_clean_seed0``."""
    return f"{env_id}_sb3-{protocol}_{'noise' if noise else 'clean'}_seed{seed}"


def load_protocols(specs: list[str], change: Callable[[CartPoleProtocol], CartPoleProtocol]
                   | None = None) -> list[CartPoleProtocol]:
    """The protocols named by ``specs`` ('paper', 'zoo' or TOML paths), each passed through
    ``change`` (the command line's settings); names must be distinct."""
    protos = [load_protocol(s) for s in specs]
    if change is not None:
        protos = [change(p) for p in protos]
    names = [p.name for p in protos]
    if len(set(names)) != len(names):
        raise ConfigError(f"--protocol {','.join(specs)!r}: protocol names must be "
                          f"distinct, got {names}")
    return protos


def merged_protocols(root: Path, env_id: str, protocols: dict[str, dict]) -> dict:
    """The protocols recorded in ``root/config.json`` merged with ``protocols``; a
    protocol of the same name with other settings (or another env) is refused so that
    runs of different settings never mix in one table."""
    cfg_path = root / "config.json"
    if not cfg_path.exists():
        return dict(protocols)
    saved = json.loads(cfg_path.read_text())
    if saved.get("env", env_id) != env_id:
        raise ConfigError(f"{root} holds {saved['env']} runs (asked: {env_id}); use another "
                          "--out")
    known = saved.get("protocols", {})
    for name, proto in protocols.items():
        if name in known and known[name] != proto:
            diff = {f"{t}.{k}": (known[name].get(t, {}).get(k), v)
                    for t, table in proto.items() for k, v in table.items()
                    if known[name].get(t, {}).get(k) != v}
            raise ConfigError(f"{root} holds {name!r} runs made with other settings "
                              f"{ {k: v[0] for k, v in diff.items()} } (asked: "
                              f"{ {k: v[1] for k, v in diff.items()} }); use another --out "
                              "or the same settings to resume")
    return {**known, **protocols}


@dataclass
class CartPoleGrid:
    """One Table II grid.

    Attributes:
        root: the result folder. protocols: our runs' protocols. noises: train-noise
        settings (False clean, True noisy observations). lambdas, seeds: of our runs.
        sb3_seeds: seeds of the sb3-contrib reference runs (zoo protocol, :attr:`sb3`).
        no_velocity: CartPoleNoVel (position and angle only). workers: processes (default
        the CPU count). population: train our runs as populations (False: one process
        per run). regularizers: what each lambda > 0 weighs, one run per regularizer
        (``--regularizers``; empty: each protocol's own ``ppo.regularizer``); lambda 0
        runs once, the baseline of every regularizer
        (:meth:`~tradelab.experiments.cartpole.protocol.CartPoleProtocol.run_regularizer`).
    """

    root: Path
    protocols: list[CartPoleProtocol]
    noises: list[bool]
    lambdas: list[float]
    seeds: list[int]
    sb3_seeds: list[int] = field(default_factory=list)
    sb3: CartPoleProtocol | None = None
    no_velocity: bool = False
    workers: int | None = None
    population: bool = True
    regularizers: list[RegularizerConfig] = field(default_factory=list)

    def __post_init__(self) -> None:
        slugs = [regularizer_slug(r) for r in self.regularizers]
        if len(set(slugs)) != len(slugs):
            raise ConfigError(f"--regularizers {', '.join(r.label for r in self.regularizers)}:"
                              " the regularizers must be distinct (their folder names are "
                              f"{slugs})")

    def runs_of(self, proto: CartPoleProtocol) -> list[tuple[float, RegularizerConfig]]:
        """(lambda, regularizer) of the runs of one seed of ``proto``: lambda 0 once (the
        baseline), every other lambda once per regularizer."""
        regs = self.regularizers or [proto.ppo.regularizer]
        out: list[tuple[float, RegularizerConfig]] = []
        for lam in self.lambdas:
            for reg in ([None] if lam == 0 else regs):
                out.append((lam, proto.run_regularizer(lam, reg)))
        return out

    @property
    def env_id(self) -> str:
        return "CartPoleNoVel" if self.no_velocity else "CartPole-v1"

    def asked(self) -> dict[str, dict]:
        """Every protocol of the grid by the name its runs are recorded under."""
        asked = {p.name: p.to_dict() for p in self.protocols}
        if self.sb3 is not None and self.sb3_seeds:
            asked[f"sb3-{self.sb3.name}"] = self.sb3.to_dict()
        return asked

    def jobs(self) -> list:
        """The sb3-contrib runs (about 10x ours: first, so that they do not trail at the
        end), then ours."""
        from tradelab.experiments.cartpole import sb3_reference
        from tradelab.experiments.cartpole.grid import JOB_TARGET
        from tradelab.runner import Job

        jobs = [Job(sb3_job_name(self.env_id, nz, s, self.sb3.name), sb3_reference.JOB_TARGET,
                    {"seed": s, "noise": nz, "no_velocity": self.no_velocity,
                     "protocol": self.sb3.to_dict()})
                for nz in self.noises for s in self.sb3_seeds] if self.sb3 else []
        jobs += [Job(job_name(self.env_id, nz, lm, s, p.name, reg), JOB_TARGET,
                     {"lam": lm, "seed": s, "noise": nz, "no_velocity": self.no_velocity,
                      "protocol": p.to_dict(),
                      # only where it is not the protocol's own: the kwargs (and done.json)
                      # of a grid without --regularizers are those of earlier grids
                      **({} if reg == p.ppo.regularizer
                         else {"regularizer": dataclasses.asdict(reg)})})
                 for p in self.protocols for nz in self.noises
                 for lm, reg in self.runs_of(p) for s in self.seeds]
        return jobs

    def n_runs(self) -> int:
        """Our runs (the sb3-contrib reference runs not counted)."""
        return len(self.noises) * len(self.seeds) * sum(len(self.runs_of(p))
                                                        for p in self.protocols)

    def n_workers(self) -> int:
        return self.workers or os.cpu_count() or 1

    def runs_at_once(self) -> int:
        """Processes at once (populations count as one each)."""
        return max(1, min(self.n_workers(), self.n_runs()))

    def trained_at_once(self) -> int:
        """Our runs held in memory at once: every run where they train as populations
        (the workers' populations together), else one per process."""
        return max(1, self.n_runs()) if self.trains_populations() else self.runs_at_once()

    def population_unavailable(self) -> str | None:
        """Why our runs train one per process although populations were asked, or None."""
        from strategies.population import unavailable_reason

        return unavailable_reason() if self.population else None

    def trains_populations(self) -> bool:
        return self.population and self.population_unavailable() is None

    def run_order(self) -> list[Job]:
        """:meth:`jobs` in the order the runner gets them: the sb3-contrib runs first, then
        ours by protocol, noise and seed, the lambdas of a seed side by side, so that the
        runner's populations (consecutive runs of one key) each get their share of every
        lambda (a contractive update costs more than a baseline one)."""
        from tradelab.experiments.cartpole.grid import JOB_TARGET

        jobs = self.jobs()
        ours = [j for j in jobs if j.target == JOB_TARGET]
        protos = [p.name for p in self.protocols]
        order = {j.name: i for i, j in enumerate(ours)}  # regularizers as listed
        ours.sort(key=lambda j: (protos.index(j.kwargs["protocol"]["protocol"]["name"]),
                                 self.noises.index(j.kwargs["noise"]),
                                 self.seeds.index(j.kwargs["seed"]),
                                 self.lambdas.index(j.kwargs["lam"]), order[j.name]))
        return [j for j in jobs if j.target != JOB_TARGET] + ours

    def batching(self):
        """How the runner groups our runs into populations
        (:class:`tradelab.runner.Batching` over
        :mod:`tradelab.experiments.cartpole.population`), or None: one process per run."""
        from tradelab.experiments.cartpole.population import POPULATION_KEY, POPULATION_TARGET
        from tradelab.runner import Batching

        return Batching(POPULATION_KEY, POPULATION_TARGET) if self.trains_populations() \
            else None


def check_grid_memory(grid: CartPoleGrid) -> None:
    """Refuse a grid whose runs at once need more memory than this machine has
    (CartPole's 4 observations), before any folder or process."""
    from tradelab.sizes import check_parts, train_parts

    at_once = grid.trained_at_once()
    how = (f"--workers {grid.workers}" if grid.workers
           else f"--workers default: all {grid.runs_at_once()} cores")
    if grid.trains_populations():
        how = "trained as populations (--no-population: one run per process)"
    for p in grid.protocols:
        check_parts(train_parts(p.ppo, p.network, n_features=4), at_once, how,
                    source=f"--protocol {p.name}")


def run_cartpole_grid(grid: CartPoleGrid,
                      on_start: Callable[[int, int, dict], None] | None = None,
                      on_done: Callable | None = None):
    """Run every job of ``grid`` not yet done into ``grid.root`` (``config.json``,
    ``provenance.json``, ``jobs/<name>/``) and write the summary (summary.md/.json,
    comparisons.json, evals.csv/.json).

    ``on_start(n_jobs, n_done, backend)`` is called once the folder is set up (``backend``:
    the record of the backend the runs resolve, :func:`tradelab.provenance.backend_record`),
    ``on_done(job, result)`` per finished run (the runner's callback). Also writes
    statistics.md/.json (:func:`~tradelab.experiments.cartpole.statistics
    .write_statistics`). Returns the summary rows, the method-minus-baseline comparisons of
    the final scores (:func:`~tradelab.experiments.cartpole.table_two.write_summary`) and
    the per-statistic comparisons of every arm with its baseline."""
    from data_pipeline.atomic import write_text_atomic
    from tradelab.experiments.cartpole.statistics import write_statistics
    from tradelab.experiments.cartpole.table_two import write_summary
    from tradelab.provenance import backend_record, provenance
    from tradelab.runner import is_done, read_result, run_grid

    root = Path(grid.root)
    known = merged_protocols(root, grid.env_id, grid.asked())
    jobs = grid.jobs()
    root.mkdir(parents=True, exist_ok=True)
    wanted = {p.name: p.ppo.backend for p in grid.protocols}  # what each protocol resolves
    ran = {name: backend_record(value) for name, value in wanted.items()}
    backend = next(iter(ran.values()), backend_record())
    config = {"env": grid.env_id, "noises": grid.noises, "lambdas": grid.lambdas,
              "regularizers": [r.label for r in grid.regularizers],
              "seeds": grid.seeds, "sb3_seeds": grid.sb3_seeds,
              "protocol_names": [p.name for p in grid.protocols], "protocols": known,
              "backend": backend}
    prov = provenance(backend=next(iter(wanted.values()), "auto"))
    if len({json.dumps(r, sort_keys=True) for r in ran.values()}) > 1:
        config["backend_by_protocol"] = prov["backend_by_protocol"] = ran
    write_text_atomic(root / "config.json", json.dumps(config, indent=2))
    write_text_atomic(root / "provenance.json", json.dumps(prov, indent=2))
    jobs_dir = root / JOBS_DIR
    done_before = sum(is_done(jobs_dir, j) for j in jobs)
    if on_start is not None:
        on_start(len(jobs), done_before, backend)
    run_grid(grid.run_order(), jobs_dir, workers=grid.n_workers(), on_done=on_done,
             batching=grid.batching())
    results = [read_result(jobs_dir, j)["result"] for j in jobs]
    rows, comparisons = write_summary(root, results)
    _, arm_comparisons = write_statistics(root, results)
    return rows, comparisons, arm_comparisons
