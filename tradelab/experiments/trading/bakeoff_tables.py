"""The bake-off's tables (:mod:`tradelab.experiments.trading.bakeoff`): the selection's
scores and choices, and the report across folds and seeds.

Selection: every selection run's ``validation.csv``
(:mod:`tradelab.experiments.trading.bakeoff_selection`) holds its validation PnL at every
evaluated epoch. A candidate is a (member, strength, epoch); its score is the mean of its seeds'
validation PnL. Per member the candidate with the largest score is chosen
(:func:`choose`; ties go to fewer epochs, then the smaller strength: the cheaper and the
weaker choice).

Report: per member and fold the test PnL across the report seeds (mean ± sample std),
stitched over the folds (each seed's sum over the folds; seeds missing a fold left out),
and against the baseline per fold and stitched :func:`backtests.stats.compare` (difference
of means with its seeded bootstrap interval, P(better) with its interval, Welch's t-test;
the seeds are the replicates), and seed by seed (:func:`backtests.stats.compare_paired`: a
report seed starts every member from the same initial network, so the per-seed difference
removes what the seed alone decides). Beside them: the choice, the measured gradient ratio
(the ``grad_ratio`` column of the runs' metrics.csv, mean over each run's epochs; omitted with
the reason where the runs do not record it) and the diagnostics the runs' done.json
records (the training diagnostics, the test split's position statistics and any
diagnostics of the evaluation).

PnL units: Eq. 6 PnL on the config's return reading summed over a panel's pairs (additive,
one unit of notional per pair), with the config's costs.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np
import pandas as pd

from backtests.json_safe import json_safe, write_json
from backtests.stats import compare, compare_paired, mean_std, paired_text
from backtests.stats import format_mean_std as _pm
from data_pipeline.atomic import atomic_path, write_text_atomic

SELECTION_TABLE = "bakeoff_selection.parquet"
CANDIDATES_TABLE = "bakeoff_candidates.parquet"
RUNS_TABLE = "bakeoff_runs.parquet"
SUMMARY_FILE = "bakeoff_summary.json"
MARKDOWN_FILE = "bakeoff.md"
GRAD_RATIO = "grad_ratio"
# The test split's position statistics in the report (backtests.metrics names and units).
TEST_METRICS = ("sharpe", "turnover", "n_trades", "flip_rate", "exposure", "long_exposure",
                "short_exposure", "max_drawdown", "cost_drag")
# Numbers of a diagnostics dict that are no diagnostic (counts; the run's own test PnL,
# a column of its own).
_NOT_DIAGNOSTICS = ("epochs", "bars", "test_pnl")
# The training diagnostics of done.json (tradelab.experiments.trading.diagnostics).
TRAINING_UNITS = {
    "z_abs": "mean |z| of the actor LSTM's output over the training rollouts, last 10 epochs",
    "entropy": "nats, the policy's entropy over the training rollouts, last 10 epochs "
               "(ln 3 = 1.0986: uniform)",
    "penalty_ratio": "lam * L_reg / |PPO loss|, last 10 epochs",
    "penalty_actor_ratio": "lam * L_reg / |L_clip - c2 * entropy|, last 10 epochs",
}
GRAD_RATIO_UNIT = ("|gradient of lam * L_reg| / |gradient of the PPO loss| on the actor's "
                   "parameters (metrics.csv grad_ratio), mean over the run's epochs; 0 or "
                   "absent at lam 0")
LAM_UNIT = ("ppo.lam: the penalty's weight (input_noise: the noise's std in feature units; "
            "spectral_norm: 1 / the bound on the LSTM input weights' largest singular value)")
EPOCHS_UNIT = "epochs (an epoch: one rollout of ppo.n_envs x ppo.rollout_len steps and " \
              "ppo.ppo_passes passes over it)"


# ------------------------------------------------------------------ reading runs
def _float(text) -> float | None:
    try:
        x = float(text)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def read_metrics(run_dir: Path) -> list[dict]:
    """The rows of a run's metrics.csv (empty if there is none)."""
    path = Path(run_dir) / "metrics.csv"
    if not path.exists():
        return []
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def grad_ratio(rows: list[dict], upto: int | None = None) -> float | None:
    """The mean of the finite ``grad_ratio`` values of ``rows`` (epochs <= ``upto``); None
    where the column is absent or has no finite value."""
    found = [_float(r.get(GRAD_RATIO)) for r in rows
             if upto is None or int(r["epoch"]) <= upto]
    vals = [v for v in found if v is not None]
    return float(np.mean(vals)) if vals else None


