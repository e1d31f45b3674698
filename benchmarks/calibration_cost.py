"""What the calibration columns cost: one PPO update with the gradient-norm measurement
(strategies/regularizers/calibration.py: the first minibatch's PPO and penalty gradients on
the actor, by the reference parts) against the same update without it, on the paper's
trading sizes (the shipped config: 128 envs x 256 steps, minibatches of 32 sequences, 4
passes, lambda 0.3, on the synthetic 'small' market).

For each path, one model is trained one epoch, then timed on ONE rollout from ONE state:
the whole update with the measurement and without it (the measurement replaced by a
function returning NaN), in ``--repeat`` interleaved rounds (the order alternating), in CPU
time (process_time), one torch thread. Printed: the best time of each, their ratio, the
median and range of the rounds' own ratios (how noisy the machine was), and the best time
of the measurement call alone on the update's first minibatch.

    python benchmarks/calibration_cost.py
    python benchmarks/calibration_cost.py --paths native --repeat 7
"""

from __future__ import annotations

import argparse
import statistics
import time

import _paths


def _trading():
    import dataclasses

    from data_pipeline.synthetic import synthetic_panel
    from tradelab.config import load_train_config
    from tradelab.training import build_trading_ppo

    cfg = load_train_config()
    cfg = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, lam=0.3, seed=0))
    return build_trading_ppo(synthetic_panel("small", seed=0), cfg)


def measure(path: str, repeat: int) -> dict:
    """Best CPU seconds of one update with and without the measurement, and of the
    measurement alone."""
    label = _paths.use(path)
    import torch

    from strategies.regularizers import calibration
    from strategies.update import Minibatch

    torch.set_num_threads(1)
    model = _trading()
    model.train_epoch()
    cfg = model.config
    model.worker.reset(model.env_seed(model.epoch))
    ro = model.worker.collect(cfg.rollout_len, model.generator, cfg.reward_scale, cfg.gamma,
                              cfg.gae_lambda)
    state = model.state_dict()
    real = calibration.gradient_norms

    def off(*args, **kwargs):
        return calibration.NOT_MEASURED

    times: dict[str, list[float]] = {"with": [], "without": []}
    for i in range(repeat):
        order = ("with", "without") if i % 2 == 0 else ("without", "with")
        for which in order:
            calibration.gradient_norms = real if which == "with" else off
            model.load_state_dict(state)
            t0 = time.process_time()
            model.update(ro)
            times[which].append(time.process_time() - t0)
    calibration.gradient_norms = real
    model.load_state_dict(state)
    mb = Minibatch.of(ro, torch.arange(cfg.minibatch_envs), cfg.normalize_advantages,
                      cfg.clip_eps)
    alone = float("inf")
    for _ in range(repeat):
        t0 = time.process_time()
        model.gradient_norms(mb)
        alone = min(alone, time.process_time() - t0)
    paired = sorted(a / b for a, b in zip(times["with"], times["without"], strict=True))
    return {"label": label, "with": min(times["with"]), "without": min(times["without"]),
            "alone": alone, "paired": paired}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--paths", default="native,reference")
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    paths = _paths.announce(args.paths)
    print(f"one trading update (16 steps), with vs without the gradient-norm measurement, "
          f"{args.repeat} interleaved rounds, CPU time, one torch thread\n")
    print(f"{'path':<11}{'backend':<19}{'without':>10}{'with':>10}{'ratio':>8}"
          f"{'measurement':>13}   rounds")
    for path in paths:
        r = measure(path, args.repeat)
        p = r["paired"]
        print(f"{path:<11}{r['label']:<19}{r['without'] * 1e3:>8.0f}ms{r['with'] * 1e3:>8.0f}ms"
              f"{r['with'] / r['without']:>8.3f}{r['alone'] * 1e3:>11.1f}ms   "
              f"{statistics.median(p):.3f} [{p[0]:.3f}, {p[-1]:.3f}]", flush=True)


if __name__ == "__main__":
    main()
