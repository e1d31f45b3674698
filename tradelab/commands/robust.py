"""`tradelab robustness RUN` (the perturbation suite of an experiment's agents, or of any
strategy with ``--strategy``) and `tradelab walkforward` (rolling or anchored folds, a
retraining per fold, or any strategy fitted per fold)."""

from __future__ import annotations

import time
from pathlib import Path

import typer

from tradelab.commands._common import (
    EVALUATOR_PARAM_HELP,
    GRID_KEYS,
    console,
    grid_progress,
    grid_seeds,
    param_option,
    parse_floats,
    parse_lambdas,
    parse_params,
    parse_range,
    print_backend,
    progress,
    result_console,
    set_option,
    train_config,
)
from tradelab.commands.checks import int_range
from tradelab.commands.checks import seed as seed_option
from tradelab.commands.choices import Device, Engine, Preset
from tradelab.commands.hints import next_command, print_next
from tradelab.commands.options import (
    address_option,
    device_option,
    engine_option,
    epochs_option,
    population_option,
    workers_option,
)

_SUITE_RULES = {  # option -> (rule, what a value must be)
    "--noise": (lambda v: v >= 0, "a sigma >= 0 (z-score units)"),
    "--dropout": (lambda v: 0 <= v < 1, "a probability in [0, 1)"),
    "--delay": (lambda v: v >= 0 and v == int(v), "a whole number of bars >= 0"),
    "--commission": (lambda v: v >= 0, "a factor >= 0"),
}


def _suite_lists(noise: str, dropout: str, delay: str, commission: str, presets: str
                 ) -> dict:
    """The suite's strengths from the options, each value checked against its option's
    rule (the error names the option: --noise, not the SuiteSpec field)."""
    from backtests.costs import PRESETS
    from tradelab.errors import ConfigError
    from tradelab.items import split_items

    out: dict[str, tuple] = {}
    for option, text in (("--noise", noise), ("--dropout", dropout), ("--delay", delay),
                         ("--commission", commission)):
        values = parse_floats(text, option)
        ok, what = _SUITE_RULES[option]
        for v in values:
            if not ok(v):
                raise ConfigError(f"{option} {text!r}: {v:g} is not {what}")
        out[option.lstrip("-")] = values
    out["delay"] = tuple(int(k) for k in out["delay"])
    names = [] if presets.strip().lower() in ("", "none") else split_items(
        presets, "--presets", "paper,zero (or none)")
    for name in names:
        if name not in PRESETS:
            raise ConfigError(f"--presets {presets!r}: unknown cost preset {name!r}: use "
                              f"some of {', '.join(PRESETS)} (or none)")
    out["presets"] = tuple(names)
    return out


def _suite_shifts(shifts: str) -> tuple[int, ...] | None:
    """The --shifts option: None for 'auto' (decided by the data), () for none, else the
    shifts without 0, each in -59..59 minutes."""
    from tradelab.errors import ConfigError

    text = shifts.strip().lower()
    if text == "auto":
        return None
    if text in ("", "none"):
        return ()
    ks = tuple(k for k in parse_range(shifts) if k != 0)
    bad = [k for k in ks if not -59 <= k <= 59]
    if bad:
        raise ConfigError(f"--shifts {shifts!r}: {bad[0]} is not a shift in minutes "
                          "(-59..59)")
    return ks


def _suite_spec(lists: dict, shifts: tuple[int, ...] | None, seed: int, data: dict,
                from_candles: bool = False):
    """The :class:`~backtests.perturb.SuiteSpec` of checked options (:func:`_suite_lists`,
    :func:`_suite_shifts`); 'auto' shifts are decided here from the experiment's data."""
    from backtests.perturb import SuiteSpec
    from tradelab.experiments.trading.robustness import default_shifts

    ks = default_shifts(data, from_candles) if shifts is None else shifts
    return SuiteSpec(**lists, shifts=ks, seed=seed)


