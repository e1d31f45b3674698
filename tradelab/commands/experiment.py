"""`tradelab experiment` (Table I across seeds), `tradelab shift` (temporal-shift sweep of
an experiment's agents or of any strategy),
`tradelab dashboard` (self-contained HTML page) and `tradelab demo` (all of it, offline)."""

from __future__ import annotations

import time
from pathlib import Path

import typer

from tradelab.commands._common import (
    EVALUATOR_PARAM_HELP,
    GRID_KEYS,
    checked_shifts,
    console,
    grid_progress,
    grid_seeds,
    param_option,
    parse_lambdas,
    parse_params,
    print_backend,
    progress,
    result_console,
    set_option,
    train_config,
)
from tradelab.commands.checks import MAX_EPOCHS, MAX_WORKERS, int_range
from tradelab.commands.checks import seed as seed_option
from tradelab.commands.choices import DemoPreset, Device, Engine, Preset, Returns
from tradelab.commands.hints import next_command, print_next
from tradelab.commands.options import (
    address_option,
    device_option,
    engine_option,
    epochs_option,
    features_option,
    population_option,
    workers_option,
    yes_option,
)
from tradelab.experiments.trading.inputs import DEMO_EPOCHS, DEMO_LAMBDAS

# Table I's columns in the terminal: the dashboard's (dashboards.run_page.table_one_rows),
# some headers shortened so that the table fits a terminal.
_SHORT = {"test max drawdown (PnL)": "test max DD (PnL)",
          "test long/short/flat %": "test L/S/F %", "actor |z|": "|z|",
          "penalty/loss": "pen/loss", "penalty/actor loss": "pen/actor"}


def _run_grid(spec, root: Path, engine: str, workers: int | None, address: str | None,
              population: bool = True, device: str = "cpu"):
    """Run the grid of ``spec`` into ``root`` with the epochs bar; Table I."""
    import torch

    from tradelab.experiments.trading.grid import run_experiment
    from tradelab.runner import is_done

    torch.set_num_threads(1)
    jobs = spec.jobs()
    epochs = int(spec.epochs or spec.config["ppo"]["epochs"])
    how = (f"as populations on {device}" if population else "one process per run")
    console.print(f"experiment: {len(jobs)} runs (lambdas {spec.lambdas} x seeds "
                  f"{spec.seeds}), {epochs} epochs each, engine {engine}, {how} -> {root}")
    print_backend(spec.config["ppo"].get("backend", "auto"))
    with grid_progress(root / "runs", epochs) as grid:
        grid.start([j.name for j in jobs], sum(is_done(root / "runs", j) for j in jobs))
        return run_experiment(spec, root, engine=engine, workers=workers, address=address,
                              on_done=grid.on_done, population=population, device=device)


def _print_table(table: dict, root: Path, synthetic: bool, name: str = "table1") -> None:
    from rich.table import Table

    from dashboards.run_page import table_one_rows

    on = f" on {table['returns']} returns" if table.get("returns") else ""
    t = Table(title=("SYNTHETIC data - " if synthetic else "")
              + f"Table I: Eq. 6 PnL{on} across seeds")
    rows = table_one_rows(table)
    for col in rows[0] if rows else ():
        t.add_column(_SHORT.get(col, col), justify="left" if col == "method" else "right")
    for row in rows:  # references (no seeds) dimmed
        t.add_row(*row.values(), style="dim" if row["seeds"] == "-" else None)
    con = result_console()
    con.print(t)
    for c in table["comparisons"]:
        w, bs = c["welch"], c["bootstrap"]
        p = "n/a (needs >= 2 seeds)" if w["p_value"] is None else f"{w['p_value']:.3g}"
        ci = "n/a" if bs["low"] is None else f"[{bs['low']:+.3f}, {bs['high']:+.3f}]"
        diff = "n/a" if c["diff_of_means"] is None else f"{c['diff_of_means']:+.3f}"
        pb = c.get("prob_improvement")
        better = "" if pb is None else f"; P(better) {pb:.2f}"
        con.print(f"test PnL {c['method']} - {c['baseline']}: {diff}; Welch p = {p}; 95% "
                  f"bootstrap {ci}{better}")
    con.print(f"table: {root / (name + '.md')} and {root / (name + '.json')}")