def has_grad_ratio(rows: list[dict]) -> bool:
    return bool(rows) and GRAD_RATIO in rows[0]


def run_diagnostics(result: dict) -> dict[str, float]:
    """The diagnostics of a run's done.json ``result``, flattened to ``{name: value}``:
    every numeric entry of each dict whose key names diagnostics (``diagnostics``: the
    training's; one holding a ``test`` dict: that split's), a name seen twice prefixed by
    its dict's key; and the test split's entries that are no backtest metric
    (evaluation diagnostics written beside them)."""
    from backtests.metrics import METRICS

    out: dict[str, float] = {}

    def add(name: str, value, prefix: str) -> None:
        if name in _NOT_DIAGNOSTICS or isinstance(value, bool) or not isinstance(
                value, (int, float)):
            return
        out[name if name not in out else f"{prefix}.{name}"] = float(value)

    for key, value in result.items():
        if "diagnostic" not in key or not isinstance(value, dict):
            continue
        part = value["test"] if isinstance(value.get("test"), dict) else value
        for name, v in part.items():
            add(name, v, key)
    for name, v in (result.get("test") or {}).items():
        if name not in METRICS:
            add(name, v, "test")
    return out


# ------------------------------------------------------------------ selection
def selection_scores(root: str | Path) -> pd.DataFrame:
    """One row per finished selection run and evaluated epoch: member, label, kind, lam,
    seed, epoch, val_pnl (its validation.csv: the PnL on the inner validation window) and
    grad_ratio (the mean of its metrics.csv column over the epochs up to that one; NaN
    where not recorded)."""
    from tradelab.experiments.trading.bakeoff_selection import read_validation
    from tradelab.experiments.trading.bakeoff_spec import (
        RUNS_DIR,
        SELECTION_DIR,
        read_bakeoff,
        selection_name,
    )
    from tradelab.runner import DONE

    spec, _ = read_bakeoff(root)
    runs = Path(root) / SELECTION_DIR / RUNS_DIR
    rows = []
    for m in spec.member_list:
        for lam in m.strengths:
            for seed in spec.select_seeds:
                folder = runs / selection_name(m, lam, seed)
                if not (folder / DONE).exists():
                    continue
                metrics = read_metrics(folder)
                for epoch, pnl in read_validation(folder):
                    ratio = grad_ratio(metrics, epoch)
                    rows.append({"member": m.name, "label": m.label, "kind": m.kind,
                                 "lam": float(lam), "seed": int(seed),
                                 "epoch": int(epoch), "val_pnl": pnl,
                                 "grad_ratio": math.nan if ratio is None else ratio})
    return pd.DataFrame(rows, columns=["member", "label", "kind", "lam", "seed", "epoch",
                                       "val_pnl", "grad_ratio"])


def candidates(scores: pd.DataFrame) -> pd.DataFrame:
    """One row per (member, lam, epoch): ``score`` (mean val_pnl over the seeds),
    ``std`` (sample std; NaN for one seed), ``n`` (seeds), ``grad_ratio`` (mean over the
    seeds), in the order the members and strengths came."""
    if scores.empty:
        return pd.DataFrame(columns=["member", "label", "kind", "lam", "epoch", "score",
                                     "std", "n", "grad_ratio"])
    g = scores.groupby(["member", "lam", "epoch"], sort=False)
    out = g.agg(label=("label", "first"), kind=("kind", "first"),
                score=("val_pnl", "mean"), std=("val_pnl", "std"), n=("val_pnl", "size"),
                grad_ratio=("grad_ratio", "mean")).reset_index()
    return out[["member", "label", "kind", "lam", "epoch", "score", "std", "n", "grad_ratio"]]


def choose(cands: pd.DataFrame) -> dict[str, dict]:
    """Per member the candidate with the largest score (ties: fewer epochs, then the
    smaller lam): ``{member: {"lam", "epochs", "score", "std", "n", "grad_ratio"}}``."""
    out = {}
    for member, g in cands.groupby("member", sort=False):
        g = g[np.isfinite(g["score"].to_numpy(np.float64))]
        if g.empty:
            raise ValueError(f"member {member!r}: no finite validation PnL to choose by")
        best = g.sort_values(["score", "epoch", "lam"], ascending=[False, True, True]).iloc[0]
        out[str(member)] = {"lam": float(best["lam"]), "epochs": int(best["epoch"]),
                            "score": float(best["score"]),
                            "std": None if pd.isna(best["std"]) else float(best["std"]),
                            "n": int(best["n"]),
                            "grad_ratio": None if pd.isna(best["grad_ratio"])
                            else float(best["grad_ratio"])}
    return out


