"""sb3-contrib RecurrentPPO vs this project's recurrent PPO on CartPole, paper configuration
(LSTM 64 + MLP 64 ReLU actor and critic, Adam 1e-3, 8 envs x 32 steps, 20 epochs, batch
256, clip 0.2, entropy 0, vf 0.5, gamma 0.98, GAE 0.8), same timesteps, same run, on every
implementation path (benchmarks/_paths.py): the native kernels (the best ISA variant this
CPU runs), each variant forced (AVX-512, AVX2, the portable baseline) and the plain
PyTorch reference, each with lambda 0 and lambda 0.3.

Each trainer runs in a process of its own with one torch thread. By default they run side
by side on a 2-process pool (sb3-contrib on one core, ours one after the other on the
other), so background load hits both alike; ``--sequential`` runs them one at a time.
Prints the accel variant and CPU flags, wall times (training only, evaluations excluded)
and CPU times (process time of training and the final evaluation: the steadier measure when
other work shares the cores), final scores (10 deterministic episodes), speed-ups over
sb3-contrib in both against the targets
(native >= 8x, forced AVX2 >= 6x, reference >= 2x) and per path the ratio of the
lambda-0.3 to the lambda-0 update time of the whole run (benchmarks/contractive_ratio.py
measures that ratio on identical minibatches).

    python benchmarks/cartpole_vs_sb3.py                        # 100,000 steps (~8 min)
    python benchmarks/cartpole_vs_sb3.py --paths native,reference
    python benchmarks/cartpole_vs_sb3.py --seeds 0-3 --paths native
    python benchmarks/cartpole_vs_sb3.py --timesteps 20000 --profile
"""

from __future__ import annotations

import argparse
import os
import statistics
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

import _paths

TARGETS = {"native": 8.0, "avx512": 8.0, "avx2": 6.0, "reference": 2.0}


def run_sb3(timesteps: int, seed: int, noise: bool, no_velocity: bool) -> dict:
    _paths.add_to_sys_path()
    import time

    import torch

    torch.set_num_threads(1)
    from _sb3_cartpole import train_sb3

    train_sb3(256, seed, noise=noise, no_velocity=no_velocity)  # imports, first-call costs
    t0 = time.process_time()
    r = train_sb3(timesteps, seed, noise=noise, no_velocity=no_velocity)
    r["cpu_s"] = time.process_time() - t0  # training + the final evaluation
    return r


def run_ours(path: str, timesteps: int, seed: int, noise: bool, no_velocity: bool,
             lam: float) -> dict:
    label = _paths.use(path)
    import time

    import torch

    torch.set_num_threads(1)
    from tradelab.experiments.cartpole.grid import run_cartpole

    run_cartpole(None, lam, seed, timesteps=256, eval_every=256)  # imports, first calls
    t0 = time.process_time()
    r = run_cartpole(None, lam, seed, noise=noise, no_velocity=no_velocity,
                     timesteps=timesteps, eval_every=timesteps, eval_episodes=10)
    r["cpu_s"] = time.process_time() - t0  # training + the final evaluation
    r.pop("evals")
    r["backend"] = label
    return r


def profile_ours(path: str, timesteps: int, seed: int, lam: float, top: int) -> str:
    """cProfile of a short run of ours: the top entries by own time and by cumulative."""
    _paths.use(path)
    import cProfile
    import io
    import pstats

    import torch

    torch.set_num_threads(1)
    from tradelab.experiments.cartpole.grid import run_cartpole

    prof = cProfile.Profile()
    prof.enable()
    run_cartpole(None, lam, seed, timesteps=timesteps, eval_every=timesteps)
    prof.disable()
    buf = io.StringIO()
    stats = pstats.Stats(prof, stream=buf).strip_dirs()
    stats.sort_stats("tottime").print_stats(top)
    stats.sort_stats("cumulative").print_stats(top)
    return buf.getvalue()


