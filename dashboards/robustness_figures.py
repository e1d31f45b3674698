"""The perturbation suite's section of an experiment page: test PnL and decision stability
as curves over each perturbation's strength (mean ± std across seeds per method), the cost
presets as bars, and the contractive-minus-baseline comparisons as a table. Built from the
suite's result files only (``robustness/``, :func:`dashboards.result_files.read_robustness`).
"""

from __future__ import annotations

import numpy as np
import plotly.graph_objects as go
from plotly.subplots import make_subplots

from dashboards.comparisons import ComparisonCells
from dashboards.figures import band, method_color, summary_unit
from dashboards.html_table import sortable_table
from dashboards.page import Section
from dashboards.result_files import read_robustness
from dashboards.style import apply_layout, rgba

# Kinds drawn as curves over strength (x axis title); the unperturbed run is their
# strength 0 (factor 1 for the commission).
CURVES: dict[str, str] = {"noise": "noise sigma (z units)", "dropout": "missing-bar rate",
                          "delay": "execution delay (bars)",
                          "commission": "commission factor", "shift": "shift (minutes)"}


def _curve_frame(frame, kind: str):
    """The rows of one kind plus the unperturbed rows at its neutral strength."""
    import pandas as pd

    rows = frame[frame["kind"] == kind]
    if kind == "commission":
        return rows
    none = frame[frame["kind"] == "none"].copy()
    none["strength"] = 0.0
    return pd.concat([none, rows], ignore_index=True)


def robustness_figure(frame, colors: dict[str, str], split: str = "test",
                      unit: str = "sum of returns") -> go.Figure:
    """Row 1: the split's PnL per strength, row 2: the share of bars whose position changed
    against the reference run, one column per kind; mean line and ± 1 std band across seeds
    per method."""
    kinds = [k for k in CURVES if (frame["kind"] == k).any()]
    fig = make_subplots(rows=2, cols=max(1, len(kinds)), shared_xaxes=False,
                        subplot_titles=[k for k in kinds] + [""] * len(kinds),
                        vertical_spacing=0.14, horizontal_spacing=0.05)
    part = frame[frame["split"] == split]
    for col, kind in enumerate(kinds, start=1):
        sub = _curve_frame(part, kind)
        for method, g in sub.groupby("method", sort=False):
            stats = g.groupby("strength").agg(
                pnl_m=("pnl", "mean"), pnl_s=("pnl", "std"),
                ch_m=("position_change", "mean"), ch_s=("position_change", "std"))
            x = stats.index.to_numpy(np.float64)
            color = colors.setdefault(method, method_color(len(colors)))
            band(x, stats["pnl_m"].to_numpy(), stats["pnl_s"].to_numpy(), color, method,
                 method, row=1, col=col, fig=fig, showlegend=col == 1)
            band(x, 100 * stats["ch_m"].to_numpy(), 100 * stats["ch_s"].to_numpy(), color,
                 method, method, row=2, col=col, fig=fig, showlegend=False)
        fig.update_xaxes(title_text=CURVES[kind], row=2, col=col)
    apply_layout(fig, 560, hovermode="closest")
    fig.update_yaxes(title_text=f"{split} PnL, all pairs ({unit})", row=1, col=1)
    fig.update_yaxes(title_text="position changed (% of bars)", row=2, col=1)
    return fig


def presets_figure(frame, colors: dict[str, str], split: str = "test",
                   unit: str = "sum of returns") -> go.Figure:
    """The split's PnL under each cost preset (same positions), bars = mean across seeds,
    whiskers = std, per method."""
    part = frame[(frame["split"] == split) & (frame["kind"] == "preset")]
    fig = go.Figure()
    for method, g in part.groupby("method", sort=False):
        stats = g.groupby("name", sort=False)["pnl"].agg(["mean", "std"])
        color = colors.setdefault(method, method_color(len(colors)))
        fig.add_trace(go.Bar(x=list(stats.index), y=stats["mean"].to_numpy(np.float32),
                             error_y={"type": "data",
                                      "array": np.nan_to_num(stats["std"].to_numpy())},
                             name=method, marker_color=rgba(color, 0.75)))
    apply_layout(fig, 360, barmode="group", hovermode="closest")
    fig.update_yaxes(title_text=f"{split} PnL, all pairs ({unit})")
    return fig


def comparison_rows(summary: dict) -> list[dict]:
    """One row per perturbation: contractive minus baseline test PnL with its bootstrap
    interval, P(better), Welch p; and the same difference for the change vs none."""
    rows = []
    for c in summary.get("comparisons", []):
        pnl = ComparisonCells.of(c["pnl"])
        rows.append({"perturbation": c["label"], "method": c["method"],
                     "test PnL diff [95% CI]": pnl.diff_with_interval(),
                     "P(better)": pnl.p_better, "Welch p": pnl.welch_p,
                     "change vs none diff [95% CI]":
                         ComparisonCells.of(c["degradation"]).diff_with_interval()})
    return rows


def robustness_sections(root, colors: dict[str, str]) -> list[Section]:
    """The page sections of ``root/robustness/``, none if the suite has not run."""
    found = read_robustness(root)
    if found is None:
        return []
    summary, frame = found
    units = summary.get("units", "")
    out = [Section("Perturbation suite: PnL and decision stability over strength",
                   robustness_figure(frame, colors, unit=summary_unit(summary)),
                   "The trained agents without retraining, test split: Gaussian noise on "
                   "the z-scored features, randomly missing bars (held flat), execution "
                   "delay, commission stress and temporal shifts; top: PnL, bottom: share "
                   "of bars whose position differs from the unperturbed run (for shifts, "
                   "from shift 0). Mean ± std across seeds. " + units)]
    if (frame["kind"] == "preset").any():
        out.append(Section("Cost presets on the same positions", presets_figure(frame, colors,
                                                                    unit=summary_unit(summary)),
                           "Test PnL of the same decisions under the paper's commission, "
                           "Binance spot (10 bp taker + a spread from the bar's range) and "
                           "no costs."))
    rows = comparison_rows(summary)
    if rows:
        out.append(Section("Perturbation suite: contractive minus baseline",
                           html=sortable_table(rows, table_id="robustness-compare"),
                           note="Difference of mean test PnL with a seeded bootstrap interval, "
                           "rliable's probability of improvement P(contractive > baseline) "
                           "and Welch's p; the change vs none compares each seed's loss "
                           "from its unperturbed PnL."))
    return out
