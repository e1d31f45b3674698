"""Reference backtests next to a result: buy-and-hold (long every available bar) and
perfect foresight (the sign of the next return: a look-ahead upper bound, not a strategy)
on the same panel, splits and costs, written as ordinary result folders so a dashboard
draws them as reference lines from files alone.

Layout: ``ROOT/reference/<name>/<split>/`` (metrics.json, curves.parquet, ...;
:func:`backtests.results.write_result`), ``<name>`` in :data:`REFERENCES`.

See docs/experiments.md.
"""

from __future__ import annotations

from pathlib import Path

from backtests.costs import CostModel

REFERENCE_DIR = "reference"
REFERENCES: tuple[str, ...] = ("buy_and_hold", "perfect_foresight")


def reference_dir(root: str | Path, name: str, split: str) -> Path:
    return Path(root) / REFERENCE_DIR / name / split


def write_references(panel, root: str | Path, splits: tuple[str, ...] = ("train", "test"),
                     cost_model: CostModel = CostModel()) -> list[Path]:
    """Backtest every reference of :data:`REFERENCES` on each split of ``panel`` (a
    :class:`~data_pipeline.panel.MarketPanel`; splits with fewer than 2 bars are skipped)
    and write the result folders under ``root``; returns them. A folder already written
    for the same panel (its fingerprint) and costs is kept."""
    import json

    from backtests.engine import backtest_panel
    from backtests.results import METRICS_FILE, write_result
    from strategies.baselines import baseline_positions

    fingerprint = panel.fingerprint()
    out = []
    for split in splits:
        part = panel.split(split)
        if part.n_bars < 2:
            continue
        for name in REFERENCES:
            folder = reference_dir(root, name, split)
            done = folder / METRICS_FILE
            if done.exists():
                meta = json.loads(done.read_text())["meta"]
                if (meta.get("panel_fingerprint") == fingerprint
                        and meta.get("cost_model") == cost_model.to_dict()):
                    out.append(folder)
                    continue
            res = backtest_panel(panel, baseline_positions(name, part), split, cost_model)
            out.append(write_result(res, folder, meta={"strategy": name, "reference": True}))
    return out
