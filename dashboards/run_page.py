"""The dashboard of a result folder: one self-contained HTML page (plotly.js embedded once,
works offline), built from the result files only, so it can be rebuilt without retraining.

All reading goes through :mod:`dashboards.result_files` (formats: docs/result-files.md).
Every backtest page opens with :func:`dashboards.quant_sections.quant_sections`: PnL with
its drawdown and buy-and-hold / perfect-foresight reference lines, a sortable per-pair
metrics table, price with a position heat strip per seed, and a window of trades on
candlesticks. Then, by folder:

- an experiment (``tradelab experiment``): the shift-robustness curves (Fig. 1 a and b) and
  the stability figure and table when ``shift/shift.json`` exists, the perturbation
  suite's curves over strength when ``robustness/`` exists, training curves
  (reward, losses, contractive term, entropy) mean ± std across seeds, Table I and the
  policy diagnostics of the runs on the test split (|z|, entropy, input sensitivity, the
  z-zeroed decisions, flip rate, positions under noise and shift, argmax and sampled PnL);
- a train run (``tradelab train``): its training curves, after the backtest of its
  checkpoint and the policy diagnostics (``eval/``, which `tradelab dashboard` writes
  first);
- a backtest folder (``tradelab backtest --out DIR``): the sections above only;
- a CartPole grid (``tradelab cartpole``: ``evals.csv`` + ``summary.json``): the Fig. 2
  curves and Table II;
- a walk-forward folder (``tradelab walkforward``, agents or ``--strategy``): the stitched
  out-of-sample PnL, the test PnL per fold and the table (:mod:`dashboards.walkforward_page`);
- a bake-off folder (``tradelab bakeoff``): each member minus the baseline, the test PnL
  per fold, the selection's scores and the tables (:mod:`dashboards.bakeoff_page`);
- a perturbation suite's own folder (``tradelab robustness --strategy ... --out DIR``) or a
  shift sweep's (``tradelab shift --strategy ... --out DIR``): the suite's or the sweep's
  sections as on an experiment page;
- a comparison folder (``tradelab compare``): the table, every strategy's cumulative PnL
  and the differences with the reference with their intervals
  (:mod:`dashboards.compare_page`).
- a parameter grid folder (``tradelab backtest --param fast=5,10,20 ...``): the
  selection-bias numbers, the parameter heatmap and the results table
  (:mod:`dashboards.grid_page`), then the best combination's backtest sections.

Page size: long curves are min/max-decimated to :data:`dashboards.figures.MAX_POINTS`
points and drawn with WebGL, position strips are int8 buckets, the trades window is the
only full-resolution part; the result files keep every bar.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from dashboards.comparisons import NA, ComparisonCells
from dashboards.evaluations import MethodRuns
from dashboards.figures import (
    MAX_POINTS,
    cartpole_figure,
    method_color,
    shift_figure,
    stability_figure,
    summary_unit,
    training_figure,
)
from dashboards.html_table import sortable_table
from dashboards.page import Section, write_page
from dashboards.policy_diagnostics import (
    DIAGNOSTICS_INFO,
    policy_diagnostics_note,
    policy_diagnostics_rows,
)
from dashboards.quant_sections import quant_sections
from dashboards.result_files import (
    EXPERIMENT_FILE,
    LEGACY_RETURNS,
    FinishedRun,
    experiment_is_synthetic,
    finished_runs,
    is_backtest_folder,
    is_bakeoff,
    is_cartpole_grid,
    is_compare,
    is_experiment,
    is_param_grid,
    is_robustness_folder,
    is_shift_folder,
    is_train_run,
    is_walkforward,
    read_cartpole_evals,
    read_cartpole_summary,
    read_market,
    read_references,
    read_result,
    read_robustness,
    read_shift_folder,
    read_shift_summary,
    read_table_one,
    read_train_config,
    read_train_run_diagnostics,
    run_evaluation,
    train_run_evaluations,
    training_rows,
)
from dashboards.robustness_figures import robustness_sections

log = logging.getLogger(__name__)

PAGE_NAME = "dashboard.html"
SCREENSHOT_NAME = "dashboard.png"
SPLITS = ("train", "test")


def _method(lam: float) -> str:
    return "PPO-LSTM" if lam == 0 else f"PPO-LSTM contractive (lambda={lam:g})"


def _training(runs: list[FinishedRun]) -> dict:
    """{method: {metric: (epochs, (N, E))}} from each run's metrics.csv."""
    from dashboards.figures import TRAINING_PANELS

    keys = [k for k, _ in TRAINING_PANELS]
    per: dict[str, list[list[dict]]] = {}
    for r in runs:
        rows = training_rows(r.dir)
        if rows:
            per.setdefault(_method(r.lam), []).append(rows)
    out = {}
    for method, all_rows in per.items():
        n_ep = max(len(rows) for rows in all_rows)
        epochs = np.arange(1, n_ep + 1, dtype=np.float64)
        cur = {}
        for k in keys:
            vals = np.full((len(all_rows), n_ep), np.nan)
            for i, rows in enumerate(all_rows):
                for j, row in enumerate(rows):
                    try:
                        vals[i, j] = float(row.get(k, "nan") or "nan")
                    except ValueError:
                        pass
            cur[k] = (epochs, vals)
        out[method] = cur
    return out