def parse_seeds(text: str) -> list[int]:
    """'0-3' -> [0, 1, 2, 3]; '0,2' -> [0, 2]."""
    seeds: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        seeds.extend(range(int(lo), int(hi or lo) + 1))
    if not seeds:
        raise SystemExit(f"--seeds {text!r}: no seeds (use e.g. 0-3 or 0,2)")
    return seeds


def _mean_std(values: list[float]) -> str:
    sd = statistics.pstdev(values) if len(values) > 1 else 0.0
    return f"{statistics.fmean(values):.1f} +- {sd:.1f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--timesteps", type=int, default=100_000)
    ap.add_argument("--seed", type=int, default=0, help="one seed (see --seeds)")
    ap.add_argument("--seeds", default=None,
                    help="several seeds, e.g. 0-3: per-seed rows, then the means")
    ap.add_argument("--paths", default="native,avx512,avx2,baseline,reference",
                    help="implementation paths to time (those this CPU cannot run are "
                         "skipped with the reason)")
    ap.add_argument("--noise", action="store_true", help="noisy observations (paper sigmas)")
    ap.add_argument("--no-velocity", action="store_true", help="CartPoleNoVel")
    ap.add_argument("--sequential", action="store_true", help="one process at a time")
    ap.add_argument("--skip-sb3", action="store_true", help="only ours (no baseline ratio)")
    ap.add_argument("--profile", action="store_true",
                    help="also profile a short run of ours (first path, lambda 0.3)")
    ap.add_argument("--profile-steps", type=int, default=10_240)
    ap.add_argument("--top", type=int, default=25)
    args = ap.parse_args()
    seeds = parse_seeds(args.seeds) if args.seeds else [args.seed]
    paths = _paths.announce(args.paths)
    env_args = (args.noise, args.no_velocity)
    print(f"CartPole{' NoVel' if args.no_velocity else ''}{' noisy' if args.noise else ''}"
          f": {args.timesteps:,} timesteps, seed{'s' if len(seeds) > 1 else ''} "
          f"{', '.join(map(str, seeds))}, paths {', '.join(paths)}; one torch thread per "
          f"process, {'sequential' if args.sequential else 'side by side'} on "
          f"{os.cpu_count()} CPUs", flush=True)
    with ProcessPoolExecutor(max_workers=1 if args.sequential else 2,
                             mp_context=get_context("spawn")) as pool:
        # Per seed sb3-contrib first, then ours: with 2 workers one runs sb3-contrib while
        # the other runs ours, so both cores stay loaded alike.
        futures = {}
        for seed in seeds:
            common = (args.timesteps, seed, *env_args)
            if not args.skip_sb3:
                futures[seed, "sb3", None] = pool.submit(run_sb3, *common)
            for path in paths:
                for lam in (0.0, 0.3):
                    futures[seed, path, lam] = pool.submit(run_ours, path, *common, lam)
        prof = (pool.submit(profile_ours, paths[0], args.profile_steps, seeds[0], 0.3,
                            args.top) if args.profile else None)
        res = {k: f.result() for k, f in futures.items()}
        prof_text = prof.result() if prof is not None else None

    def wall(r: dict) -> float:
        return r["wall_s"] if "wall_s" in r else r["train_seconds"]

    def score(r: dict) -> float:
        return r["score"] if "score" in r else r["final_score"]

    have_sb3 = not args.skip_sb3
    print(f"\n{'seed':<6}{'trainer':<40}{'wall s':>9}{'cpu s':>9}{'score':>8}"
          f"{'rollout s':>11}{'update s':>10}{'wall x':>9}{'cpu x':>9}")
    for seed in seeds:
        rows = ([("sb3-contrib RecurrentPPO", res[seed, "sb3", None])] if have_sb3 else [])
        rows += [(f"{p}: {res[seed, p, lam]['backend']} lambda {lam:g}", res[seed, p, lam])
                 for p in paths for lam in (0.0, 0.3)]
        for name, r in rows:
            split = ("" if "wall_s" in r else
                     f"{r['rollout_seconds']:>11.1f}{r['update_seconds']:>10.1f}")
            ratio = ("" if "wall_s" in r or not have_sb3
                     else f"{wall(res[seed, 'sb3', None]) / wall(r):>8.2f}x"
                          f"{res[seed, 'sb3', None]['cpu_s'] / r['cpu_s']:>8.2f}x")
            print(f"{seed:<6}{name:<40}{wall(r):>9.1f}{r['cpu_s']:>9.1f}"
                  f"{score(r):>8.1f}{split or '':>21}{ratio}")
    if len(seeds) > 1:
        print(f"\nover seeds {', '.join(map(str, seeds))} (mean +- std):")
        keys = ([("sb3", None)] if have_sb3 else []) + [(p, lam) for p in paths
                                                          for lam in (0.0, 0.3)]
        for p, lam in keys:
            walls = [wall(res[s, p, lam]) for s in seeds]
            scores = [score(res[s, p, lam]) for s in seeds]
            name = "sb3-contrib" if p == "sb3" else f"{p} lambda {lam:g}"
            print(f"  {name:<28} wall {_mean_std(walls)} s, final score {_mean_std(scores)}")
    print("\nper path (total wall time over the seeds):")
    for p in paths:
        label = res[seeds[0], p, 0.0]["backend"]
        totals = {lam: sum(wall(res[s, p, lam]) for s in seeds) for lam in (0.0, 0.3)}
        update = {lam: sum(res[s, p, lam]["update_seconds"] for s in seeds)
                  for lam in (0.0, 0.3)}
        line = f"  {p:<10} {label:<18}"
        if have_sb3:
            sb3_total = sum(wall(res[s, "sb3", None]) for s in seeds)
            sb3_cpu = sum(res[s, "sb3", None]["cpu_s"] for s in seeds)
            ups = {lam: sb3_total / totals[lam] for lam in (0.0, 0.3)}
            cpu_ups = {lam: sb3_cpu / sum(res[s, p, lam]["cpu_s"] for s in seeds)
                       for lam in (0.0, 0.3)}
            target = TARGETS.get(p)
            verdict = ("" if target is None else
                       f" (target >= {target:g}x: wall "
                       f"{'met' if min(ups.values()) >= target else 'NOT met'}, cpu "
                       f"{'met' if min(cpu_ups.values()) >= target else 'NOT met'})")
            line += (f" speed-up vs sb3-contrib: lambda 0 {ups[0.0]:.2f}x wall / "
                     f"{cpu_ups[0.0]:.2f}x cpu, lambda 0.3 {ups[0.3]:.2f}x wall / "
                     f"{cpu_ups[0.3]:.2f}x cpu{verdict};")
        line += (f" update time lambda 0.3 / lambda 0: {update[0.3] / update[0.0]:.3f} "
                 f"(whole runs; their rollouts differ)")
        print(line)
    if have_sb3:
        r0 = res[seeds[0], paths[0], 0.0]
        print(f"sb3-contrib (seed {seeds[0]}): "
              f"{1000 * wall(res[seeds[0], 'sb3', None]) / (r0['epochs'] * 20):.2f} ms per "
              "gradient step, rollout included")
    for p in paths:
        r = res[seeds[0], p, 0.0]
        print(f"{p} lambda 0 (seed {seeds[0]}): "
              f"{1000 * r['update_seconds'] / (r['epochs'] * 20):.2f} ms per gradient step, "
              f"{1e6 * r['rollout_seconds'] / (r['epochs'] * 32):.0f} us per env step")
    if prof_text is not None:
        print(f"\ncProfile of ours ({paths[0]}, lambda 0.3, {args.profile_steps:,} steps):"
              f"\n{prof_text}")


if __name__ == "__main__":
    main()
