"""`tradelab bakeoff`: every regularizer of a list against the baseline PPO, strengths and
epochs chosen on an inner validation window, reported on walk-forward folds after it
(:mod:`tradelab.experiments.trading.bakeoff`; docs/regularizers.md, "The bake-off")."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import typer

from tradelab.commands._common import (
    EpochCounter,
    GridProgress,
    console,
    parse_seeds,
    print_backend,
    progress,
    result_console,
    set_option,
    train_config,
)
from tradelab.commands.checks import int_range
from tradelab.commands.choices import Costs, Device, Engine
from tradelab.commands.hints import next_command, print_next
from tradelab.commands.options import (
    address_option,
    device_option,
    engine_option,
    population_option,
    workers_option,
    yes_option,
)

# Keys the bake-off sets per run: --set may not change them.
FIXED_KEYS = {"ppo.lam": "--member / --strengths (and the choice)",
              "ppo.seed": "--select-seeds / --seeds",
              "ppo.epochs": "--epochs (the selection's) and the choice",
              "ppo.regularizer": "--member", "run.eval_every": "--eval-every"}
# The [env] keys a --costs preset sets.
COST_KEYS = ("commission", "half_spread_bp", "range_spread", "short_rate", "long_rate")

MEMBER_HELP = ("A member, KIND[:KEY=VALUE,...][@L1,L2,...] (repeatable): a regularizer kind "
               "and its ppo.regularizer options, e.g. contractive:target=z, "
               "sa_ppo:pgd_steps=2, input_noise@0.05,0.1,0.3; @ gives its strengths "
               "(ppo.lam). Default: the 13 members of docs/regularizers.md. The baseline "
               "(lambda 0) is always in.")


@dataclass
class _RunEpochs(EpochCounter):
    """An :class:`EpochCounter` whose runs have budgets of their own (the report's runs
    train the epochs their member chose)."""

    budgets: dict[str, int] = field(default_factory=dict)

    @property
    def total(self) -> int:
        return sum(self.budgets.values())

    def run_epochs(self, name: str) -> int:
        from tradelab.runner import DONE

        cap = self.budgets[name]
        folder = Path(self.runs_dir) / name
        if (folder / DONE).exists():
            return cap
        return min(cap, self._rows(folder / "metrics.csv", name))


class _PhaseBars:
    """One epochs bar per phase (selection, report) under one progress display, polled
    every second while the workers train."""

    def __init__(self, bar):
        self.bar, self.current = bar, None
        self._stop = threading.Event()
        self._poller = threading.Thread(target=self._poll, name="bakeoff-progress",
                                        daemon=True)
        self._poller.start()

    def _poll(self) -> None:
        while not self._stop.wait(1.0):
            if self.current is not None:
                self.current.refresh()

    def on_phase(self, phase: str, jobs: list, runs_dir: Path) -> None:
        from tradelab.runner import is_done

        if self.current is not None:
            self.current.refresh()
        budgets = {j.name: int(j.kwargs["epochs"]) for j in jobs}
        grid = GridProgress(self.bar, self.bar.add_task(f"{phase} epochs", total=None,
                                                        info=""), runs_dir, 1)
        grid.start([j.name for j in jobs], sum(is_done(runs_dir, j) for j in jobs))
        grid.counter = _RunEpochs(runs_dir, [j.name for j in jobs], 1, budgets=budgets)
        console.print(f"{phase}: {len(jobs)} runs, {sum(budgets.values()):,} agent-epochs "
                      f"-> {runs_dir}")
        self.current = grid
        grid.refresh()

    def on_done(self, job, result: dict) -> None:
        if self.current is not None:
            self.current.on_done(job, result)

    def close(self) -> None:
        self._stop.set()
        self._poller.join()
        if self.current is not None:
            self.current.refresh()


def _with_costs(cfg, costs: Costs | None, sets: list[str] | None):
    """``cfg`` trained and evaluated under the cost preset ``costs`` (its [env] cost keys;
    the return reading kept)."""
    import dataclasses

    from backtests.costs import CostModel
    from tradelab.errors import ConfigError

    if costs is None:
        return cfg
    given = [s for s in sets or () if s.split("=", 1)[0].strip() in
             {f"env.{k}" for k in COST_KEYS}]
    if given:
        raise ConfigError(f"--costs {costs} sets the [env] costs; --set {given[0]} does too: "
                          "leave out one of the two")
    model = dataclasses.asdict(CostModel.preset(str(costs), cfg.env.cost_model.returns))
    return dataclasses.replace(cfg, env=cfg.env.with_table({k: model[k] for k in COST_KEYS},
                                                           "--costs"))


def _refuse_regularizer_sets(sets: list[str] | None) -> None:
    """The members set ``[ppo.regularizer]``: a ``--set ppo.regularizer.KEY`` would be
    overwritten by each member's, so it is one line instead."""
    from tradelab.errors import ConfigError

    for item in sets or ():
        name = str(item).split("=", 1)[0].strip()
        if name.startswith("ppo.regularizer.") and name != "ppo.regularizer.coef":
            raise ConfigError(f"--set {item}: ppo.regularizer is set by --member; write the "
                              "option into the member, e.g. -m contractive:target=z")