def experiment_command(
    config: Path | None = typer.Option(None, "--config", help="TOML training config "
                                       "(default: the shipped paper config)."),
    seeds: str = typer.Option("0-4", "--seeds", help="Seeds: a range 0-4 or a list 0,1,2."),
    lambdas: str = typer.Option("0,0.3", "--lambdas", help="Contractive weights; 0 = "
                                "baseline PPO."),
    epochs: int | None = epochs_option("Epochs per run (default: the config's: 150, chosen "
                                       "on validation; the paper's 2000)."),
    features: Path | None = features_option(),
    synthetic: Preset | None = typer.Option(None, "--synthetic", help="Run on the synthetic "
                                         "market instead: tiny, small, demo or full."),
    synth_seed: int = typer.Option(0, "--synthetic-seed", callback=seed_option,
                                   help="Seed of the synthetic "
                                   "market."),
    engine: Engine = engine_option(),
    address: str | None = address_option(),
    workers: int | None = workers_option(),
    population: bool = population_option(),
    device: Device = device_option(),
    out: Path = typer.Option(Path("runs/experiment"), "--out", help="Experiment folder; "
                             "rerun with the same options to resume."),
    sets: list[str] | None = set_option(),
    report_returns: list[Returns] | None = typer.Option(
        None, "--report-returns", help="Also tabulate the same agents' positions under this "
        "reading of Eq. 6's return (repeatable): table1-<reading>.md, nothing retrained."),
    yes: bool = yes_option(),
) -> None:
    """Train every (lambda, seed), backtest train and test, write Table I (resumable)."""
    from tradelab.errors import ConfigError
    from tradelab.experiments.trading.grid import ExperimentSpec, check_device

    engine, synthetic = str(engine), None if synthetic is None else str(synthetic)  # type: ignore[assignment]  # the enums' values from here on
    check_device(str(device), population)  # --device cuda without a GPU: before any file
    if engine == "ray":
        import importlib.util

        if importlib.util.find_spec("ray") is None:
            raise ConfigError("--engine ray needs Ray: pip install 'tradelab[ray]' (or use "
                              "--engine local)")
    lams = parse_lambdas(lambdas)  # bad lists and absurd grids fail before any file
    seed_list = grid_seeds(seeds, lams, lambdas, yes)
    cfg = train_config(config, sets, fixed=GRID_KEYS)
    from tradelab.cleanup import removed_on_failure
    from tradelab.experiments.trading.inputs import experiment_data
    from tradelab.paths import check_writable_folder
    from tradelab.sizes import check_grid_memory

    check_writable_folder(out, "--out")  # a file or read-only folder: before any training
    data = experiment_data(features, synthetic, synth_seed, cfg.features)
    check_grid_memory(cfg, len(lams) * len(seed_list), engine, workers, population)
    spec = ExperimentSpec(config=cfg.to_dict(), lambdas=lams, seeds=seed_list,
                          epochs=epochs, data=data)

    with removed_on_failure(out):  # a failure before any run trained leaves no folder
        table = _run_grid(spec, out, engine, workers, address, population, str(device))
    from dashboards.result_files import experiment_is_synthetic
    from tradelab.experiments.trading.grid import retabulate

    _print_table(table, out, experiment_is_synthetic(out))
    for other in dict.fromkeys(str(r) for r in report_returns or ()):
        if other != table.get("returns"):
            _print_table(retabulate(out, other), out, experiment_is_synthetic(out),
                         f"table1-{other}")
    print_next(result_console(), next_command("shift", run=out),
               next_command("dashboard", str(out)))


def _print_shift(summary: dict, out: Path) -> None:
    from rich.table import Table

    t = Table(title=("SYNTHETIC data - " if summary.get("synthetic") else "")
              + f"shift sweep {summary['shifts'][0]:+d}..{summary['shifts'][-1]:+d} min"
              + (" (one run per strategy, n = 1)" if summary.get("strategies") else ""))
    for col in ("method", "split", "mean PnL over shifts", "std across shifts",
                "range across shifts", "position changes"):
        t.add_column(col, justify="left" if col in ("method", "split") else "right")
    from dashboards.run_page import shift_stability_rows

    changes = {(m["method"], split): m[split].get("position_change", {}).get(
        "mean_over_shifts") for m in summary["methods"].values() for split in ("train", "test")}
    for row in shift_stability_rows(summary):
        cells = list(row.values())
        share = changes.get((cells[0], cells[1]))
        t.add_row(*cells, "-" if share is None else f"{100 * share:.1f}%")
    con = result_console()
    con.print(t)
    for name, per_split in (summary.get("baselines") or {}).items():
        for split, vals in per_split.items():
            vals = [v for v in vals if v is not None and v == v]
            if vals:
                con.print(f"{name} on the same shifted {split} bars: mean "
                          f"{sum(vals) / len(vals):+.3f}, range {min(vals):+.3f} .. "
                          f"{max(vals):+.3f}")
    skipped = (summary.get("source") or {}).get("skipped_pairs") or {}
    for pair, why in skipped.items():
        con.print(f"not in the sweep: {pair}: {why}")
    con.print(f"sweep: {out / 'shift.json'}, {out / 'shift_pnl.parquet'}, {out / 'shift.md'}")


