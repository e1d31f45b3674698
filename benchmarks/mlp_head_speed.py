"""Speed of the recurrent networks' MLP head: the fused C head (strategies/mlp_head.py)
against the nn.Sequential modules (the path before it) and the eager torch-op fallback,
all in the same process, interleaved, best of N rounds, CPU time, one torch thread.

Per net (CartPole: Linear(64, 64) -> ReLU -> Linear(64, A), A = 2 actor, 1 critic):
``fwd+bwd`` on the update's (32, 8, 64) rows (backward of a fixed dense output gradient)
and ``no-grad`` on the rollout step's (8, 64) rows. With ``--update`` also one PPO gradient
step and one rollout env step of the paper's CartPole config, the modules vs the fused head.

    python benchmarks/mlp_head_speed.py [--rounds 15] [--update]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from strategies import mlp_head  # noqa: E402
from strategies.networks import NetConfig, RecurrentNet, build_actor_critic  # noqa: E402


def _modules(net: RecurrentNet, z: torch.Tensor) -> torch.Tensor:
    return net.head(net.mlp(z))  # the path before the fused head


def _eager(net: RecurrentNet, z: torch.Tensor) -> torch.Tensor:
    return mlp_head.eager_head(z, net.mlp[0].weight, net.mlp[0].bias, net.head[1].weight,
                               net.head[1].bias, "relu")


def _fused(net: RecurrentNet, z: torch.Tensor) -> torch.Tensor:
    return net._head(z, None)


PATHS = {"modules": _modules, "fused": _fused, "eager": _eager}


def _cpu_us(fn, calls: int) -> float:
    t0 = time.process_time()
    fn()
    return (time.process_time() - t0) / calls * 1e6


def head_bench(rounds: int) -> dict:
    """{(net, path, case): best microseconds per call}."""
    torch.manual_seed(0)
    nets = dict(zip(("actor", "critic"), build_actor_critic(NetConfig.cartpole(4), 2),
                    strict=True))
    z = torch.randn(32, 8, 64, requires_grad=True)
    z_step = torch.randn(8, 64)
    best: dict = {}
    for _ in range(rounds):
        for name, net in nets.items():
            net.train()
            gy = torch.randn(32, 8, net.out_dim)
            for path, head in PATHS.items():
                def fwd_bwd(net=net, head=head, gy=gy):
                    for _ in range(20):
                        head(net, z).backward(gy)

                def no_grad(net=net, head=head):
                    with torch.no_grad():
                        for _ in range(200):
                            head(net, z_step)

                for case, fn, calls in (("fwd+bwd", fwd_bwd, 20), ("no-grad", no_grad, 200)):
                    key = (name, path, case)
                    best[key] = min(best.get(key, float("inf")), _cpu_us(fn, calls))
    return best


def update_bench(rounds: int) -> dict:
    """{(part, path): best microseconds}: one PPO gradient step and one rollout env step
    (paper CartPole config, lambda 0) with the module heads vs the fused heads."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from backtests.cartpole import paper_ppo_config
    from strategies.ppo import RecurrentPPO
    from strategies.rollout import ObsAdapter
    from tradelab.cartpole import BatchedCartPole, CartPoleConfig

    cfg = paper_ppo_config(0.0, 0, 4 * 256)
    env = BatchedCartPole(cfg.n_envs, CartPoleConfig(), seed=0)
    ppo = RecurrentPPO(env, cfg, NetConfig.cartpole(4), 2, ObsAdapter.box())
    for _ in range(4):
        ppo.train_epoch()
    ro = ppo.worker.collect(cfg.rollout_len, ppo.generator, 1.0, cfg.gamma, cfg.gae_lambda)
    fused = {net: net._fused for net in (ppo.actor, ppo.critic)}
    best: dict = {}
    for _ in range(rounds):
        for path in ("modules", "fused"):
            for net, parts in fused.items():
                net._fused = parts if path == "fused" else None  # None: the module path
            for part, fn, steps in (
                    ("update", lambda: ppo.update(ro), cfg.ppo_passes),
                    ("rollout", lambda: ppo.worker.collect(cfg.rollout_len, ppo.generator,
                                                           1.0, cfg.gamma, cfg.gae_lambda),
                     cfg.rollout_len)):
                key = (part, path)
                best[key] = min(best.get(key, float("inf")), _cpu_us(fn, steps))
    for net, parts in fused.items():
        net._fused = parts
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=15)
    ap.add_argument("--update", action="store_true", help="also a PPO step and an env step")
    args = ap.parse_args()
    torch.set_num_threads(1)
    print(f"C head available: {mlp_head.available()}")
    best = head_bench(args.rounds)
    for name in ("actor", "critic"):
        for case in ("fwd+bwd", "no-grad"):
            base = best[(name, "modules", case)]
            cells = [f"{p} {best[(name, p, case)]:.1f} us ({base / best[(name, p, case)]:.2f}x)"
                     for p in PATHS]
            print(f"{name:6s} {case:7s}: " + ", ".join(cells))
    if args.update:
        best = update_bench(max(3, args.rounds // 3))
        for part, unit in (("update", "gradient step"), ("rollout", "env step")):
            a, b = best[(part, "modules")], best[(part, "fused")]
            print(f"{part}: per {unit} modules {a:.0f} us, fused {b:.0f} us ({a / b:.3f}x)")


if __name__ == "__main__":
    main()
