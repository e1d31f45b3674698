"""The page of a walk-forward folder (``tradelab walkforward``, trained agents or
``--strategy``): the stitched out-of-sample PnL over time (mean ± std across seeds per
method, or each strategy's one run; fold boundaries marked), the test PnL per fold as bars
(with buy-and-hold), the table with the comparisons (contractive minus baseline, or
each strategy minus the first) and the agents' policy diagnostics per fold. Built from
the folder's result files only (:func:`dashboards.result_files.read_walkforward`)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import plotly.graph_objects as go

from dashboards.comparisons import ComparisonCells
from dashboards.figures import MAX_POINTS, band, method_color, summary_unit
from dashboards.html_table import sortable_table
from dashboards.page import Section
from dashboards.policy_diagnostics import (
    DIAGNOSTICS_INFO,
    policy_diagnostics_note,
    walkforward_diagnostics_rows,
)
from dashboards.result_files import read_walkforward
from dashboards.style import apply_layout, rgba


def _method(lam: float) -> str:
    return "PPO-LSTM" if lam == 0 else f"PPO-LSTM contractive (lambda={lam:g})"


def stitched_figure(summary: dict, oos, colors: dict[str, str],
                    max_points: int = MAX_POINTS) -> go.Figure:
    """Cumulative out-of-sample PnL stitched across the folds, per method: the mean over
    seeds with a ± 1 std band; dotted lines at the folds' test starts."""
    fig = go.Figure()
    # strategies: one run each, named by the "method" column; agents: by lambda
    by_method = "lam" not in oos.columns
    groups = (((str(m), g) for m, g in oos.groupby("method", sort=False)) if by_method
              else ((_method(float(lam)), g) for lam, g in oos.groupby("lam", sort=True)))
    for name, g in groups:
        wide = g.pivot_table(index="timestamp", columns="seed", values="pnl", aggfunc="sum")
        cum = wide.fillna(0.0).cumsum()
        x = cum.index.asi8 / 1e6                      # epoch ms: plotly's date axis
        mean = cum.mean(axis=1).to_numpy()
        std = cum.std(axis=1, ddof=1).to_numpy() if cum.shape[1] > 1 else None
        color = colors.setdefault(name, method_color(len(colors)))
        band(x, mean, std, color, name, name, fig=fig, max_points=max_points)
    for f in summary["folds"]:
        ms = np.datetime64(f["test_start"], "ms").astype(np.int64)
        fig.add_vline(x=float(ms), line={"color": "#999", "dash": "dot", "width": 1})
    apply_layout(fig, 420)
    fig.update_xaxes(type="date")
    fig.update_yaxes(title_text="cumulative out-of-sample PnL, all pairs "
                     f"({summary_unit(summary)})")
    return fig


def fold_bars_figure(summary: dict, colors: dict[str, str]) -> go.Figure:
    """Test PnL per fold: bars = mean across seeds, whiskers = std, per method; the
    buy-and-hold PnL of each fold's test window beside them."""
    folds = [f"{f['name']}<br>{f['test_start'][:10]}" for f in summary["folds"]]
    fig = go.Figure()
    for m in summary["methods"]:
        mean = [np.nan if r["test_pnl"]["mean"] is None else r["test_pnl"]["mean"]
                for r in m["folds"]]
        std = [0.0 if r["test_pnl"]["std"] is None else r["test_pnl"]["std"]
               for r in m["folds"]]
        color = colors.setdefault(m["method"], method_color(len(colors)))
        fig.add_trace(go.Bar(x=folds, y=np.asarray(mean, np.float32), name=m["method"],
                             error_y={"type": "data", "array": std},
                             marker_color=rgba(color, 0.75)))
    for name, r in summary.get("references", {}).items():
        vals = [np.nan if v is None else v for v in r["per_fold"]]
        fig.add_trace(go.Bar(x=folds, y=np.asarray(vals, np.float32), name=name,
                             marker_color="rgba(120,120,120,0.5)"))
    apply_layout(fig, 380, barmode="group", hovermode="closest")
    fig.update_yaxes(title_text=f"test PnL of the fold, all pairs ({summary_unit(summary)})")
    return fig