def print_suite(summary: dict, out: Path) -> None:
    """The suite's test-split table (mean ± std across seeds; a strategy's one run) and
    the comparisons."""
    from rich.table import Table

    from backtests.paired import comparison_line
    from backtests.stats import format_mean_std as _pm

    con = result_console()
    strategies = bool(summary.get("strategies"))
    title = ("SYNTHETIC data - " if summary.get("synthetic") else "") + \
        "perturbation suite, test split" + (" (one run per strategy, n = 1)" if strategies
                                            else "")
    t = Table(title=title)
    for col in ("perturbation", "method", "test PnL", "change vs none", "Sharpe",
                "position changed", "flip rate", "train PnL"):
        t.add_column(col, justify="left" if col in ("perturbation", "method") else "right")
    for i, label in enumerate(summary["perturbations"]):
        for m in summary["methods"]:
            p = m["perturbations"][i]
            s = p["test"]
            t.add_row(label, m["method"], _pm(s["pnl"]), _pm(s["degradation"]),
                      _pm(s["sharpe"], 2), _pm(s["position_change"], 1, 100) + " %",
                      _pm(s["flip_rate"], 4), _pm(p["train"]["pnl"]))
    con.print(t)
    for c in summary["comparisons"]:
        con.print(f"{c['label']}: test PnL {c['method']} - {c['baseline']}: "
                  f"{comparison_line(c['pnl'])}")
    con.print(f"{summary['units']}. Files: {out}/robustness.md, robustness.json, "
              "robustness.parquet, robustness_pnl.parquet"
              + (", provenance.json" if strategies else ""))


_STRATEGY_HELP = ("A strategy to evaluate instead of RUN's agents (repeatable; comparisons "
                  "are against the first): a baseline (flat, buy_and_hold, random, "
                  "perfect_foresight, momentum), a checkpoint or run folder, PATH.py:NAME or "
                  "MODULE:NAME (a signal function, Strategy class or model: "
                  "docs/strategies.md).")


def _run_or_strategies(run: Path | None, strategy: list[str] | None, command: str,
                       run_name: str = "RUN") -> None:
    """Exactly one of ``run`` (an experiment's agents) and ``--strategy``."""
    from tradelab.errors import ConfigError

    if run is not None and strategy:
        raise ConfigError(f"tradelab {command}: give an experiment folder {run_name} or "
                          "--strategy SPEC, not both (evaluate the agents of one "
                          "experiment, or any strategies)")
    if run is None and not strategy:
        raise ConfigError(f"tradelab {command}: give an experiment folder {run_name} (its "
                          "trained agents) or --strategy SPEC (repeatable: a baseline, a "
                          "checkpoint, PATH.py:NAME or MODULE:NAME)")


def _strategy_panel_stats(features: Path | None) -> dict | None:
    """The statistics beside ``features``' unshifted panel (a checkpoint is checked
    against them), None without them."""
    from data_pipeline.panel import panel_path
    from tradelab.provenance import panel_stats_near

    return None if features is None else panel_stats_near(panel_path(features))