def _missing(v) -> bool:
    return v is None or (isinstance(v, float) and not np.isfinite(v))


def _fmt(ms: dict | None, digits: int = 3) -> str:
    """'mean ± std' of a {"mean", "std"} dict; 'n/a' for a missing mean, the mean alone
    for a missing std (one seed)."""
    if not ms or _missing(ms.get("mean")):
        return "n/a"
    if _missing(ms.get("std")):
        return f"{ms['mean']:.{digits}f}"
    return f"{ms['mean']:.{digits}f} ± {ms['std']:.{digits}f}"


def _shares(t: dict) -> str:
    """Test bars long / short / flat in percent (means across seeds), '-' if unknown."""
    raw = [t.get(k) for k in ("long_exposure", "short_exposure", "exposure")]
    vals: list[Any] = [v.get("mean") if isinstance(v, dict) else v for v in raw]
    if any(_missing(v) for v in vals):
        return "-"
    return f"{100 * vals[0]:.0f} / {100 * vals[1]:.0f} / {100 * (1 - vals[2]):.0f}"


def table_one_rows(table: dict) -> list[dict]:
    """Table I's rows: each method with its collapse diagnostics (actor |z|, policy
    entropy, penalty / loss, share of test bars long / short / flat), then the
    references (no seeds)."""
    rows = []
    for m in table["methods"]:
        t, d = m["test"], m.get("diagnostics", {})
        rows.append({"method": m["method"], "seeds": str(len(m["seeds"])),
                     "train PnL": _fmt(m["train_pnl"]), "test PnL": _fmt(m["test_pnl"]),
                     "test Sharpe": _fmt(t["sharpe"], 2),
                     "test max drawdown (PnL)": _fmt(t["max_drawdown"]),
                     "test trades (round trips)": _fmt(t["n_trades"], 0),
                     "test flip rate": _fmt(t["flip_rate"], 4),
                     "test long/short/flat %": _shares(t),
                     "actor |z|": _fmt(d.get("z_abs")), "entropy": _fmt(d.get("entropy")),
                     "penalty/loss": _fmt(d.get("penalty_ratio"), 4),
                     "penalty/actor loss": _fmt(d.get("penalty_actor_ratio"), 3)})
    for r in table.get("references", []):
        t = r["test"]
        rows.append({"method": r["method"], "seeds": "-",
                     "train PnL": _fmt({"mean": r["train"].get("total_pnl")}),
                     "test PnL": _fmt({"mean": t.get("total_pnl")}),
                     "test Sharpe": _fmt({"mean": t.get("sharpe")}, 2),
                     "test max drawdown (PnL)": _fmt({"mean": t.get("max_drawdown")}),
                     "test trades (round trips)": _fmt({"mean": t.get("n_trades")}, 0),
                     "test flip rate": _fmt({"mean": t.get("flip_rate")}, 4),
                     "test long/short/flat %": _shares(t), "actor |z|": "-",
                     "entropy": "-", "penalty/loss": "-", "penalty/actor loss": "-"})
    return rows


def _comparison_note(table: dict) -> str:
    notes = []
    for c in table.get("comparisons", []):
        cells = ComparisonCells.of(c)
        better = "" if cells.p_better == NA else f"; P(better) {cells.p_better}"
        notes.append(f"Test PnL {c['method']} minus {c['baseline']}: {cells.diff} (Welch p = "
                     f"{cells.welch_p}; 95% bootstrap interval {cells.interval}{better}).")
    return " ".join(notes)


