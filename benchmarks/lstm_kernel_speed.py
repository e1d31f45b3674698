"""Per-network speed of the fused C LSTM (strategies/lstm_kernel.py), one thread.

For each shape (CartPole T 32, B 8, H 64, F 4; trading T 32, B 8, H 32, F 3; float32):
  fwd      ``lstm_run`` forward with autograd on (what the update's forward costs)
  fwd+bwd  forward + ``backward`` into ``.grad`` views of one flat buffer (as the trainer's
           FlatParameters sets them up)
  step     one no-grad ``lstm_step`` (the rollout path), weights unchanged between calls
  step+upd the same after an in-place weight update (what the first rollout step after an
           optimizer step costs)
Best wall and CPU (process_time) microseconds of interleaved rounds, after one large
allocation that puts glibc's allocator in a trainer's steady state (no page faults).

    python benchmarks/lstm_kernel_speed.py
    python benchmarks/lstm_kernel_speed.py --against /tmp/old/strategies/lstm_kernel.py
        # also an older copy of the module, measured in the same process, and new/old ratios
    python benchmarks/lstm_kernel_speed.py --against OLD --trainer
        # also the CartPole trainer (paper config, lambda 0 and 0.3): RecurrentPPO.update
        # per gradient step and worker.collect per env step with either module swapped
        # into strategies.networks, interleaved, best CPU time
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import time
from pathlib import Path
from types import ModuleType

import torch
from torch import nn

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _load_copy(path: str) -> ModuleType:
    """Another version of lstm_kernel.py as module ``lstm_kernel_old`` (its own kernel
    name, so both libraries stay loaded side by side)."""
    src = Path(path).read_text().replace('_NAME = "lstm"', '_NAME = "lstm_old"')
    spec = importlib.util.spec_from_loader("lstm_kernel_old", loader=None)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up
    exec(compile(src, path, "exec"), mod.__dict__)
    return mod


def _flat_grads(lstm: nn.LSTM) -> torch.Tensor:
    """Make every parameter's data and .grad views of two flat buffers (as
    strategies.ppo.FlatParameters does); returns the flat gradient."""
    params = list(lstm.parameters())
    sizes = [p.numel() for p in params]
    data = torch.empty(sum(sizes))
    grad = torch.zeros(sum(sizes))
    for p, d, g in zip(params, data.split(sizes), grad.split(sizes), strict=True):
        d.copy_(p.detach().reshape(-1))
        p.data = d.view(p.shape)
        p.grad = g.view(p.shape)
    return grad


def _cases(mod: ModuleType, t_len: int, b: int, f: int, hidden: int) -> dict:
    torch.manual_seed(0)
    lstm = nn.LSTM(f, hidden)
    grad = _flat_grads(lstm)
    x = torch.randn(t_len, b, f)
    starts = torch.rand(t_len, b) < 0.05
    state = (torch.randn(b, hidden), torch.randn(b, hidden))
    gz = torch.randn(t_len, b, hidden)
    xs, start = torch.randn(b, f), torch.rand(b) < 0.1
    params = list(lstm.parameters())

    def fwd():
        mod.lstm_run(lstm, x, state, starts)

    def fwd_bwd():
        grad.zero_()
        mod.lstm_run(lstm, x, state, starts).backward(gz)

    def step():
        with torch.no_grad():
            mod.lstm_step(lstm, xs, state, start)

    def step_upd():
        with torch.no_grad():
            params[1].mul_(1.0)  # in place: bumps the version, as an optimizer step does
            mod.lstm_step(lstm, xs, state, start)

    return {"fwd": fwd, "fwd+bwd": fwd_bwd, "step": step, "step+upd": step_upd}


def _best(fns: dict, repeat: int, inner: int) -> dict:
    """Best wall and CPU microseconds per call of each function, in interleaved rounds of
    ``inner`` calls."""
    best = {k: [float("inf"), float("inf")] for k in fns}
    for fn in fns.values():
        for _ in range(inner):
            fn()
    for _ in range(repeat):
        for k, fn in fns.items():
            c0, w0 = time.process_time(), time.perf_counter()
            for _ in range(inner):
                fn()
            w, c = time.perf_counter() - w0, time.process_time() - c0
            best[k] = [min(best[k][0], w / inner * 1e6), min(best[k][1], c / inner * 1e6)]
    return best


def _trainer(old: ModuleType, lam: float, rounds: int = 7) -> None:
    """Print the CartPole trainer's update (per gradient step) and rollout (per env step)
    CPU times with the current and the ``old`` module, same process, same weights."""
    from backtests.cartpole import paper_ppo_config
    from strategies import lstm_kernel, networks
    from strategies.networks import NetConfig
    from strategies.ppo import RecurrentPPO
    from strategies.rollout import ObsAdapter
    from tradelab.cartpole import BatchedCartPole, CartPoleConfig

    cfg = paper_ppo_config(lam, 0, 8 * 256)
    env = BatchedCartPole(cfg.n_envs, CartPoleConfig(), seed=0)
    ppo = RecurrentPPO(env, cfg, NetConfig.cartpole(4), 2, ObsAdapter.box())
    for _ in range(8):
        ppo.train_epoch()
    ro = ppo.worker.collect(cfg.rollout_len, ppo.generator, 1.0, cfg.gamma, cfg.gae_lambda)
    p0 = ppo.flat.param.detach().clone()
    best: dict = {}
    try:
        for _ in range(rounds):
            for tag, mod in (("old", old), ("new", lstm_kernel)):
                networks.lstm_kernel = mod
                with torch.no_grad():
                    ppo.flat.param.copy_(p0)
                ppo.flat.stepped()
                for what, fn, steps in (
                        ("update per gradient step", lambda: ppo.update(ro), cfg.ppo_passes),
                        ("rollout per env step", lambda: ppo.worker.collect(
                            cfg.rollout_len, ppo.generator, 1.0, cfg.gamma,
                            cfg.gae_lambda), cfg.rollout_len)):
                    c0 = time.process_time()
                    fn()
                    us = (time.process_time() - c0) / steps * 1e6
                    best[(what, tag)] = min(best.get((what, tag), float("inf")), us)
    finally:
        networks.lstm_kernel = lstm_kernel
    for what in ("update per gradient step", "rollout per env step"):
        o, n = best[(what, "old")], best[(what, "new")]
        print(f"  CartPole trainer, lambda {lam}, {what}: new {n:.0f} us, old {o:.0f} us "
              f"CPU, new/old {n / o:.3f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--against", help="path of another lstm_kernel.py to compare with")
    ap.add_argument("--trainer", action="store_true",
                    help="with --against: also the CartPole trainer's update and rollout")
    ap.add_argument("--repeat", type=int, default=30)
    ap.add_argument("--inner", type=int, default=20)
    args = ap.parse_args()
    torch.set_num_threads(1)
    # glibc serves allocations above its mmap threshold (128 KB at start) with fresh pages,
    # ~0.25 us of page faults per 4 KB on first touch: 20-30 us per LSTM call here. Freeing
    # one large block raises the threshold to its size, the state a trainer process reaches
    # by itself (~2 faults per gradient step measured in RecurrentPPO.update).
    torch.empty(1 << 22).fill_(0)
    from strategies import lstm_kernel

    mods = {"new": lstm_kernel}
    if args.against:
        mods["old"] = _load_copy(args.against)
    for name, shape in (("cartpole", (32, 8, 4, 64)), ("trading", (32, 8, 3, 32))):
        fns = {}
        for tag, mod in mods.items():
            for k, fn in _cases(mod, *shape).items():
                fns[(k, tag)] = fn
        best = _best(fns, args.repeat, args.inner)
        t_len, b, f, hidden = shape
        print(f"{name} (T {t_len}, B {b}, F {f}, H {hidden}, float32), us per call, "
              f"best wall / cpu:")
        for k in ("fwd", "fwd+bwd", "step", "step+upd"):
            line = "  ".join(f"{tag} {best[(k, tag)][0]:7.1f} / {best[(k, tag)][1]:7.1f}"
                             for tag in mods)
            if "old" in mods:
                line += f"  new/old {best[(k, 'new')][0] / best[(k, 'old')][0]:.2f}"
            print(f"  {k:9s} {line}")
    if args.trainer and "old" in mods:
        for lam in (0.0, 0.3):
            _trainer(mods["old"], lam)


if __name__ == "__main__":
    main()