def _sweep(run: Path, shifts: str, period: str | None, workers: int = 1,
           candles: Path | None = None, out: Path | None = None,
           allow_other_panel: bool = False, yes: bool = False) -> dict:
    from tradelab.experiments.trading.shift_sweep import SHIFT_DIR, run_shift_sweep

    ks = checked_shifts(shifts, yes)
    if out is not None:
        from tradelab.paths import check_writable_folder

        check_writable_folder(out, "--out")
    t0 = time.perf_counter()
    with progress() as bar:
        task = bar.add_task(f"shift sweep ({len(ks)} shifts, batched)", total=None, info="")

        def step(i, n, name):
            bar.update(task, total=n, completed=i, info=name)

        summary = run_shift_sweep(run, ks, period, progress=step, workers=workers,
                                  candles=candles, out=out,
                                  allow_other_panel=allow_other_panel)
    console.print(f"shift sweep done in {time.perf_counter() - t0:.1f} s")
    _print_shift(summary, out if out is not None else run / SHIFT_DIR)
    return summary


def shift_command(
    run: Path | None = typer.Option(None, "--run", help="Experiment folder (default "
                                    "runs/experiment); or give --strategy instead."),
    strategy: list[str] | None = typer.Option(
        None, "--strategy", "-s", help="A strategy to sweep instead of an experiment's "
        "agents (repeatable): a baseline (flat, buy_and_hold, random, perfect_foresight, "
        "momentum), a checkpoint or run folder, PATH.py:NAME or MODULE:NAME (a signal "
        "function, Strategy class or model: docs/strategies.md)."),
    param: list[str] | None = param_option(EVALUATOR_PARAM_HELP),
    shifts: str = typer.Option("-15..15", "--shifts", help="Shifts in minutes: LOW..HIGH, "
                               "LOW..HIGH:STEP or a list."),
    period: str | None = typer.Option(None, "--period", help="Only bars opening in "
                                      "START..END (UTC dates), e.g. 2021-03-15..2021-06-01."),
    workers: int = typer.Option(1, "--workers", callback=int_range(1, MAX_WORKERS),
                                help="Agents evaluated at once in "
                                "separate processes (each loads the shifted data once; "
                                "pays off for many agents on many cores)."),
    features: Path | None = typer.Option(None, "--features", help="--strategy: the folder "
                                         "of shifted panels (tradelab data build "
                                         "--all-shifts; default $TRADELAB_DATA/features); "
                                         "with --candles, whose statistics normalise the "
                                         "candles' bars."),
    synthetic: Preset | None = typer.Option(None, "--synthetic", help="--strategy: sweep "
                                            "the synthetic market instead: tiny, small, "
                                            "demo or full."),
    candles: Path | None = typer.Option(None, "--candles", help="Build the shifted bars "
                                        "from this candle store (e.g. 1m or 5m windows), "
                                        "normalised with the agents' own feature "
                                        "statistics (--strategy: those of --features / "
                                        "--synthetic, else fitted on the candles' unshifted "
                                        "training bars); pairs it cannot build at every "
                                        "shift are left out and listed. Default: the "
                                        "experiment's data."),
    out: Path | None = typer.Option(None, "--out", help="Folder of the sweep's files "
                                    "(default: RUN/shift, which the dashboard shows; "
                                    "--strategy: runs/shift/<strategy>)."),
    allow_other_panel: bool = typer.Option(False, "--allow-other-panel",
                                           help="Sweep --candles of another kind than the "
                                           "agents trained on (synthetic vs exchange); "
                                           "refused without it."),
    yes: bool = typer.Option(False, "--yes", help="Sweep more than 1,000 shifts."),
) -> None:
    """Evaluate trained agents or any strategies (--strategy) on bars shifted by k
    minutes (no retraining; a strategy is fitted once on the unshifted training bars):
    Fig. 1."""
    from tradelab.errors import ConfigError

    if run is not None and strategy:
        raise ConfigError("tradelab shift: give an experiment folder --run RUN or --strategy "
                          "SPEC, not both (sweep the agents of one experiment, or any "
                          "strategies)")
    if strategy:
        if workers != 1:
            raise ConfigError("--workers runs several agents of an experiment at once; with "
                              "--strategy the strategies are swept in this process: leave "
                              "out --workers")
        _strategy_sweep(strategy, param, shifts, period, features,
                        None if synthetic is None else str(synthetic), candles, out,
                        allow_other_panel, yes)
        return
    for given, option in ((param, "--param"), (features, "--features"),
                          (synthetic, "--synthetic")):
        if given:
            raise ConfigError(f"{option} goes with --strategy: an experiment's agents are "
                              "swept on their own data (or --candles)")
    run = run if run is not None else Path("runs/experiment")
    _sweep(run, shifts, period, workers, candles, out, allow_other_panel, yes)
    print_next(result_console(), next_command("dashboard", str(run)))


