"""Plotly figures of an experiment's research side (shift robustness, stability, training
curves, CartPole), built from plain arrays (no file reading here; see
:mod:`dashboards.run_page`); the backtest figures are in :mod:`dashboards.quant_figures`.

Long curves are decimated with :func:`dashboards.page.downsample` (min/max per bucket) and
drawn with WebGL ``scattergl``; float curves are stored as float32, time axes as epoch
milliseconds (float64: float32 cannot hold milliseconds since 1970). Bands of mean +- std
use SVG ``scatter`` fills on a few hundred points.
"""

from __future__ import annotations

import numpy as np
import plotly.graph_objects as go
from plotly.subplots import make_subplots

from dashboards.page import uniform_xy
from dashboards.style import apply_layout, f32, rgba

PALETTE = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b")
MAX_POINTS = 1500  # per long curve on the page; the result files keep every bar


def method_color(i: int) -> str:
    return PALETTE[i % len(PALETTE)]


def _strided(x: np.ndarray, arrays: list[np.ndarray], max_points: int
             ) -> tuple[dict, list[np.ndarray]]:
    """Every k-th point (k so that at most ``max_points`` remain) as x0/dx trace arguments
    when x is evenly spaced, else as x arrays."""
    n = len(x)
    k = max(1, int(np.ceil(n / max_points)))
    idx = np.arange(0, n, k)
    even = n > 1 and np.allclose(np.diff(x), x[1] - x[0])
    base = ({"x0": float(x[0]), "dx": float(x[1] - x[0]) * k} if even
            else {"x": np.asarray(x)[idx]})
    return base, [np.asarray(a)[idx] for a in arrays]