def robustness_command(
    run: Path | None = typer.Argument(None, help="Experiment folder (tradelab experiment "
                                      "--out); or give --strategy instead."),
    strategy: list[str] | None = typer.Option(None, "--strategy", "-s", help=_STRATEGY_HELP),
    param: list[str] | None = param_option(EVALUATOR_PARAM_HELP),
    noise: str = typer.Option("0.1,0.25,0.5,1", "--noise", help="Sigmas of Gaussian noise "
                              "on the features, in z-score units; a strategy's observed "
                              "prices get log-noise of sigma times each pair's per-bar "
                              "return std (a list; 'none')."),
    dropout: str = typer.Option("0.01,0.02,0.05,0.1", "--dropout", help="Probabilities of "
                                "a missing bar (held through, as the data's holes; a "
                                "strategy sees no prices there)."),
    delay: str = typer.Option("1,2", "--delay", help="Execution delays in bars."),
    commission: str = typer.Option("1,5,10,50", "--commission", help="Factors on the "
                                   "commission (the runs' or the strategy's)."),
    presets: str = typer.Option("paper,binance-spot,zero", "--presets", help="Cost presets "
                                "on the same positions (binance-spot needs panels with bar "
                                "ranges)."),
    shifts: str = typer.Option("auto", "--shifts", help="Temporal shifts in minutes "
                               "(LOW..HIGH:STEP or a list); 'auto': -15..15:5 where the "
                               "data can build them; 'none'."),
    period: str | None = typer.Option(None, "--period", help="Only bars opening in "
                                      "START..END (UTC dates)."),
    features: Path | None = typer.Option(None, "--features", help="RUN: take the unshifted "
                                         "panel from this folder instead (the same data "
                                         "rebuilt, e.g. with bar ranges; checked to be the "
                                         "runs'). --strategy: the folder of panels to "
                                         "evaluate on (default $TRADELAB_DATA/features)."),
    synthetic: Preset | None = typer.Option(None, "--synthetic", help="--strategy: evaluate "
                                            "on the synthetic market instead: tiny, small, "
                                            "demo or full."),
    candles: Path | None = typer.Option(None, "--candles", help="Build every variant, the "
                                        "unshifted bars too, from this candle store's 1m or "
                                        "5m candles (shifts on real data), normalised with "
                                        "the runs' feature statistics (--strategy: those of "
                                        "--features / --synthetic, else fitted on the "
                                        "candles' training bars)."),
    seed: int = typer.Option(0, "--seed", callback=seed_option, help="Seed of the noise and "
                             "dropout draws (the same for every agent or strategy) and of "
                             "the random baseline."),
    allow_other_panel: bool = typer.Option(False, "--allow-other-panel",
                                           help="Evaluate on --candles of another kind "
                                           "than the agents trained on (synthetic vs "
                                           "exchange); refused without it."),
    out: Path | None = typer.Option(None, "--out", help="Folder of the suite's files "
                                    "(default RUN/robustness, which the dashboard shows; "
                                    "--strategy: runs/robustness/<strategy>)."),
    yes: bool = typer.Option(False, "--yes", help="Evaluate more than 1,000 perturbations."),
) -> None:
    """Evaluate trained agents (RUN) or any strategies (--strategy) under noise, dropped
    bars, delay, cost stress and shifts, at several strengths, with no retraining: PnL,
    Sharpe and decision stability."""
    from tradelab.errors import ConfigError
    from tradelab.experiments.trading.grid import read_spec
    from tradelab.experiments.trading.robustness import ROBUST_DIR, run_robustness
    from tradelab.sizes import check_grid, count_range

    _run_or_strategies(run, strategy, "robustness")
    if run is not None and (param or synthetic is not None):
        raise ConfigError(f"{'--param' if param else '--synthetic'} goes with --strategy: an "
                          "experiment's agents take no parameters and run on their own data")
    n_lists = sum(len([p for p in text.split(",") if p.strip()])
                  for text in (noise, dropout, delay, commission, presets))
    n_shifts = (0 if shifts.strip().lower() in ("auto", "", "none")
                else count_range(shifts))  # from the bounds: no list of 10**8 shifts
    if n_shifts is not None:
        big_shifts = n_shifts >= n_lists
        check_grid(n_lists + n_shifts, f"--shifts {shifts!r}" if big_shifts else
                   "--noise, --dropout, --delay, --commission and --presets", yes,
                   what="perturbations", lower=None if big_shifts else "those lists")
    lists = _suite_lists(noise, dropout, delay, commission, presets)  # options first
    ks = _suite_shifts(shifts)
    if period is not None:
        from tradelab.items import parse_period

        parse_period(period)
    if candles is not None and not Path(candles).is_dir():
        raise FileNotFoundError(f"no candle store at {candles}: import candles (tradelab data "
                                "import / download) or leave out --candles")
    if out is not None:
        from tradelab.paths import check_writable_folder

        check_writable_folder(out, "--out")
    if strategy:
        _strategy_suite(strategy, param, lists, ks, seed, features,
                        None if synthetic is None else str(synthetic), candles, period,
                        allow_other_panel, out)
        return
    assert run is not None  # _run_or_strategies
    spec = _suite_spec(lists, ks, seed, read_spec(run).data, from_candles=candles is not None)
    t0 = time.perf_counter()
    with progress() as bar:
        task = bar.add_task(f"robustness ({len(spec.perturbations())} perturbations, "
                            "batched)", total=None, info="")
        summary = run_robustness(run, spec, period, features, out, progress=lambda i, n, name:
                                 bar.update(task, total=n, completed=i, info=name),
                                 candles=candles, allow_other_panel=allow_other_panel)
    console.print(f"robustness suite done in {time.perf_counter() - t0:.1f} s")
    print_suite(summary, out if out is not None else run / ROBUST_DIR)
    print_next(result_console(), next_command("dashboard", str(run)))


