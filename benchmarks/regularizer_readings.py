"""What each reading of Eq. 4 measures and costs on one trading minibatch of the paper's
sizes (32 env sequences x 256 steps, LSTM 32, F features), next to the paper's reading.

The shipped trading config (docs/ppo.md) builds the agent on the synthetic 'small' market
(or on the panel ``--features`` names), optionally loads a trained run's networks
(``--checkpoint``, e.g. a ``runs/<run>/final.pt`` of `tradelab train` on those features)
or trains it ``--train-epochs`` epochs with the shipped settings (the paper's reading,
lambda 0.3, the running backend), collects one rollout and takes its first minibatch.
For each of the 54 readings (strategies/regularizers/contractive_readings.py) it prints
the penalty's value, its ratio to the paper's (z * z, Frobenius, mean, step), and the
best CPU time of one value and gradient w.r.t. the actor's parameters (the LSTM replay,
the penalty, its backward; one torch thread, ``--repeat`` rounds) and its ratio to the
paper's reading on the same reference path, measured in the same run. The baselines
printed first: the paper's reading on the reference path (the named baseline), on the
native kernel where it is built, and one PPO minibatch at lambda 0 (both networks,
forward and backward) for scale.

    python benchmarks/regularizer_readings.py
    python benchmarks/regularizer_readings.py --features data/features/1h_shift+0.npz \
        --checkpoint runs/lambda0.3_seed0/final.pt
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import time

import _paths

_paths.add_to_sys_path()


def _best_cpu(fn, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.process_time()
        fn()
        best = min(best, time.process_time() - t0)
    return best


def build(features: str | None, seed: int):
    """The shipped trading agent on ``features`` (a panel file or features folder) or on
    the synthetic 'small' market."""
    from data_pipeline.panel import load_panel
    from data_pipeline.synthetic import synthetic_panel
    from tradelab.config import load_train_config
    from tradelab.training import build_trading_ppo

    cfg = load_train_config()
    cfg = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, seed=seed))
    panel = load_panel(features) if features else synthetic_panel("small", seed=0)
    return build_trading_ppo(panel, cfg), panel


def first_minibatch(ppo):
    """One rollout of the agent (the env reset of its next epoch) and its first
    minibatch of ``minibatch_envs`` sequences."""
    import torch

    from strategies.update import Minibatch

    cfg = ppo.config
    ppo.worker.reset(ppo.env_seed(ppo.epoch))
    ro = ppo.worker.collect(cfg.rollout_len, ppo.generator, cfg.reward_scale, cfg.gamma,
                            cfg.gae_lambda)
    return Minibatch.of(ro, torch.arange(cfg.minibatch_envs), cfg.normalize_advantages,
                        cfg.clip_eps)


def reading_costs(actor, mb, reading, lam: float, repeat: int) -> tuple[float, float]:
    """The reading's penalty on ``mb`` and the best CPU seconds of value + gradient."""
    from strategies.regularizers import Outputs
    from strategies.regularizers.contractive_readings import ContractiveReading

    reg = ContractiveReading(reading, 0, lam)

    def penalty():
        z = actor.lstm_sequence(mb.x, mb.actor_state, mb.starts)
        return reg.penalty(actor, mb, Outputs(z, z, z[..., 0]))

    def value_and_gradient():
        actor.zero_grad(set_to_none=True)
        penalty().backward()

    return float(penalty().detach()), _best_cpu(value_and_gradient, repeat)


def native_paper_seconds(actor, mb, repeat: int) -> float | None:
    """The paper's reading by the compiled kernel (the fused LSTM and contractive_norms of
    strategies.accel.native), value + gradient; None where the kernels do not run."""
    from strategies import accel

    if accel.describe()["variant"] is None:
        return None
    from strategies.accel.native import NativeRecurrentNet, contractive_norms

    net = NativeRecurrentNet(actor.config, actor.out_dim)
    net.load_state_dict(actor.state_dict())

    def value_and_gradient():
        net.zero_grad(set_to_none=True)
        z = net.lstm_sequence(mb.x, mb.actor_state, mb.starts)
        contractive_norms(net.lstm, mb.x, z, mb.actor_state, mb.starts).mean().backward()

    return _best_cpu(value_and_gradient, repeat)