def band(x, mean, std, color: str, name: str, legendgroup: str, row=None, col=None,
         fig: go.Figure | None = None, showlegend: bool = True,
         max_points: int = 600) -> list[go.Scatter]:
    """Mean line plus a shaded mean +- std band (std None/NaN: line only); long curves are
    decimated (the line with its min/max envelope, the band by striding)."""
    x = np.asarray(x, np.float64)
    mean = np.asarray(mean, np.float64)
    traces = []
    std = None if std is None else np.asarray(std, np.float64)
    if std is not None and np.isfinite(std).any():
        s = np.nan_to_num(std)
        xb, (hi, lo) = _strided(x, [mean + s, mean - s], max_points // 2)
        traces.append(go.Scatter(**xb, y=f32(hi), mode="lines", line={"width": 0},
                                 hoverinfo="skip", showlegend=False, legendgroup=legendgroup))
        traces.append(go.Scatter(**xb, y=f32(lo), mode="lines", line={"width": 0},
                                 fill="tonexty", fillcolor=rgba(color, 0.18),
                                 hoverinfo="skip", showlegend=False, legendgroup=legendgroup))
    xy = uniform_xy(x, f32(mean), max_points)
    traces.append(go.Scatter(**xy, mode="lines+markers" if len(x) < 60 else "lines",
                             name=name, line={"color": color}, legendgroup=legendgroup,
                             showlegend=showlegend))
    if fig is not None:
        for t in traces:
            fig.add_trace(t, row=row, col=col)
    return traces


def summary_unit(summary: dict) -> str:
    """The PnL unit of a summary file (shift sweep, perturbation suite, walk-forward) for
    its axes: "sum of log returns" from its ``returns`` (or ``return_reading``), "sum of
    returns" where an old file does not say."""
    reading = summary.get("return_reading") or summary.get("returns")
    return f"sum of {reading} returns" if reading else "sum of returns"


def shift_figure(summary: dict, colors: dict[str, str]) -> go.Figure:
    """Fig. 1: mean +- std across seeds of the pair-summed PnL per shift, (a) test and
    (b) train, per method, with buy-and-hold as a reference."""
    shifts = np.asarray(summary["shifts"], np.float64)
    fig = make_subplots(rows=1, cols=2, subplot_titles=(
        "(a) test period", "(b) train period"), horizontal_spacing=0.08)
    for col, split in ((1, "test"), (2, "train")):
        for m in summary["methods"].values():
            mean = np.array([np.nan if v is None else v for v in m[split]["mean"]])
            std = np.array([np.nan if v is None else v for v in m[split]["std"]])
            band(shifts, mean, std, colors[m["method"]], m["method"], m["method"],
                 row=1, col=col, fig=fig, showlegend=col == 1)
        for name, ref in summary.get("baselines", {}).items():
            vals = np.array([np.nan if v is None else v for v in ref[split]])
            fig.add_trace(go.Scatter(x=shifts, y=f32(vals), mode="lines",
                                     name=name.replace("_", "-"), legendgroup=name,
                                     showlegend=col == 1,
                                     line={"color": "#888", "dash": "dash"}), row=1, col=col)
    apply_layout(fig, 420, hovermode="x")
    fig.update_xaxes(title_text="shift of the hourly bars (minutes)", dtick=5)
    fig.update_yaxes(title_text=f"PnL, all pairs ({summary_unit(summary)})", row=1, col=1)
    return fig


def stability_figure(summary: dict, colors: dict[str, str]) -> go.Figure:
    """Spread of PnL across shifts per method: per seed, the std and the range (max - min)
    of its PnL over the shifts; bars = mean over seeds, whiskers = std over seeds, dots =
    the seeds."""
    fig = make_subplots(rows=1, cols=2, subplot_titles=(
        "std of PnL across shifts", "range (max - min) of PnL across shifts"))
    for col, key in ((1, "per_seed_std"), (2, "per_seed_range")):
        for m in summary["methods"].values():
            xs, ys, err = [], [], []
            for split in ("test", "train"):
                v = np.array([np.nan if x is None else x for x in m[split]["stability"][key]])
                xs.append(split)
                ys.append(float(np.nanmean(v)) if np.isfinite(v).any() else np.nan)
                err.append(float(np.nanstd(v, ddof=1)) if np.isfinite(v).sum() > 1 else 0.0)
            c = colors[m["method"]]
            fig.add_trace(go.Bar(x=xs, y=ys, name=m["method"], marker_color=rgba(c, 0.7),
                                 error_y={"type": "data", "array": err}, legendgroup=m["method"],
                                 showlegend=col == 1), row=1, col=col)
    apply_layout(fig, 380, barmode="group", hovermode="closest")
    fig.update_yaxes(title_text=f"PnL spread ({summary_unit(summary)})", row=1, col=1)
    return fig


TRAINING_PANELS = (("rollout_reward", "rollout reward (PnL per env and rollout)"),
                   ("policy_loss", "policy loss (clipped surrogate)"),
                   ("value_loss", "value loss"),
                   ("contractive", "contractive term L_c (Eq. 4)"),
                   ("entropy", "policy entropy"),
                   ("test_pnl", "deterministic test PnL (when evaluated)"))


# Each training panel's y-axis unit; "{u}" is the run's PnL unit ("sum of log returns").
TRAINING_UNITS = {"rollout_reward": "PnL ({u})", "policy_loss": "loss (no unit)",
                  "value_loss": "loss (squared PnL units)", "contractive": "L_c (no unit)",
                  "entropy": "entropy (nats)", "test_pnl": "PnL ({u})"}


def training_figure(curves: dict, colors: dict[str, str],
                    unit: str = "sum of returns") -> go.Figure:
    """Per-epoch training curves, mean +- std across seeds per method.
    ``curves[method] = {metric: (epochs (E,), values (N_seeds, E))}``; ``unit``: the runs'
    PnL unit for the reward and test-PnL axes ("sum of log returns")."""
    present = [(k, t) for k, t in TRAINING_PANELS
               if any(k in c and np.isfinite(c[k][1]).any() for c in curves.values())]
    n = max(1, len(present))
    rows = (n + 1) // 2
    fig = make_subplots(rows=rows, cols=2, subplot_titles=[t for _, t in present],
                        vertical_spacing=0.12 if rows > 1 else 0.1)
    for i, (key, _) in enumerate(present):
        r, c = i // 2 + 1, i % 2 + 1
        fig.update_yaxes(title_text=TRAINING_UNITS[key].format(u=unit), row=r, col=c)
        for method, cur in curves.items():
            if key not in cur:
                continue
            epochs, vals = cur[key]
            ok = np.isfinite(vals).any(axis=0)
            if not ok.any():
                continue
            with np.errstate(invalid="ignore"):
                import warnings

                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", RuntimeWarning)
                    mean = np.nanmean(vals[:, ok], axis=0)
                    std = (np.nanstd(vals[:, ok], axis=0, ddof=1) if len(vals) > 1
                           else None)
            band(epochs[ok], mean, std, colors[method], method, method, row=r, col=c,
                 fig=fig, showlegend=i == 0)
    apply_layout(fig, 300 * rows, hovermode="x")
    fig.update_xaxes(title_text="epoch")
    return fig


def cartpole_figure(rows: list[dict]) -> go.Figure:
    """Fig. 2: mean +- std across seeds of the evaluation reward over env steps, (a)
    normal and (b) noisy training observations, per method. ``rows``: the CartPole grid's
    ``evals.csv`` rows (method, noise, seed, env_steps, mean; protocol and eval_env where
    present: several protocols prefix the method, and a noisy run's evaluation on the
    clean env is its own curve, "(clean eval)")."""
    import pandas as pd

    df = pd.DataFrame(rows)
    df["noise"] = df["noise"].astype(str).str.lower().isin(("true", "1"))
    if "protocol" in df and df["protocol"].nunique() > 1:  # e.g. paper and zoo
        df["method"] = df["protocol"].astype(str) + " " + df["method"].astype(str)
    if "env" in df and df["env"].nunique() > 1:  # e.g. CartPole-v1 and CartPoleNoVel
        df["method"] = df["env"].astype(str) + " " + df["method"].astype(str)
    if "eval_env" in df:
        clean_eval = df["noise"] & (df["eval_env"].astype(str) == "clean")
        df.loc[clean_eval, "method"] = df.loc[clean_eval, "method"] + " (clean eval)"
    noises = sorted(df["noise"].unique())
    fig = make_subplots(rows=1, cols=len(noises), subplot_titles=[
        "(b) noisy observations" if n else "(a) normal observations" for n in noises])
    methods = sorted(df["method"].unique())
    for col, noise in enumerate(noises, start=1):
        sub = df[df["noise"] == noise]
        for mi, method in enumerate(methods):
            g = sub[sub["method"] == method].pivot_table(index="env_steps", columns="seed",
                                                         values="mean")
            if g.empty:
                continue
            vals = g.to_numpy().T
            with np.errstate(invalid="ignore"):
                mean = np.nanmean(vals, axis=0)
                std = np.nanstd(vals, axis=0) if len(vals) > 1 else None
            band(g.index.to_numpy(np.float64), mean, std, method_color(mi), method, method,
                 row=1, col=col, fig=fig, showlegend=col == 1)
    apply_layout(fig, 420, hovermode="x")
    fig.update_xaxes(title_text="env steps")
    fig.update_yaxes(title_text="episode reward (eval)", row=1, col=1)
    return fig
