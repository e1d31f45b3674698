"""Table II of the paper (section III-B): the CartPole sanity check's summary across seeds,
from per-run result dicts (:func:`tradelab.experiments.cartpole.grid.run_cartpole` and the
sb3-contrib reference :func:`tradelab.experiments.cartpole.sb3_reference.run_sb3_cartpole`: the
settings, ``by_eval_env`` with each evaluation env's ``final_score`` and ``time_to_475_s``,
the evaluations); as Markdown, JSON and flat evaluation rows, and the grid folder's files
(:func:`write_summary`).

One row per (env, protocol, training noise, evaluation env, method, lambda): the mean and
standard deviation across seeds of the FINAL evaluation's mean reward (the paper's
Table II), the share of seeds whose final evaluation reaches 475 and of seeds that reached
475 at some evaluation. A run trained on noisy observations is evaluated on the noisy env
and on the clean one (the paper does not say which it reports), so it appears in two rows.
The standard deviation is the population one (``ddof = 0``, numpy's default): the paper
does not say.

One comparison per (env, protocol, training noise, evaluation env, method, lambda) other
than the baseline and sb3-contrib: mean(method) - mean(baseline) of the final scores, a
95 % percentile bootstrap interval resampling the seeds of each group, and Welch's t-test
(:mod:`backtests.stats`). The method of a run at lambda > 0 is its regularizer's label
(:func:`method_name`: 'contractive' for the paper's Eq. 4).

Per-seed final, best, last-3 and area-under-curve statistics of every arm, with
P(better), are :mod:`tradelab.experiments.cartpole.statistics` (``statistics.md``).

See docs/cartpole.md.
"""

from __future__ import annotations

import csv
import io
import json
import warnings
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from backtests.stats import bootstrap_diff, welch_t
from data_pipeline.atomic import write_text_atomic

TARGET = 475.0  # CartPole-v1's "solved" threshold
PAPER_TABLE_II = {  # (method, noise) -> (mean, std), CartPole-v1
    ("baseline", False): (453.0, 42.0), ("contractive", False): (500.0, 0.0),
    ("baseline", True): (469.0, 26.0), ("contractive", True): (489.0, 10.0),
}
EVALS_CSV = "evals.csv"
EVALS_JSON = "evals.json"
SUMMARY_MD = "summary.md"
SUMMARY_JSON = "summary.json"
COMPARISONS_JSON = "comparisons.json"
SB3_METHOD = "sb3-contrib"
METHOD_ORDER = ("baseline", "contractive", SB3_METHOD)
EVAL_ORDER = ("noisy", "clean")
PROTOCOL_ORDER = ("paper", "zoo", "zoo-ppo")


def method_name(lam: float, regularizer=None) -> str:
    """The table's method name of a run of strength ``lam`` (0: the baseline) with
    ``regularizer`` (a :class:`strategies.config.RegularizerConfig`; None: the paper's
    Eq. 4): its label, 'contractive' for the paper's reading, e.g. 'weight_decay' or
    'contractive(optimizer=sgd)' for others."""
    if lam == 0:
        return "baseline"
    return "contractive" if regularizer is None else regularizer.label