def write_selection(root: str | Path) -> dict[str, dict]:
    """The selection's tables (``bakeoff_selection.parquet``, ``bakeoff_candidates.parquet``)
    from its finished runs; returns the choices (:func:`choose`). Every member must have
    finished runs."""
    from tradelab.experiments.trading.bakeoff_spec import read_bakeoff

    root = Path(root)
    spec, _ = read_bakeoff(root)
    scores = selection_scores(root)
    cands = candidates(scores)
    missing = [m.name for m in spec.member_list if m.name not in set(cands["member"])]
    if missing:
        raise ValueError(f"no finished selection run with a validation PnL for {missing}: "
                         "rerun the bake-off to finish them")
    for frame, name in ((scores, SELECTION_TABLE), (cands, CANDIDATES_TABLE)):
        with atomic_path(root / name) as tmp:
            frame.to_parquet(tmp, index=False)
    return choose(cands)


# ------------------------------------------------------------------ report
def report_rows(root: Path, spec, folds, choices: dict) -> pd.DataFrame:
    """One row per finished report run: member, label, kind, lam, epochs, fold, seed,
    train_pnl, test_pnl, the test split's :data:`TEST_METRICS` (``test_<name>``),
    grad_ratio and the run's diagnostics (:func:`run_diagnostics`)."""
    from tradelab.experiments.trading.bakeoff_spec import REPORT_DIR, RUNS_DIR, report_jobs
    from tradelab.runner import is_done, read_result

    runs = root / REPORT_DIR / RUNS_DIR
    by_name = {m.name: m for m in spec.member_list}
    rows = []
    jobs = report_jobs(spec, root, folds, choices)
    names = [(f, m, s) for f in folds for m in spec.member_list for s in spec.seeds]
    for job, (fold, member, seed) in zip(jobs, names, strict=True):
        if not is_done(runs, job):
            continue
        res = read_result(runs, job)["result"]
        test = res.get("test") or {}
        metrics = read_metrics(runs / job.name)
        row = {"member": member.name, "label": by_name[member.name].label,
               "kind": member.kind, "lam": float(job.kwargs["lam"]),
               "epochs": int(job.kwargs["epochs"]), "fold": fold.index, "seed": int(seed),
               "train_pnl": res.get("train_pnl"), "test_pnl": res.get("test_pnl"),
               **{f"test_{k}": test.get(k) for k in TEST_METRICS},
               GRAD_RATIO: grad_ratio(metrics) if has_grad_ratio(metrics) else None,
               "has_grad_ratio": has_grad_ratio(metrics)}
        row.update({f"diag_{k}": v for k, v in run_diagnostics(res).items()})
        rows.append(row)
    return pd.DataFrame(rows)


def _per_seed(frame: pd.DataFrame) -> dict[int, float]:
    return {int(s): float(v) for s, v in zip(frame["seed"], frame["test_pnl"], strict=True)
            if v is not None and math.isfinite(float(v))}


def _stitched(runs: pd.DataFrame, n_folds: int) -> dict[int, float]:
    """Each seed's test PnL summed over the folds (seeds with every fold only)."""
    out = {}
    for seed, g in runs.groupby("seed"):
        vals = pd.to_numeric(g["test_pnl"], errors="coerce")
        if g["fold"].nunique() == n_folds and vals.notna().all():
            out[int(str(seed))] = float(vals.sum())
    return out