def ppo_seconds(ppo, mb, repeat: int) -> float:
    """One PPO minibatch at lambda 0 on the reference path: both networks replayed, the
    PPO loss, its backward."""
    from strategies.contractive import contractive_norms
    from strategies.ppo_loss import ppo_loss
    from strategies.update import minibatch_terms

    cfg = dataclasses.replace(ppo.config, lam=0.0)

    def step():
        ppo.actor.zero_grad(set_to_none=True)
        ppo.critic.zero_grad(set_to_none=True)
        minibatch_terms(ppo.actor, ppo.critic, mb, cfg, ppo_loss, contractive_norms
                        ).loss.backward()

    return _best_cpu(step, repeat)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--features", help="a panel .npz or features folder (default: the "
                    "synthetic 'small' market)")
    ap.add_argument("--checkpoint", help="a training run's checkpoint (final.pt, last.pt): "
                    "measure its networks instead of the initial ones")
    ap.add_argument("--train-epochs", type=int, default=0,
                    help="epochs of the shipped training before measuring (default 0: "
                    "the initial network)")
    ap.add_argument("--repeat", type=int, default=3, help="timed rounds per reading")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    if args.train_epochs < 0 or args.repeat < 1:
        raise SystemExit("--train-epochs must be >= 0 and --repeat >= 1")

    import torch
    from _cpu import cpu_line

    from strategies.config import JACOBIANS, NORMS, REDUCTIONS, TARGETS, RegularizerConfig

    print(cpu_line())
    ppo, panel = build(args.features, args.seed)
    print(f"market: {args.features or 'synthetic small'} ({panel.n_pairs} pairs, "
          f"{panel.n_bars} bars); training backend: {ppo.backend.label}")
    if args.checkpoint:
        from strategies.checkpoint import load_checkpoint

        trainer = load_checkpoint(args.checkpoint)["trainer"]
        ppo.actor.load_state_dict(trainer["actor"])
        ppo.critic.load_state_dict(trainer["critic"])
        print(f"networks of {args.checkpoint} (epoch {trainer['epoch']})")
    t0 = time.perf_counter()
    for _ in range(args.train_epochs):
        m = ppo.train_epoch()
    if args.train_epochs:
        print(f"trained {args.train_epochs} epochs (lambda {ppo.config.lam}, paper's "
              f"reading) in {time.perf_counter() - t0:.0f} s; last rollout |z| "
              f"{m.z_abs_mean:.4f}")
    mb = first_minibatch(ppo)
    torch.set_num_threads(1)
    actor, lam = ppo.actor, ppo.config.lam
    t_len, batch, n_in = mb.x.shape
    resets = int(mb.starts[1:].sum())
    print(f"minibatch: {batch} sequences x {t_len} steps, F={n_in}, H={actor.hidden_size}, "
          f"{resets} resets after step 0; one torch thread, best CPU time of {args.repeat}")
    paper_value, paper_s = reading_costs(actor, mb, RegularizerConfig(), lam, args.repeat)
    print(f"\nbaseline, the paper's reading (zz, frobenius, mean, step): value "
          f"{paper_value:.6g}; value + gradient {paper_s * 1e3:.1f} ms (reference)")
    native = native_paper_seconds(actor, mb, args.repeat)
    if native is not None:
        print(f"  the same on the native kernel: {native * 1e3:.1f} ms")
    print(f"  one PPO minibatch at lambda 0 (reference, both networks, forward + "
          f"backward): {ppo_seconds(ppo, mb, args.repeat) * 1e3:.1f} ms")
    print(f"\n{'target':<7}{'norm':<10}{'reduction':<10}{'jacobian':<9}{'value':>13}"
          f"{'x paper':>11}{'ms':>10}{'x paper':>9}")
    for target, norm, reduction, jacobian in itertools.product(TARGETS, NORMS, REDUCTIONS,
                                                               JACOBIANS):
        reading = RegularizerConfig(target=target, norm=norm, reduction=reduction,
                                    jacobian=jacobian)
        value, seconds = reading_costs(actor, mb, reading, lam, args.repeat)
        print(f"{target:<7}{norm:<10}{reduction:<10}{jacobian:<9}{value:>13.6g}"
              f"{value / paper_value:>11.4g}{seconds * 1e3:>10.1f}{seconds / paper_s:>9.1f}",
              flush=True)


if __name__ == "__main__":
    main()
