"""Env-steps per second of TradingVectorEnv (one numpy op over N envs) vs gymnasium's
SyncVectorEnv over N TradingEnv copies, in the same run.

    python benchmarks/env_steps.py [--envs 128 256 1024 4096] [--steps 2000]

Target: >= 1,000,000 env-steps/s at 128+ envs. Actions are pre-drawn so the policy costs
nothing; same-step autoresets are included (episode_length 512).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks._market import random_market  # noqa: E402
from tradelab.envs.trading import EnvConfig, TradingEnv, TradingVectorEnv  # noqa: E402


def _time_vector(env, actions: np.ndarray, repeats: int = 3) -> float:
    best = np.inf
    for _ in range(repeats):
        env.reset(seed=0)
        t0 = time.perf_counter()
        for a in actions:
            env.step(a)
        best = min(best, time.perf_counter() - t0)
    return actions.shape[0] * actions.shape[1] / best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envs", type=int, nargs="+", default=[128, 256, 1024, 4096])
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--sync-steps", type=int, default=200, help="steps of the slow baseline")
    ap.add_argument("--sync-max", type=int, default=256, help="largest N for the baseline")
    args = ap.parse_args()
    import gymnasium

    panel = random_market()
    cfg = EnvConfig(episode_length=512)
    rng = np.random.default_rng(0)
    print(f"panel: {panel.n_pairs} pairs x {panel.n_bars:,} bars; episode_length "
          f"{cfg.episode_length}; best of 3")
    print(f"{'envs':>6} {'TradingVectorEnv':>18} {'SyncVectorEnv':>15} {'ratio':>8}")
    for n in args.envs:
        env = TradingVectorEnv(panel, n, cfg, seed=0)
        fast = _time_vector(env, rng.integers(0, 3, (args.steps, n)))
        if n > args.sync_max:  # each TradingEnv copy holds its own arrays (~15 MB here)
            print(f"{n:>6} {fast:>14,.0f}/s {'-':>15} {'-':>8}")
            continue
        sync = gymnasium.vector.SyncVectorEnv(
            [lambda: TradingEnv(panel, cfg) for _ in range(n)],
            autoreset_mode=gymnasium.vector.AutoresetMode.SAME_STEP)
        slow = _time_vector(sync, rng.integers(0, 3, (max(args.sync_steps * 128 // n, 5), n)),
                            repeats=1)
        print(f"{n:>6} {fast:>14,.0f}/s {slow:>13,.0f}/s {fast / slow:>7.0f}x")


if __name__ == "__main__":
    main()
