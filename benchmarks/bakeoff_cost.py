"""What one bake-off run costs (``tradelab bakeoff``; docs/regularizers.md, "The
bake-off"): per member, a population of P copies of it (seeds 0..P-1, the update each
member's own, as in the bake-off) trained on a panel, and

  - the CPU seconds (process_time, one torch thread) per agent-epoch: the fastest epoch
    after the first, divided by P;
  - the CPU seconds of one evaluation of all P members on the panel's test split (what a
    selection run evaluates every --eval-every epochs: the validation window) and on its
    training split (what it does not).

The panel: a bake-off's selection panel (``OUT/selection/features``) or any folder of
built panels. The config: the shipped paper config with --n-envs, --minibatch-envs and
run.eval_every = 0.

    python benchmarks/bakeoff_cost.py --features runs/bakeoff/selection/features \\
        --member contractive@0.03 --member input_noise@0.1 --sizes 4,12 --n-envs 16

One line of JSON per (member, P).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import time
from pathlib import Path


def measure(panel, member: str, size: int, n_envs: int, minibatch_envs: int,
            epochs: int) -> dict:
    """The costs of a population of ``size`` copies of ``member`` on ``panel``."""
    from strategies.config import RegularizerConfig
    from tradelab.config import load_train_config
    from tradelab.experiments.trading.bakeoff_members import parse_member
    from tradelab.population_training import PopulationRun

    m = parse_member(member)
    reg = RegularizerConfig() if m.is_baseline else RegularizerConfig.from_table(
        dict(m.regularizer))
    base = load_train_config()
    cfgs = []
    for seed in range(size):
        c = base.replace(lam=m.strengths[0], seed=seed, epochs=epochs)
        cfgs.append(dataclasses.replace(
            c, ppo=dataclasses.replace(c.ppo, n_envs=n_envs, minibatch_envs=minibatch_envs,
                                       regularizer=reg),
            run=dataclasses.replace(c.run, eval_every=0, checkpoint_every=10**6)))
    with tempfile.TemporaryDirectory() as tmp:
        run = PopulationRun([Path(tmp) / f"m{i}" for i in range(size)], cfgs, panel)
        ticks = [time.process_time()]
        run.run(on_epoch=lambda rows: ticks.append(time.process_time()), hparams=False)
        per_epoch = [b - a for a, b in zip(ticks, ticks[1:], strict=False)]
        t0 = time.process_time()
        run.positions(panel.split("test"))
        val = time.process_time() - t0
        t0 = time.process_time()
        run.positions(panel.split("train"))
        train = time.process_time() - t0
    return {"member": member, "lam": m.strengths[0], "P": size, "n_envs": n_envs,
            "minibatch_envs": minibatch_envs, "update": run.ppo.update_path,
            "epoch_cpu_s": [round(x, 2) for x in per_epoch],
            "cpu_s_per_agent_epoch": round(min(per_epoch[1:] or per_epoch) / size, 3),
            "test_split_eval_cpu_s": round(val, 2),
            "train_split_eval_cpu_s": round(train, 2),
            "bars": {"train": int(panel.split("train").n_bars),
                     "test": int(panel.split("test").n_bars)}, "pairs": len(panel.pairs)}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description="What one bake-off run costs, per member: CPU seconds per agent-epoch "
        "and per evaluation of the test and the training split (docs/regularizers.md).")
    parser.add_argument("--features", type=Path, required=True,
                        help="folder of the panel (1h, unshifted), e.g. a bake-off's "
                        "selection/features")
    parser.add_argument("--member", action="append", default=None,
                        help="a bake-off member (repeatable; its first strength is used); "
                        "default: baseline and contractive@0.03")
    parser.add_argument("--sizes", default="4", help="population sizes, e.g. 4,12,40")
    parser.add_argument("--n-envs", type=int, default=16)
    parser.add_argument("--minibatch-envs", type=int, default=8)
    parser.add_argument("--epochs", type=int, default=3)
    args = parser.parse_args(argv)
    import torch

    from data_pipeline.panel import load_panel

    torch.set_num_threads(1)
    panel = load_panel(args.features, "1h", 0)
    for member in args.member or ["baseline", "contractive@0.03"]:
        for size in (int(s) for s in args.sizes.split(",")):
            print(json.dumps(measure(panel, member, size, args.n_envs, args.minibatch_envs,
                                     args.epochs)), flush=True)


if __name__ == "__main__":
    main()
