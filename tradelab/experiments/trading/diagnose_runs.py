"""The policy diagnostics (:mod:`tradelab.experiments.trading.policy_diagnostics`) of an
experiment's finished runs, recomputed from their checkpoints, e.g. for runs from before
the diagnostics were written into ``done.json``: ``python -m
tradelab.experiments.trading.diagnose_runs EXPERIMENT`` prints them per run and per
method as Markdown and writes nothing.

See docs/regularizers.md ("Diagnostics").
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from tradelab.experiments.trading.policy_diagnostics import (
    DIGITS,
    KEY,
    NAMES,
    DiagnosticsConfig,
    add_to_table,
    diagnostics_markdown,
    members_diagnostics,
    plain_actor,
    shifted_panel,
)


def experiment_diagnostics(root: str | Path, config: DiagnosticsConfig = DiagnosticsConfig()
                           ) -> list[dict]:
    """The diagnostics of every finished run of the experiment at ``root`` (e.g. one from
    before they were written into ``done.json``), recomputed from the runs' ``final.pt``
    on the experiment's panel: the runs of one network shape and env in one pass. Nothing
    is written. Returns one dict per run: ``run``, ``lam``, ``seed`` and its diagnostics
    (:func:`~tradelab.experiments.trading.policy_diagnostics.members_diagnostics`),
    ``done_test_pnl`` the run's own ``done.json`` test PnL (the same number as
    ``test_pnl``)."""
    from strategies.checkpoint import FINAL
    from tradelab.experiments.trading.data import data_stats, experiment_panel
    from tradelab.experiments.trading.grid import RUNS_DIR, read_spec
    from tradelab.policies import load_agent
    from tradelab.runner import is_done, read_result

    root = Path(root)
    spec = read_spec(root)
    jobs = [j for j in spec.jobs() if is_done(root / RUNS_DIR, j)]
    if not jobs:
        raise FileNotFoundError(f"no finished run in {root / RUNS_DIR}")
    panel = experiment_panel(spec.data)
    stats = data_stats(spec.data)
    shifted = shifted_panel(spec.data, config.shift_minutes)
    groups: dict[str, list[tuple]] = {}
    for job in jobs:
        agent, env = load_agent(root / RUNS_DIR / job.name / FINAL, panel,
                                panel_stats=None if stats is None else stats.to_dict())
        key = repr((agent.actor.config, agent.actor.out_dim, env, agent.adapter))
        groups.setdefault(key, []).append((job, agent, env))
    out = []
    for group in groups.values():
        found = members_diagnostics([plain_actor(a.actor) for _, a, _ in group],
                                    group[0][1].adapter, panel, group[0][2], shifted=shifted,
                                    config=config)
        for (job, _, _), d in zip(group, found, strict=True):
            done = read_result(root / RUNS_DIR, job)["result"]
            out.append({"run": job.name, "lam": float(job.kwargs["lam"]),
                        "seed": int(job.kwargs["seed"]), **d,
                        "done_test_pnl": done.get("test_pnl")})
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m tradelab.experiments.trading.diagnose_runs EXPERIMENT``: the
    diagnostics of an experiment's finished runs, per run and per method, as Markdown."""
    import argparse

    from backtests.table_one import table_one

    ap = argparse.ArgumentParser(
        prog="python -m tradelab.experiments.trading.diagnose_runs",
        description="Policy diagnostics of every finished run of an experiment folder "
                    "(tradelab experiment --out DIR) on its test split, recomputed from "
                    "the runs' final.pt; prints Markdown, writes nothing.")
    ap.add_argument("experiment", help="the experiment folder")
    ap.add_argument("--noise-sigma", type=float, default=DiagnosticsConfig.noise_sigma,
                    help="std of the feature noise, feature (z-score) units")
    ap.add_argument("--samples", type=int, default=DiagnosticsConfig.samples,
                    help="rollouts of the sampled policy")
    ap.add_argument("--seed", type=int, default=0, help="seed of the noise and the samples")
    args = ap.parse_args(argv)
    try:
        config = DiagnosticsConfig(noise_sigma=args.noise_sigma, noise_seed=args.seed,
                                   samples=args.samples, sample_seed=args.seed)
        found = experiment_diagnostics(args.experiment, config)
    except (FileNotFoundError, ValueError) as e:   # one line, exit 2 (docs/bad-input.md)
        import sys

        print(f"error: {e}", file=sys.stderr)
        return 2
    runs = [{"lam": d["lam"], "seed": d["seed"], "test_pnl": d["test_pnl"],
             "test": {"flip_rate": d["flip_rate"]}, KEY: d} for d in found]
    table = add_to_table(table_one(runs), runs)
    head = table[KEY + "_info"]["columns"]
    lines = ["| run | " + " | ".join(head[n] for n in NAMES) + " |",
             "|---|" + "---|" * len(NAMES)]
    lines += [f"| {d['run']} | " + " | ".join(
        "n/a" if d[n] is None else f"{d[n]:.{DIGITS.get(n, 3)}f}" for n in NAMES) + " |"
        for d in found]
    print("\n".join(lines) + "\n" + diagnostics_markdown(table))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