def _data(candles: Path | None, synthetic: str | None) -> dict:
    from tradelab.experiments.trading.inputs import walkforward_data

    return walkforward_data(candles, synthetic)


def print_bakeoff(summary: dict, out: Path) -> None:
    """The report table: per member its choice, the stitched test PnL and the difference to
    the baseline with its interval and P(better)."""
    from rich.table import Table

    from backtests.stats import format_mean_std as _pm
    from backtests.stats import paired_text

    con = result_console()
    t = Table(title=("SYNTHETIC data - " if summary.get("synthetic") else "")
              + "bake-off: out-of-sample test PnL (mean ± std over seeds)")
    heads = [f["name"] for f in summary["folds"]]
    for col in ("member", "lam", "epochs", *heads, "stitched", "- baseline [95 % CI]",
                "P(better)", "paired [95 % CI] (+/-/=)"):
        t.add_column(col, justify="left" if col == "member" else "right")
    for m in summary["members"]:
        st = m["stitched"]
        c = st.get("vs_baseline") or {}
        diff = ("" if c.get("diff_of_means") is None else
                f"{c['diff_of_means']:+.3f} [{c['bootstrap']['low']:+.3f}, "
                f"{c['bootstrap']['high']:+.3f}]")
        pb = "" if c.get("prob_improvement") is None else f"{c['prob_improvement']:.2f}"
        t.add_row(m["label"], f"{m['chosen']['lam']:g}", str(m["chosen"]["epochs"]),
                  *(_pm(f["test_pnl"]) for f in m["folds"]), _pm(st["test_pnl"]), diff, pb,
                  "" if "vs_baseline_paired" not in st else paired_text(st["vs_baseline_paired"]))
    con.print(t)
    con.print(f"{summary['units']['test_pnl']}. paired: the member minus the baseline on "
              "the same seed, mean over the seeds (+/-/=: seeds above, below, equal). "
              f"{summary['holdout']}. Files: "
              f"{out}/bakeoff.md, bakeoff_summary.json, bakeoff_runs.parquet, "
              "bakeoff_candidates.parquet, bakeoff_selection.parquet")


