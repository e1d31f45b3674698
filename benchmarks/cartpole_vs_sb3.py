"""sb3-contrib RecurrentPPO vs this project's recurrent PPO on CartPole, paper configuration
(LSTM 64 + MLP 64 ReLU actor and critic, Adam 1e-3, 8 envs x 32 steps, 20 epochs, batch
256, clip 0.2, entropy 0, vf 0.5, gamma 0.98, GAE 0.8), same timesteps, same run.

Each trainer runs in a process of its own with one torch thread. By default they run side
by side on a 2-process pool (sb3 on one core; ours with lambda 0, then ours with lambda 0.3,
on the other), so background load hits both alike; ``--sequential`` runs them one after
the other. Prints both wall times, both final scores (10 deterministic episodes), the
ratios, our rollout/update split and, with ``--profile``, the top cProfile entries of a
short run of ours (lambda 0.3).

    python benchmarks/cartpole_vs_sb3.py                      # 100,000 steps (~6 min)
    python benchmarks/cartpole_vs_sb3.py --timesteps 20000 --profile
"""

from __future__ import annotations

import argparse
import os
import sys
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _path() -> None:
    for p in (str(ROOT), str(ROOT / "benchmarks")):
        if p not in sys.path:
            sys.path.insert(0, p)


def run_sb3(timesteps: int, seed: int, noise: bool, no_velocity: bool) -> dict:
    _path()
    import torch

    torch.set_num_threads(1)
    from _sb3_cartpole import train_sb3

    return train_sb3(timesteps, seed, noise=noise, no_velocity=no_velocity)


def run_ours(timesteps: int, seed: int, noise: bool, no_velocity: bool, lam: float) -> dict:
    _path()
    import torch

    torch.set_num_threads(1)
    from backtests.cartpole import run_cartpole

    r = run_cartpole(None, lam, seed, noise=noise, no_velocity=no_velocity,
                     timesteps=timesteps, eval_every=timesteps, eval_episodes=10)
    r.pop("evals")
    return r


def profile_ours(timesteps: int, seed: int, lam: float, top: int) -> str:
    """cProfile of a short run of ours: the top entries by own time and by cumulative."""
    _path()
    import cProfile
    import io
    import pstats

    import torch

    torch.set_num_threads(1)
    from backtests.cartpole import run_cartpole

    prof = cProfile.Profile()
    prof.enable()
    run_cartpole(None, lam, seed, timesteps=timesteps, eval_every=timesteps)
    prof.disable()
    buf = io.StringIO()
    stats = pstats.Stats(prof, stream=buf).strip_dirs()
    stats.sort_stats("tottime").print_stats(top)
    stats.sort_stats("cumulative").print_stats(top)
    return buf.getvalue()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--timesteps", type=int, default=100_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--noise", action="store_true", help="noisy observations (paper sigmas)")
    ap.add_argument("--no-velocity", action="store_true", help="CartPoleNoVel")
    ap.add_argument("--sequential", action="store_true", help="one process at a time")
    ap.add_argument("--skip-sb3", action="store_true", help="only ours (no baseline ratio)")
    ap.add_argument("--profile", action="store_true", help="also profile a short run of ours")
    ap.add_argument("--profile-steps", type=int, default=10_240)
    ap.add_argument("--top", type=int, default=25)
    args = ap.parse_args()
    common = (args.timesteps, args.seed, args.noise, args.no_velocity)
    print(f"CartPole{' NoVel' if args.no_velocity else ''}{' noisy' if args.noise else ''}"
          f": {args.timesteps:,} timesteps, seed {args.seed}, one torch thread per process, "
          f"{'sequential' if args.sequential else 'side by side'} on {os.cpu_count()} CPUs",
          flush=True)
    with ProcessPoolExecutor(max_workers=1 if args.sequential else 2,
                             mp_context=get_context("spawn")) as pool:
        sb3 = None if args.skip_sb3 else pool.submit(run_sb3, *common)
        ours0 = pool.submit(run_ours, *common, 0.0)
        ours3 = pool.submit(run_ours, *common, 0.3)
        prof = (pool.submit(profile_ours, args.profile_steps, args.seed, 0.3, args.top)
                if args.profile else None)
        r0, r3 = ours0.result(), ours3.result()
        rs = sb3.result() if sb3 is not None else None
        prof_text = prof.result() if prof is not None else None

    print(f"\n{'trainer':<28}{'wall s':>9}{'steps/s':>10}{'score':>8}{'rollout s':>11}"
          f"{'update s':>10}")
    if rs is not None:
        print(f"{'sb3-contrib RecurrentPPO':<28}{rs['wall_s']:>9.1f}{rs['steps_per_s']:>10.0f}"
              f"{rs['score']:>8.1f}{'':>11}{'':>10}")
    for name, r in (("ours lambda 0 (same PPO)", r0), ("ours lambda 0.3 (contractive)", r3)):
        print(f"{name:<28}{r['train_seconds']:>9.1f}{r['steps_per_s']:>10.0f}"
              f"{r['final_score']:>8.1f}{r['rollout_seconds']:>11.1f}"
              f"{r['update_seconds']:>10.1f}")
    if rs is not None:
        print(f"\nspeed-up vs sb3-contrib (wall time ratio, target >= 8x): lambda 0 "
              f"{rs['wall_s'] / r0['train_seconds']:.2f}x, lambda 0.3 "
              f"{rs['wall_s'] / r3['train_seconds']:.2f}x")
    for name, r in (("lambda 0", r0), ("lambda 0.3", r3)):
        tot = r["train_seconds"]
        print(f"ours {name}: rollout {100 * r['rollout_seconds'] / tot:.0f}%, update "
              f"{100 * r['update_seconds'] / tot:.0f}% of {tot:.1f} s; "
              f"{1000 * r['update_seconds'] / (r['epochs'] * 20):.2f} ms per gradient step "
              f"({r['epochs']} rollouts x 20 passes)")
    if rs is not None:
        print(f"sb3-contrib: {1000 * rs['wall_s'] / (r0['epochs'] * 20):.2f} ms per gradient "
              "step, rollout included")
    if prof_text is not None:
        print(f"\ncProfile of ours (lambda 0.3, {args.profile_steps:,} steps):\n{prof_text}")


if __name__ == "__main__":
    main()
