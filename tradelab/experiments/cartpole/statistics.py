"""Per-seed statistics of a CartPole grid's arms and each arm against its baseline
(``statistics.md`` / ``statistics.json`` of the result folder).

An **arm** is one (env, protocol, train noise, evaluation env, method, lambda) of
:mod:`tradelab.experiments.cartpole.table_two` (the method of a run at lambda > 0 is its
regularizer's label, so the regularizer is part of the arm); its runs differ only in
seed. A noisy-trained run is evaluated on the noisy and on the clean env, so it is in two
arms, one per evaluation env.

Per run (seed), from its deterministic evaluations (``run.eval_episodes`` episodes every
``run.eval_every`` env steps and at the end; each evaluation's score is the mean episode
reward, 0-500 on CartPole-v1 and CartPoleNoVel), all in episode-reward units:

* ``final``: the last evaluation's score (Table II's number);
* ``best``: the highest score of any evaluation;
* ``last3``: the mean of the last 3 evaluations' scores (all of them where there are
  fewer);
* ``auc``: the area under the learning curve normalised by its length: the trapezoid
  integral of the score over env steps from the first evaluation to the last, divided by
  the env steps between them, i.e. the curve's mean score over that span of training
  (with evaluations every 10,000 steps of a 100,000-step run: from about 10,000 to
  100,096 steps; the untrained policy at step 0 is not evaluated). A run with one
  evaluation has that score.

Per arm: mean and sample standard deviation (ddof 1, :func:`backtests.stats.mean_std`)
over its seeds of each statistic. Table II's ``summary.md`` reports the population
standard deviation (ddof 0) of the final score, so its ± differs from this file's by the
factor sqrt(n / (n - 1)) (1.026 at 20 seeds).

Each arm at lambda > 0 (not the sb3-contrib reference) against its **baseline**, the
lambda-0 arm of the same env, protocol, train noise and evaluation env, per statistic
(:func:`backtests.stats.compare`, one value per seed, the seeds unpaired): the difference
of means (arm - baseline), its 95 % percentile bootstrap interval (10,000 resamples of each
arm's seeds, seeded), Welch's t-test p-value (two-sided) and P(better): the probability
that a random seed of the arm scores higher than a random seed of the baseline, ties
counting one half (rliable's probability of improvement), with its bootstrap interval.

See docs/cartpole.md ("Statistics per arm").
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from backtests.stats import compare as compare_values
from backtests.stats import mean_std
from data_pipeline.atomic import write_text_atomic
from tradelab.experiments.cartpole.table_two import SB3_METHOD, group_order, method_name

STATISTICS_MD = "statistics.md"
STATISTICS_JSON = "statistics.json"
LAST_N = 3
# statistic -> what it is (the tables' column heads say the same)
STATISTICS = {
    "final": "final evaluation",
    "best": "best evaluation",
    "last3": f"mean of the last {LAST_N} evaluations",
    "auc": "area under the learning curve / its env steps",
}


def curve_statistics(steps, scores) -> dict[str, float]:
    """The four statistics (module docstring) of one run's learning curve: ``steps``
    (K,) env steps of its evaluations, increasing, and ``scores`` (K,) their mean episode
    rewards; K >= 1. All in episode-reward units."""
    x = np.asarray(steps, np.float64)
    y = np.asarray(scores, np.float64)
    if x.ndim != 1 or x.shape != y.shape or len(x) == 0:
        raise ValueError(f"a learning curve needs K >= 1 (steps, score) pairs, got shapes "
                         f"{x.shape} and {y.shape}")
    if np.any(np.diff(x) <= 0):
        raise ValueError(f"evaluation steps must increase, got {x.tolist()}")
    span = x[-1] - x[0]
    auc = float(y[0]) if span == 0 else float(
        np.sum((y[1:] + y[:-1]) * np.diff(x)) / 2 / span)
    return {"final": float(y[-1]), "best": float(y.max()),
            "last3": float(y[-LAST_N:].mean()), "auc": auc}


@dataclass(frozen=True)
class ArmStatistics:
    """One arm's statistics over its seeds.

    Attributes:
        env, protocol, noise, eval_env, method, lam: the arm (see the module docstring).
        seeds: the seeds, in order. per_seed: statistic -> one value per seed (in
            ``seeds`` order), episode reward. summary: statistic -> ``{"mean", "std",
            "n"}`` (std: sample std, ddof 1; None with one seed).
    """

    env: str
    protocol: str
    noise: bool
    eval_env: str
    method: str
    lam: float
    seeds: tuple[int, ...]
    per_seed: dict[str, list[float]]
    summary: dict[str, dict]


@dataclass(frozen=True)
class ArmComparison:
    """One arm against its baseline (lambda 0 of its env, protocol, train noise and
    evaluation env): statistic -> :func:`backtests.stats.compare` of (baseline, arm)
    (``diff_of_means`` = arm - baseline, ``bootstrap``, ``prob_improvement`` = P(arm
    better), ``prob_improvement_ci``, ``welch``)."""

    env: str
    protocol: str
    noise: bool
    eval_env: str
    method: str
    lam: float
    n_baseline: int
    n_arm: int
    by_statistic: dict[str, dict]


def _runs_by_arm(results: Iterable[dict]) -> dict[tuple, list[tuple[int, dict]]]:
    """(env, protocol, noise, eval_env, method, lam) -> [(seed, statistics)], ordered as
    Table II's rows."""
    arms: dict[tuple, list[tuple[int, dict]]] = {}
    for r in results:
        method = r.get("method") or method_name(float(r["lam"]))
        evals = r["evals"]
        for eval_env in _eval_envs(r):
            rows = [e for e in evals if e.get("eval_env", eval_env) == eval_env]
            stats = curve_statistics([e["env_steps"] for e in rows], [e["mean"] for e in rows])
            key = (r["env"], r.get("protocol", "paper"), bool(r["noise"]), eval_env, method,
                   float(r["lam"]))
            arms.setdefault(key, []).append((int(r["seed"]), stats))
    return {k: sorted(v, key=lambda sv: sv[0])
            for k, v in sorted(arms.items(), key=lambda kv: group_order(kv[0]))}


