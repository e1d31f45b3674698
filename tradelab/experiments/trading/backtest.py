"""One backtest (``tradelab backtest``): the positions of a baseline or a checkpoint on one
split of a built panel, the Eq. 6 result with its metrics, written to a result folder with
the reference lines the dashboard draws. A checkpoint is checked against the panel
(:func:`tradelab.policies.checkpoint_positions`) and backtested with its own cost model
unless told otherwise; a result folder of another strategy is never replaced."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from backtests.costs import CostModel
    from backtests.engine import BacktestResult
    from data_pipeline.panel import MarketPanel


@dataclass
class BacktestRun:
    """What :func:`run_backtest` did: the label of the strategy (a baseline's name or the
    checkpoint path), the panel, the split's part, the cost model, the result and its
    metrics, and the result folder."""

    label: str
    panel: MarketPanel
    part: MarketPanel
    cost_model: CostModel
    result: BacktestResult
    metrics: dict
    out_dir: Path


def run_backtest(strategy: str, split: str = "test", shift: int = 0,
                 features: Path | None = None, out: Path | None = None, seed: int = 0,
                 commission: float | None = None, returns: str | None = None,
                 costs: str | None = None, allow_other_panel: bool = False) -> BacktestRun:
    """Backtest ``strategy`` (a baseline name or a checkpoint path) on ``split`` of the
    panel of ``shift`` in ``features`` (default ``$TRADELAB_DATA/features``) and write
    the result folder ``out`` (default ``runs/backtests/<strategy>_<split>_shift<k>``).

    The cost model is the checkpoint's own (a baseline: the paper's commission on
    :data:`tradelab.config.DEFAULT_RETURNS`), or the preset ``costs``, with ``commission``
    and ``returns`` over it."""
    from backtests.costs import CostModel
    from backtests.engine import backtest_panel
    from backtests.metrics import compute_metrics
    from backtests.results import write_result
    from data_pipeline.panel import load_panel, panel_path
    from tradelab.cleanup import removed_on_failure
    from tradelab.experiments.trading.data import require_available
    from tradelab.experiments.trading.references import write_references
    from tradelab.paths import default_features, default_runs

    if not -15 <= shift <= 15:
        raise ValueError(f"--shift must be in -15..15 minutes, got {shift}")
    feat_dir = features if features is not None else default_features()
    panel = load_panel(feat_dir, "1h", shift)
    require_available(panel, split, panel_path(feat_dir, "1h", shift))
    part = panel.split(split)
    positions, label = strategy_positions(
        strategy, part, seed, allow_other_panel=allow_other_panel,
        panel_stats=_panel_stats(features, shift))
    saved = saved_costs(label)
    if costs is not None:
        saved = CostModel.preset(str(costs), saved.returns)
    cost_model = dataclasses.replace(
        saved, commission=saved.commission if commission is None else commission,
        returns=saved.returns if returns is None else str(returns))
    res = backtest_panel(panel, positions, split, cost_model)
    metrics = compute_metrics(res)
    identity = _identity(label)
    out_dir = out if out is not None else (
        default_runs() / "backtests" / f"{_folder_name(label)}_{split}_shift{shift:+d}")
    _refuse_other_result(out_dir, identity)
    with removed_on_failure(out_dir):
        write_result(res, out_dir, meta={"strategy": label, "strategy_id": identity,
                                         "seed": seed}, metrics=metrics)
        write_references(panel, out_dir, (split,), cost_model)  # the dashboard's lines
    return BacktestRun(label, panel, part, cost_model, res, metrics, out_dir)


def strategy_positions(strategy: str, panel, seed: int, *, allow_other_panel: bool = False,
                       panel_stats: dict | None = None):
    """Positions (T, P) of a baseline name or a checkpoint path on ``panel`` (a checkpoint
    is checked against the panel: :func:`tradelab.policies.checkpoint_positions`)."""
    from strategies.baselines import BASELINES, baseline_positions

    key = strategy.strip().lower().replace("-", "_")
    if key in BASELINES:
        return baseline_positions(key, panel, seed), key
    path = Path(strategy)
    if not path.exists():
        raise ValueError(f"--strategy {strategy!r} is neither a baseline "
                         f"({', '.join(BASELINES)}) nor an existing checkpoint path")
    from tradelab.policies import checkpoint_positions

    return checkpoint_positions(path, panel, allow_other_panel=allow_other_panel,
                                panel_stats=panel_stats), str(path)


def _panel_stats(features: Path | None, shift: int) -> dict | None:
    """The feature statistics beside the backtested panel (None when it has none)."""
    from data_pipeline.panel import panel_path
    from tradelab.paths import default_features
    from tradelab.provenance import panel_stats_near

    return panel_stats_near(panel_path(features if features is not None
                                       else default_features(), "1h", shift))


def saved_costs(label: str):
    """The cost model a checkpoint trained with, or the shipped defaults for a baseline
    (the paper's commission, :data:`tradelab.config.DEFAULT_RETURNS`)."""
    from backtests.costs import CostModel
    from strategies.baselines import BASELINES
    from tradelab.config import DEFAULT_RETURNS

    if label in BASELINES:
        return CostModel(returns=DEFAULT_RETURNS)
    from tradelab.policies import load_agent

    return load_agent(label)[1].cost_model


def _identity(label: str) -> str:
    """What a result folder is the backtest of: a baseline's name or the checkpoint file's
    absolute path."""
    from strategies.baselines import BASELINES

    if label in BASELINES:
        return label
    from strategies.checkpoint import resolve_checkpoint

    return str(resolve_checkpoint(label).resolve())


def _folder_name(label: str) -> str:
    """The default result folder's stem: the baseline, or ``<run folder>_<checkpoint>``
    (two runs' ``final.pt`` must not share ``final_test_shift+0``)."""
    from strategies.baselines import BASELINES

    if label in BASELINES:
        return label
    path = Path(label).resolve()
    return path.name if path.is_dir() else f"{path.parent.name}_{path.stem}"


def _refuse_other_result(out_dir: Path, identity: str) -> None:
    """A folder that already holds the result of another strategy or checkpoint is not
    overwritten (the same strategy again is: that is a rerun)."""
    import json

    from tradelab.errors import ConfigError

    metrics = out_dir / "metrics.json"
    if not metrics.exists():
        return
    try:
        meta = json.loads(metrics.read_text()).get("meta", {})
    except (ValueError, OSError):
        meta = {}
    held = meta.get("strategy_id")
    if held is None and meta.get("strategy") is not None:  # folders from before strategy_id
        from strategies.baselines import BASELINES

        held = meta["strategy"]
        held = held if held in BASELINES else str(Path(held).resolve())
    if held is not None and held != identity:
        raise ConfigError(f"{out_dir} already holds the backtest of {held}; pass --out DIR "
                          "to keep this one elsewhere (result folders are never replaced by "
                          "another strategy's)")
