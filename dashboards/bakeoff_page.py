"""The page of a bake-off folder (``tradelab bakeoff``): each member's stitched
out-of-sample PnL minus the baseline's with its bootstrap interval, the test PnL per fold,
the selection's validation PnL by epoch for every strength, and the tables (report,
diagnostics, every candidate). Built from ``bakeoff_summary.json`` alone
(:func:`dashboards.result_files.read_bakeoff_summary`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import plotly.graph_objects as go

from dashboards.comparisons import ComparisonCells
from dashboards.figures import method_color
from dashboards.html_table import sortable_table
from dashboards.page import Section
from dashboards.result_files import read_bakeoff_summary
from dashboards.style import apply_layout, rgba


def _pm(ms: dict | None, digits: int = 3) -> str:
    if not ms or ms.get("mean") is None:
        return "n/a"
    if ms.get("std") is None:
        return f"{ms['mean']:.{digits}f}"
    return f"{ms['mean']:.{digits}f} ± {ms['std']:.{digits}f}"


def paired_cell(c: dict | None) -> str:
    """A seed-by-seed comparison (``vs_baseline_paired``) as ``"+0.123 [-0.010, +0.250]
    (3/1/1)"``: the mean per-seed difference, its interval and the seeds above / below /
    equal to the baseline; ``"n/a"`` without one."""
    if not c or c.get("mean_diff") is None:
        return "n/a"
    bs = c["bootstrap"]
    return (f"{c['mean_diff']:+.3f} [{bs['low']:+.3f}, {bs['high']:+.3f}] "
            f"({c['n_better']}/{c['n_worse']}/{c['n_tied']})")


def difference_figure(summary: dict) -> go.Figure:
    """Per member (not the baseline) its stitched test PnL minus the baseline's with the 95 %
    bootstrap interval as whiskers, twice: the difference of the means over seeds, and the
    mean of the per-seed differences (the same seed starts both from one network); 0
    dotted."""
    members = [m for m in summary["members"] if m["label"] != "baseline"]
    labels = [f"{m['label']} (lam {m['chosen']['lam']:g}, {m['chosen']['epochs']} ep.)"
              for m in members]
    fig = go.Figure()
    for i, (key, mean_key, name) in enumerate((
            ("vs_baseline", "diff_of_means", "difference of the means"),
            ("vs_baseline_paired", "mean_diff", "paired: mean per-seed difference"))):
        diff, lo, hi = [], [], []
        for m in members:
            c = m["stitched"].get(key) or {}
            d, bs = c.get(mean_key), c.get("bootstrap") or {}
            diff.append(np.nan if d is None else d)
            lo.append(0.0 if d is None or bs.get("low") is None else d - bs["low"])
            hi.append(0.0 if d is None or bs.get("high") is None else bs["high"] - d)
        if all(np.isnan(diff)):
            continue
        fig.add_trace(go.Scatter(
            x=np.asarray(diff, np.float64), y=labels, mode="markers", name=name,
            marker={"size": 9, "color": method_color(i), "symbol": ("circle", "diamond")[i]},
            error_x={"type": "data", "symmetric": False, "array": hi, "arrayminus": lo}))
    fig.add_vline(x=0.0, line={"color": "#999", "dash": "dot", "width": 1})
    apply_layout(fig, 120 + 32 * max(1, len(members)), hovermode="closest")
    fig.update_xaxes(title_text="stitched test PnL, member minus baseline (PnL unit below)")
    fig.update_yaxes(autorange="reversed")
    return fig


def fold_figure(summary: dict) -> go.Figure:
    """Test PnL per report fold: bars = mean over seeds, whiskers = std, per member; the
    buy-and-hold PnL of each fold beside them."""
    folds = [f"{f['name']}<br>{f['test_start'][:10]}" for f in summary["folds"]]
    fig = go.Figure()
    for i, m in enumerate(summary["members"]):
        mean = [np.nan if f["test_pnl"]["mean"] is None else f["test_pnl"]["mean"]
                for f in m["folds"]]
        std = [0.0 if f["test_pnl"]["std"] is None else f["test_pnl"]["std"]
               for f in m["folds"]]
        fig.add_trace(go.Bar(x=folds, y=np.asarray(mean, np.float32), name=m["label"],
                             error_y={"type": "data", "array": std},
                             marker_color=rgba(method_color(i), 0.75)))
    for name, r in summary.get("references", {}).items():
        vals = [np.nan if v is None else v for v in r["per_fold"]]
        fig.add_trace(go.Bar(x=folds, y=np.asarray(vals, np.float32), name=name,
                             marker_color="rgba(120,120,120,0.5)"))
    apply_layout(fig, 400, barmode="group", hovermode="closest")
    fig.update_yaxes(title_text="test PnL of the fold, all pairs")
    return fig


def selection_figure(summary: dict) -> go.Figure:
    """The selection's score (mean validation PnL over its seeds) against the epoch, one
    line per member and strength; the chosen candidate of each member ringed."""
    fig = go.Figure()
    chosen = {m["member"]: (m["chosen"]["lam"], m["chosen"]["epochs"])
              for m in summary["members"]}
    order = {m["member"]: i for i, m in enumerate(summary["members"])}
    lines: dict[tuple, list] = {}
    for c in summary["candidates"]:
        lines.setdefault((c["member"], c["label"], c["lam"]), []).append(c)
    for (member, label, lam), cs in lines.items():
        cs = sorted(cs, key=lambda c: c["epoch"])
        color = method_color(order.get(member, 0))
        fig.add_trace(go.Scatter(
            x=[c["epoch"] for c in cs],
            y=np.asarray([np.nan if c["score"] is None else c["score"] for c in cs]),
            mode="lines+markers", name=f"{label} lam {lam:g}", legendgroup=label,
            line={"color": color}))
        pick = [c for c in cs if (c["lam"], c["epoch"]) == chosen.get(member)]
        if pick:
            fig.add_trace(go.Scatter(x=[pick[0]["epoch"]], y=[pick[0]["score"]],
                                     mode="markers", showlegend=False, legendgroup=label,
                                     marker={"size": 14, "symbol": "circle-open",
                                             "color": color}))
    apply_layout(fig, 420, hovermode="closest")
    fig.update_xaxes(title_text="epoch")
    fig.update_yaxes(title_text="validation PnL, mean over the selection seeds")
    return fig


def report_rows(summary: dict) -> list[dict]:
    rows = []
    for m in summary["members"]:
        row = {"member": m["label"], "lam": m["chosen"]["lam"],
               "epochs": m["chosen"]["epochs"], "val PnL": m["chosen"]["score"]}
        for f, r in zip(summary["folds"], m["folds"], strict=True):
            row[f"{f['name']} test PnL"] = _pm(r["test_pnl"])
        row["stitched"] = _pm(m["stitched"]["test_pnl"])
        cells = ComparisonCells.of(m["stitched"].get("vs_baseline") or {})
        row.update({"- baseline": cells.diff, "95% bootstrap": cells.interval,
                    "P(better)": cells.p_better,
                    "paired - baseline [95%] (seeds +/-/=)":
                        "" if m["label"] == "baseline"
                        else paired_cell(m["stitched"].get("vs_baseline_paired"))})
        row["grad ratio"] = _pm(m.get("grad_ratio"))
        rows.append(row)
    return rows


def diagnostic_rows(summary: dict) -> list[dict]:
    keys = ("test_turnover", "test_flip_rate", "test_exposure", "test_n_trades")
    diags = sorted({k for m in summary["members"] for k in m["diagnostics"]})
    rows = []
    for m in summary["members"]:
        row = {"member": m["label"]}
        for k in keys:
            vals = [f[k]["mean"] for f in m["folds"] if f[k]["mean"] is not None]
            row[k] = float(np.mean(vals)) if vals else None
        row.update({k: (m["diagnostics"].get(k) or {}).get("mean") for k in diags})
        rows.append(row)
    return rows


def bakeoff_sections(root: Path) -> tuple[list[Section], str, bool]:
    """The sections of a bake-off folder's page, its title and whether it is synthetic."""
    summary = read_bakeoff_summary(root)
    units = summary["units"]
    sel = summary["selection_window"]
    protocol = (f"Strengths and epochs chosen on the validation window "
                f"{sel['test_start'][:10]} .. {sel['test_end'][:10]} (seeds "
                f"{summary['select_seeds']}); reported on folds whose test bars lie after "
                f"it (seeds {summary['seeds']}). {summary['holdout']}. PnL: "
                f"{units['test_pnl']}.")
    sections = [
        Section("Each member minus the baseline", difference_figure(summary),
                "Stitched out-of-sample test PnL over the report folds: the difference of "
                "the means over seeds (circles) and the mean of the per-seed differences "
                "(diamonds: each report seed starts every member from the same network), "
                "whiskers the 95 % bootstrap intervals. " + protocol),
        Section("Test PnL per fold", fold_figure(summary),
                "Mean ± std over the report seeds; buy-and-hold on the same bars and costs."),
        Section("Report", html=sortable_table(report_rows(summary), table_id="bakeoff"),
                note=f"lam: {units['lam']}. grad ratio: {units['grad_ratio']}. paired: "
                     f"{units.get('paired_diff', 'n/a')}."),
        Section("Diagnostics", html=sortable_table(diagnostic_rows(summary),
                                                   table_id="bakeoff-diagnostics"),
                note="Mean over folds and seeds. " + "; ".join(
                    f"{k}: {v}" for k, v in units.items()
                    if k.startswith("test_") or k in ("z_abs", "entropy"))),
        Section("Selection: validation PnL by epoch", selection_figure(summary),
                "Every candidate's score, one line per member and strength; the ring is "
                "the member's choice (ties: fewer epochs, then the smaller strength)."),
        Section("Selection: every candidate", html=sortable_table(
            [{k: c.get(k) for k in ("label", "lam", "epoch", "score", "std", "n",
                                    "grad_ratio")} for c in summary["candidates"]],
            table_id="bakeoff-candidates"))]
    return sections, f"tradelab bake-off: {Path(root).name}", bool(summary.get("synthetic"))