def _strategy_suite(specs: list[str], param: list[str] | None, lists: dict,
                    ks: tuple[int, ...] | None, seed: int, features: Path | None,
                    synthetic: str | None, candles: Path | None, period: str | None,
                    allow_other_panel: bool, out: Path | None) -> None:
    """`tradelab robustness --strategy ...`: load, run, print (robustness_command)."""
    from tradelab.cleanup import removed_on_failure
    from tradelab.experiments.trading.strategy_eval import (
        data_of,
        default_out,
        load_strategies,
        method_names,
        refuse_other_strategies,
    )
    from tradelab.experiments.trading.strategy_robustness import run_strategy_robustness
    from tradelab.strategy_loading import strategy_record

    params = parse_params(param)
    strategies = load_strategies(specs, params, "robustness", seed=seed,
                                 allow_other_panel=allow_other_panel,
                                 panel_stats=_strategy_panel_stats(features))
    data = (None if candles is not None and features is None and synthetic is None
            else data_of(features, synthetic))
    spec = _suite_spec(lists, ks, seed, data or {}, from_candles=candles is not None)
    folder = out if out is not None else default_out("robustness", method_names(strategies))
    refuse_other_strategies(folder, [strategy_record(s) for s in strategies])
    t0 = time.perf_counter()
    with removed_on_failure(folder), progress() as bar:
        task = bar.add_task(f"robustness ({len(spec.perturbations())} perturbations)",
                            total=len(strategies), info="")
        summary = run_strategy_robustness(
            strategies, spec, folder, data, candles, period,
            progress=lambda i, n, name: bar.update(task, total=n, completed=i, info=name))
    console.print(f"robustness suite done in {time.perf_counter() - t0:.1f} s")
    print_suite(summary, folder)
    print_next(result_console(), next_command("dashboard", str(folder)))


def _walk_grid(spec, root: Path, engine: str, workers: int | None, address: str | None,
               yes: bool = False, built: tuple | None = None, population: bool = True,
               device: str = "cpu"):
    """Run the walk-forward with the epochs bar over every fold's runs."""
    import torch

    from tradelab.experiments.trading.walkforward import RUNS_DIR, run_walkforward
    from tradelab.runner import is_done
    from tradelab.sizes import check_grid

    torch.set_num_threads(1)
    epochs = int(spec.epochs or spec.config["ppo"]["epochs"])
    with grid_progress(root / RUNS_DIR, epochs) as grid:

        def on_start(jobs):  # the folds are known once the bars are loaded
            check_grid(len(jobs), "--train/--test/--step x --lambdas x --seeds", yes)
            n_folds = len(jobs) // (len(spec.lambdas) * len(spec.seeds))
            how = (f"as populations per fold on {device}" if population
                   else "one process per run")
            console.print(f"walk-forward: {len(jobs)} runs ({n_folds} folds x lambdas "
                          f"{spec.lambdas} x seeds {spec.seeds}), {epochs} epochs each, "
                          f"engine {engine}, {how} -> {root}")
            print_backend(spec.config.get("ppo", {}).get("backend", "auto"))
            grid.start([j.name for j in jobs], sum(is_done(root / RUNS_DIR, j) for j in jobs))

        return run_walkforward(spec, root, engine, workers, address, grid.on_done, on_start,
                               built, population=population, device=device)


def print_walkforward(summary: dict, out: Path) -> None:
    """Per fold and method the test PnL (mean ± std across seeds), the stitched row and
    the comparisons."""
    from rich.table import Table

    from backtests.paired import comparison_line
    from backtests.stats import format_mean_std as _pm

    con = result_console()
    t = Table(title=("SYNTHETIC data - " if summary.get("synthetic") else "")
              + "walk-forward: out-of-sample PnL per fold"
              + (" (one run per strategy, n = 1)" if summary.get("strategies") else ""))
    for col in ("fold", "test window", "method", "test PnL", "test Sharpe", "train PnL"):
        t.add_column(col, justify="left" if col in ("fold", "test window", "method")
                     else "right")
    for i, f in enumerate(summary["folds"]):
        for m in summary["methods"]:
            row = m["folds"][i]
            t.add_row(f["name"], f"{f['test_start'][:10]} .. {f['test_end'][:10]}",
                      m["method"], _pm(row["test_pnl"]), _pm(row["test_sharpe"], 2),
                      _pm(row["train_pnl"]))
        for name, r in summary.get("references", {}).items():
            v = r["per_fold"][i]
            t.add_row(f["name"], "", name, "n/a" if v is None else f"{v:.3f}", "", "",
                      style="dim")
    for m in summary["methods"]:
        st = m["stitched"]
        t.add_row("stitched", "", m["method"], _pm(st["test_pnl"]), _pm(st["test_sharpe"], 2),
                  "")
    con.print(t)
    for c in summary.get("comparisons", []):
        con.print(f"stitched test PnL {c['method']} - {c['baseline']}: "
                  f"{comparison_line(c['stitched'])}")
    con.print(f"{summary['units']}. Files: {out}/walkforward.md, walkforward_summary.json, "
              "walkforward_folds.parquet, walkforward_oos.parquet")


