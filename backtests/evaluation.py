"""Backtest one strategy on the train and the test period of a panel, and write each
period's result folder (what every run of an experiment and the dashboard size benchmark
record).

See docs/result-files.md."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from backtests.costs import CostModel
from backtests.engine import backtest_panel
from backtests.metrics import compute_metrics
from backtests.results import write_result

SPLITS: tuple[str, ...] = ("train", "test")


def evaluate_positions(panel, positions_fn: Callable, out_dir: Path | None = None,
                       cost_model: CostModel = CostModel(), meta: dict | None = None) -> dict:
    """Backtest ``positions_fn(split_panel) -> (T_split, P)`` positions on the train and
    the test split of ``panel`` (a :class:`~data_pipeline.panel.MarketPanel`); write each
    to ``out_dir/<split>/`` (:func:`backtests.results.write_result`, with ``meta`` and the
    split) when given.

    Returns:
        ``{split: overall metrics}`` (:func:`backtests.metrics.compute_metrics`); a split
        with fewer than 2 bars is omitted.
    """
    out = {}
    for split in SPLITS:
        part = panel.split(split)
        if part.n_bars < 2:
            continue
        res = backtest_panel(panel, positions_fn(part), split, cost_model)
        metrics = compute_metrics(res)
        if out_dir is not None:
            write_result(res, Path(out_dir) / split, meta={**(meta or {}), "split": split},
                         metrics=metrics)
        out[split] = metrics["overall"]
    return out
