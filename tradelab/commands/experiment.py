"""`tradelab experiment` (Table I across seeds), `tradelab shift` (temporal-shift sweep),
`tradelab dashboard` (self-contained HTML page) and `tradelab demo` (all of it, offline)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import typer

from tradelab.commands.checks import MAX_EPOCHS, MAX_WORKERS, int_range
from tradelab.commands.checks import seed as seed_option
from tradelab.commands.choices import DemoPreset, Engine, Preset, Returns
from tradelab.commands.hints import next_command, print_next

# The demo's training budget (everything else: the shipped paper config). The paper's
# lr 5e-5 over 2000 epochs is hours of CPU; lr 2e-3 with 16 envs x 128 bars learns the
# synthetic market's planted momentum in a few dozen epochs (tests/test_ppo.py measures it).
DEMO_PPO = {"n_envs": 16, "minibatch_envs": 8, "rollout_len": 128, "ppo_passes": 4,
            "lr": 2e-3}
DEMO_ENV = {"episode_length": 128}
DEMO_EPOCHS = 30


def _console():
    from rich.console import Console

    out = Console()
    return out if out.is_terminal else Console(width=200)


def _progress(eta: bool = False):
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    from tradelab.logs import console

    columns = [TextColumn("{task.description}"), BarColumn(bar_width=24 if eta else 40),
               MofNCompleteColumn(), TextColumn("{task.fields[info]}"), TimeElapsedColumn()]
    if eta:
        columns += [TextColumn("ETA"), TimeRemainingColumn(elapsed_when_finished=False)]
    return Progress(*columns, console=console, transient=False)


def _seeds(text: str) -> list[int]:
    from tradelab.commands.cartpole import parse_seeds

    return parse_seeds(text)


def _lambdas(text: str) -> list[float]:
    from tradelab.commands.cartpole import parse_lambdas

    return parse_lambdas(text)


YES_HELP = "Run a grid of more than 1,000 runs (a guard against a typo such as 0-100000)."


def _grid_seeds(seeds: str, lams: list[float], lambdas: str, yes: bool,
                per_seed: int = 1, per_seed_name: str = "") -> list[int]:
    """The seeds of ``--seeds``, after the grid's size (``per_seed`` runs per seed and
    lambda, e.g. folds) is checked from the range bounds: a typo such as 0-100000000 is
    refused before a list of its seeds exists (:func:`tradelab.sizes.check_grid`)."""
    from tradelab.sizes import check_grid, count_seeds

    n = count_seeds(seeds)
    if n is not None:
        check_grid(n * len(lams) * per_seed, f"--seeds {seeds!r} x --lambdas {lambdas!r}"
                   + (f" x {per_seed_name}" if per_seed_name else ""), yes,
                   lower="--seeds or the folds (--folds N, a longer --step)"
                   if per_seed_name else None)
    return _seeds(seeds)


def _check_run_memory(config: dict, n_runs: int, engine: str, workers: int | None) -> None:
    """Refuse a grid whose runs at once (the local pool's processes) need more memory
    than this machine has (:func:`tradelab.sizes.check_train_memory`), before any file."""
    import os

    from tradelab.config import TrainConfig
    from tradelab.sizes import check_train_memory

    at_once = 1 if engine == "ray" else max(1, min(workers or os.cpu_count() or 1, n_runs))
    how = f"--workers {workers}" if workers else f"--workers default: all {at_once} cores"
    check_train_memory(TrainConfig.from_dict(config), runs_at_once=at_once, how=how)


def _data_spec(features: Path | None, synthetic: str | None, synth_seed: int) -> dict:
    from dataclasses import asdict

    from data_pipeline.panel import panel_path
    from tradelab.errors import ConfigError
    from tradelab.experiments.trading.data import DataSpec
    from tradelab.paths import default_features

    if features is not None and synthetic is not None:
        raise ConfigError("give either --features DIR or --synthetic PRESET, not both")
    if synthetic is not None:
        from data_pipeline.synthetic import PRESETS

        if synthetic not in PRESETS:
            raise ConfigError(f"--synthetic {synthetic!r}: use one of {', '.join(PRESETS)}")
        return asdict(DataSpec(kind="synthetic", preset=synthetic, seed=synth_seed))
    feat = features if features is not None else default_features()
    if not panel_path(feat).exists():
        build = next_command("data", "build", "--all-shifts", out=features)
        raise FileNotFoundError(
            f"no market panel at {panel_path(feat)}: build one (`tradelab data synth` then "
            f"`{build}`), point --features at it, or run on the synthetic market with "
            "--synthetic demo")
    return asdict(DataSpec(kind="features", features=str(feat.resolve())))


def _train_config(config: Path | None, demo: bool = False,
                  returns: str | None = None) -> dict:
    import dataclasses

    from tradelab.config import load_train_config

    cfg = load_train_config(config)
    if returns is not None:  # --returns overrides the config's [env] returns
        cfg = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, returns=str(returns)))
    if demo:
        cfg = dataclasses.replace(
            cfg, ppo=dataclasses.replace(cfg.ppo, **DEMO_PPO),  # type: ignore[arg-type]  # DEMO_PPO names numeric fields
            env=dataclasses.replace(cfg.env, **DEMO_ENV),  # type: ignore[arg-type]  # DEMO_ENV an int field
            run=dataclasses.replace(cfg.run, eval_every=0, checkpoint_every=10))
    return cfg.to_dict()


def _run_grid(spec, out: Path, engine: str, workers: int | None, address: str | None):
    import torch

    from tradelab.experiments.trading.grid import run_experiment
    from tradelab.logs import console
    from tradelab.provenance import backend_line, backend_record

    torch.set_num_threads(1)
    n = len(spec.lambdas) * len(spec.seeds)
    epochs = spec.epochs or spec.config["ppo"]["epochs"]
    console.print(f"experiment: {n} runs (lambdas {spec.lambdas} x seeds {spec.seeds}), "
                  f"{epochs} epochs each, engine {engine} -> {out}")
    console.print(backend_line(backend_record(spec.config["ppo"].get("backend", "auto"))),
                  markup=False, highlight=False)
    import threading

    from tradelab.commands._common import EpochCounter
    from tradelab.runner import is_done

    jobs = spec.jobs()
    counter = EpochCounter(out / "runs", [j.name for j in jobs], int(epochs))
    with _progress(eta=True) as bar:
        # Epochs done across all workers (their metrics.csv rows), polled while they train.
        finished: dict[str, Any] = {"n": sum(is_done(out / "runs", j) for j in jobs), "last": ""}
        task = bar.add_task("epochs", total=counter.total, completed=counter.done(), info="")
        stop, lock = threading.Event(), threading.Lock()

        def refresh():
            with lock:  # the poller and on_done (the runner's thread) both refresh
                bar.update(task, completed=counter.done(),
                           info=f"{finished['n']}/{n} runs {finished['last']}".rstrip())

        def poll():
            while not stop.wait(1.0):
                refresh()

        def on_done(job, result):
            r = result["result"]
            finished["n"] += 1
            finished["last"] = (f"· {job.name} test {r['test_pnl']:+.3f}"
                                if r.get("test_pnl") is not None else f"· {job.name}")
            refresh()

        refresh()
        poller = threading.Thread(target=poll, name="epoch-progress", daemon=True)
        poller.start()
        try:
            return run_experiment(spec, out, engine=engine, workers=workers,
                                  address=address, on_done=on_done)
        finally:
            stop.set()
            poller.join()
            refresh()


def _print_table(table: dict, out: Path, synthetic: bool, name: str = "table1") -> None:
    from rich.table import Table

    from backtests.table_one import _shares
    from dashboards.run_page import _fmt

    on = f" on {table['returns']} returns" if table.get("returns") else ""
    t = Table(title=("SYNTHETIC data - " if synthetic else "")
              + f"Table I: Eq. 6 PnL{on} across seeds")
    for col in ("method", "seeds", "train PnL", "test PnL", "test Sharpe", "test max DD (PnL)",
                "test trades (round trips)", "test flip rate", "test L/S/F %", "|z|", "entropy",
                "pen/loss", "pen/actor"):
        t.add_column(col, justify="left" if col == "method" else "right")
    for m in table["methods"]:
        s, d = m["test"], m.get("diagnostics", {})
        t.add_row(m["method"], str(len(m["seeds"])), _fmt(m["train_pnl"]), _fmt(m["test_pnl"]),
                  _fmt(s["sharpe"], 2), _fmt(s["max_drawdown"]), _fmt(s["n_trades"], 0),
                  _fmt(s["flip_rate"], 4), _shares(s), _fmt(d.get("z_abs")),
                  _fmt(d.get("entropy")), _fmt(d.get("penalty_ratio"), 4),
                  _fmt(d.get("penalty_actor_ratio"), 3))
    for r in table.get("references", []):
        s = r["test"]
        t.add_row(r["method"], "-", _fmt({"mean": r["train"].get("total_pnl")}),
                  _fmt({"mean": s.get("total_pnl")}), _fmt({"mean": s.get("sharpe")}, 2),
                  _fmt({"mean": s.get("max_drawdown")}), _fmt({"mean": s.get("n_trades")}, 0),
                  _fmt({"mean": s.get("flip_rate")}, 4), _shares(s), "-", "-", "-", "-",
                  style="dim")
    con = _console()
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
    con.print(f"table: {out / (name + '.md')} and {out / (name + '.json')}")


def experiment_command(
    config: Path | None = typer.Option(None, "--config", help="TOML training config "
                                       "(default: the shipped paper config)."),
    seeds: str = typer.Option("0-4", "--seeds", help="Seeds: a range 0-4 or a list 0,1,2."),
    lambdas: str = typer.Option("0,0.3", "--lambdas", help="Contractive weights; 0 = "
                                "baseline PPO."),
    epochs: int | None = typer.Option(None, "--epochs", callback=int_range(1, MAX_EPOCHS),
                                      help="Epochs per run "
                                      "(default: the config's: 150, chosen on validation; "
                                      "the paper's 2000)."),
    features: Path | None = typer.Option(None, "--features", help="Folder of built panels "
                                         "(default: $TRADELAB_DATA/features)."),
    synthetic: Preset | None = typer.Option(None, "--synthetic", help="Run on the synthetic "
                                         "market instead: tiny, small, demo or full."),
    synth_seed: int = typer.Option(0, "--synthetic-seed", callback=seed_option,
                                   help="Seed of the synthetic "
                                   "market."),
    engine: Engine = typer.Option(Engine.LOCAL, "--engine", help="local (process pool) or "
                                  "ray."),
    address: str | None = typer.Option(None, "--address", help="Ray cluster address "
                                       "(default: a local Ray instance)."),
    workers: int | None = typer.Option(None, "--workers", callback=int_range(1, MAX_WORKERS),
                                       help="Local processes "
                                       "(default: all cores)."),
    out: Path = typer.Option(Path("runs/experiment"), "--out", help="Experiment folder; "
                             "rerun with the same options to resume."),
    returns: Returns | None = typer.Option(None, "--returns", help="Eq. 6's return in the "
                                           "reward and every backtest: log or simple "
                                           "(default: the config's env.returns, log)."),
    report_returns: list[Returns] | None = typer.Option(
        None, "--report-returns", help="Also tabulate the same agents' positions under this "
        "reading of Eq. 6's return (repeatable): table1-<reading>.md, nothing retrained."),
    yes: bool = typer.Option(False, "--yes", help=YES_HELP),
) -> None:
    """Train every (lambda, seed), backtest train and test, write Table I (resumable)."""
    from tradelab.errors import ConfigError
    from tradelab.experiments.trading.grid import ExperimentSpec

    engine, synthetic = str(engine), None if synthetic is None else str(synthetic)  # type: ignore[assignment]  # the enums' values from here on
    if engine == "ray":
        import importlib.util

        if importlib.util.find_spec("ray") is None:
            raise ConfigError("--engine ray needs Ray: pip install 'tradelab[ray]' (or use "
                              "--engine local)")
    lams = _lambdas(lambdas)  # bad lists and absurd grids fail before any file
    seed_list = _grid_seeds(seeds, lams, lambdas, yes)
    from tradelab.paths import check_writable_folder

    check_writable_folder(out, "--out")  # a file or read-only folder: before any training
    data = _data_spec(features, synthetic, synth_seed)
    train_config = _train_config(config, returns=returns)
    _check_run_memory(train_config, len(lams) * len(seed_list), engine, workers)
    spec = ExperimentSpec(config=train_config, lambdas=lams,
                          seeds=seed_list,
                          epochs=epochs, data=data)
    from tradelab.commands.cleanup import removed_on_failure

    with removed_on_failure(out):  # a failure before any run trained leaves no folder
        table = _run_grid(spec, out, engine, workers, address)
    from dashboards.result_files import experiment_is_synthetic
    from tradelab.experiments.trading.grid import retabulate

    _print_table(table, out, experiment_is_synthetic(out))
    for other in dict.fromkeys(str(r) for r in report_returns or ()):
        if other != table.get("returns"):
            _print_table(retabulate(out, other), out, experiment_is_synthetic(out),
                         f"table1-{other}")
    print_next(_console(), next_command("shift", run=out), next_command("dashboard", str(out)))


def _print_shift(summary: dict, out: Path) -> None:
    from rich.table import Table

    t = Table(title=("SYNTHETIC data - " if summary.get("synthetic") else "")
              + f"shift sweep {summary['shifts'][0]:+d}..{summary['shifts'][-1]:+d} min")
    for col in ("method", "split", "mean PnL over shifts", "std across shifts",
                "range across shifts", "position changes"):
        t.add_column(col, justify="left" if col in ("method", "split") else "right")
    from dashboards.run_page import _stability_rows

    changes = {(m["method"], split): m[split].get("position_change", {}).get(
        "mean_over_shifts") for m in summary["methods"].values() for split in ("train", "test")}
    for row in _stability_rows(summary):
        cells = list(row.values())
        share = changes.get((cells[0], cells[1]))
        t.add_row(*cells, "-" if share is None else f"{100 * share:.1f}%")
    con = _console()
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
    from tradelab.experiments.trading.shift_sweep import SHIFT_DIR, parse_range, run_shift_sweep
    from tradelab.logs import console
    from tradelab.sizes import check_grid, count_range

    n_shifts = count_range(shifts)  # from the bounds: no list of a typo's 10**8 shifts
    if n_shifts is not None:
        check_grid(n_shifts, f"--shifts {shifts!r}", yes, what="shifts")
    ks = parse_range(shifts)
    if out is not None:
        from tradelab.paths import check_writable_folder

        check_writable_folder(out, "--out")
    t0 = time.perf_counter()
    with _progress() as bar:
        task = bar.add_task(f"shift sweep ({len(ks)} shifts, batched)", total=None, info="")

        def progress(i, n, name):
            bar.update(task, total=n, completed=i, info=name)

        summary = run_shift_sweep(run, ks, period, progress=progress, workers=workers,
                                  candles=candles, out=out,
                                  allow_other_panel=allow_other_panel)
    console.print(f"shift sweep done in {time.perf_counter() - t0:.1f} s")
    _print_shift(summary, out if out is not None else run / SHIFT_DIR)
    return summary


def shift_command(
    run: Path = typer.Option(Path("runs/experiment"), "--run", help="Experiment folder."),
    shifts: str = typer.Option("-15..15", "--shifts", help="Shifts in minutes: LOW..HIGH, "
                               "LOW..HIGH:STEP or a list."),
    period: str | None = typer.Option(None, "--period", help="Only bars opening in "
                                      "START..END (UTC dates), e.g. 2021-03-15..2021-06-01."),
    workers: int = typer.Option(1, "--workers", callback=int_range(1, MAX_WORKERS),
                                help="Agents evaluated at once in "
                                "separate processes (each loads the shifted data once; "
                                "pays off for many agents on many cores)."),
    candles: Path | None = typer.Option(None, "--candles", help="Build the shifted bars "
                                        "from this candle store (e.g. 1m or 5m windows), "
                                        "normalised with the agents' own feature "
                                        "statistics; pairs it cannot build at every shift "
                                        "are left out and listed. Default: the "
                                        "experiment's data."),
    out: Path | None = typer.Option(None, "--out", help="Folder of the sweep's files "
                                    "(default: RUN/shift, which the dashboard shows)."),
    allow_other_panel: bool = typer.Option(False, "--allow-other-panel",
                                           help="Sweep --candles of another kind than the "
                                           "agents trained on (synthetic vs exchange); "
                                           "refused without it."),
    yes: bool = typer.Option(False, "--yes", help="Sweep more than 1,000 shifts."),
) -> None:
    """Evaluate the trained agents on bars shifted by k minutes (no retraining): Fig. 1."""
    _sweep(run, shifts, period, workers, candles, out, allow_other_panel, yes)
    print_next(_console(), next_command("dashboard", str(run)))


def _dashboard(run_dir: Path, out: Path | None, check: bool, window: str | None = None,
               features: Path | None = None) -> Path:
    from dashboards.run_page import SCREENSHOT_NAME, build_dashboard
    from tradelab.experiments.trading.shift_sweep import parse_period
    from tradelab.experiments.trading.train_eval import evaluate_train_run, is_train_run

    con = _console()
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
    run_dir: Path = typer.Argument(..., help="An experiment, train run, backtest result or "
                                   "CartPole grid folder."),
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


def _demo_features(out: Path, data: dict, shifts: list[int]) -> Path:
    """All shifted panels of the synthetic market into ``out`` (the `data build` layout)."""
    from data_pipeline.panel import panel_path
    from tradelab.experiments.trading.data import shifted_panels

    for k, panel in shifted_panels(data, shifts).items():
        panel.save(panel_path(out, panel.timeframe, k))
    return out


def demo_command(
    out: Path = typer.Option(Path("runs/demo"), "--out", help="Demo folder."),
    preset: DemoPreset = typer.Option(DemoPreset.DEMO, "--preset", help="Synthetic market: "
                                      "demo (6 pairs, 9 months), small (6 pairs, 6 months) "
                                      "or tiny (4 pairs, 60 days)."),
    seeds: str = typer.Option("0,1", "--seeds", help="Training seeds per method."),
    epochs: int = typer.Option(DEMO_EPOCHS, "--epochs", callback=int_range(1, MAX_EPOCHS),
                               help="Epochs per run."),
    shifts: str = typer.Option("-15..15", "--shifts", help="Shifts of the sweep (minutes)."),
    workers: int | None = typer.Option(None, "--workers", callback=int_range(1, MAX_WORKERS),
                                       help="Processes (default: "
                                       "all cores)."),
    check: bool = typer.Option(False, "--check", help="Check the page in headless Chromium "
                               "and save a screenshot."),
    yes: bool = typer.Option(False, "--yes", help=YES_HELP),
) -> None:
    """The whole pipeline on the SYNTHETIC market, offline, in a few minutes.

    Features, training of PPO-LSTM (lambda 0) and PPO-LSTM contractive (lambda 0.3),
    backtests, the shift sweep and the dashboard."""
    from tradelab.commands.cleanup import removed_on_failure
    from tradelab.experiments.trading.shift_sweep import parse_range
    from tradelab.sizes import check_grid, count_range

    preset = str(preset)  # type: ignore[assignment]  # the enum's value from here on
    t0 = time.perf_counter()
    con = _console()
    seed_list = _grid_seeds(seeds, [0.0, 0.3], "0,0.3", yes)  # before the features
    n_shifts = count_range(shifts)
    if n_shifts is not None:
        check_grid(n_shifts, f"--shifts {shifts!r}", yes, what="shifts")
    ks = parse_range(shifts)
    demo_config = _train_config(None, demo=True)
    from tradelab.paths import check_writable_folder

    check_writable_folder(out, "--out")
    _check_run_memory(demo_config, 2 * len(seed_list), "local", workers)
    with removed_on_failure(out):  # every option was checked before the features are written
        _demo(out, preset, shifts, ks, seed_list, epochs, workers, check, con, t0,
              demo_config, yes)


def _demo(out: Path, preset: str, shifts: str, ks: list[int], seed_list: list[int],
          epochs: int, workers: int | None, check: bool, con, t0: float, demo_config,
          yes: bool) -> None:
    """The demo's four steps (:func:`demo_command`), into ``out``."""
    from dataclasses import asdict

    from tradelab.experiments.trading.data import DataSpec
    from tradelab.experiments.trading.grid import ExperimentSpec

    con.print(f"[bold yellow]SYNTHETIC[/] demo on preset '{preset}': nothing is downloaded")
    feat = out / "features"
    synth = asdict(DataSpec(kind="synthetic", preset=preset))
    from data_pipeline.panel import panel_path

    if not all(panel_path(feat, "1h", k).exists() for k in sorted({0, *ks})):
        t1 = time.perf_counter()
        _demo_features(feat, synth, sorted({0, *ks}))
        con.print(f"1. features: {len(set(ks) | {0})} shifted hourly panels from 1-minute "
                  f"candles in {time.perf_counter() - t1:.1f} s -> {feat}")
    else:
        con.print(f"1. features: reusing {feat}")
    data = asdict(DataSpec(kind="features", features=str(feat.resolve())))
    spec = ExperimentSpec(config=demo_config, lambdas=[0.0, 0.3],
                          seeds=seed_list, epochs=epochs, data=data)
    con.print("2. training + backtests")
    table = _run_grid(spec, out, "local", workers, None)
    _print_table(table, out, True)
    con.print("3. shift sweep")
    _sweep(out, shifts, None, yes=yes)
    con.print("4. dashboard")
    page = _dashboard(out, None, check)
    wall = time.perf_counter() - t0
    con.print(f"[bold green]demo done in {wall:.0f} s.[/] Open {page.resolve()}")


def register(app: typer.Typer) -> None:
    """Add experiment, shift, dashboard and demo to the root app."""
    app.command("experiment")(experiment_command)
    app.command("shift")(shift_command)
    app.command("dashboard")(dashboard_command)
    app.command("demo")(demo_command)