def _eval_envs(r: dict) -> list[str]:
    if "by_eval_env" in r:
        return list(r["by_eval_env"])
    return ["noisy" if r["noise"] else "clean"]


def arm_statistics(results: Iterable[dict]) -> list[ArmStatistics]:
    """Every arm of the run results (:func:`tradelab.experiments.cartpole.grid
    .run_cartpole`'s, or the sb3-contrib reference's) with its per-seed statistics."""
    out = []
    for (env, protocol, noise, eval_env, method, lam), runs in _runs_by_arm(results).items():
        per_seed = {name: [s[name] for _, s in runs] for name in STATISTICS}
        out.append(ArmStatistics(
            env=env, protocol=protocol, noise=noise, eval_env=eval_env, method=method,
            lam=lam, seeds=tuple(seed for seed, _ in runs), per_seed=per_seed,
            summary={name: mean_std(v) for name, v in per_seed.items()}))
    return out


def compare_arms(arms: list[ArmStatistics], n_boot: int = 10_000, level: float = 0.95,
                 seed: int = 0) -> list[ArmComparison]:
    """Each arm at lambda > 0 (not sb3-contrib) against its baseline arm, per statistic
    (module docstring); an arm without a baseline is skipped."""
    base = {(a.env, a.protocol, a.noise, a.eval_env): a for a in arms
            if a.method == "baseline"}
    out = []
    for a in arms:
        b = base.get((a.env, a.protocol, a.noise, a.eval_env))
        if a.method in ("baseline", SB3_METHOD) or b is None:
            continue
        with warnings.catch_warnings():  # arms of equal scores (all 500) are no error
            warnings.simplefilter("ignore", RuntimeWarning)
            by_stat = {name: compare_values(b.per_seed[name], a.per_seed[name], n_boot,
                                            level, seed) for name in STATISTICS}
        out.append(ArmComparison(env=a.env, protocol=a.protocol, noise=a.noise,
                                 eval_env=a.eval_env, method=a.method, lam=a.lam,
                                 n_baseline=len(b.seeds), n_arm=len(a.seeds),
                                 by_statistic=by_stat))
    return out