def _pm(ms: dict, digits: int = 3) -> str:
    if ms.get("mean") is None:
        return "n/a"
    if ms.get("std") is None:
        return f"{ms['mean']:.{digits}f}"
    return f"{ms['mean']:.{digits}f} ± {ms['std']:.{digits}f}"


def table_rows(summary: dict) -> list[dict]:
    """One row per fold (and the stitched one) and method."""
    rows = []
    for i, f in enumerate(summary["folds"]):
        for m in summary["methods"]:
            r = m["folds"][i]
            rows.append({"fold": f["name"], "train": f"{f['train_start'][:10]} .. "
                         f"{f['test_start'][:10]}",
                         "test": f"{f['test_start'][:10]} .. {f['test_end'][:10]}",
                         "method": m["method"], "test PnL": _pm(r["test_pnl"]),
                         "test Sharpe": _pm(r["test_sharpe"], 2),
                         "train PnL": _pm(r["train_pnl"])})
    for m in summary["methods"]:
        st = m["stitched"]
        rows.append({"fold": "stitched", "train": "", "test": "", "method": m["method"],
                     "test PnL": _pm(st["test_pnl"]), "test Sharpe": _pm(st["test_sharpe"], 2),
                     "train PnL": ""})
    return rows


def comparison_rows(summary: dict) -> list[dict]:
    rows = []
    for c in summary.get("comparisons", []):
        for label, x in [*((f"fold{pf['fold']:02d}", pf) for pf in c["per_fold"]),
                         ("stitched", c["stitched"])]:
            cells = ComparisonCells.of(x)
            rows.append({"fold": label, "method": c["method"], "test PnL diff": cells.diff,
                         "95% bootstrap": cells.interval, "P(better)": cells.p_better,
                         "Welch p": cells.welch_p})
    return rows


def walkforward_sections(root: Path, max_points: int = MAX_POINTS
                         ) -> tuple[list[Section], str, bool]:
    """The sections of a walk-forward folder's page, its title and whether it is
    synthetic."""
    summary, oos = read_walkforward(root)
    colors: dict[str, str] = {}
    units = summary.get("units", "")
    spec = summary.get("fold_spec", {})
    how = (f"{'anchored' if spec.get('anchored') else 'rolling'} folds, train "
           f"{spec.get('train')}, test {spec.get('test')}, step {spec.get('step')}")
    strategies = bool(summary.get("strategies"))
    who, spread = (("the strategies fitted on that fold's train window only",
                    "one run per strategy (n = 1)") if strategies else
                   ("the agents retrained on that fold's train window only",
                    "mean ± std across seeds"))
    sections = [
        Section("Stitched out-of-sample PnL", stitched_figure(summary, oos, colors, max_points),
                f"Each fold's test window, traded by {who} ({how}), one after the other; "
                f"{spread}. {units}"),
        Section("Test PnL per fold", fold_bars_figure(summary, colors),
                f"{spread[0].upper()}{spread[1:]}; buy-and-hold on the same bars and costs."),
        Section("Walk-forward table", html=sortable_table(table_rows(summary),
                                                          table_id="walkforward"))]
    diag = walkforward_diagnostics_rows(summary)
    if diag:
        sections.append(Section(
            "Policy diagnostics per fold", html=sortable_table(
                diag, table_id="walkforward-diagnostics"),
            note=policy_diagnostics_note(summary[DIAGNOSTICS_INFO]).replace(
                "mean ± std across seeds", "per fold mean ± std across seeds, all folds: "
                "over every fold and seed")))
    rows = comparison_rows(summary)
    if rows and strategies:
        sections.append(Section(f"Each strategy minus {summary['comparisons'][0]['baseline']}",
                                html=sortable_table(rows, table_id="walkforward-compare"),
                                note="Difference of the total test PnL with the interval and "
                                "P(better) of a paired block bootstrap of the per-bar PnL "
                                "difference (one run per strategy: the bars are the "
                                "replicates; no Welch test)."))
    elif rows:
        sections.append(Section("Contractive minus baseline",
                                html=sortable_table(rows, table_id="walkforward-compare"),
                                note="Difference of mean test PnL with a seeded bootstrap "
                                "interval, rliable's probability of improvement "
                                "P(contractive > baseline) and Welch's p."))
    return sections, f"tradelab walk-forward: {Path(root).name}", bool(summary.get("synthetic"))