def _strategy_sweep(specs: list[str], param: list[str] | None, shifts: str,
                    period: str | None, features: Path | None, synthetic: str | None,
                    candles: Path | None, out: Path | None, allow_other_panel: bool,
                    yes: bool) -> None:
    """`tradelab shift --strategy ...`: load, sweep, print (shift_command)."""
    from tradelab.cleanup import removed_on_failure
    from tradelab.experiments.trading.strategy_eval import (
        data_of,
        default_out,
        load_strategies,
        method_names,
        refuse_other_strategies,
    )
    from tradelab.experiments.trading.strategy_shift import run_strategy_shift
    from tradelab.paths import check_writable_folder
    from tradelab.strategy_loading import strategy_record

    ks = checked_shifts(shifts, yes)
    if period is not None:
        from tradelab.items import parse_period

        parse_period(period)
    if candles is not None and not Path(candles).is_dir():
        raise FileNotFoundError(f"no candle store at {candles}: import candles (tradelab data "
                                "import / download) or leave out --candles")
    if out is not None:
        check_writable_folder(out, "--out")
    panel_stats = None
    if features is not None:
        from data_pipeline.panel import panel_path
        from tradelab.provenance import panel_stats_near

        panel_stats = panel_stats_near(panel_path(features))
    strategies = load_strategies(specs, parse_params(param), "shift",
                                 allow_other_panel=allow_other_panel, panel_stats=panel_stats)
    data = (None if candles is not None and features is None and synthetic is None
            else data_of(features, synthetic))
    folder = out if out is not None else default_out("shift", method_names(strategies))
    refuse_other_strategies(folder, [strategy_record(s) for s in strategies])
    t0 = time.perf_counter()
    with removed_on_failure(folder), progress() as bar:
        task = bar.add_task(f"shift sweep ({len(set(ks) | {0})} shifts, batched)",
                            total=len(strategies), info="")
        summary = run_strategy_shift(
            strategies, ks, folder, data, candles, period,
            progress=lambda i, n, name: bar.update(task, total=n, completed=i, info=name))
    console.print(f"shift sweep done in {time.perf_counter() - t0:.1f} s")
    _print_shift(summary, folder)
    print_next(result_console(), next_command("dashboard", str(folder)))


def _dashboard(run_dir: Path, out: Path | None, check: bool, window: str | None = None,
               features: Path | None = None) -> Path:
    from dashboards.run_page import SCREENSHOT_NAME, build_dashboard
    from tradelab.experiments.trading.train_eval import evaluate_train_run, is_train_run
    from tradelab.items import parse_period

    con = result_console()
    span = parse_period(window, "--window")
    if is_train_run(run_dir):  # the checkpoint's backtests first, so the page has them
        con.print(f"backtesting the checkpoint of {run_dir} on its train and test split")
        evaluate_train_run(run_dir, features)
    page = build_dashboard(run_dir, out, window=span)
    con.print(f"dashboard: {page.resolve()} ({page.stat().st_size / 1e6:.1f} MB, "
              "self-contained, works offline)")
    if check:
        from dashboards.browser import check_page, screenshot

        result = check_page(page)
        if not result.ok:
            con.print(f"[bold red]page check failed:[/] {result.rendered}/{result.figures} "
                      f"figures rendered, errors: {result.errors or 'none'}")
            raise typer.Exit(1)
        png = screenshot(page, Path(run_dir) / SCREENSHOT_NAME)
        con.print(f"checked in headless Chromium: {result.figures} figures rendered, no "
                  f"JavaScript errors; screenshot {png}")
    return page