def csv_text(rows: list[dict]) -> str:
    """Rows of equal keys as CSV text with a header (empty for no rows)."""
    buf = io.StringIO()
    if rows:
        writer = csv.DictWriter(buf, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    return buf.getvalue()


@dataclass(frozen=True)
class SummaryRow:
    """One cell group of Table II: final-evaluation mean rewards across seeds.

    Attributes:
        env, protocol, method, lam: the group (method 'baseline', 'contractive' or
            'sb3-contrib'); noise: trained on noisy observations; eval_env: evaluated on
            the 'noisy' or the 'clean' env; seeds: how many runs.
        mean, std: across seeds of the final evaluation's mean reward (std with ddof 0).
        final_475: runs whose FINAL evaluation reached 475; reached: runs whose evaluation
            reached 475 at least once.
        time_to_475_s: mean training seconds to the first 475 over the runs that reached it
            (None if none did); steps_to_475 likewise in env steps.
        train_seconds: mean training wall time per run (evaluations excluded).
        paper_mean, paper_std: the paper's Table II value, where it has one (its noisy rows
            stand next to both evaluation readings).
        finals: the final score of each run, in seed order; seed_list: those seeds.
    """

    env: str
    protocol: str
    method: str
    lam: float
    noise: bool
    eval_env: str
    seeds: int
    mean: float
    std: float
    final_475: int
    reached: int
    time_to_475_s: float | None
    steps_to_475: float | None
    train_seconds: float
    paper_mean: float | None
    paper_std: float | None
    finals: tuple[float, ...]
    seed_list: tuple[int, ...]


@dataclass(frozen=True)
class Comparison:
    """A method (``method``: 'contractive' or another regularizer's label) minus the
    baseline of the final scores in one (env, protocol, noise, eval_env) group: ``diff`` =
    mean difference, ``low``/``high`` its percentile bootstrap
    interval at ``level``, Welch's ``t``, ``df`` and two-sided ``p_value`` (None when both
    groups have no spread or fewer than two seeds)."""

    env: str
    protocol: str
    noise: bool
    eval_env: str
    lam: float
    n_baseline: int
    n_contractive: int  # runs of the method (the name of the paper's method kept)
    diff: float
    low: float | None
    high: float | None
    level: float
    t: float | None
    df: float | None
    p_value: float | None
    method: str = "contractive"


def _eval_summaries(r: dict) -> dict:
    """``by_eval_env`` of a result (results of older grids had only the training env's)."""
    if "by_eval_env" in r:
        return r["by_eval_env"]
    return {"noisy" if r["noise"] else "clean": {k: r.get(k) for k in (
        "final_score", "time_to_475_s", "steps_to_475")}}


def group_order(key: tuple) -> tuple:
    """The sort key of a group (env, protocol, noise, eval_env, method, lam): env,
    protocol (paper, zoo, zoo-ppo, others), noise, eval env (noisy, clean), method
    (baseline, contractive, sb3-contrib, others), lambda."""
    env, protocol, noise, eval_env, method, lam = key
    p = PROTOCOL_ORDER.index(protocol) if protocol in PROTOCOL_ORDER else len(PROTOCOL_ORDER)
    m = METHOD_ORDER.index(method) if method in METHOD_ORDER else len(METHOD_ORDER)
    return (env, p, protocol, noise, EVAL_ORDER.index(eval_env), m, method, lam)


def _groups(results: Iterable[dict]) -> dict[tuple, list[tuple[int, dict]]]:
    """(env, protocol, noise, eval_env, method, lam) -> [(seed, that env's summary)]."""
    groups: dict[tuple, list[tuple[int, dict]]] = {}
    for r in results:
        method = r.get("method") or method_name(float(r["lam"]))
        for eval_env, s in _eval_summaries(r).items():
            key = (r["env"], r.get("protocol", "paper"), bool(r["noise"]), eval_env, method,
                   float(r["lam"]))
            groups.setdefault(key, []).append((int(r["seed"]), {**s, "train_seconds":
                                                                r.get("train_seconds")}))
    ordered = sorted(groups.items(), key=lambda kv: group_order(kv[0]))
    return {k: sorted(v, key=lambda sv: sv[0]) for k, v in ordered}


def summarize(results: Iterable[dict]) -> list[SummaryRow]:
    """Table II rows of run results (module docstring), sorted by env, protocol (paper,
    zoo, others), training noise, evaluation env (noisy, clean), method and lambda."""
    rows = []
    for (env, protocol, noise, eval_env, method, lam), runs in _groups(results).items():
        finals = np.array([s["final_score"] for _, s in runs], dtype=float)
        hit = [s for _, s in runs if s.get("time_to_475_s") is not None]
        paper = PAPER_TABLE_II.get((method, noise)) if env == "CartPole-v1" else None
        times = [s["train_seconds"] for _, s in runs if s.get("train_seconds") is not None]
        rows.append(SummaryRow(
            env=env, protocol=protocol, method=method, lam=lam, noise=noise,
            eval_env=eval_env, seeds=len(runs), mean=float(finals.mean()),
            std=float(finals.std()), final_475=int((finals >= TARGET).sum()),
            reached=len(hit),
            time_to_475_s=float(np.mean([s["time_to_475_s"] for s in hit])) if hit else None,
            steps_to_475=float(np.mean([s["steps_to_475"] for s in hit])) if hit else None,
            train_seconds=float(np.mean(times)) if times else float("nan"),
            paper_mean=paper[0] if paper else None, paper_std=paper[1] if paper else None,
            finals=tuple(float(f) for f in finals), seed_list=tuple(s for s, _ in runs),
        ))
    return rows


def compare(rows: list[SummaryRow], n_boot: int = 10_000, level: float = 0.95,
            seed: int = 0) -> list[Comparison]:
    """Each row of a regularized method (not the baseline, not sb3-contrib) against the
    baseline row of its (env, protocol, noise, eval_env) group (module docstring); groups
    without both are skipped."""
    base = {(r.env, r.protocol, r.noise, r.eval_env): r for r in rows
            if r.method == "baseline"}
    out = []
    for r in rows:
        b = base.get((r.env, r.protocol, r.noise, r.eval_env))
        if r.method in ("baseline", SB3_METHOD) or b is None:
            continue
        boot = bootstrap_diff(b.finals, r.finals, n_boot=n_boot, level=level, seed=seed)
        with warnings.catch_warnings():  # a group of equal scores (all 500) is no error
            warnings.simplefilter("ignore", RuntimeWarning)
            welch = welch_t(b.finals, r.finals)
        out.append(Comparison(
            env=r.env, protocol=r.protocol, noise=r.noise, eval_env=r.eval_env, lam=r.lam,
            n_baseline=b.seeds, n_contractive=r.seeds, diff=r.mean - b.mean,
            low=boot["low"], high=boot["high"], level=level, t=welch["t"], df=welch["df"],
            p_value=welch["p_value"], method=r.method))
    return out


def _pm(mean: float | None, std: float | None) -> str:
    return "-" if mean is None else f"{mean:.0f} ± {std:.0f}"


def _num(value: float | None, fmt: str) -> str:
    return "-" if value is None else format(value, fmt)


def table_markdown(rows: list[SummaryRow], comparisons: list[Comparison] | None = None
                   ) -> str:
    """Table II (Method | Noise | Episode reward) with our columns: protocol, evaluation
    env, the paper's value, seeds at 475, time to 475, training time; then the
    contractive-minus-baseline comparisons."""
    lines = ["| Env | Protocol | Train noise | Eval env | Method | λ | Seeds "
             "| Episode reward (ours) | Paper | Final ≥ 475 | Reached 475 "
             "| Steps to 475 | Train time (s) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r.env} | {r.protocol} | {'yes' if r.noise else 'no'} | {r.eval_env} "
            f"| {r.method} | {r.lam:g} | {r.seeds} | {_pm(r.mean, r.std)} "
            f"| {_pm(r.paper_mean, r.paper_std)} | {r.final_475}/{r.seeds} "
            f"| {r.reached}/{r.seeds} | {_num(r.steps_to_475, ',.0f')} "
            f"| {_num(r.train_seconds, '.0f')} |")
    if comparisons:
        lines += ["", "| Env | Protocol | Train noise | Eval env | Method | λ "
                  "| Method − baseline | 95% bootstrap interval | Welch t | p |",
                  "|---|---|---|---|---|---|---|---|---|---|"]
        for c in comparisons:
            ci = "-" if c.low is None else f"[{c.low:+.0f}, {c.high:+.0f}]"
            lines.append(
                f"| {c.env} | {c.protocol} | {'yes' if c.noise else 'no'} | {c.eval_env} "
                f"| {c.method} | {c.lam:g} | {c.diff:+.0f} | {ci} | {_num(c.t, '.2f')} "
                f"| {_num(c.p_value, '.3f')} |")
    return "\n".join(lines) + "\n"


def table_json(rows: list[SummaryRow]) -> str:
    return json.dumps([asdict(r) for r in rows], indent=2)


def eval_rows(results: Iterable[dict]) -> list[dict]:
    """Flat per-evaluation rows of all runs (for the grid's evals.csv); ``noise`` is the
    training noise, ``eval_env`` the env of that evaluation."""
    out = []
    for r in results:
        for e in r["evals"]:
            e = {"eval_env": "noisy" if r["noise"] else "clean", **e}
            out.append({"env": r["env"], "protocol": r.get("protocol", "paper"),
                        "method": r.get("method") or method_name(float(r["lam"])),
                        "lam": r["lam"], "noise": r["noise"], "seed": r["seed"],
                        "eval_env": e.pop("eval_env"), **e})
    return out


def write_summary(root: Path, results: list[dict]) -> tuple[list[SummaryRow],
                                                             list[Comparison]]:
    """Write evals.csv/json, summary.md/json and comparisons.json for ``results`` into
    ``root`` (atomic); returns the rows and the comparisons."""
    root = Path(root)
    rows = summarize(results)
    comparisons = compare(rows)
    flat = eval_rows(results)
    write_text_atomic(root / EVALS_CSV, csv_text(flat))
    write_text_atomic(root / EVALS_JSON, json.dumps(flat, indent=2))
    write_text_atomic(root / SUMMARY_MD, table_markdown(rows, comparisons))
    write_text_atomic(root / SUMMARY_JSON, table_json(rows))
    write_text_atomic(root / COMPARISONS_JSON,
                      json.dumps([asdict(c) for c in comparisons], indent=2))
    return rows, comparisons
