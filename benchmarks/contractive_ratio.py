"""What the contractive loss costs: one PPO update with lambda 0.3 against the same update
with lambda 0, on every implementation path (benchmarks/_paths.py), target <= 1.15x.

For each path and task, two models are built from one seed, trained a few epochs with
lambda 0 (so that episodes end inside the rollouts, as in real training), given the same
weights and optimizer state, and timed on the SAME rollout: one whole update each (all
passes over all minibatches), in ``--repeat`` interleaved rounds (the order alternating),
in CPU time (process_time: the steadier number on a shared machine), each round from the
same state. The ratio is that of the best times (each the update with the least
interference); the spread of the rounds' own ratios is printed too, as a measure of how
noisy the machine was.

Tasks: ``cartpole`` (the paper's CartPole config: 8 envs x 32 steps, one minibatch, 20
passes, LSTM 64) and ``trading`` (the paper's trading config: 128 envs x 256 steps,
minibatches of 32 sequences, 4 passes, LSTM 32 with the position encoder and dropout, on
the synthetic 'small' market).

On the reference path it also prints where the extra time goes, on one minibatch of the
task's shape: the 15% budget per gradient step, what recomputing the gate pre-activations
alone costs (one matmul, forward and backward), and the whole closed form.

    python benchmarks/contractive_ratio.py
    python benchmarks/contractive_ratio.py --tasks cartpole --paths native,reference
"""

from __future__ import annotations

import argparse
import statistics
import time

import _paths

TARGET = 1.15


def _cartpole(lam: float):
    from strategies.networks import NetConfig
    from strategies.ppo import RecurrentPPO
    from tradelab.experiments.cartpole.env import BatchedCartPole
    from tradelab.experiments.cartpole.grid import paper_ppo_config

    cfg = paper_ppo_config(lam, seed=0)
    return RecurrentPPO(BatchedCartPole(cfg.n_envs, seed=0), cfg, NetConfig.cartpole())


def _trading(lam: float):
    import dataclasses

    from data_pipeline.synthetic import synthetic_panel
    from tradelab.config import load_train_config
    from tradelab.training import build_trading_ppo

    cfg = load_train_config()
    cfg = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, lam=lam, seed=0))
    return build_trading_ppo(synthetic_panel("small", seed=0), cfg)


TASKS = {"cartpole": (_cartpole, 8), "trading": (_trading, 1)}  # builder, warm-up epochs


def measure(path: str, task: str, repeat: int) -> dict:
    """Best CPU seconds of one update with lambda 0 and with lambda 0.3 on one rollout."""
    label = _paths.use(path)
    import torch

    torch.set_num_threads(1)
    build, warm = TASKS[task]
    base, contr = build(0.0), build(0.3)
    for _ in range(warm):
        base.train_epoch()
    cfg = base.config
    if cfg.reset_each_epoch:
        base.worker.reset(base.env_seed(base.epoch))
    ro = base.worker.collect(cfg.rollout_len, base.generator, cfg.reward_scale, cfg.gamma,
                             cfg.gae_lambda)
    state = base.state_dict()
    contr.load_state_dict(state)
    times = {0.0: [], 0.3: []}
    for i in range(repeat):
        order = ((0.0, base), (0.3, contr)) if i % 2 == 0 else ((0.3, contr), (0.0, base))
        for lam, model in order:
            model.load_state_dict(state)
            t0 = time.process_time()
            model.update(ro)
            times[lam].append(time.process_time() - t0)
    steps = cfg.ppo_passes * (cfg.n_envs // cfg.minibatch_envs)
    paired = sorted(b / a for a, b in zip(times[0.0], times[0.3], strict=True))
    out = {"label": label, "lam0": min(times[0.0]), "lam3": min(times[0.3]), "steps": steps,
           "paired": paired}
    if path == "reference":
        out.update(closed_form_costs(contr.actor.lstm, cfg.rollout_len, cfg.minibatch_envs,
                                     repeat))
    return out


def _best_cpu(fn, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.process_time()
        fn()
        best = min(best, time.process_time() - t0)
    return best


def closed_form_costs(lstm, t_len: int, batch: int, repeat: int) -> dict:
    """CPU seconds, forward and backward, of the gate pre-activations alone and of the whole
    closed form (strategies.contractive) on random (t_len, batch) sequences for ``lstm``."""
    import torch

    from strategies.contractive import contractive_norms, gate_preactivations

    g = torch.Generator().manual_seed(0)
    x = torch.randn(t_len, batch, lstm.input_size, generator=g)
    h0 = torch.zeros(batch, lstm.hidden_size)
    starts = torch.zeros(t_len, batch, dtype=torch.bool)
    starts[0] = True
    with torch.no_grad():
        z = lstm(x)[0]
    z.requires_grad_()

    def gates():
        gate_preactivations(lstm, x, z).sum().backward()

    def closed_form():
        contractive_norms(lstm, x, z, (h0, h0), starts).mean().backward()

    return {"gates": _best_cpu(gates, repeat * 3), "closed": _best_cpu(closed_form, repeat * 3)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--paths", default="native,avx512,avx2,baseline,reference")
    ap.add_argument("--tasks", default="cartpole,trading")
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    paths = _paths.announce(args.paths)
    tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
    unknown = [t for t in tasks if t not in TASKS]
    if unknown:
        raise SystemExit(f"unknown task(s) {unknown}: use {', '.join(TASKS)}")
    print(f"one update, lambda 0.3 vs lambda 0 on the same rollout, {args.repeat} interleaved "
          f"rounds, CPU time, one torch thread (target <= {TARGET}x)\n"
          "ratio: of the best times; rounds: the median of the rounds' own ratios [lowest, "
          "highest], how noisy the machine was\n")
    print(f"{'task':<10}{'path':<11}{'backend':<19}{'lambda 0':>11}{'lambda 0.3':>12}"
          f"{'per step':>10}{'ratio':>8}   rounds")
    for task in tasks:
        for path in paths:
            r = measure(path, task, args.repeat)
            ratio = r["lam3"] / r["lam0"]
            paired = r["paired"]
            median = statistics.median(paired)
            print(f"{task:<10}{path:<11}{r['label']:<19}{r['lam0'] * 1e3:>9.1f}ms"
                  f"{r['lam3'] * 1e3:>10.1f}ms{r['lam0'] / r['steps'] * 1e3:>8.2f}ms"
                  f"{ratio:>8.3f}   {median:.3f} [{paired[0]:.3f}, {paired[-1]:.3f}]"
                  f"{'' if ratio <= TARGET else '  (over the target)'}", flush=True)
            if "closed" in r:
                per_step = r["lam0"] / r["steps"]
                print(f"{'':<21}where it goes, per gradient step: budget {TARGET - 1:.0%} of "
                      f"lambda 0 = {(TARGET - 1) * per_step * 1e3:.2f} ms; the closed form "
                      f"{r['closed'] * 1e3:.2f} ms, of which recomputing the gate "
                      f"pre-activations alone {r['gates'] * 1e3:.2f} ms", flush=True)


if __name__ == "__main__":
    main()
