"""The temporal-shift sweep of any strategies (``tradelab shift --strategy SPEC ...``, Fig. 1):
the PnL of each strategy on hourly bars shifted by k minutes, the bars rebuilt from 1m / 5m
candles as for the agents (:mod:`tradelab.experiments.trading.shift_sweep`).

How a strategy goes through it: fitted once on the unshifted training bars, then given
each shifted panel on its own, split by split
(:func:`tradelab.experiments.trading.strategy_eval.panel_positions`: a history strategy
decides on the test split with the training bars of the same shift before it); its
positions are then backtested in one batched pass over every (split, shift, pair)
(:func:`backtests.stacking.stacked_positions`, :func:`backtests.shift.batch_pnl`), and
the share of bars whose position differs from shift 0 is its decision stability. One run
per strategy (n = 1): the summary has its one value per shift, no spread across seeds.

The shifted panels come from a features folder holding every shift (``tradelab data
build --all-shifts``), the synthetic market, or a candle store (``candles``: each pair
from its coarsest stored timeframe that tiles every shift), normalised with the
unshifted training statistics: the data's, or, for a store alone, fitted on its
unshifted training bars.

Outputs in ``OUT/`` (formats: docs/result-files.md): shift.json, shift_pnl.parquet and
shift.md as for agents (method = the strategy's name, seed 0), and provenance.json.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from backtests.json_safe import json_safe, write_json
from backtests.shift import (
    SPLITS,
    batch_pnl,
    pnl_frame,
    position_change,
    stability_markdown,
    stack_shifts,
    summarize,
)
from backtests.stacking import stacked_positions
from data_pipeline.atomic import atomic_path, write_text_atomic
from tradelab.experiments.trading.shift_sweep import SHIFT_JSON, SHIFT_MD, SHIFT_PNL

if TYPE_CHECKING:
    from strategies.protocol import Strategy

log = logging.getLogger(__name__)


def sweep_panels(shifts: list[int], data: dict | None, candles: str | Path | None
                 ) -> tuple[dict, dict]:
    """``{k: panel}`` at 0 and every shift of ``shifts``, and where they came from: the
    data's shifted panels (:func:`tradelab.experiments.trading.data.shifted_panels`), or
    built from the store ``candles`` with the data's statistics (when ``data`` is given)
    or statistics fitted on the candles."""
    from tradelab.experiments.trading.data import (
        candle_shifted_panels,
        data_stats,
        shifted_panels,
    )
    from tradelab.experiments.trading.strategy_eval import describe, fitted_candle_panels

    ks = sorted({0, *shifts})
    if candles is None:
        if data is None:
            raise ValueError("a shift sweep needs data: a features folder, the synthetic "
                             "market or a candle store")
        return shifted_panels(data, ks), describe(data)
    stats = data_stats(data) if data is not None else None
    if stats is None:
        panels, where = fitted_candle_panels(candles, ks, (data or {}).get("timeframe", "1h"))
        return panels, describe(data, where)
    panels, built = candle_shifted_panels(candles, stats, ks,
                                          data.get("timeframe", "1h"))  # type: ignore[union-attr]  # stats come from data
    for pair, why in built.skipped.items():
        log.warning("shift sweep: %s left out: %s", pair, why)
    return panels, describe(data, {"candles": str(candles), "source_timeframes": built.pairs,
                                   "skipped_pairs": built.skipped,
                                   "stats": "the data's unshifted training statistics"})


def run_strategy_shift(strategies: list[Strategy], shifts: Iterable[int], out: str | Path,
                       data: dict | None = None, candles: str | Path | None = None,
                       period: str | None = None,
                       baselines: Iterable[str] = ("buy_and_hold",),
                       progress: Callable | None = None) -> dict:
    """The shift sweep of ``strategies`` (module docstring) over ``shifts`` (minutes) on
    ``data`` (a DataSpec dict) or the candle store ``candles``; writes ``out`` and returns
    the summary. ``period``: START..END keeps the bars opening inside it;
    ``progress(done, total, name)`` after each strategy."""
    import pandas as pd

    from strategies.baselines import baseline_positions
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

    ks = sorted({0, *(int(k) for k in shifts)})   # shift 0: the reference of the changes
    rng = parse_period(period)
    panels, origin = sweep_panels(ks, data, candles)
    coverage = (candle_coverage(panels[0], data, rng, "shift sweep")
                if candles is not None else None)
    members = {k: panels[k] for k in ks}
    batch = stack_shifts(members, SPLITS, rng)
    if int(batch.bars.sum()) == 0:
        raise ValueError(f"--period {period} holds no bar of the data "
                         f"({panels[0].timestamps[0]} .. {panels[0].timestamps[-1]})")
    names = method_names(strategies)
    costs = cost_models(strategies)
    pnl: dict[tuple[float, int], np.ndarray] = {}
    changes: dict[tuple[float, int], np.ndarray] = {}
    rows = []
    needed = splits_with_bars(batch.bars, SPLITS)
    for i, (strat, name) in enumerate(zip(strategies, names, strict=True)):
        fit_once(strat, panels[0])
        per_shift = {k: panel_positions(strat, members[k], needed) for k in ks}
        positions = stacked_positions(members, per_shift, SPLITS, {k: k for k in ks}, rng)
        pnl[float(i), 0] = batch_pnl(batch, positions, costs[i])
        changes[float(i), 0] = position_change(batch, positions)
        rows.append(pnl_frame(pnl[float(i), 0], batch, name, np.nan, 0))
        if progress:
            progress(i + 1, len(strategies), name)
    summary = summarize(pnl, ks, changes=changes,
                        names={float(i): n for i, n in enumerate(names)})
    ref = {}
    for base in baselines:
        b = batch_pnl(batch, baseline_positions(base, batch.panel), costs[0]).sum(axis=2)
        ref[base] = {s: b[si].tolist() for si, s in enumerate(SPLITS)}
    stats_end = panels[0].meta.get("stats_train_end")
    summary.update(period=period, baselines=ref, pairs=list(batch.pairs),
                   candle_coverage=coverage,
                   bars={s: batch.bars[si].tolist() for si, s in enumerate(SPLITS)},
                   nominal_range={s: [batch.start[si], batch.end[si]]
                                  for si, s in enumerate(SPLITS)},
                   synthetic=bool(batch.panel.synthetic), source=origin,
                   returns=costs[0].returns, stats_train_end=stats_end,
                   strategies=[strategy_record(s) for s in strategies],
                   units=f"Eq. 6 PnL on {costs[0].returns} returns summed over pairs "
                   "(additive); one run per strategy (n = 1)")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with atomic_path(out / SHIFT_PNL) as tmp:
        pd.concat(rows, ignore_index=True).to_parquet(tmp, index=False)
    write_text_atomic(out / SHIFT_MD, stability_markdown(summary))
    write_text_atomic(out / SHIFT_JSON, json.dumps(json_safe(summary), indent=2))
    write_json(out / "provenance.json", strategies_provenance(panels[0], strategies))
    return summary