def shift_stability_rows(summary: dict) -> list[dict]:
    u = summary_unit(summary)
    rows = []
    for m in summary["methods"].values():
        for split in ("test", "train"):
            st = m[split]["stability"]
            rows.append({"method": m["method"], "split": split,
                         f"mean PnL over shifts ({u})": _fmt(
                             {"mean": st["mean_over_shifts"]}),
                         f"std across shifts ({u})": _fmt(
                             {"mean": st["std_across_shifts"]["mean"][0],
                              "std": st["std_across_shifts"]["std"][0]}),
                         f"range across shifts ({u})": _fmt(
                             {"mean": st["range_across_shifts"]["mean"][0],
                              "std": st["range_across_shifts"]["std"][0]})})
    return rows


def shift_sections(summary: dict, colors: dict[str, str]) -> list[Section]:
    """The shift sweep's sections (Fig. 1, the stability figure and table) of its summary
    (``shift.json``): an experiment's agents or the strategies of ``tradelab shift
    --strategy``."""
    for m in summary["methods"].values():
        colors.setdefault(m["method"], method_color(len(colors)))
    period = f", period {summary['period']}" if summary.get("period") else ""
    if summary.get("strategies"):
        who = ("PnL of the strategies (fitted once on the unshifted training bars) on "
               "hourly bars shifted by k minutes")
        spread = "one run per strategy (n = 1: no band)."
    else:
        who = "PnL of the trained agents (no retraining) on hourly bars shifted by k minutes"
        spread = "mean ± std across seeds."
    return [Section("Temporal-shift robustness (Fig. 1)", shift_figure(summary, colors),
                    f"{who}{period}, features normalised with the unshifted training "
                    f"statistics; {spread}"),
            Section("Stability across shifts", stability_figure(summary, colors),
                    "How much each seed's (each strategy's) PnL varies over the shifts "
                    "(lower is more robust)."),
            Section("Shift stability table",
                    html=sortable_table(shift_stability_rows(summary),
                                        table_id="shift-stability"))]


def suite_folder_sections(root: Path) -> tuple[list[Section], str, bool]:
    """A perturbation suite's own folder (``tradelab robustness ... --out DIR``)."""
    found = read_robustness(root)
    assert found is not None, "is_robustness_folder checked the files"
    sections = robustness_sections(root, {})
    return (sections, f"tradelab robustness: {root.name}", bool(found[0].get("synthetic")))


def shift_folder_sections(root: Path) -> tuple[list[Section], str, bool]:
    """A shift sweep's own folder (``tradelab shift ... --out DIR``)."""
    summary = read_shift_folder(root)
    return (shift_sections(summary, {}), f"tradelab shift: {root.name}",
            bool(summary.get("synthetic")))


def _experiment_methods(runs: list[FinishedRun]) -> list[MethodRuns]:
    by_method: dict[str, MethodRuns] = {}
    for r in runs:
        evals = {s: e for s in SPLITS if (e := run_evaluation(r, s)) is not None}
        if not evals:
            continue
        name = _method(r.lam)
        m = by_method.setdefault(name, MethodRuns(name, method_color(len(by_method)),
                                                  short=f"λ={r.lam:g}"))
        m.seeds.append(r.seed)
        m.evals.append(evals)
    return list(by_method.values())