def walkforward_command(
    ctx: typer.Context,
    strategy: list[str] | None = typer.Option(
        None, "--strategy", "-s", help="Walk forward any strategy instead of training PPO "
        "(repeatable; comparisons are against the first): per fold fit(train bars) on the "
        "fold's training bars only, positions on its test bars. A baseline, a checkpoint, "
        "PATH.py:NAME or MODULE:NAME (docs/strategies.md)."),
    param: list[str] | None = param_option(EVALUATOR_PARAM_HELP),
    candles: Path | None = typer.Option(None, "--candles", help="Candle store of the bars "
                                        "(1h, or finer candles resampled); default "
                                        "$TRADELAB_DATA/store."),
    synthetic: str | None = typer.Option(None, "--synthetic", help="Run on the synthetic "
                                         "market instead: tiny, small, demo or full."),
    train: str = typer.Option("24M", "--train", help="Train window: 24M (months), 90D, 2W, "
                              "36h."),
    test: str = typer.Option("3M", "--test", help="Test window."),
    step: str = typer.Option("3M", "--step", help="Distance between folds (>= --test)."),
    anchored: bool = typer.Option(False, "--anchored", help="Every train window starts at "
                                  "the data's start (default: rolling windows)."),
    folds: int | None = typer.Option(None, "--folds", callback=int_range(1, 10**6),
                                     help="Keep the last N folds "
                                     "(folds are laid out from the end of the data)."),
    start: str | None = typer.Option(None, "--start", help="Use data from this date on."),
    end: str | None = typer.Option(None, "--end", help="Use data before this date."),
    config: Path | None = typer.Option(None, "--config", help="TOML training config "
                                       "(default: the shipped paper config)."),
    lambdas: str = typer.Option("0,0.3", "--lambdas", help="Contractive weights."),
    seeds: str = typer.Option("0-2", "--seeds", help="Seeds: 0-2 or 0,1,2."),
    epochs: int | None = epochs_option("Epochs per run (default: the config's)."),
    min_train_bars: int = typer.Option(720, "--min-train-bars", callback=int_range(2, 10**9),
                                       help="Available "
                                       "training bars a pair needs in a fold."),
    engine: Engine = engine_option(),
    address: str | None = address_option(),
    workers: int | None = workers_option(),
    population: bool = population_option(),
    device: Device = device_option(),
    out: Path = typer.Option(Path("runs/walkforward"), "--out", help="Walk-forward folder; "
                             "rerun with the same options to resume."),
    sets: list[str] | None = set_option(),
    yes: bool = typer.Option(False, "--yes", help="Run more than 1,000 runs (folds x "
                             "lambdas x seeds)."),
) -> None:
    """Walk-forward: a retraining per fold and (lambda, seed), or any strategy (--strategy)
    fitted per fold on its training bars only; feature statistics per fold from its
    training bars only, per-fold and stitched out-of-sample PnL (resumable)."""
    from dataclasses import asdict

    from backtests.walkforward import FoldSpec
    from tradelab.cleanup import removed_on_failure
    from tradelab.errors import ConfigError
    from tradelab.experiments.trading.grid import check_device
    from tradelab.experiments.trading.inputs import fold_count, walkforward_data
    from tradelab.experiments.trading.walkforward import WalkForwardSpec, build_fold_panels
    from tradelab.paths import check_writable_folder
    from tradelab.sizes import check_grid_memory

    engine = str(engine)  # type: ignore[assignment]  # the enum's value from here on
    if strategy:
        _refuse_ppo_options(ctx)
    elif param:
        raise ConfigError("--param goes with --strategy: the PPO walk-forward takes its "
                          "settings from --config / --set")
    lams = parse_lambdas(lambdas)  # bad lists fail before any file (--seeds in grid_seeds)
    data = walkforward_data(candles, synthetic)
    try:
        fold_spec = FoldSpec(train, test, step, anchored, folds, start, end)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    if strategy:
        check_writable_folder(out, "--out")
        _strategy_walk(strategy, param, fold_spec, data, min_train_bars, out)
        return
    # folds x lambdas x seeds, the folds laid out over the data's span before a fold panel
    # is built (checked again on the loaded bars in _walk_grid)
    n_folds = fold_count(data, fold_spec) or folds or 1
    seed_list = grid_seeds(seeds, lams, lambdas, yes, per_seed=n_folds,
                           per_seed_name=f"{n_folds} folds (--train/--test/--step)")
    cfg = train_config(config, sets, fixed=GRID_KEYS)
    check_device(str(device), population)  # --device cuda without a GPU: before any file
    check_writable_folder(out, "--out")
    check_grid_memory(cfg, len(lams) * len(seed_list) * n_folds, engine, workers, population)
    spec = WalkForwardSpec(config=cfg.to_dict(), folds=asdict(fold_spec), lambdas=lams,
                           seeds=seed_list, epochs=epochs, data=data,
                           min_train_bars=min_train_bars)
    t0 = time.perf_counter()
    built = build_fold_panels(spec)  # the folds fit the data before anything is shown
    with removed_on_failure(out):
        summary = _walk_grid(spec, out, engine, workers, address, yes, built, population,
                             str(device))
    console.print(f"walk-forward done in {time.perf_counter() - t0:.1f} s")
    print_walkforward(summary, out)
    print_next(result_console(), next_command("dashboard", str(out)))


