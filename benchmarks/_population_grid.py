"""The grid of benchmarks/population_speed.py, trained both ways on a 2-process spawn pool.

* runs alone (today's path): :func:`tradelab.runner.run_grid` on the jobs of
  :class:`tradelab.experiments.trading.grid.ExperimentSpec`, each the experiment's own
  job target ``tradelab.experiments.trading.grid:train_and_evaluate`` (train with
  evaluations every ``run.eval_every`` epochs, then the train/test backtest);
* populations: :func:`population_job` per group of members, one group per process, each a
  :class:`strategies.population.PopulationPPO` driven here as ``train_and_evaluate``
  drives a run alone: the same run folders (config.json, provenance.json, metrics.csv,
  tb/, last.pt every ``run.checkpoint_every`` epochs, final.pt, eval/train/, eval/test/),
  the same evaluations (:func:`tradelab.training.evaluate_pnl` of each member every
  ``run.eval_every`` epochs and at the end) and the same final backtest.

This driver exists only to measure. Users get population training from ``tradelab
experiment`` (the CLI groups the grid into populations and spreads them over processes;
``--no-population`` keeps one process per run); the benchmark drives PopulationPPO
itself so that it measures the population core, whatever the scheduling around it.
"""

from __future__ import annotations

import csv
import json
import math
import resource
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from multiprocessing import get_context
from pathlib import Path

TIMED_TARGET = "_population_grid:timed_train_and_evaluate"  # resolved in the workers


def children_cpu() -> float:
    """CPU seconds (user + system) of this process's finished, waited-for children."""
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def evaluations(epochs: int, every: int) -> int:
    """How many evaluations a run of ``epochs`` epochs makes (every ``every`` epochs and
    at the last, as :meth:`tradelab.training.TrainingRun.run` does; 0 when off)."""
    if not every:
        return 0
    return epochs // every + (1 if epochs % every else 0)


def timed_train_and_evaluate(out_dir, **kwargs) -> dict:
    """The experiment's own job, ``tradelab.experiments.trading.grid:train_and_evaluate``,
    run unchanged, with each epoch's CPU and wall seconds recorded (through the
    ``on_epoch`` hook of :meth:`tradelab.training.TrainingRun.run`; an epoch with an
    evaluation is marked). Returns the job's summary and the timings."""
    from tradelab.experiments.trading import grid
    from tradelab.training import TrainingRun

    cpu0, wall0 = time.process_time(), time.perf_counter()
    records: list[dict] = []
    original = TrainingRun.run

    def run(self, epochs=None, on_epoch=None, hparams=True):
        last = [time.process_time(), time.perf_counter()]

        def timed(row: dict) -> None:
            cpu, wall = time.process_time(), time.perf_counter()
            pnl = row.get("train_pnl")
            records.append({"cpu": cpu - last[0], "wall": wall - last[1],
                            "eval": isinstance(pnl, float) and math.isfinite(pnl)})
            last[:] = [cpu, wall]
            if on_epoch is not None:
                on_epoch(row)

        return original(self, epochs, on_epoch=timed, hparams=hparams)

    TrainingRun.run = run  # type: ignore[method-assign]  # this worker process only
    try:
        summary = grid.train_and_evaluate(out_dir=out_dir, **kwargs)
    finally:
        TrainingRun.run = original  # type: ignore[method-assign]
    return {"summary": summary, "epochs": records, "cpu": time.process_time() - cpu0,
            "wall": time.perf_counter() - wall0}


def run_alone_grid(spec, root: Path, workers: int) -> dict:
    """Today's path: the spec's runs alone, each the experiment's job
    (:func:`timed_train_and_evaluate`), on :func:`tradelab.runner.run_grid`'s
    ``workers``-process spawn pool. Returns the pool's wall and CPU seconds (every
    process, startup included) and each run's timings and summary."""
    from tradelab.runner import Job, run_grid

    jobs = [Job(j.name, TIMED_TARGET, j.kwargs) for j in spec.jobs()]
    cpu0, wall0 = children_cpu(), time.perf_counter()
    results = run_grid(jobs, root, workers=workers)
    return {"wall": time.perf_counter() - wall0, "cpu": children_cpu() - cpu0,
            "runs": {name: res["result"] for name, res in results.items()}}


def population_grid(config: dict, data: dict, groups: list[list[tuple[float, int]]],
                    epochs: int, root: Path, workers: int) -> dict:
    """The same runs as populations: each group of (lam, seed) members one
    :func:`population_job`, on a ``workers``-process spawn pool (as
    :func:`tradelab.runner.run_grid`'s: a fresh interpreter per worker). Returns the
    pool's wall and CPU seconds (every process, startup included) and each job's."""
    cpu0, wall0 = children_cpu(), time.perf_counter()
    with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
        futures = [pool.submit(population_job, str(root), config, data, group, epochs)
                   for group in groups]
        jobs = [f.result() for f in futures]
    return {"wall": time.perf_counter() - wall0, "cpu": children_cpu() - cpu0,
            "jobs": jobs}


def _append_row(path: Path, row: dict) -> None:
    new = not path.exists()
    with open(path, "a", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(row))
        if new:
            w.writeheader()
        w.writerow({k: (f"{v:.9g}" if isinstance(v, float) else v) for k, v in row.items()})