def _ms(ms: dict) -> str:
    if ms["mean"] is None:
        return "-"
    return f"{ms['mean']:.0f}" if ms["std"] is None else f"{ms['mean']:.0f} ± {ms['std']:.0f}"


def _arm_cells(a) -> str:
    return (f"| {a.env} | {a.protocol} | {'yes' if a.noise else 'no'} | {a.eval_env} "
            f"| {a.method} | {a.lam:g} ")


def statistics_markdown(arms: list[ArmStatistics], comparisons: list[ArmComparison]) -> str:
    """``statistics.md``: the units, the per-arm table (mean ± sample std over seeds of
    each statistic) and the arm-against-baseline table (one row per arm and statistic)."""
    lines = [
        "# Statistics per arm",
        "",
        "Episode reward of the deterministic evaluations (mean over the evaluation's "
        "episodes; 0-500 on CartPole-v1 and CartPoleNoVel). Per seed: final = the last "
        f"evaluation, best = the highest, last {LAST_N} = the mean of the last {LAST_N}, "
        "AUC = the trapezoid area under the evaluation curve over env steps, from the "
        "first evaluation to the last, divided by those env steps (the curve's mean, in "
        "reward units). Per arm: mean ± sample std (ddof 1) over seeds.",
        "",
        "| Env | Protocol | Train noise | Eval env | Method | λ | Seeds | Final | Best "
        f"| Last {LAST_N} | AUC |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for a in arms:
        lines.append(_arm_cells(a) + f"| {len(a.seeds)} | "
                     + " | ".join(_ms(a.summary[s]) for s in STATISTICS) + " |")
    if comparisons:
        lines += [
            "",
            "Each arm against its baseline (λ 0, same env, protocol, train noise and eval "
            "env): difference of means (arm − baseline, reward), its 95 % percentile "
            "bootstrap interval (10,000 resamples of each arm's seeds), P(better) = P(a "
            "seed of the arm scores higher than a seed of the baseline), ties ½, with its "
            "bootstrap interval, and Welch's two-sided p.",
            "",
            "| Env | Protocol | Train noise | Eval env | Method | λ | Seeds (b / arm) "
            "| Statistic | Arm − baseline | 95% bootstrap | P(better) [95%] | Welch p |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for c in comparisons:
            for name, label in STATISTICS.items():
                s = c.by_statistic[name]
                bs, pi, p = s["bootstrap"], s["prob_improvement_ci"], s["welch"]["p_value"]
                lines.append(
                    _arm_cells(c) + f"| {c.n_baseline} / {c.n_arm} | {label} "
                    f"| {s['diff_of_means']:+.0f} | [{bs['low']:+.0f}, {bs['high']:+.0f}] "
                    f"| {s['prob_improvement']:.2f} [{pi['low']:.2f}, {pi['high']:.2f}] "
                    f"| {'-' if p is None else f'{p:.3f}'} |")
    return "\n".join(lines) + "\n"


def statistics_json(arms: list[ArmStatistics], comparisons: list[ArmComparison]) -> str:
    """``statistics.json``: the units, every arm (per-seed values and summaries) and
    every comparison."""
    return json.dumps({
        "units": "episode reward (mean over an evaluation's episodes)",
        "statistics": STATISTICS,
        "std": "sample standard deviation over seeds (ddof 1)",
        "arms": [asdict(a) for a in arms],
        "comparisons": [asdict(c) for c in comparisons],
    }, indent=2)


def write_statistics(root: Path, results: list[dict]
                     ) -> tuple[list[ArmStatistics], list[ArmComparison]]:
    """Write ``statistics.md`` and ``statistics.json`` of ``results`` into ``root``
    (atomic); returns the arms and the comparisons."""
    arms = arm_statistics(results)
    comparisons = compare_arms(arms)
    write_text_atomic(Path(root) / STATISTICS_MD, statistics_markdown(arms, comparisons))
    write_text_atomic(Path(root) / STATISTICS_JSON, statistics_json(arms, comparisons))
    return arms, comparisons
