"""`tradelab backtest`: positions of a baseline or a checkpoint -> metrics table + result folder."""

from __future__ import annotations

from pathlib import Path

import typer

from tradelab.commands.checks import finite_non_negative, int_range
from tradelab.commands.checks import seed as seed_option
from tradelab.commands.choices import Costs, Returns, Split

# Columns of the printed table (every metric goes to metrics.json, with its unit):
# (metric, header, format); "{r}" in a header is the return reading ("log" or "simple").
_TABLE = (("total_pnl", "PnL (sum {r} ret.)", "{:+.4f}"),
          ("sharpe", "Sharpe (ann.)", "{:.2f}"), ("sortino", "Sortino (ann.)", "{:.2f}"),
          ("max_drawdown", "MaxDD (sum {r} ret.)", "{:.4f}"),
          ("compounded_max_drawdown", "MaxDD (% equity)", "{:.2%}"),
          ("calmar", "Calmar", "{:.2f}"), ("n_trades", "Trades (round trips)", "{:,.0f}"),
          ("n_position_changes", "Position changes", "{:,.0f}"),
          ("flip_rate", "Changes per bar", "{:.3f}"),
          ("exposure", "Expo (share of bars)", "{:.2f}"), ("hit_rate", "Hit (share)", "{:.3f}"),
          ("avg_holding_bars", "Hold (bars)", "{:.1f}"),
          ("cost_drag", "Cost (sum {r} ret.)", "{:.4f}"),
          ("compounded_return", "Compounded (%)", "{:+.2%}"))

def table_headers(returns: str) -> list[str]:
    """The printed table's column headers for the return reading ``returns``."""
    return [head.format(r=returns) for _, head, _ in _TABLE]

def _console():
    from rich.console import Console

    out = Console()
    return out if out.is_terminal else Console(width=200)


def _fmt(value, spec: str) -> str:
    return "-" if value is None else spec.format(value)


def load_panel(features: Path, shift: int, timeframe: str = "1h"):
    """The MarketPanel `tradelab data build` wrote for ``shift`` (clear error if missing)."""
    from data_pipeline.panel import load_built_panel

    panel = load_built_panel(features, timeframe, shift)
    if panel.shift_minutes != shift or panel.timeframe != timeframe:
        import logging

        logging.getLogger(__name__).warning(
            "the panel for %s shift %+d holds %s bars with shift %+d", timeframe, shift,
            panel.timeframe, panel.shift_minutes)
    return panel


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


