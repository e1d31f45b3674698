"""The perturbation suite of one agent: every perturbation batched into one evaluation pass
(``backtests.perturb``, what ``tradelab robustness`` runs) against evaluating them one by
one (a pass of the agent per perturbation and split on its own panel, then its backtest),
measured side by side in one run, with the agreement of their numbers.

    python benchmarks/robustness_suite.py                 # synthetic 'demo' market, 6 pairs
    python benchmarks/robustness_suite.py --preset small --repeat 2

The agent is the paper's network (recurrent PPO, NetConfig.trading()) after one short
training epoch: the evaluation cost does not depend on the weights. One torch thread (the
suite's setting). The suite: the default SuiteSpec (4 noise sigmas, 4 dropout rates, 2
delays, 4 commission factors, 3 cost presets) plus 6 shifts (-15..15 step 5) on both
splits.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402


def _agent(panel, out: Path):
    from strategies.agent import RecurrentAgent
    from strategies.config import PPOConfig
    from tradelab.config import RunSettings, TrainConfig
    from tradelab.envs.trading import EnvConfig
    from tradelab.training import TrainingRun

    cfg = TrainConfig(ppo=PPOConfig(n_envs=8, rollout_len=64, epochs=1, ppo_passes=1,
                                    minibatch_envs=8),
                      env=EnvConfig(episode_length=64),
                      run=RunSettings(checkpoint_every=1, eval_every=0))
    TrainingRun(out, cfg, panel).run(1, hparams=False)
    return RecurrentAgent.load(out / "final.pt")


def _one_by_one(agent, variants, spec, costs, ppy):
    """Each perturbation and split evaluated on its own: the agent run over that split of
    that perturbation's panel, then backtested (delays and cost stress rerun the agent on
    the unperturbed panel, as a separate evaluation would)."""
    from backtests.costs import CostModel
    from backtests.engine import backtest_panel
    from backtests.perturb import delayed, variant_name
    from tradelab.policies import agent_positions

    out = {}
    for p in spec.perturbations():
        panel = variants[variant_name(p)]
        for split in ("train", "test"):
            part = panel.split(split)
            pos = agent_positions(agent, part)
            cm = costs
            if p.kind == "delay":
                pos = delayed(pos, part.available, int(p.strength))
            elif p.kind == "commission":
                cm = costs.scaled(p.strength)
            elif p.kind == "preset":
                cm = CostModel.preset(p.name, costs.returns)
            out[p.label, split] = backtest_panel(panel, pos, split, cm).total
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--preset", default="demo", help="synthetic market preset")
    ap.add_argument("--repeat", type=int, default=1, help="timed rounds (best kept)")
    args = ap.parse_args()

    import torch

    torch.set_num_threads(1)
    from _cpu import print_cpu_line

    from backtests.costs import CostModel
    from backtests.perturb import SuiteSpec, observation_variants, stack_variants, suite_metrics
    from data_pipeline.synthetic import preset_config, synthetic_shifted_panels
    from tradelab.policies import agent_positions

    print_cpu_line()
    shifts = (-15, -10, -5, 5, 10, 15)
    built = synthetic_shifted_panels(preset_config(args.preset), 0, (0, *shifts))
    panel = built.panel(0)
    spec = SuiteSpec(shifts=shifts)
    costs = CostModel(commission=2e-5, returns="log")
    with tempfile.TemporaryDirectory() as tmp:
        agent = _agent(panel, Path(tmp) / "agent")
    variants, shift_of = observation_variants(panel, spec,
                                              {k: built.panel(k) for k in shifts})
    n_pert = len(spec.perturbations())
    print(f"SYNTHETIC '{args.preset}': {panel.n_pairs} pairs, {panel.split('train').n_bars} "
          f"train + {panel.split('test').n_bars} test bars; {n_pert} perturbations "
          f"({len(variants)} observation variants) x 2 splits; 1 torch thread")
    best = {"batched": (np.inf, np.inf), "one by one": (np.inf, np.inf)}
    for _ in range(args.repeat):
        w0, c0 = time.perf_counter(), time.process_time()
        batch = stack_variants(variants, shift_of)
        recs = suite_metrics(batch, agent_positions(agent, batch.panel), spec, costs, 8760.0)
        w1, c1 = time.perf_counter(), time.process_time()
        single = _one_by_one(agent, variants, spec, costs, 8760.0)
        w2, c2 = time.perf_counter(), time.process_time()
        best["batched"] = tuple(map(min, best["batched"], (w1 - w0, c1 - c0)))
        best["one by one"] = tuple(map(min, best["one by one"], (w2 - w1, c2 - c1)))
    diff = max(abs(r["pnl"] - single[r["label"], r["split"]]) for r in recs)
    print(f"{'':12s} {'wall s':>8s} {'CPU s':>8s}  agent passes  envs per LSTM step")
    print(f"{'batched':12s} {best['batched'][0]:8.2f} {best['batched'][1]:8.2f}  "
          f"{1:>12d}  {batch.panel.n_pairs:>17d}")
    print(f"{'one by one':12s} {best['one by one'][0]:8.2f} {best['one by one'][1]:8.2f}  "
          f"{2 * n_pert:>12d}  {panel.n_pairs:>17d}")
    print(f"speed-up: {best['one by one'][0] / best['batched'][0]:.1f}x wall, "
          f"{best['one by one'][1] / best['batched'][1]:.1f}x CPU; max |PnL batched - one by "
          f"one| over {len(recs)} (perturbation, split) = {diff:.1e}")


if __name__ == "__main__":
    main()
