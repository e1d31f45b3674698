"""The perturbation suite of any strategies (``tradelab robustness --strategy SPEC ...``):
the suite of :mod:`tradelab.experiments.trading.robustness` (noise, dropout, delay, cost
stress, cost presets, shifts where the data has them, at several strengths, train and
test split) for a rule, a model, an sb3 agent or a checkpoint, with the same result files
and tables.

How a strategy goes through it:

- a strategy that learns is fitted ONCE, on the unperturbed training bars; every variant
  is then evaluated without refitting;
- each observation variant is a panel of its own, given to ``positions`` split by split
  (:func:`tradelab.experiments.trading.strategy_eval.panel_positions`: a history strategy
  decides on the test split with the variant's training bars before it), so that a
  signal per pair, a wide (cross-sectional) signal and a model all see one market at a
  time;
- the perturbation reaches the strategy through what it is given
  (:func:`backtests.perturb.observed_variants`): noise moves the features (z units) AND
  the prices (multiplicative log-noise in units of each pair's per-bar return std), a
  dropped bar has no prices (NaN), features 0 and ``available`` False; a shift gives the
  shifted bars;
- the backtest pays the real returns of the paid variants as the agents' suite does: the
  noisy prices are never used to compute a return, and a position is carried through a
  dropped bar earning its real move (cost model ``gaps = "carry"``);
- a deterministic strategy runs once (n = 1): the tables show its one value, no spread
  across seeds; several strategies are compared with the first by a paired block
  bootstrap of the per-bar PnL difference on the same bars (:mod:`backtests.paired`).

Outputs in ``OUT/`` (formats: docs/result-files.md): robustness.json, robustness.parquet,
robustness_pnl.parquet, robustness.md as for agents (method = the strategy's name, seed 0),
and provenance.json with every strategy's record. ``tradelab dashboard OUT`` draws them.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from backtests.json_safe import write_json
from backtests.paired import paired_compare
from backtests.perturb import (
    SPLITS,
    SuiteSpec,
    observation_variants,
    observed_variants,
    stack_variants,
    suite_metrics,
    variant_name,
)
from backtests.stacking import stacked_positions
from backtests.stats import mean_std
from tradelab.experiments.trading.robustness import (
    METRICS,
    write_suite_files,
)

if TYPE_CHECKING:
    from strategies.protocol import Strategy

log = logging.getLogger(__name__)


def suite_panels(spec: SuiteSpec, data: dict | None, candles: str | Path | None
                 ) -> tuple:
    """(unshifted panel, {k: shifted panel} or None, source description) of a strategy
    suite: the panels of ``data`` (a DataSpec dict: a features folder or the synthetic
    market; shifts from its shifted panels), or every variant built from the candle store
    ``candles`` (normalised with ``data``'s statistics when given, else with statistics
    fitted on the candles' unshifted training bars)."""
    from tradelab.experiments.trading.data import (
        candle_shifted_panels,
        data_stats,
        experiment_panel,
        shifted_panels,
    )
    from tradelab.experiments.trading.strategy_eval import describe, fitted_candle_panels

    if candles is None:
        if data is None:
            raise ValueError("a strategy suite needs data: a features folder, the synthetic "
                             "market or a candle store")
        panel = experiment_panel(data)
        shifted = shifted_panels(data, spec.shifts) if spec.shifts else None
        return panel, shifted, describe(data)
    stats = data_stats(data) if data is not None else None
    if stats is None:
        panels, where = fitted_candle_panels(candles, spec.shifts,
                                             (data or {}).get("timeframe", "1h"))
        source = describe(data, where)
    else:
        panels, built = candle_shifted_panels(candles, stats, {0, *spec.shifts},
                                              data.get("timeframe", "1h"))  # type: ignore[union-attr]  # stats come from data
        for pair, why in built.skipped.items():
            log.warning("robustness suite: %s left out: %s", pair, why)
        source = describe(data, {"candles": str(candles), "source_timeframes": built.pairs,
                                 "skipped_pairs": built.skipped,
                                 "stats": "the data's unshifted training statistics"})
    panel = panels.pop(0)
    return panel, panels, source


def run_strategy_robustness(strategies: list[Strategy], spec: SuiteSpec, out: str | Path,
                            data: dict | None = None, candles: str | Path | None = None,
                            period: str | None = None,
                            progress: Callable | None = None) -> dict:
    """The perturbation suite of ``strategies`` (module docstring) on ``data`` (a DataSpec
    dict) or a candle store ``candles``; writes ``out`` and returns the summary.
    ``period``: START..END keeps the bars opening inside it (both splits);
    ``progress(done, total, name)`` after each strategy."""
    import pandas as pd

    from data_pipeline.timeframes import periods_per_year
    from tradelab.experiments.trading.strategy_eval import (
        candle_coverage,
        cost_models,
        fit_once,
        method_names,
        panel_positions,
        splits_with_bars,
        strategies_provenance,
    )
    from tradelab.items import parse_period
    from tradelab.strategy_loading import strategy_record

    if not strategies:
        raise ValueError("the suite needs at least one strategy")
    rng = parse_period(period)
    panel, shifted, source = suite_panels(spec, data, candles)
    coverage = candle_coverage(panel, data, rng) if candles is not None else None
    variants, shift_of = observation_variants(panel, spec, shifted)
    batch = stack_variants(variants, shift_of, SPLITS, rng)
    if int(batch.bars.sum()) == 0:
        raise ValueError(f"--period {period} holds no bar of the data")
    seen = observed_variants(variants, spec)
    names = method_names(strategies)
    costs = cost_models(strategies)
    ppy = periods_per_year(panel.timeframe)
    log.info("robustness suite: %d strategies x %d perturbations (%d observation variants "
             "x %d pairs x 2 splits)", len(strategies), len(spec.perturbations()),
             len(variants), len(batch.pairs))
    needed = splits_with_bars(batch.bars, SPLITS)
    rows, pair_rows, books = [], [], {}
    for i, (strat, name) in enumerate(zip(strategies, names, strict=True)):
        fit_once(strat, panel)
        per_variant = {v: panel_positions(strat, seen[v], needed) for v in variants}
        positions = stacked_positions(variants, per_variant, SPLITS, shift_of, rng)
        for rec in suite_metrics(batch, positions, spec, costs[i], ppy, books=True):
            per_pair = rec.pop("pnl_per_pair")
            books[name, rec["label"], rec["split"]] = rec.pop("book")
            rows.append({"method": name, "lam": np.nan, "seed": 0, **rec})
            pair_rows += [{"method": name, "lam": np.nan, "seed": 0, "label": rec["label"],
                           "split": rec["split"], "pair": p, "pnl": v}
                          for p, v in zip(batch.pairs, per_pair, strict=True)]
        if progress:
            progress(i + 1, len(strategies), name)
    frame = pd.DataFrame(rows)
    base = frame[frame["kind"] == "none"].set_index(["method", "split"])["pnl"]
    frame["degradation"] = frame["pnl"].to_numpy() - base.reindex(
        pd.MultiIndex.from_frame(frame[["method", "split"]])).to_numpy()
    summary = summarize_strategies(frame, spec, names, books)
    reading = costs[0].returns
    records = [strategy_record(s) for s in strategies]
    summary.update(period=period, pairs=list(batch.pairs), source=source,
                   bars={s: int(batch.bars[i, 0]) for i, s in enumerate(SPLITS)},
                   nominal_range={s: [batch.start[i], batch.end[i]]
                                  for i, s in enumerate(SPLITS)},
                   synthetic=bool(panel.synthetic), returns=reading, strategies=records,
                   candle_coverage=coverage,
                   units=f"Eq. 6 PnL on {reading} returns summed over pairs "
                         "(additive, one unit of notional per pair)")
    out = Path(out)
    write_suite_files(out, frame, pair_rows, summary)
    write_json(out / "provenance.json", strategies_provenance(panel, strategies))
    return summary


def summarize_strategies(frame, spec: SuiteSpec, names: list[str], books: dict) -> dict:
    """Per strategy (in ``names``' order), perturbation and split: each metric of
    :data:`~tradelab.experiments.trading.robustness.METRICS` of its one run
    (:func:`backtests.stats.mean_std` of one value: n = 1, no std); per strategy after the
    first and perturbation, the paired comparison with the first
    (:func:`backtests.paired.paired_compare`) of the test split's per-bar PnL (``books``:
    ``{(name, label, split): (rows,) per-bar PnL}``) and of its change from the
    unperturbed run (the perturbed minus the unperturbed per-bar PnL, bar by bar)."""
    perts = spec.perturbations()
    methods = []
    for name in names:
        entry: dict[str, Any] = {"method": name, "lam": None, "seeds": [0], "n": 1,
                                 "perturbations": []}
        for p in perts:
            row = {"kind": p.kind, "strength": p.strength, "name": p.name, "label": p.label}
            for split in SPLITS:
                sel = frame[(frame["method"] == name) & (frame["label"] == p.label)
                            & (frame["split"] == split)]
                row[split] = {m: mean_std(sel[m].astype(float).tolist()) for m in METRICS}
            entry["perturbations"].append(row)
        methods.append(entry)
    comparisons = []
    first = names[0]
    for name in names[1:]:
        for p in perts:
            a, b = books[first, p.label, "test"], books[name, p.label, "test"]
            a0, b0 = books[first, "none", "test"], books[name, "none", "test"]
            comparisons.append({
                "baseline": first, "method": name, "label": p.label, "kind": p.kind,
                "strength": p.strength, "split": "test", "variant": variant_name(p),
                "pnl": paired_compare(a, b), "degradation": paired_compare(a - a0, b - b0)})
    return {"spec": spec.to_dict(), "perturbations": [p.label for p in perts],
            "methods": methods, "comparisons": comparisons}