def bakeoff_command(
    member: list[str] | None = typer.Option(None, "--member", "-m", help=MEMBER_HELP),
    strengths: list[str] | None = typer.Option(
        None, "--strengths", metavar="KIND=L1,L2,...", help="The strengths (ppo.lam) of "
        "every member of KIND written without @ (repeatable), e.g. --strengths "
        "contractive=0.01,0.1,1; default: the table of docs/regularizers.md."),
    candles: Path | None = typer.Option(None, "--candles", help="Candle store of the bars "
                                        "(1h, or finer candles resampled); default "
                                        "$TRADELAB_DATA/store."),
    synthetic: str | None = typer.Option(None, "--synthetic", help="Run on the synthetic "
                                         "market instead: tiny, small, demo or full."),
    val_start: str = typer.Option("2019-03-15", "--val-start", help="Start of the inner "
                                  "validation window (UTC date), where strengths and "
                                  "epochs are chosen."),
    val_end: str = typer.Option("2020-03-15", "--val-end", help="Its end (exclusive); the "
                                "report folds' test windows start at or after it."),
    report_end: str = typer.Option("2021-03-15", "--report-end", help="End of the last "
                                   "report fold (exclusive, UTC date)."),
    holdout_from: str | None = typer.Option(None, "--holdout-from", help="No bar opening "
                                            "at or after this date is loaded (default: "
                                            "--report-end)."),
    train: str = typer.Option("18M", "--train", help="Training window before the "
                              "validation window and before each report fold: 18M "
                              "(months), 90D, 2W, 36h."),
    test: str = typer.Option("6M", "--test", help="Report folds' test window."),
    step: str = typer.Option("6M", "--step", help="Distance between report folds "
                             "(>= --test)."),
    anchored: bool = typer.Option(False, "--anchored", help="Every training window starts "
                                  "at the data's first bar (default: rolling windows of "
                                  "--train)."),
    folds: int | None = typer.Option(None, "--folds", callback=int_range(1, 10**6),
                                     help="Keep the last N report folds."),
    config: Path | None = typer.Option(None, "--config", help="TOML training config "
                                       "(default: the shipped paper config)."),
    sets: list[str] | None = set_option(),
    costs: Costs | None = typer.Option(None, "--costs", help="Train and evaluate every run "
                                       "under this cost preset: paper, binance-spot (10 bp "
                                       "taker + 2 % of the bar's range) or zero (default: "
                                       "the config's env table)."),
    epochs: int = typer.Option(100, "--epochs", callback=int_range(1, 10**7),
                               help="The selection's epochs per run: the most a member "
                               "can choose."),
    eval_every: int = typer.Option(25, "--eval-every", callback=int_range(1, 10**7),
                                   help="Epochs between the selection's validation "
                                   "evaluations (the epochs a member can choose)."),
    select_seeds: str = typer.Option("0-1", "--select-seeds", help="The selection's seeds: "
                                     "0-1 or 0,1."),
    seeds: str = typer.Option("0-4", "--seeds", help="The report's seeds: 0-4 or 0,1,2."),
    min_train_bars: int = typer.Option(720, "--min-train-bars", callback=int_range(2, 10**9),
                                       help="Available training bars a pair needs in a "
                                       "window."),
    engine: Engine = engine_option(),
    address: str | None = address_option(),
    workers: int | None = workers_option(),
    population: bool = population_option(),
    device: Device = device_option(),
    out: Path = typer.Option(Path("runs/bakeoff"), "--out", help="Bake-off folder; rerun "
                             "with the same options to resume."),
    yes: bool = yes_option("Run a bake-off of more than 1,000 runs (selection + report)."),
) -> None:
    """The regularizer bake-off: strengths and epochs chosen on an inner validation window,
    every member and the baseline reported on the walk-forward folds after it, with
    bootstrap intervals and P(better) (resumable)."""
    from tradelab.cleanup import removed_on_failure
    from tradelab.errors import ConfigError
    from tradelab.experiments.trading.bakeoff import BakeoffSpec, build_panels, run_bakeoff
    from tradelab.experiments.trading.bakeoff_members import parse_members
    from tradelab.experiments.trading.grid import check_device
    from tradelab.paths import check_writable_folder
    from tradelab.sizes import check_grid, check_grid_memory, count_seeds

    engine = str(engine)  # type: ignore[assignment]  # the enum's value from here on
    n_sel, n_rep = count_seeds(select_seeds), count_seeds(seeds)
    members = parse_members(member, strengths)
    if n_sel is not None and n_rep is not None:  # a typo such as 0-10**8 before its list
        check_grid(n_sel * sum(len(m.strengths) for m in members) + n_rep * len(members),
                   f"--select-seeds {select_seeds!r} x strengths + --seeds {seeds!r} x "
                   "members x folds", yes, lower="--seeds, --select-seeds or --member")
    sel_list = parse_seeds(select_seeds, "--select-seeds")
    seed_list = parse_seeds(seeds, "--seeds")
    data = _data(candles, synthetic)
    _refuse_regularizer_sets(sets)
    cfg = _with_costs(train_config(config, sets, fixed=FIXED_KEYS), costs, sets)
    check_device(str(device), population)
    check_writable_folder(out, "--out")
    spec = BakeoffSpec(config=cfg.to_dict(), members=[m.to_dict() for m in members],
                       select_seeds=sel_list, seeds=seed_list, epochs=epochs,
                       eval_every=eval_every, val_start=val_start, val_end=val_end,
                       train=train, test=test, step=step, anchored=anchored, folds=folds,
                       report_end=report_end,
                       holdout_from=holdout_from if holdout_from is not None else report_end,
                       data=data, min_train_bars=min_train_bars)
    t0 = time.perf_counter()
    built = build_panels(spec)  # the windows fit the data before anything is written
    n_folds = len(built["folds"])
    n_runs = spec.n_selection_runs() + spec.n_report_runs(n_folds)
    check_grid(n_runs, f"{spec.n_selection_runs():,} selection runs + "
               f"{spec.n_report_runs(n_folds):,} report runs", yes,
               lower="--seeds, --select-seeds or --member")
    check_grid_memory(cfg, max(spec.n_selection_runs(), spec.n_report_runs(n_folds)), engine,
                      workers, population)
    if not built["folds"]:  # report_folds refuses this; a guard for the count above
        raise ConfigError("no report fold")
    how = f"as populations on {device}" if population else "one process per run"
    console.print(f"bake-off: {len(members) - 1} members + baseline; selection "
                  f"{spec.n_selection_runs()} runs x {epochs} epochs (validation "
                  f"{val_start} .. {val_end}, every {eval_every} epochs), report "
                  f"{spec.n_report_runs(n_folds)} runs ({n_folds} folds x seeds "
                  f"{seed_list}); engine {engine}, {how} -> {out}")
    console.print(f"{len(built['dropped'])} fold(s) before --val-end left out; no bar at "
                  f"or after {spec.holdout_from} loaded (last bar {built['last_bar'][:16]})")
    print_backend(cfg.ppo.backend)
    import torch

    torch.set_num_threads(1)
    with removed_on_failure(out), progress(eta=True) as bar:
        bars = _PhaseBars(bar)
        try:
            summary = run_bakeoff(spec, out, engine, workers, address, bars.on_phase,
                                  bars.on_done, built, population, str(device))
        finally:
            bars.close()
    console.print(f"bake-off done in {time.perf_counter() - t0:.1f} s")
    print_bakeoff(summary, out)
    print_next(result_console(), next_command("dashboard", str(out)))


def register(app: typer.Typer) -> None:
    """Add bakeoff to the root app."""
    app.command("bakeoff")(bakeoff_command)