def dashboard_command(
    run_dir: Path = typer.Argument(..., help="An experiment, train run, backtest result, "
                                   "comparison (tradelab compare) or CartPole grid "
                                   "folder."),
    out: Path | None = typer.Option(None, "--out", help="HTML file, or a folder to put "
                                    "dashboard.html in (default: RUN_DIR/dashboard.html)."),
    check: bool = typer.Option(False, "--check", help="Open the page in headless Chromium: "
                               "fail on JavaScript errors, save RUN_DIR/dashboard.png."),
    window: str | None = typer.Option(None, "--window", help="Bars of the trades chart "
                                      "(candles and entry/exit markers): START..END (UTC "
                                      "dates); default the last week."),
    features: Path | None = typer.Option(None, "--features", help="A train run: the folder "
                                         "of panels it trained on (default: the panel path "
                                         "its checkpoint records)."),
) -> None:
    """Write the interactive HTML page of a result folder (from result files only; a train
    run's checkpoint is backtested into it first)."""
    _dashboard(run_dir, out, check, window, features)


def demo_command(
    out: Path = typer.Option(Path("runs/demo"), "--out", help="Demo folder."),
    preset: DemoPreset = typer.Option(DemoPreset.DEMO, "--preset", help="Synthetic market: "
                                      "demo (6 pairs, 9 months), small (6 pairs, 6 months) "
                                      "or tiny (4 pairs, 60 days)."),
    seeds: str = typer.Option("0,1", "--seeds", help="Training seeds per method."),
    epochs: int = typer.Option(DEMO_EPOCHS, "--epochs", callback=int_range(1, MAX_EPOCHS),
                               help="Epochs per run."),
    shifts: str = typer.Option("-15..15", "--shifts", help="Shifts of the sweep (minutes)."),
    workers: int | None = workers_option(),
    check: bool = typer.Option(False, "--check", help="Check the page in headless Chromium "
                               "and save a screenshot."),
    yes: bool = yes_option(),
) -> None:
    """The whole pipeline on the SYNTHETIC market, offline, in a few minutes.

    Features, training of PPO-LSTM (lambda 0) and PPO-LSTM contractive (lambda 0.3),
    backtests, the shift sweep and the dashboard."""
    from tradelab.cleanup import removed_on_failure
    from tradelab.experiments.trading.inputs import demo_config
    from tradelab.paths import check_writable_folder
    from tradelab.sizes import check_grid_memory

    t0 = time.perf_counter()
    seed_list = grid_seeds(seeds, list(DEMO_LAMBDAS), "0,0.3", yes)  # before the features
    ks = checked_shifts(shifts, yes)
    cfg = demo_config()
    check_writable_folder(out, "--out")
    check_grid_memory(cfg, len(DEMO_LAMBDAS) * len(seed_list), "local", workers,
                      population=True)  # the demo trains populations (the default)
    with removed_on_failure(out):  # every option was checked before the features are written
        page = _demo(out, str(preset), shifts, ks, seed_list, epochs, workers, check, cfg, yes)
    result_console().print(f"[bold green]demo done in {time.perf_counter() - t0:.0f} s.[/] "
                           f"Open {page.resolve()}")


def _demo(out: Path, preset: str, shifts: str, ks: list[int], seed_list: list[int],
          epochs: int, workers: int | None, check: bool, cfg, yes: bool) -> Path:
    """The demo's four steps (:func:`demo_command`), into ``out``; the dashboard page."""
    from tradelab.experiments.trading.grid import ExperimentSpec
    from tradelab.experiments.trading.inputs import demo_features

    con = result_console()
    con.print(f"[bold yellow]SYNTHETIC[/] demo on preset '{preset}': nothing is downloaded")
    t1 = time.perf_counter()
    data, built = demo_features(out / "features", preset, ks)
    con.print(f"1. features: {len(set(ks) | {0})} shifted hourly panels from 1-minute "
              f"candles in {time.perf_counter() - t1:.1f} s -> {out / 'features'}" if built
              else f"1. features: reusing {out / 'features'}")
    spec = ExperimentSpec(config=cfg.to_dict(), lambdas=list(DEMO_LAMBDAS), seeds=seed_list,
                          epochs=epochs, data=data)
    con.print("2. training + backtests")
    table = _run_grid(spec, out, "local", workers, None)
    _print_table(table, out, True)
    con.print("3. shift sweep")
    _sweep(out, shifts, None, yes=yes)
    con.print("4. dashboard")
    return _dashboard(out, None, check)


def register(app: typer.Typer) -> None:
    """Add experiment, shift, dashboard and demo to the root app."""
    app.command("experiment")(experiment_command)
    app.command("shift")(shift_command)
    app.command("dashboard")(dashboard_command)
    app.command("demo")(demo_command)