def population_job(root: str, config: dict, data: dict, members: list[tuple[float, int]],
                   epochs: int) -> dict:
    """Train ``members`` ((lam, seed) pairs) as one population for ``epochs`` epochs and
    evaluate each as ``train_and_evaluate`` evaluates a run alone, into
    ``root/lambda<L>_seed<S>/``. Returns this process's CPU and wall seconds: in total,
    of setting up, of each epoch (its evaluations apart), of each evaluation, of the final
    backtests; and each member's train and test PnL."""
    wall0, cpu0 = time.perf_counter(), time.process_time()
    import torch

    torch.set_num_threads(1)  # as tradelab.runner.execute
    from torch.utils.tensorboard import SummaryWriter

    from backtests.evaluation import evaluate_positions
    from strategies.checkpoint import FINAL
    from strategies.population import PopulationPPO
    from tradelab.config import TrainConfig
    from tradelab.envs.trading import TradingVectorEnv
    from tradelab.experiments.trading.data import experiment_panel
    from tradelab.experiments.trading.grid import EVAL_DIR, run_name
    from tradelab.policies import agent_positions, load_agent
    from tradelab.tensorboard import tag
    from tradelab.training import TrainingRun, evaluate_pnl, reading_fields

    cfg = TrainConfig.from_dict(config).replace(epochs=int(epochs))
    panel = experiment_panel(data)
    runs = [TrainingRun(Path(root) / run_name(lam, seed), cfg.replace(lam=lam, seed=seed),
                        panel, panel_info={"data_spec": data},
                        provenance={"data_spec": data}) for lam, seed in members]
    env = TradingVectorEnv(panel, num_envs=len(runs) * cfg.ppo.n_envs,
                           config=replace(cfg.env, split="train"), members=len(runs))
    pop = PopulationPPO(env, [r.cfg.ppo for r in runs], cfg.network)
    writers = [SummaryWriter(str(r.out / "tb")) for r in runs]
    reading = reading_fields(cfg.env.cost_model)
    every, eval_every = cfg.run.checkpoint_every, cfg.run.eval_every
    setup_s = time.perf_counter() - wall0
    records: list[dict] = []
    evals: list[dict] = []
    for _ in range(epochs):
        c_epoch, w_epoch = time.process_time(), time.perf_counter()
        n_before = len(evals)
        rows = pop.train_epoch()
        for p, (run, m) in enumerate(zip(runs, rows, strict=True)):
            row = m.as_dict()
            row["rollout_pnl"] = row["rollout_reward"]
            if eval_every and (m.epoch % eval_every == 0 or m.epoch == epochs):
                c0, w0 = time.process_time(), time.perf_counter()
                row.update(evaluate_pnl(pop.member_model(p), panel, cfg.env))
                evals.append({"cpu": time.process_time() - c0,
                              "wall": time.perf_counter() - w0})
            else:
                row.update(train_pnl=math.nan, test_pnl=math.nan)
            row.update(reading)
            _append_row(run.out / "metrics.csv", row)
            for key, val in row.items():
                if key != "epoch" and isinstance(val, float) and math.isfinite(val):
                    writers[p].add_scalar(tag(key), val, m.epoch)
            if m.epoch % every == 0 and m.epoch < epochs:
                run.ppo = pop.member_model(p)
                run.checkpoint()
        mine = evals[n_before:]  # this epoch's evaluations, timed apart
        records.append({k: now - start - sum(e[k] for e in mine) for k, now, start in
                        (("cpu", time.process_time(), c_epoch),
                         ("wall", time.perf_counter(), w_epoch))})
    for w in writers:
        w.close()
    t0 = time.perf_counter()
    summaries = {}
    for p, run in enumerate(runs):  # as train_and_evaluate: final.pt, then its backtests
        run.ppo = pop.member_model(p)
        run.checkpoint(final=True)
        agent, env_cfg = load_agent(run.out / FINAL)
        meta = {"strategy": f"ppo lambda={run.cfg.ppo.lam:g}", "lam": run.cfg.ppo.lam,
                "seed": run.cfg.ppo.seed, "epochs": epochs}
        overall = evaluate_positions(panel, lambda part, a=agent, e=env_cfg:
                                     agent_positions(a, part, e),
                                     run.out / EVAL_DIR, env_cfg.cost_model, meta)
        pnl = {s: overall.get(s, {}).get("total_pnl", math.nan) for s in ("train", "test")}
        run.write_hparams({"train_pnl": pnl["train"], "test_pnl": pnl["test"]})
        summaries[run.out.name] = {"train_pnl": pnl["train"], "test_pnl": pnl["test"]}
        (run.out / "done.json").write_text(json.dumps({"job": run.out.name,
                                                       "result": summaries[run.out.name]}))
    final_s = time.perf_counter() - t0
    return {"members": len(runs), "label": pop.label, "setup_s": setup_s,
            "epochs": records, "evals": evals, "final_s": final_s,
            "wall": time.perf_counter() - wall0, "cpu": time.process_time() - cpu0,
            "summaries": summaries}


def _mean(values: list[float]) -> float:
    return sum(values) / len(values) if values else math.nan


def alone_rates(runs: dict) -> tuple[dict, dict]:
    """(seconds per epoch of training, seconds per evaluation), CPU and wall, of the runs
    alone: the mean of their epochs after the first (a warm-up) without an evaluation;
    an evaluation's is its epoch's excess over that."""
    later = [r for run in runs.values() for r in run["epochs"][1:]]
    train = [r for r in later if not r["eval"]]
    evals = [r for r in later if r["eval"]]
    rate = {k: _mean([r[k] for r in train]) for k in ("cpu", "wall")}
    return rate, {k: _mean([r[k] for r in evals]) - rate[k] for k in ("cpu", "wall")}


def population_rates(job: dict) -> tuple[dict, dict]:
    """(seconds per epoch of training the whole population, seconds per evaluation of
    one member), CPU and wall, of one :func:`population_job`: the mean of its epochs
    after the first (a warm-up), evaluations timed apart."""
    rate = {k: _mean([r[k] for r in job["epochs"][1:]]) for k in ("cpu", "wall")}
    return rate, {k: _mean([e[k] for e in job["evals"]]) for k in ("cpu", "wall")}