def experiment_sections(root: Path, max_points: int = MAX_POINTS, window: tuple | None = None
                        ) -> tuple[list[Section], str, bool]:
    """The sections of an experiment folder's page, its title and whether it is synthetic.
    ``max_points``: points per long curve (decimation); ``window``: the trades chart's
    (start, end)."""
    synthetic = experiment_is_synthetic(root)
    runs = finished_runs(root)
    methods = _experiment_methods(runs)
    if not methods:
        raise FileNotFoundError(f"no finished run in {root / 'runs'}: the experiment has not "
                                "finished a single (lambda, seed) yet")
    colors = {m.name: m.color for m in methods}
    sections = quant_sections(methods, read_references(root), read_market(root), window,
                              max_points)
    summary = read_shift_summary(root)
    if summary is not None:
        sections += shift_sections(summary, colors)
    sections += robustness_sections(root, colors)  # robustness/, if the suite ran
    training = _training(runs)
    if training:
        sections.append(Section("Training curves", training_figure(
            training, colors, _reading_unit(_experiment_reading(root))),
                                ("Per epoch, mean ± std across seeds (the trainer "
                                "skips the contractive term where lambda = 0).")))
    table = read_table_one(root)
    if table is not None:
        # An HTML table, not a Plotly one: Plotly's has a fixed height and scrolls inside
        # it, so a printed or captured page would hide the last rows (the references).
        sections.append(Section("Table I: PnL across seeds",
                                note=_comparison_note(table) + " " + table.get("units", "")
                                + " PnL columns: mean ± std across seeds in those units; "
                                "trades: round trips.",
                                html=sortable_table(table_one_rows(table), table_id="table-one")))
        rows = policy_diagnostics_rows(table)
        if rows:
            sections.append(Section(
                "Policy diagnostics (test split)", note=policy_diagnostics_note(
                    table[DIAGNOSTICS_INFO]),
                html=sortable_table(rows, table_id="policy-diagnostics")))
    return sections, f"tradelab experiment: {root.name}", synthetic


def train_sections(root: Path, max_points: int = MAX_POINTS, window: tuple | None = None
                   ) -> tuple[list[Section], str, bool]:
    """A `tradelab train` run folder: its checkpoint's backtests (``eval/``) with the
    quant sections, its policy diagnostics (``eval/policy_diagnostics.json``), then its
    training curves."""
    cfg = read_train_config(root)
    lam, seed = float(cfg["ppo"]["lam"]), int(cfg["ppo"]["seed"])
    evals = train_run_evaluations(root)
    name = _method(lam)
    sections: list[Section] = []
    synthetic = False
    if evals:
        m = MethodRuns(name, method_color(0), [seed], [evals], short=f"λ={lam:g}")
        sections = quant_sections([m], read_references(root), None, window, max_points)
        synthetic = any(bool(e.meta.get("synthetic")) for e in evals.values())
    else:
        log.info("%s has no eval/ backtests: only the training curves are shown", root)
    diag = read_train_run_diagnostics(root)
    rows = policy_diagnostics_rows(diag) if diag else []
    if diag and rows:
        sections.append(Section("Policy diagnostics (test split)",
                                note=policy_diagnostics_note(diag[DIAGNOSTICS_INFO]),
                                html=sortable_table(rows, table_id="policy-diagnostics")))
    run = FinishedRun(lam, seed, root, {})
    training = _training([run])
    if training:
        reading = (cfg.get("env") or {}).get("returns", LEGACY_RETURNS)
        sections.append(Section("Training curves", training_figure(
            training, {name: method_color(0)}, _reading_unit(reading)),
            f"Per epoch of the run (seed {seed})."))
    if not sections:
        raise FileNotFoundError(f"{root} has neither backtests (eval/) nor training metrics")
    return sections, f"tradelab train: {root.name} (lambda={lam:g}, seed {seed})", synthetic


def _experiment_reading(root: Path) -> str | None:
    """The return reading an experiment trained on (its spec's ``[env] returns``; an
    experiment from before the key: simple returns), None if the spec does not say."""
    import json

    try:
        spec = json.loads((root / EXPERIMENT_FILE).read_text())["spec"]
    except (OSError, ValueError, KeyError):
        return None
    env = (spec.get("config") or {}).get("env") or {}
    return str(env.get("returns", LEGACY_RETURNS))


def _reading_unit(reading: str | None) -> str:
    return f"sum of {reading} returns" if reading else "sum of returns"


def backtest_sections(root: Path, max_points: int = MAX_POINTS, window: tuple | None = None
                      ) -> tuple[list[Section], str, bool]:
    """A backtest result folder (``tradelab backtest --out DIR``)."""
    res = read_result(root)
    meta = res.meta
    split = meta.get("split", "all")
    strategy = str(meta.get("strategy", root.name))
    m = MethodRuns(strategy, method_color(0), [int(meta.get("seed") or 0)], [{split: res}])
    sections = quant_sections([m], read_references(root), None, window, max_points)
    return (sections, f"tradelab backtest: {strategy} on {split} ({root.name})",
            bool(meta.get("synthetic")))