# The PPO walk-forward's own options, refused beside --strategy (they would do nothing).
_PPO_OPTIONS = {"config": "--config", "lambdas": "--lambdas", "seeds": "--seeds",
                "epochs": "--epochs", "engine": "--engine", "address": "--address",
                "workers": "--workers", "population": "--no-population",
                "device": "--device", "sets": "--set", "yes": "--yes"}


def _refuse_ppo_options(ctx: typer.Context) -> None:
    """One line naming a training option given with --strategy."""
    from tradelab.errors import ConfigError

    for name, option in _PPO_OPTIONS.items():
        source = ctx.get_parameter_source(name)  # by name: typer may bring its own click
        if source is not None and source.name not in ("DEFAULT", "DEFAULT_MAP"):
            raise ConfigError(f"{option} trains PPO per fold and does not go with "
                              "--strategy (a strategy is fitted per fold by its own fit); "
                              f"leave out {option}")


def _strategy_walk(specs: list[str], param: list[str] | None, fold_spec, data: dict,
                   min_train_bars: int, out: Path) -> None:
    """`tradelab walkforward --strategy ...`: folds, per fold fit + positions, tables."""
    from dataclasses import asdict

    from tradelab.cleanup import removed_on_failure
    from tradelab.experiments.trading.strategy_eval import load_strategies
    from tradelab.experiments.trading.strategy_walkforward import (
        StrategyWalkForwardSpec,
        run_strategy_walkforward,
    )
    from tradelab.experiments.trading.walkforward import build_fold_panels
    from tradelab.strategy_loading import strategy_record

    strategies = load_strategies(specs, parse_params(param), "walkforward")
    spec = StrategyWalkForwardSpec(strategies=[strategy_record(s) for s in strategies],
                                   folds=asdict(fold_spec), data=data,
                                   min_train_bars=min_train_bars)
    t0 = time.perf_counter()
    built = build_fold_panels(spec.folds_spec())  # a window longer than the data fails here
    console.print(f"walk-forward: {len(built[0])} folds x {len(strategies)} strategies, each "
                  f"fitted per fold on its training bars -> {out}")
    with removed_on_failure(out), progress() as bar:
        task = bar.add_task("walk-forward", total=len(built[0]) * len(strategies), info="")
        summary = run_strategy_walkforward(
            strategies, spec, out, built,
            progress=lambda i, n, name: bar.update(task, total=n, completed=i, info=name))
    console.print(f"walk-forward done in {time.perf_counter() - t0:.1f} s")
    print_walkforward(summary, out)
    print_next(result_console(), next_command("dashboard", str(out)))


def register(app: typer.Typer) -> None:
    """Add robustness and walkforward to the root app."""
    app.command("robustness")(robustness_command)
    app.command("walkforward")(walkforward_command)