def backtest_command(
    strategy: str = typer.Option(..., "--strategy", "-s",
                                 help="Baseline (flat, buy_and_hold, random, "
                                 "perfect_foresight, momentum) or the path of a PPO "
                                 "checkpoint."),
    split: Split = typer.Option(Split.TEST, "--split", help="Period: train, test or all."),
    shift: int = typer.Option(0, "--shift", callback=int_range(-15, 15),
                              help="Bar offset k in minutes (-15..15) of the "
                              "panel to use."),
    features: Path | None = typer.Option(None, "--features", help="Folder of built panels "
                                         "(default: $TRADELAB_DATA/features)."),
    out: Path | None = typer.Option(None, "--out", help="Result folder (default: "
                                    "runs/backtests/<strategy>_<split>_shift<k>, a checkpoint "
                                    "named after its run folder: <run>_<file>). A folder "
                                    "holding another strategy's result is never replaced."),
    seed: int = typer.Option(0, "--seed", callback=seed_option,
                             help="Seed of the random baseline."),
    commission: float | None = typer.Option(None, "--commission",
                                            callback=finite_non_negative,
                                            help="c of Eq. 6 per "
                                            "unit of position change (default: the "
                                            "paper's 2e-5)."),
    returns: Returns | None = typer.Option(None, "--returns",
                                           help="Eq. 6's return: log (log(C_t+1/C_t)) or "
                                           "simple (C_t+1/C_t - 1). Default: a checkpoint's "
                                           "own (its config's env.returns), else log."),
    costs: Costs | None = typer.Option(None, "--costs", help="Cost preset: paper (c = "
                                       "2e-5), binance-spot (10 bp taker + 2 % of the bar's "
                                       "range as spread) or zero; --commission then "
                                       "overrides its commission. Default: a checkpoint's "
                                       "own costs, else paper."),
    allow_other_panel: bool = typer.Option(False, "--allow-other-panel",
                                           help="Backtest a checkpoint on another kind of "
                                           "panel than it trained on (synthetic vs exchange "
                                           "data, other pairs, another timeframe); refused "
                                           "without it."),
) -> None:
    """Backtest a strategy on one split of a panel: metrics table and result folder."""
    import dataclasses

    from rich.table import Table

    from backtests.costs import CostModel
    from backtests.engine import backtest_panel
    from backtests.metrics import compute_metrics, metrics_table
    from backtests.results import write_result
    from tradelab.paths import default_features, default_runs

    split = str(split)  # type: ignore[assignment]  # the enum's value from here on
    if not -15 <= shift <= 15:
        raise ValueError(f"--shift must be in -15..15 minutes, got {shift}")
    from data_pipeline.panel import panel_path

    feat_dir = features if features is not None else default_features()
    panel = load_panel(feat_dir, shift)
    from tradelab.experiments.trading.data import require_available

    require_available(panel, split, panel_path(feat_dir, "1h", shift))
    part = panel.split(split)
    positions, label = strategy_positions(
        strategy, part, seed, allow_other_panel=allow_other_panel,
        panel_stats=_panel_stats(features, shift))
    saved = _saved_costs(label)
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
    from tradelab.commands.cleanup import removed_on_failure
    from tradelab.experiments.trading.references import write_references

    with removed_on_failure(out_dir):
        write_result(res, out_dir, meta={"strategy": label, "strategy_id": identity,
                                         "seed": seed}, metrics=metrics)
        write_references(panel, out_dir, (split,), cost_model)  # the dashboard's lines

    table = Table(title=f"{label} on {split} ({part.n_bars:,} bars, shift {shift:+d} min"
                  f"{', SYNTHETIC data' if panel.synthetic else ''})")
    table.add_column("pair")
    for head in table_headers(cost_model.returns):
        table.add_column(head, justify="right", overflow="fold")
    df = metrics_table(metrics)
    for row_name, row in df.iterrows():
        vals = [None if v != v else v for v in (row[k] for k, _, _ in _TABLE)]  # NaN -> -
        cells = [_fmt(v, spec) for v, (_, _, spec) in zip(vals, _TABLE, strict=True)]
        table.add_row(str(row_name), *cells, style="bold" if row_name == "ALL" else None)
    con = _console()
    con.print(table)
    con.print(f"PnL, MaxDD and Cost: Eq. 6 PnL, {cost_model.pnl_unit} (additive; "
              f"return reading: {cost_model.returns}); MaxDD (%) and Compounded: % of the "
              "compounded equity; Trades: round trips (trades.parquet)")
    con.print(f"total Eq. 6 PnL on {cost_model.returns} returns (sum over pairs): "
              f"[bold]{res.total:+.4f}[/]; results in {out_dir}")


def _panel_stats(features: Path | None, shift: int) -> dict | None:
    """The feature statistics beside the backtested panel (None when it has none)."""
    from data_pipeline.panel import panel_path
    from tradelab.paths import default_features
    from tradelab.provenance import panel_stats_near

    return panel_stats_near(panel_path(features if features is not None
                                       else default_features(), "1h", shift))


def _saved_costs(label: str):
    """The cost model a checkpoint trained with, or the shipped defaults for a baseline
    (the paper's commission, :data:`tradelab.config.DEFAULT_RETURNS`)."""
    from backtests.costs import CostModel
    from strategies.baselines import BASELINES
    from tradelab.config import DEFAULT_RETURNS, env_cost_model

    if label in BASELINES:
        return CostModel(returns=DEFAULT_RETURNS)
    from strategies.checkpoint import load_checkpoint, resolve_checkpoint
    from tradelab.policies import payload_env_config

    return env_cost_model(payload_env_config(load_checkpoint(resolve_checkpoint(label))))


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


def register(app: typer.Typer) -> None:
    """Add ``tradelab backtest`` to the root app."""
    app.command("backtest")(backtest_command)