def param_grid_sections(root: Path, max_points: int = MAX_POINTS, window: tuple | None = None
                        ) -> tuple[list[Section], str, bool]:
    """A parameter grid folder: the grid's sections, then the best combination's."""
    from dashboards.grid_page import grid_sections
    from dashboards.result_files import read_param_grid

    doc, frame = read_param_grid(root)
    best, _, synthetic = backtest_sections(root, max_points, window)
    best = [Section(f"{s.title} (best combination: {doc['best']['name']})", s.figure,
                    s.note, s.html) for s in best]
    title = (f"tradelab parameter grid: {doc.get('strategy')} on {doc.get('split')}, "
             f"{doc.get('n_trials')} trials ({root.name})")
    return grid_sections(doc, frame) + best, title, synthetic or bool(doc.get("synthetic"))


def cartpole_sections(root: Path) -> tuple[list[Section], str]:
    rows = read_cartpole_evals(root)
    sections = [Section("CartPole: evaluation reward over training (Fig. 2)",
                        cartpole_figure(rows),
                        "Mean ± std across seeds of the deterministic policy's episode "
                        "reward at each evaluation.")]
    table = read_cartpole_summary(root)
    if table is not None:
        keep = ("env", "protocol", "method", "lam", "noise", "eval_env", "seeds", "mean",
                "std", "final_475", "reached", "time_to_475_s", "paper_mean", "paper_std")
        sections.append(Section("Table II", html=sortable_table(
            [{k: r.get(k) for k in keep} for r in table], table_id="table-two")))
    return sections, f"tradelab CartPole: {root.name}"


def build_dashboard(run_dir: str | Path, out: str | Path | None = None,
                    max_points: int = MAX_POINTS, window: tuple | None = None) -> Path:
    """Write the page of ``run_dir`` (an experiment, a train run, a backtest or a CartPole
    folder) to ``out`` (default ``run_dir/dashboard.html``; an existing folder gets
    ``dashboard.html`` inside it); returns its path. ``max_points``: points kept per long
    curve (min/max decimation; the result files keep every bar); ``window``: (start, end)
    datetime64 of the trades chart (default: the last week)."""
    root = Path(run_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"result folder {root} not found")
    out_path = Path(out) if out is not None else root / PAGE_NAME
    if out_path.is_dir():
        out_path = out_path / PAGE_NAME
    if is_bakeoff(root):
        from dashboards.bakeoff_page import bakeoff_sections

        sections, title, synthetic = bakeoff_sections(root)
    elif is_walkforward(root):
        from dashboards.walkforward_page import walkforward_sections

        sections, title, synthetic = walkforward_sections(root, max_points)
    elif is_compare(root):
        from dashboards.compare_page import compare_sections

        sections, title, synthetic = compare_sections(root, max_points)
    elif is_experiment(root):
        sections, title, synthetic = experiment_sections(root, max_points, window)
    elif is_cartpole_grid(root):
        (sections, title), synthetic = cartpole_sections(root), False
    elif is_train_run(root):
        sections, title, synthetic = train_sections(root, max_points, window)
    elif is_param_grid(root) and is_backtest_folder(root):
        sections, title, synthetic = param_grid_sections(root, max_points, window)
    elif is_backtest_folder(root):
        sections, title, synthetic = backtest_sections(root, max_points, window)
    elif is_robustness_folder(root):
        sections, title, synthetic = suite_folder_sections(root)
    elif is_shift_folder(root):
        sections, title, synthetic = shift_folder_sections(root)
    else:
        raise FileNotFoundError(
            f"{root} is neither an experiment folder (experiment.json), a walk-forward "
            "(walkforward.json), a bake-off (bakeoff.json), a comparison (compare.json), "
            "a train run (config.json + metrics.csv), a backtest result (metrics.json), a "
            "perturbation suite (robustness.json), a shift sweep (shift.json) nor a CartPole "
            "grid (evals.csv): point at the --out folder of `tradelab experiment`, `train`, "
            "`backtest`, `compare`, `robustness`, `shift`, `walkforward`, `bakeoff` or "
            "`cartpole`")
    banner = ("SYNTHETIC data: results on the built-in synthetic market, not an exchange."
              if synthetic else "")
    return write_page(sections, out_path, title, banner)