def _member_entry(m, choice: dict, runs: pd.DataFrame, base: pd.DataFrame, folds,
                  diag_cols: list[str]) -> dict:
    r = runs[runs["member"] == m.name] if len(runs) else runs
    entry: dict = {"member": m.name, "label": m.label, "kind": m.kind,
                   "regularizer": m.regularizer, "strengths": list(m.strengths),
                   "chosen": choice, "folds": []}
    for f in folds:
        fr = r[r["fold"] == f.index].sort_values("seed") if len(r) else r
        br = base[base["fold"] == f.index] if len(base) else base
        per_seed = _per_seed(fr) if len(fr) else {}
        fold = {"fold": f.index, "test_pnl": mean_std(per_seed.values()),
                "per_seed": {str(k): v for k, v in per_seed.items()},
                "train_pnl": mean_std(fr["train_pnl"]) if len(fr) else mean_std([])}
        for k in TEST_METRICS:
            col = f"test_{k}"
            fold[col] = mean_std(fr[col]) if len(fr) and col in fr else mean_std([])
        if not m.is_baseline:
            base_seeds = _per_seed(br) if len(br) else {}
            fold["vs_baseline"] = compare(list(base_seeds.values()), list(per_seed.values()))
            fold["vs_baseline_paired"] = compare_paired(base_seeds, per_seed)
        entry["folds"].append(fold)
    stitched = _stitched(r, len(folds)) if len(r) else {}
    entry["stitched"] = {"test_pnl": mean_std(stitched.values()),
                         "per_seed": {str(k): v for k, v in stitched.items()}}
    if not m.is_baseline:
        base_stitched = _stitched(base, len(folds)) if len(base) else {}
        entry["stitched"]["vs_baseline"] = compare(list(base_stitched.values()),
                                                   list(stitched.values()))
        entry["stitched"]["vs_baseline_paired"] = compare_paired(base_stitched, stitched)
    recorded = bool(len(r)) and bool(r["has_grad_ratio"].all())
    entry["grad_ratio"] = mean_std(r[GRAD_RATIO]) if recorded else None
    if not recorded:
        entry["grad_ratio_missing"] = (
            "no finished run" if not len(r) else
            "the runs' metrics.csv has no grad_ratio column (this tradelab does not log "
            "the gradient norms)")
    entry["diagnostics"] = {c[len("diag_"):]: mean_std(pd.to_numeric(r[c], errors="coerce"))
                            for c in diag_cols} if len(r) else {}
    return entry


def references(root: Path, spec, folds) -> dict:
    """Buy-and-hold's test PnL per report fold (its panel, the config's costs)."""
    from backtests.engine import backtest_panel
    from data_pipeline.panel import load_panel
    from strategies.baselines import baseline_positions
    from tradelab.config import env_cost_model
    from tradelab.experiments.trading.bakeoff_spec import REPORT_DIR

    costs = env_cost_model(spec.config.get("env"))
    per_fold = []
    for f in folds:
        panel = load_panel(root / REPORT_DIR / "folds" / f.name / "features", spec.timeframe, 0)
        part = panel.split("test")
        per_fold.append(float(backtest_panel(panel, baseline_positions("buy_and_hold", part),
                                             "test", costs).total))
    return {"buy-and-hold": {"per_fold": per_fold, "stitched": float(sum(per_fold))}}


def units(spec) -> dict[str, str]:
    """Every column's unit."""
    from backtests.metrics import metric_units
    from tradelab.config import env_cost_model

    costs = env_cost_model(spec.config.get("env"))
    pnl = (f"Eq. 6 PnL ({costs.pnl_unit}) summed over the panel's pairs, commission "
           f"{costs.commission:g}" + (f", range spread {costs.range_spread:g} of the bar's "
                                      "range" if costs.range_spread else "")
           + (f", half-spread {costs.half_spread_bp:g} bp" if costs.half_spread_bp else ""))
    metric = metric_units(costs.returns)
    out = {"val_pnl": f"{pnl}, on the inner validation window", "test_pnl": pnl,
           "train_pnl": pnl, "diff": f"{pnl}: member minus baseline, mean over seeds",
           "paired_diff": f"{pnl}: member minus baseline on the same seed, mean over the "
                          "seeds both have (seeds +/-/=: how many are above, below, equal)",
           "lam": LAM_UNIT, "epochs": EPOCHS_UNIT, GRAD_RATIO: GRAD_RATIO_UNIT}
    out.update({f"test_{k}": metric[k] for k in TEST_METRICS})
    out.update(TRAINING_UNITS)
    from tradelab.experiments.trading.policy_diagnostics import SPLIT
    from tradelab.experiments.trading.policy_diagnostics import UNITS as POLICY_UNITS

    out.update({k: f"{v}, on the {SPLIT} split" for k, v in POLICY_UNITS.items()
                if k not in out and k not in _NOT_DIAGNOSTICS})
    return out


