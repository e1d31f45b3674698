"""The policy diagnostics' tables of the experiment, walk-forward and train-run pages, from
the result files alone: each column's header (with its unit), digits, units and settings
are in the file beside the values (``table1.json``, ``walkforward_summary.json``, a train
run's ``eval/policy_diagnostics.json``: the ``policy_diagnostics_info`` entry that
:mod:`tradelab.experiments.trading.policy_diagnostics` writes).

See docs/experiments.md ("Policy diagnostics")."""

from __future__ import annotations

import math

# Where a result file keeps the diagnostics (each method's, each fold's) and their record.
DIAGNOSTICS_KEY = "policy_diagnostics"
DIAGNOSTICS_INFO = DIAGNOSTICS_KEY + "_info"


def _pm(ms: dict | None, digits: int = 3) -> str:
    """'mean ± std' of a {"mean", "std"} dict; 'n/a' without a mean, the mean alone
    without a std (one value)."""
    def missing(v) -> bool:
        return v is None or (isinstance(v, float) and not math.isfinite(v))

    if not ms or missing(ms.get("mean")):
        return "n/a"
    if missing(ms.get("std")):
        return f"{ms['mean']:.{digits}f}"
    return f"{ms['mean']:.{digits}f} ± {ms['std']:.{digits}f}"


def policy_diagnostics_rows(table: dict) -> list[dict]:
    """The policy diagnostics of Table I's methods (each run's on the test split, mean ±
    std across seeds), one row per method; each column's header names its unit (the
    file's ``columns``). No rows when the table has none (an experiment from before)."""
    meta = table.get(DIAGNOSTICS_INFO) or {}
    if not meta.get("runs_with_diagnostics"):
        return []
    head, digits = meta["columns"], meta.get("digits", {})
    return [{"method": m["method"], "seeds": str(len(m["seeds"])),
             **{head[n]: _pm((m.get(DIAGNOSTICS_KEY) or {}).get(n), digits.get(n, 3))
                for n in meta["names"]}}
            for m in table["methods"]]


def policy_diagnostics_note(meta: dict) -> str:
    """The diagnostics table's note: each column's unit, the settings, why any is absent."""
    s = meta.get("settings") or {}
    names = meta.get("names", [])
    labels = meta.get("labels") or meta["columns"]
    text = (f"Each run's argmax policy on its {meta.get('split', 'test')} split, mean ± "
            "std across seeds. Units: " + "; ".join(
                f"{labels[n]}: {meta['units'][n]}" for n in names) + ".")
    if s:
        text += (f" Noise N(0, {s.get('noise_sigma')}^2) on every feature (seed "
                 f"{s.get('noise_seed')}); shift {int(s.get('shift_minutes', 0)):+d} min; "
                 f"sampled policy: {s.get('samples')} rollouts (seed {s.get('sample_seed')}).")
    for name, why in (meta.get("absent") or {}).items():
        text += f" {meta['columns'].get(name, name)}: absent ({why})."
    return text


def walkforward_diagnostics_rows(summary: dict) -> list[dict]:
    """The policy diagnostics (each run's on its fold's test window): per method one row
    per fold (mean ± std across seeds) and one over all folds and seeds; headers with
    units (the summary's ``columns``). No rows without diagnostics."""
    meta = summary.get(DIAGNOSTICS_INFO) or {}
    if not meta.get("runs_with_diagnostics"):
        return []
    head, digits, names = meta["columns"], meta.get("digits", {}), meta["names"]
    rows = []
    for m in summary["methods"]:
        if DIAGNOSTICS_KEY not in m:
            continue
        cells = [(summary["folds"][i].get("name", f"fold{f['fold']:02d}"), f[DIAGNOSTICS_KEY])
                 for i, f in enumerate(m["folds"])] + [("all folds", m[DIAGNOSTICS_KEY])]
        rows += [{"fold": fold, "method": m["method"],
                  **{head[n]: _pm(d.get(n) or {}, digits.get(n, 3)) for n in names}}
                 for fold, d in cells]
    return rows
