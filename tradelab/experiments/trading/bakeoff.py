"""The bake-off (``tradelab bakeoff``): every regularizer of a list of members against the
baseline PPO, with an honest split of the development data.

1. **Selection** on an inner validation window [val_start, val_end): every member at each
   of its strengths (``ppo.lam``) and every ``select_seeds`` seed is trained on the bars
   before val_start (the ``train`` length before it, or all bars from the data's start
   with ``anchored``) for ``epochs`` epochs, its deterministic policy evaluated on the
   window every ``eval_every`` epochs and at the end (its ``validation.csv``:
   :mod:`tradelab.experiments.trading.bakeoff_selection`). Per member the (strength,
   epochs) with the largest mean validation PnL over the seeds is chosen
   (:func:`tradelab.experiments.trading.bakeoff_tables.choose`); the baseline (lambda 0)
   chooses its epochs the same way. Every candidate's score is recorded.
2. **Report** on walk-forward folds (:class:`backtests.walkforward.FoldSpec`, laid out
   back from ``report_end`` by :func:`backtests.walkforward.make_folds`) whose test
   windows start at or after val_end, so their bars took part in no choice (checked: the
   folds that would start earlier are dropped and listed): each member at its chosen
   strength and epochs and the baseline at its chosen epochs, ``seeds`` seeds, every fold
   trained on its own training bars (rolling or anchored as the walk-forward does, each
   fold's panel and feature statistics built by
   :func:`tradelab.experiments.trading.walkforward.fold_panel`).
3. The tables (:mod:`tradelab.experiments.trading.bakeoff_tables`): the selection's
   candidates and choices, per member the test PnL per fold and stitched, its difference
   to the baseline with a bootstrap interval and P(better)
   (:func:`backtests.stats.compare` across seeds), the measured gradient ratio and the
   diagnostics the runs record.

No bar opening at or after ``holdout_from`` is loaded (the candles are read up to it; the
last bar loaded is recorded), and ``report_end`` may not pass it.

A bake-off folder::

    OUT/bakeoff.json                 the spec, the selection window, the report folds (and
                                     those dropped), the holdout and the provenance
    OUT/selection/features/          the selection panel: train before val_start, test =
                                     the inner validation window
    OUT/selection/runs/<member>_lambda<L>_seed<S>/   one run per candidate and seed
                                     (tradelab.experiments.trading.bakeoff_selection:
                                     its validation.csv, no backtest folders)
    OUT/report/folds/foldNN/features/    each report fold's panel
    OUT/report/runs/foldNN_<member>_lambda<L>_epochs<E>_seed<S>/   one run per fold,
                                     member and seed at the member's choice
    OUT/bakeoff_selection.parquet    one row per (member, lambda, evaluated epoch, seed)
    OUT/bakeoff_candidates.parquet   one row per (member, lambda, epoch): the score
    OUT/bakeoff_runs.parquet         one row per (member, fold, seed) of the report
    OUT/bakeoff_summary.json, OUT/bakeoff.md   the tables with their units

Runs go through :func:`tradelab.runner.run_grid` and train as populations
(:func:`tradelab.experiments.trading.grid.population_batching`: the selection's runs share
one panel and epoch count; the report's runs share a fold's panel and their chosen
epochs), so rerunning the same command resumes: finished runs are skipped, an interrupted
one continues from its last checkpoint; a folder holding another spec is refused.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path

import numpy as np

from backtests.json_safe import write_json
from tradelab.errors import ConfigError
from tradelab.experiments.trading.bakeoff_spec import (
    BAKEOFF_FILE,
    REPORT_DIR,
    RUNS_DIR,
    SELECTION_DIR,
    SELECTION_INDEX,
    BakeoffSpec,
    check_spec,
    features_dir,
    holdout_text,
    report_folds,
    report_jobs,
    selection_fold,
    selection_jobs,
    utc,
)

log = logging.getLogger(__name__)

# ------------------------------------------------------------------ the bars
def load_bars(data: dict, holdout_from: str, timeframe: str = "1h") -> dict:
    """``{pair: bars}`` at ``timeframe`` from the bake-off's data, none opening at or after
    ``holdout_from``: a candle store's candles are read up to it
    (:meth:`data_pipeline.store.CandleStore.read`'s ``end``), the synthetic market's
    minutes are cut there before they are resampled; a pair without a bar before it is
    left out."""
    import pandas as pd

    from data_pipeline.errors import DataError
    from data_pipeline.panels import coarsest_source, resample_pairs

    end = pd.Timestamp(holdout_from, tz="UTC") if pd.Timestamp(holdout_from).tzinfo is None \
        else pd.Timestamp(holdout_from).tz_convert("UTC")
    if data["kind"] == "synthetic":
        from data_pipeline.synthetic import iter_minutes, preset_config

        cfg = preset_config(data.get("preset", "tiny"), signal=data.get("signal"))
        candles = [(p, f[f["timestamp"] < end].reset_index(drop=True), "1m")
                   for p, f in iter_minutes(cfg, int(data.get("seed", 0)))]
    else:
        from data_pipeline.store import CandleStore

        store = CandleStore(data["store"])
        candles = []
        for pair in store.pairs():
            tf = coarsest_source(store.timeframes(pair), timeframe, [0])
            if tf is not None:
                candles.append((pair, store.read(pair, tf, end=end), tf))
    candles = [c for c in candles if len(c[1])]
    if not candles:
        raise DataError(f"no {timeframe} bar of the bake-off's data opens before "
                        f"--holdout-from {holdout_from}")
    bars = resample_pairs(iter(candles), timeframe, [0])[0]
    last = max(utc(b["timestamp"].iloc[-1]) for b in bars.values())
    if last >= utc(holdout_from):  # the reads above cut there; a guard, not a filter
        raise AssertionError(f"a bar at {last} was loaded despite --holdout-from")
    return bars


def data_span(bars: dict) -> tuple[np.datetime64, np.datetime64]:
    """The first bar's open and one bar after the last bar's open over all pairs (UTC)."""
    import pandas as pd

    first = min(utc(b["timestamp"].iloc[0]) for b in bars.values())
    last = max(utc(b["timestamp"].iloc[-1]) for b in bars.values())
    step = min(pd.Series(b["timestamp"]).diff().min() for b in bars.values() if len(b) > 1)
    return first, last + np.timedelta64(step.value, "ns")


# ------------------------------------------------------------------ the panels
def build_panels(spec: BakeoffSpec) -> dict:
    """The bake-off's windows and panels, in memory (a window that does not fit fails here,
    before a file is written): ``{"selection": Fold, "folds": [Fold], "dropped": [...],
    "panels": {fold index: (panel, stats, skipped)}, "last_bar": str}``."""
    from tradelab.experiments.trading.walkforward import fold_panel

    bars = load_bars(spec.data, spec.holdout_from, spec.timeframe)
    span = data_span(bars)
    sel = selection_fold(spec, span[0])
    folds, dropped = report_folds(spec, span)
    synthetic = spec.data["kind"] == "synthetic"
    panels = {}
    for fold in (sel, *folds):
        try:
            panels[fold.index] = fold_panel(bars, fold, spec.timeframe, spec.min_train_bars,
                                            synthetic, spec.feature_spec)
        except ValueError as exc:
            raise ConfigError(str(exc).replace(f"{fold.name}:", "the selection window:")
                              if fold.index == SELECTION_INDEX else str(exc)) from None
    last = max(utc(b["timestamp"].iloc[-1]) for b in bars.values())
    return {"selection": sel, "folds": folds, "dropped": dropped, "panels": panels,
            "last_bar": str(last)}


def write_panels(spec: BakeoffSpec, root: Path, built: dict) -> dict:
    """Write (or check) every panel under ``root``; returns per window (``selection``,
    ``foldNN``) its bounds, pairs, skipped pairs and bar counts. A stored panel that
    differs from the rebuilt one (other data) is an error."""
    from data_pipeline.features import stats_path
    from data_pipeline.panel import MarketPanel, panel_path

    info = {}
    for fold in (built["selection"], *built["folds"]):
        panel, stats, skipped = built["panels"][fold.index]
        path = panel_path(features_dir(root, fold), spec.timeframe, 0)
        if path.exists():
            if MarketPanel.load(path).fingerprint() != panel.fingerprint():
                raise ConfigError(f"{path} holds another panel than the data gives now: the "
                                  "data changed since the bake-off started; use another --out")
        else:
            path.parent.mkdir(parents=True, exist_ok=True)
            panel.save(path)
            stats.save(stats_path(path))
        name = "selection" if fold.index == SELECTION_INDEX else fold.name
        info[name] = {**fold.to_dict(), "name": name, "pairs": list(panel.pairs),
                      "skipped": skipped, "train_bars": int(panel.split("train").n_bars),
                      "test_bars": int(panel.split("test").n_bars)}
    return info


PhaseHook = Callable[[str, list, Path], None]


def run_bakeoff(spec: BakeoffSpec, root: str | Path, engine: str = "local",
                workers: int | None = None, address: str | None = None,
                on_phase: PhaseHook | None = None, on_done: Callable | None = None,
                built: dict | None = None, population: bool = True,
                device: str = "cpu") -> dict:
    """Run (or resume) the bake-off of ``spec`` under ``root`` (module docstring) and write
    its tables; returns the summary. ``on_phase(phase, jobs, runs_dir)`` is called before
    each phase ('selection', 'report') runs its jobs, ``on_done(job, result)`` after each
    job (progress). ``built``: :func:`build_panels`'s result when the caller built it."""
    from tradelab.experiments.trading import bakeoff_tables as tables
    from tradelab.experiments.trading.bakeoff_selection import selection_batching
    from tradelab.experiments.trading.grid import population_batching
    from tradelab.provenance import provenance
    from tradelab.runner import run_grid

    batching = population_batching(population, device)
    sel_batching = selection_batching(population, device)
    root = Path(root)
    check_spec(root, spec)
    if built is None:
        built = build_panels(spec)
    root.mkdir(parents=True, exist_ok=True)
    info = write_panels(spec, root, built)
    if not (root / BAKEOFF_FILE).exists():
        write_json(root / BAKEOFF_FILE, {
            "spec": spec.to_dict(), "windows": info, "dropped_folds": built["dropped"],
            "holdout": holdout_text(spec, built["last_bar"]), "last_bar": built["last_bar"],
            "provenance": provenance(backend=spec.config.get("ppo", {}).get("backend",
                                                                            "auto"))})
    sel_jobs = selection_jobs(spec, root, built["selection"])
    if on_phase:
        on_phase("selection", sel_jobs, root / SELECTION_DIR / RUNS_DIR)
    run_grid(sel_jobs, root / SELECTION_DIR / RUNS_DIR, engine=engine, workers=workers,
             address=address, on_done=on_done, batching=sel_batching)
    choices = tables.write_selection(root)
    rep_jobs = report_jobs(spec, root, built["folds"], choices)
    if on_phase:
        on_phase("report", rep_jobs, root / REPORT_DIR / RUNS_DIR)
    run_grid(rep_jobs, root / REPORT_DIR / RUNS_DIR, engine=engine, workers=workers,
             address=address, on_done=on_done, batching=batching)
    return tables.tabulate(root)


__all__ = ["BakeoffSpec", "build_panels", "data_span", "load_bars", "run_bakeoff",
           "write_panels"]