def tabulate(root: str | Path) -> dict:
    """The bake-off's report tables from its finished runs (also for a partly finished
    one): writes the selection tables, ``bakeoff_runs.parquet``, ``bakeoff_summary.json``
    and ``bakeoff.md``; returns the summary."""
    from tradelab.experiments.trading.bakeoff_spec import read_bakeoff, windows_of

    root = Path(root)
    spec, doc = read_bakeoff(root)
    _, folds = windows_of(doc)
    choices = write_selection(root)
    cands = pd.read_parquet(root / CANDIDATES_TABLE)
    runs = report_rows(root, spec, folds, choices)
    with atomic_path(root / RUNS_TABLE) as tmp:
        runs.to_parquet(tmp, index=False)
    diag_cols = sorted(c for c in runs.columns if c.startswith("diag_")) if len(runs) else []
    base = runs[runs["member"] == "baseline"] if len(runs) else runs
    members = [_member_entry(m, choices[m.name], runs, base, folds, diag_cols)
               for m in spec.member_list]
    u = units(spec)
    for col in diag_cols:  # every diagnostic column has a unit, those units() lacks too
        name = col[len("diag_"):]
        stem = name[:-len("_std")] if name.endswith("_std") else ""
        u.setdefault(name, f"{u[stem]}: its std over the samples" if stem in u else
                     "as the runs' done.json records it (docs/regularizers.md, Diagnostics)")
    summary = json_safe({
        "members": members, "folds": [{**f.to_dict()} for f in folds],
        "selection_window": doc["windows"]["selection"], "dropped_folds": doc["dropped_folds"],
        "candidates": cands.to_dict(orient="records"), "holdout": doc["holdout"],
        "references": references(root, spec, folds), "units": u,
        "synthetic": spec.data["kind"] == "synthetic", "data": spec.data,
        "select_seeds": spec.select_seeds, "seeds": spec.seeds, "epochs": spec.epochs,
        "eval_every": spec.eval_every, "env": spec.config.get("env", {}),
        "pairs": {k: v["pairs"] for k, v in doc["windows"].items()},
        "skipped": {k: v["skipped"] for k, v in doc["windows"].items()},
        "complete": bool(len(runs)) and len(runs) == spec.n_report_runs(len(folds))})
    write_json(root / SUMMARY_FILE, summary)
    write_text_atomic(root / MARKDOWN_FILE, markdown(summary))
    return summary


# ------------------------------------------------------------------ markdown
def _num(x, digits: int = 3) -> str:
    return "n/a" if x is None or (isinstance(x, float) and not math.isfinite(x)) \
        else f"{x:.{digits}g}" if abs(x) < 1e-3 and x != 0 else f"{x:.{digits}f}"


def _diff(c: dict | None) -> str:
    if not c or c.get("diff_of_means") is None:
        return "n/a"
    bs = c["bootstrap"]
    return f"{c['diff_of_means']:+.3f} [{bs['low']:+.3f}, {bs['high']:+.3f}]"


def _pbetter(c: dict | None) -> str:
    if not c or c.get("prob_improvement") is None:
        return "n/a"
    pi = c["prob_improvement_ci"]
    return f"{c['prob_improvement']:.2f} [{pi['low']:.2f}, {pi['high']:.2f}]"


