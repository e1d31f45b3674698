"""Speed of the recurrent networks' MLP head: the fused C head (strategies/accel/mlp_head.py)
on every ISA variant this CPU runs against the named baseline ``nn.Sequential(Linear,
ReLU, Linear)`` (the reference), in one process, interleaved, best of N rounds, CPU time,
one torch thread.

Per net (CartPole: Linear(64, 64) -> ReLU -> Linear(64, A), A = 2 actor, 1 critic):
``fwd+bwd`` on the update's (32, 8, 64) rows (backward of a fixed dense output gradient)
and ``no-grad`` on the rollout step's (8, 64) rows. Ratios: nn.Sequential's time over
each variant's (> 1: faster than the modules).

    python benchmarks/mlp_head_speed.py [--rounds 40] [--variants avx2,baseline]

Short timed loops (5 and 50 calls, ~1-2 ms) and many rounds: on a shared machine the best
of many short windows is the one least disturbed by other processes.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import torch  # noqa: E402
from _cpu import start_kernel_bench  # noqa: E402
from torch import nn  # noqa: E402


def _cpu_us(fn, calls: int) -> float:
    t0 = time.process_time()
    fn()
    return (time.process_time() - t0) / calls * 1e6


def head_bench(rounds: int, variants: list[str]) -> dict:
    """{(net, path, case): best microseconds per call}; path "nn.Sequential" or a
    variant."""
    from strategies import accel
    from strategies.accel.mlp_head import fused_head

    torch.manual_seed(0)
    nets = {name: nn.Sequential(nn.Linear(64, 64), nn.ReLU(), nn.Linear(64, out))
            for name, out in (("actor", 2), ("critic", 1))}
    z = torch.randn(32, 8, 64, requires_grad=True)
    z_step = torch.randn(8, 64)

    def modules(net, x):
        return net(x)

    def fused(net, x):
        return fused_head(x, net[0].weight, net[0].bias, net[2].weight, net[2].bias, "relu")

    paths = {"nn.Sequential": (modules, contextlib.nullcontext)}
    for v in variants:
        paths[v] = (fused, lambda v=v: accel.using(v))
    best: dict = {}
    for _ in range(rounds):
        for name, net in nets.items():
            gy = torch.randn(32, 8, net[2].out_features)
            for path, (head, ctx) in paths.items():
                def fwd_bwd(net=net, head=head, gy=gy):
                    for _ in range(5):
                        head(net, z).backward(gy)

                def no_grad(net=net, head=head):
                    with torch.no_grad():
                        for _ in range(50):
                            head(net, z_step)

                for case, fn, calls in (("fwd+bwd", fwd_bwd, 5), ("no-grad", no_grad, 50)):
                    key = (name, path, case)
                    with ctx():
                        us = _cpu_us(fn, calls)
                    best[key] = min(best.get(key, float("inf")), us)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=40)
    ap.add_argument("--variants", help="comma-separated subset of the runnable variants")
    args = ap.parse_args()
    variants = start_kernel_bench(args.variants)
    best = head_bench(args.rounds, variants)
    for name in ("actor", "critic"):
        for case in ("fwd+bwd", "no-grad"):
            base = best[(name, "nn.Sequential", case)]
            cells = [f"{p} {best[(name, p, case)]:.1f} us ({base / best[(name, p, case)]:.2f}x)"
                     for p in ("nn.Sequential", *variants)]
            print(f"{name:6s} {case:7s}: " + ", ".join(cells))


if __name__ == "__main__":
    main()
