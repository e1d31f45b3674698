"""Population training measured against the machine's limit, and the Table I grid trained
both ways, side by side in one run.

Prints:
  [1] the FLOP limit: this core's peak fp32 multiply-add GFLOP/s from the microkernel
      benchmarks/fma_peak.c, built with the system C compiler for every ISA variant this
      CPU runs (benchmarks/_fma_peak.py; torch.mm where no compiler is found), and one
      thread of torch.mm on 2048 x 2048 as a second reference;
  [2] the FLOPs of one trading epoch of one agent, counted from the config
      (benchmarks/_epoch_flops.py; the formulas are in docs/population.md, "Measured
      against the machine");
  [3] per path, for one agent and for populations of P members (a Table I mix: lambda 0
      and 0.3 alternating), the CPU seconds (process_time, one thread) per agent-epoch of
      one epoch after a warm-up epoch, the achieved GFLOP/s, its share of the limit and
      the speed against the named baseline, the same lambda mix run alone on the native
      path in this run. Paths: run alone native, run alone reference,
      strategies.population.PopulationPPO with update='members' (each member's own
      native update) and update='batched' (the stacked reference);
  [4] the 10-run Table I grid (5 seeds x lambda {0, 0.3}) at --epochs epochs, both ways
      in this run (benchmarks/_population_grid.py): today's path, a 2-process spawn pool
      of runs alone (tradelab.runner.run_grid with the experiment's job target), against
      2 processes of 5 members each; evaluations as the experiment runs them (every
      run.eval_every epochs of tradelab/configs/ppo_trading.toml and at the end, then the
      train/test backtest). Wall and CPU seconds, the speed-up, and both extrapolated to
      Table I at 150 epochs and to the paper's protocol (2000 epochs x 5 seeds x 2
      lambdas);
  [5] whether each target of the population-training issue holds here.

The grid's population side is a driver of this benchmark: users run ``tradelab
experiment``, which schedules the populations itself (``--no-population``: runs alone).

Paper sizes throughout (tradelab/configs/ppo_trading.toml: 128 envs x 256 steps, 4 passes,
4 minibatches of 32), one torch thread per process, the synthetic market of
data_pipeline.synthetic (--preset).

    python benchmarks/population_speed.py            # about 10 min here: P 1-64, the
                                                     # batched reference up to P 16
    python benchmarks/population_speed.py --quick    # about 2 min: P 1, 4, 16 (batched 1,
                                                     # 4), a 3-epoch grid
    python benchmarks/population_speed.py --sections peak,flops,paths --sizes 1,16
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import _paths

_paths.add_to_sys_path()

from _epoch_flops import EpochFlops, check_heads, epoch_flops  # noqa: E402
from _fma_peak import Peak, machine_limit  # noqa: E402

SECTIONS = ("peak", "flops", "paths", "grid")
GRID_LAMBDAS, GRID_SEEDS = (0.0, 0.3), (0, 1, 2, 3, 4)
PROTOCOL_EPOCHS, TABLE_EPOCHS = 2000, 150


def member_lams(size: int) -> list[float]:
    """The lambdas of a population of ``size``: a Table I mix, 0 and 0.3 alternating."""
    return [GRID_LAMBDAS[i % 2] for i in range(size)]


def time_epoch(trainer, repeat: int) -> dict:
    """CPU and wall seconds of one epoch of ``trainer`` (a RecurrentPPO or a
    PopulationPPO) after one warm-up epoch (best of ``repeat``), and its rollout and
    update wall seconds (summed over members)."""
    trainer.train_epoch()
    best: dict = {"cpu": math.inf}
    for _ in range(repeat):
        c0, w0 = time.process_time(), time.perf_counter()
        rows = trainer.train_epoch()
        cpu, wall = time.process_time() - c0, time.perf_counter() - w0
        rows = rows if isinstance(rows, list) else [rows]
        if cpu < best["cpu"]:
            best = {"cpu": cpu, "wall": wall,
                    "rollout": sum(r.rollout_seconds for r in rows),
                    "update": sum(r.update_seconds for r in rows)}
    return best


class Paths:
    """Section [3]: builds and times each path on one panel and config."""

    def __init__(self, cfg, panel, limit: Peak, repeat: int):
        self.cfg, self.panel, self.limit, self.repeat = cfg, panel, limit, repeat
        self.flops: dict[float, EpochFlops] = {}
        self.alone: dict[str, dict[float, dict]] = {}

    def agent_flops(self, lams: list[float]) -> float:
        return float(sum(self.flops[lam].matmul for lam in lams))

    def run_alone(self, path: str) -> str:
        from tradelab.training import build_trading_ppo

        _paths.use(path)
        self.alone[path] = {}
        label = ""
        for lam in GRID_LAMBDAS:
            ppo = build_trading_ppo(self.panel, self.cfg.replace(lam=lam, seed=0))
            label = ppo.backend.label
            if lam not in self.flops:
                self.flops[lam] = epoch_flops(ppo.config, ppo.net_config, ppo.n_actions,
                                              self.cfg.env.episode_length)
            self.alone[path][lam] = time_epoch(ppo, self.repeat)
        return label

    def population(self, update: str, size: int) -> tuple[dict, str]:
        from strategies.population import PopulationPPO
        from tradelab.envs.trading import TradingVectorEnv

        _paths.use("native" if update == "members" else "reference")
        p = self.cfg.ppo
        configs = [replace(p, seed=i, lam=lam) for i, lam in enumerate(member_lams(size))]
        env = TradingVectorEnv(self.panel, num_envs=size * p.n_envs,
                               config=replace(self.cfg.env, split="train"), members=size)
        pop = PopulationPPO(env, configs, self.cfg.network, update=update)
        return time_epoch(pop, self.repeat), pop.label

    def baseline(self, path: str, lams: list[float]) -> float:
        """CPU seconds per agent-epoch of the mix ``lams`` run alone on ``path``."""
        return sum(self.alone[path][lam]["cpu"] for lam in lams) / len(lams)

    def row(self, name: str, size: int, r: dict, lams: list[float]) -> dict:
        """One printed row: ``r`` timed ``len(lams)`` agents of these lambdas (a
        population of ``size``, or the runs alone of the mix, ``size`` 1)."""
        per_agent = r["cpu"] / len(lams)
        gflops = self.agent_flops(lams) / r["cpu"] / 1e9
        out = {"path": name, "P": size, "s": per_agent, "gflops": gflops,
               "share": gflops / self.limit.gflops,
               "x_native": self.baseline("native", lams) / per_agent
               if "native" in self.alone else math.nan,
               "x_reference": self.baseline("reference", lams) / per_agent
               if "reference" in self.alone else math.nan}
        n = len(lams)
        print(f"  {name:18s} {size:3d} {per_agent:11.3f} {r['rollout'] / n:8.3f} "
              f"{r['update'] / n:7.3f} {gflops:8.1f} {100 * out['share']:7.1f} "
              f"{out['x_native']:7.2f}x {out['x_reference']:6.2f}x", flush=True)
        return out


def section_paths(args, cfg, panel, limit: Peak) -> tuple[list[dict], Paths]:
    runnable, skipped = _paths.runnable(["native", "reference"])
    for p, why in skipped.items():
        print(f"path {p} skipped: {why}")
    paths = Paths(cfg, panel, limit, args.repeat)
    labels = {p: paths.run_alone(p) for p in runnable}
    print(f"\n[3] per path: CPU s per agent-epoch (one epoch after a warm-up epoch, best of "
          f"{args.repeat}), GFLOP/s of the counted FLOPs, % of the {limit.name} limit "
          f"({limit.gflops:.1f} GFLOP/s), speed against the baselines: the same lambda mix "
          "run alone, native and reference, this run")
    print(f"  {'path':18s} {'P':>3s} {'CPU s/agent':>11s} {'rollout':>8s} {'update':>7s} "
          f"{'GFLOP/s':>8s} {'% peak':>7s} {'x native':>8s} {'x ref':>7s}")
    print(f"  {'':22s} {'':9s} {'(wall s per agent)':>18s} {'':16s} {'(x the run alone)':>17s}")
    rows = []
    for p in runnable:
        per = paths.alone[p]
        mix = {k: sum(per[lam][k] for lam in GRID_LAMBDAS) for k in ("cpu", "rollout",
                                                                      "update")}
        rows.append(paths.row(f"alone {p}", 1, mix, list(GRID_LAMBDAS)))
        print(f"  {'':23s}({labels[p]}; lambda 0: {per[0.0]['cpu']:.3f} s, lambda 0.3: "
              f"{per[0.3]['cpu']:.3f} s)")
    sizes = [int(s) for s in args.sizes.split(",")]
    if "native" in runnable:
        label = ""
        for size in sizes:
            r, label = paths.population("members", size)
            rows.append(paths.row("population members", size, r, member_lams(size)))
        print(f"  {'':23s}({label})")
    else:
        print("  population members skipped: the native path does not run here")
    batched = [s for s in sizes if s <= args.batched_max]
    if len(batched) < len(sizes):
        print(f"  (population batched: P <= {args.batched_max} only, --batched-max; each "
              "larger P costs about 2 s x 2 epochs x P here)")
    label = ""
    for size in batched:
        r, label = paths.population("batched", size)
        rows.append(paths.row("population batched", size, r, member_lams(size)))
    if batched:
        print(f"  {'':23s}({label})")
    return rows, paths


def section_grid(args, cfg) -> dict:
    from _population_grid import (
        alone_rates,
        evaluations,
        population_grid,
        population_rates,
        run_alone_grid,
    )

    from strategies.population import population_groups
    from tradelab.experiments.trading.data import DataSpec
    from tradelab.experiments.trading.grid import ExperimentSpec

    _paths.use("native")  # what `tradelab experiment` runs by default (backend auto)
    epochs, workers = args.epochs, args.workers
    data = DataSpec(kind="synthetic", preset=args.preset, seed=0).to_dict()
    spec = ExperimentSpec(config=cfg.to_dict(), lambdas=list(GRID_LAMBDAS),
                          seeds=list(GRID_SEEDS), epochs=epochs, data=data)
    members = [(lam, seed) for lam in GRID_LAMBDAS for seed in GRID_SEEDS]  # spec.jobs order
    configs = [replace(cfg.ppo, lam=lam, seed=seed) for lam, seed in members]
    size = math.ceil(len(members) / workers)
    groups = [[members[i] for i in g] for g in population_groups(configs, max_size=size)]
    every = cfg.run.eval_every
    n_runs = len(members)
    print(f"\n[4] the Table I grid: {n_runs} runs (seeds {GRID_SEEDS[0]}-{GRID_SEEDS[-1]} x "
          f"lambda {', '.join(f'{x:g}' for x in GRID_LAMBDAS)}), {epochs} epochs, evaluation "
          f"every {every} epochs and at the end, then the train/test backtest; synthetic "
          f"'{args.preset}' market; {workers} spawn processes each way; load average "
          f"{os.getloadavg()[0]:.2f} before", flush=True)
    with tempfile.TemporaryDirectory(prefix="population_speed_") as tmp:
        alone = run_alone_grid(spec, Path(tmp) / "alone", workers)
        print(f"  (a) runs alone, tradelab.runner.run_grid, the experiment's job: "
              f"{alone['wall']:.1f} s wall, {alone['cpu']:.1f} s CPU", flush=True)
        pop = population_grid(cfg.to_dict(), data, groups, epochs, Path(tmp) / "population",
                              workers)
    print(f"  (b) {len(groups)} populations of {'/'.join(str(len(g)) for g in groups)} "
          f"members ({pop['jobs'][0]['label']}): {pop['wall']:.1f} s wall, {pop['cpu']:.1f} s "
          f"CPU; load average {os.getloadavg()[0]:.2f} after")
    a_rate, a_eval = alone_rates(alone["runs"])
    print(f"      runs alone: {a_rate['cpu']:.3f} s CPU ({a_rate['wall']:.3f} s wall) per "
          f"epoch after the first, {a_eval['cpu']:.2f} s CPU per evaluation")
    rates = []
    for g, job in zip(groups, pop["jobs"], strict=True):
        rate, ev = population_rates(job)
        rates.append((job, rate, ev))
        lams = ", ".join(sorted({f"{lam:g}" for lam, _ in g}))
        print(f"      population of lambda {lams}: {rate['cpu']:.3f} s CPU "
              f"({rate['wall']:.3f} s wall) per epoch after the first = "
              f"{rate['cpu'] / job['members']:.3f} s per member-epoch, {ev['cpu']:.2f} s CPU "
              f"per evaluation; setup {job['setup_s']:.1f} s, final backtests "
              f"{job['final_s']:.1f} s, {job['wall']:.1f} s wall in all")
    # the same agents both ways: members equal runs alone (tests/test_population.py)
    diffs = [abs(alone["runs"][name]["summary"][k] - job["summaries"][name][k])
             for job in pop["jobs"] for name in job["summaries"]
             for k in ("train_pnl", "test_pnl")]
    print(f"      the same agents both ways: the members' final train/test PnL against "
          f"the runs alone's, max |diff| {max(diffs):.2e}")

    def alone_at(total: int, k: str) -> float:
        """Runs alone at ``total`` epochs: wall (k 'wall') or CPU seconds over the
        workers (k 'cpu': the wall on otherwise idle cores)."""
        more = (total - epochs) * a_rate[k] + (
            evaluations(total, every) - evaluations(epochs, every)) * a_eval[k]
        return alone[k] / (workers if k == "cpu" else 1) + n_runs / workers * more

    def pop_at(total: int, k: str) -> float:
        more = [(total - epochs) * rate[k] + (evaluations(total, every)
                - evaluations(epochs, every)) * ev[k] * job["members"]
                for job, rate, ev in rates]
        return (pop[k] / (workers if k == "cpu" else 1)
                + (max(more) if len(more) <= workers else sum(more) / workers))

    out: dict = {"epochs": epochs}
    print(f"  wall time: 'CPU' is the CPU seconds of both processes over {workers} cores "
          "(the wall time on otherwise idle cores), 'wall' the measured wall clock; beyond "
          f"{epochs} epochs, extrapolated at the rates above")
    for total in (epochs, TABLE_EPOCHS, PROTOCOL_EPOCHS):
        what = {epochs: "measured", TABLE_EPOCHS: "Table I at 150 epochs",
                PROTOCOL_EPOCHS: "paper protocol, 2000 epochs"}[total]
        est = {k: (alone_at(total, k), pop_at(total, k)) for k in ("cpu", "wall")}
        out[total] = est
        print(f"      {what:28s} runs alone {_hms(est['cpu'][0]):>14s} CPU "
              f"{_hms(est['wall'][0]):>14s} wall | populations {_hms(est['cpu'][1]):>14s} CPU "
              f"{_hms(est['wall'][1]):>14s} wall | speed-up {est['cpu'][0] / est['cpu'][1]:.2f}x "
              f"CPU, {est['wall'][0] / est['wall'][1]:.2f}x wall")
    return out


def _hms(seconds: float) -> str:
    h, rest = divmod(int(round(seconds)), 3600)
    m, s = divmod(rest, 60)
    return f"{h} h {m:02d} min" if h else f"{m} min {s:02d} s" if m else f"{s} s"


def section_targets(limit: Peak | None, rows: list[dict], grid: dict | None,
                    epoch_matmul: float | None = None, workers: int = 2) -> None:
    print("\n[5] the issue's targets on this machine:")
    if limit is not None and epoch_matmul:
        # what each time target asks of the machine, before any code: the grid's matmul
        # FLOPs over (target seconds x cores x the measured limit)
        runs = len(GRID_LAMBDAS) * len(GRID_SEEDS)
        need = runs * PROTOCOL_EPOCHS * epoch_matmul / (1800 * workers * limit.gflops * 1e9)
        print(f"  what the 30-min target asks: {runs} runs x {PROTOCOL_EPOCHS} epochs x "
              f"{epoch_matmul / 1e9:.2f} GFLOP of matmul work in 1800 s on {workers} cores is "
              f"{100 * need:.0f} % of the FLOP limit, sustained, training alone (no "
              f"evaluation, no elementwise work); at the 3x-of-the-limit target it takes "
              f"{_hms(3 * need * 1800)}")
        if grid:
            alone = grid[TABLE_EPOCHS]["cpu"][0]
            need4 = runs * TABLE_EPOCHS * epoch_matmul / (alone / 4 * workers
                                                         * limit.gflops * 1e9)
            print(f"  what the 4x target asks: Table I in {_hms(alone / 4)} (a quarter of "
                  f"the runs alone's {_hms(alone)}) is {100 * need4:.0f} % of the FLOP limit, "
                  "sustained, evaluations included")

    def verdict(ok: bool) -> str:
        return "holds" if ok else "does NOT hold"

    if grid:
        cpu, wall = grid[TABLE_EPOCHS]["cpu"], grid[TABLE_EPOCHS]["wall"]
        print(f"  Table I grid at 150 epochs >= 4x faster than the 2-process pool of runs "
              f"alone: {cpu[0] / cpu[1]:.2f}x CPU, {wall[0] / wall[1]:.2f}x wall "
              f"(extrapolated from {grid['epochs']} epochs) -> {verdict(cpu[0] / cpu[1] >= 4)}")
        cpu, wall = grid[PROTOCOL_EPOCHS]["cpu"], grid[PROTOCOL_EPOCHS]["wall"]
        print(f"  the paper's protocol (2000 epochs x 5 seeds x 2 lambdas) <= 30 min wall: "
              f"{_hms(cpu[1])} on idle cores, {_hms(wall[1])} by the wall clock here "
              f"-> {verdict(cpu[1] <= 1800)}")
    else:
        print("  grid targets: not measured (section grid not run)")
    big = [r for r in rows if r["path"].startswith("population") and r["P"] >= 16]
    if limit is not None and big:
        best = max(big, key=lambda r: r["share"])
        print(f"  per agent at P >= 16 within 3x of the FLOP limit ({limit.name} "
              f"{limit.gflops:.1f} GFLOP/s): best {best['path']} P={best['P']} at "
              f"{100 * best['share']:.1f} % of it, {1 / best['share']:.1f}x the limit's time "
              f"-> {verdict(best['share'] >= 1 / 3)}")
    else:
        print("  within 3x of the FLOP limit at P >= 16: not measured (no population of 16+)")
    ref = [r for r in rows if r["path"] == "population batched" and r["P"] > 1
           and math.isfinite(r["x_reference"])]
    if ref:
        best = max(ref, key=lambda r: r["x_reference"])
        print(f"  reference population >= 2x faster per agent than the reference alone: "
              f"best P={best['P']} at {best['x_reference']:.2f}x (P measured: "
              f"{', '.join(str(r['P']) for r in ref)}) -> {verdict(best['x_reference'] >= 2)}")
    else:
        print("  reference population >= 2x: not measured (no batched population of 2+)")
    print("  (the single-run CartPole ratio against sb3-contrib: "
          "benchmarks/cartpole_vs_sb3.py)")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0].replace("\n", " "),
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="\n\n".join(__doc__.split("\n\n")[1:]))
    ap.add_argument("--quick", action="store_true",
                    help="about 2 min: P 1, 4, 16 (batched up to 4), a 3-epoch grid")
    ap.add_argument("--sizes", default=None,
                    help="population sizes, comma-separated (default 1,2,4,8,16,32,64; "
                    "--quick 1,4,16)")
    ap.add_argument("--batched-max", type=int, default=None,
                    help="largest P timed on the batched reference (default 16, --quick 4): "
                    "it costs about 2 s x 2 epochs x P here")
    ap.add_argument("--epochs", type=int, default=None,
                    help="epochs of the grid comparison (default 10, --quick 3)")
    ap.add_argument("--repeat", type=int, default=1,
                    help="timed epochs per path and size after the warm-up (best is kept)")
    ap.add_argument("--workers", type=int, default=2,
                    help="processes of each grid pool (default 2: the issue's 2-process pool)")
    ap.add_argument("--preset", default="small", choices=("tiny", "small", "demo", "full"),
                    help="synthetic market preset (default small: 6 pairs, 6 months)")
    ap.add_argument("--sections", default=",".join(SECTIONS),
                    help=f"which to run, comma-separated: {', '.join(SECTIONS)}")
    args = ap.parse_args(argv)
    args.sizes = args.sizes or ("1,4,16" if args.quick else "1,2,4,8,16,32,64")
    args.batched_max = args.batched_max or (4 if args.quick else 16)
    args.epochs = args.epochs or (3 if args.quick else 10)
    sections = [s.strip() for s in args.sections.split(",") if s.strip()]
    problems = []
    if not sections or any(s not in SECTIONS for s in sections):
        problems.append(f"--sections {args.sections!r}: use some of {', '.join(SECTIONS)}")
    try:
        if min(int(s) for s in args.sizes.split(",")) < 1:
            raise ValueError
    except ValueError:
        problems.append(f"--sizes {args.sizes!r}: give positive integers, e.g. 1,4,16")
    if args.epochs < 3:
        problems.append(f"--epochs {args.epochs}: give at least 3 (a warm-up epoch, a timed "
                        "one, one with the evaluation)")
    for name in ("workers", "repeat", "batched_max"):
        if getattr(args, name) < 1:
            problems.append(f"--{name.replace('_', '-')} {getattr(args, name)}: give at "
                            "least 1")
    if problems:
        print(f"population_speed.py: {problems[0]}", file=sys.stderr)
        raise SystemExit(2)

    import torch

    torch.set_num_threads(1)
    torch.empty(1 << 22).fill_(0)  # glibc's allocator in a trainer's steady state (_cpu.py)
    from _cpu import print_cpu_line

    from data_pipeline.synthetic import synthetic_panel
    from tradelab.config import load_train_config

    print_cpu_line()
    t_start = time.perf_counter()
    cfg = load_train_config()
    p = cfg.ppo
    print(f"config: {p.n_envs} envs x {p.rollout_len} steps, {p.ppo_passes} passes, "
          f"{p.n_envs // p.minibatch_envs} minibatches of {p.minibatch_envs}, lambda 0 and "
          f"0.3; one torch thread per process; synthetic '{args.preset}' market")
    limit = None
    if "peak" in sections or "paths" in sections:
        limit, peaks, notes = machine_limit(quick=args.quick)
        print("\n[1] the FLOP limit, one core, fp32 (best of 3, CPU seconds):")
        for peak in peaks:
            print("  " + peak.line())
        for note in notes:
            print("  " + note)
        print(f"  limit used below: {limit.name}, {limit.gflops:.1f} GFLOP/s")
    panel = synthetic_panel(args.preset, 0) if {"flops", "paths"} & set(sections) else None
    matmuls: list[float] = []
    if "flops" in sections:
        from tradelab.training import build_trading_ppo

        shape = build_trading_ppo(panel, cfg)  # the networks' input sizes and actions
        net = shape.net_config
        print(f"\n[2] FLOPs of one epoch of one agent (multiply-add = 2; "
              f"docs/population.md, 'Measured against the machine'): F = {net.obs_dim} "
              f"features, position one-hot {net.pos_dim}, {shape.n_actions} actions, H "
              f"{net.lstm_hidden}, MLP {net.mlp_hidden}:")
        for lam in GRID_LAMBDAS:
            e = epoch_flops(replace(p, lam=lam), net, shape.n_actions, cfg.env.episode_length)
            matmuls.append(e.matmul)
            print(f"  lambda {lam:g}:")
            for line in e.lines():
                print("    " + line)
            if limit is not None:
                print(f"    at the limit: {e.matmul / limit.gflops / 1e9:.3f} s per epoch")
        formula, fwd, bwd = check_heads(net, shape.n_actions)
        print(f"  checked: torch.utils.flop_counter on the reference actor's layers after the "
              f"LSTM counts {fwd:,} FLOPs per sample forward (the formula: {formula:,}) and "
              f"{bwd:,} backward (the 2x counted: {2 * formula:,}, less input gradients no "
              "path needs)")
    rows: list[dict] = []
    if "paths" in sections and limit is not None:
        rows, _ = section_paths(args, cfg, panel, limit)
    grid = section_grid(args, cfg) if "grid" in sections else None
    section_targets(limit, rows, grid, sum(matmuls) / len(matmuls) if matmuls else None,
                    args.workers)
    print(f"\n(benchmark wall time {_hms(time.perf_counter() - t_start)})")


if __name__ == "__main__":
    main()