def markdown(summary: dict) -> str:
    """The bake-off as Markdown: the protocol's windows and the holdout, the choices, the
    report table (per fold and stitched, against the baseline), the diagnostics and every
    candidate's score; each table's units above it."""
    u = summary["units"]
    sel = summary["selection_window"]
    lines = []
    if summary.get("synthetic"):
        lines += ["**SYNTHETIC data**.", ""]
    lines += [
        f"Selection: trained on {sel['train_start'][:10]} .. {sel['test_start'][:10]}, "
        f"validated on {sel['test_start'][:10]} .. {sel['test_end'][:10]} every "
        f"{summary['eval_every']} of {summary['epochs']} epochs, seeds "
        f"{summary['select_seeds']}. Report: seeds {summary['seeds']} on "
        + ", ".join(f"{f['name']} (train {f['train_start'][:10]} .. {f['test_start'][:10]}, "
                    f"test {f['test_start'][:10]} .. {f['test_end'][:10]})"
                    for f in summary["folds"]) + ".",
        f"Holdout: {summary['holdout']}.", "",
        f"PnL: {u['test_pnl']}. lam: {u['lam']}. Gradient ratio: {u['grad_ratio']}. "
        f"Paired: {u.get('paired_diff', 'n/a')}.", "",
        "## Report: test PnL per fold (mean ± std over seeds) and against the baseline", ""]
    heads = [f"{f['name']} test PnL" for f in summary["folds"]]
    lines += ["| member | lam | epochs | val PnL | " + " | ".join(heads)
              + " | stitched | stitched - baseline [95 % CI] | P(better) [95 % CI] "
              "| paired - baseline [95 % CI] (seeds +/-/=) | grad ratio |",
              "|---" * (9 + len(heads)) + "|"]
    for m in summary["members"]:
        ch = m["chosen"]
        cells = [_pm(f["test_pnl"]) for f in m["folds"]]
        st = m["stitched"]
        gr = "n/a" if m["grad_ratio"] is None else _pm(m["grad_ratio"], 3)
        lines.append(f"| {m['label']} | {ch['lam']:g} | {ch['epochs']} | "
                     f"{_num(ch['score'])} | " + " | ".join(cells)
                     + f" | {_pm(st['test_pnl'])} | {_diff(st.get('vs_baseline'))} | "
                     f"{_pbetter(st.get('vs_baseline'))} | "
                     f"{paired_text(st.get('vs_baseline_paired'))} | {gr} |")
    for name, r in summary.get("references", {}).items():
        lines.append(f"| {name} | | | | " + " | ".join(_num(v) for v in r["per_fold"])
                     + f" | {_num(r['stitched'])} | | | | |")
    missing = {m["label"]: m["grad_ratio_missing"] for m in summary["members"]
               if m.get("grad_ratio_missing")}
    if missing:
        lines += ["", "Gradient ratio not shown: " + "; ".join(
            f"{k}: {v}" for k, v in missing.items()) + "."]
    lines += ["", "Per fold, member minus baseline (difference of means [95 % bootstrap "
              "interval], P(better) [interval]; paired: the mean per-seed difference "
              "[interval] (seeds +/-/=)):", ""]
    for m in summary["members"]:
        if m["label"] == "baseline":
            continue
        folds = "; ".join(f"fold{f['fold']:02d} {_diff(f.get('vs_baseline'))}, P(better) "
                          f"{_pbetter(f.get('vs_baseline'))}, paired "
                          f"{paired_text(f.get('vs_baseline_paired'))}" for f in m["folds"])
        lines.append(f"- {m['label']}: {folds}")
    lines += ["", "## Diagnostics (report runs, mean ± std over folds and seeds)", ""]
    tm = [f"test_{k}" for k in ("turnover", "flip_rate", "exposure", "n_trades")]
    diags = sorted({k for m in summary["members"] for k in m["diagnostics"]})
    lines += ["| member | " + " | ".join(tm + diags) + " |",
              "|---" * (1 + len(tm) + len(diags)) + "|"]
    for m in summary["members"]:
        cells = []
        for k in tm:
            per = [f[k]["mean"] for f in m["folds"] if f[k]["mean"] is not None]
            cells.append(_pm(mean_std(per)))
        cells += [_pm(m["diagnostics"].get(k, {"mean": None}), 4) for k in diags]
        lines.append(f"| {m['label']} | " + " | ".join(cells) + " |")
    lines += ["", "Units: " + "; ".join(f"{k}: {u[k]}" for k in tm + diags if k in u) + ".",
              "", "## Selection: every candidate (mean ± std of the validation PnL over "
              "the selection seeds)", "",
              "| member | lam | epoch | val PnL | seeds | grad ratio | chosen |",
              "|---|---|---|---|---|---|---|"]
    chosen = {m["member"]: (m["chosen"]["lam"], m["chosen"]["epochs"])
              for m in summary["members"]}
    for c in summary["candidates"]:
        mark = "**yes**" if chosen.get(c["member"]) == (c["lam"], c["epoch"]) else ""
        lines.append(f"| {c['label']} | {c['lam']:g} | {c['epoch']} | "
                     f"{_pm({'mean': c['score'], 'std': c['std']})} | {c['n']} | "
                     f"{_num(c['grad_ratio'])} | {mark} |")
    if summary.get("dropped_folds"):
        lines += ["", "Folds left out: " + "; ".join(
            f"test {d['test_start'][:10]} .. {d['test_end'][:10]}: {d['why']}"
            for d in summary["dropped_folds"]) + "."]
    return "\n".join(lines) + "\n"


def read_summary(root: str | Path) -> dict:
    return json.loads((Path(root) / SUMMARY_FILE).read_text())


__all__ = ["CANDIDATES_TABLE", "MARKDOWN_FILE", "RUNS_TABLE", "SELECTION_TABLE",
           "SUMMARY_FILE", "candidates", "choose", "grad_ratio", "markdown", "read_summary",
           "report_rows", "run_diagnostics", "selection_scores", "tabulate", "units",
           "write_selection"]
