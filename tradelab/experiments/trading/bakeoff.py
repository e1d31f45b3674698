"""The bake-off (``tradelab bakeoff``): every regularizer of a list of members against the
baseline PPO, with an honest split of the development data.

1. **Selection** on an inner validation window [val_start, val_end): every member at each
   of its strengths (``ppo.lam``) and every ``select_seeds`` seed is trained on the bars
   before val_start (the ``train`` length before it, or all bars from the data's start
   with ``anchored``) for ``epochs`` epochs, its deterministic policy evaluated on the
   window every ``eval_every`` epochs and at the end (its ``validation.csv``:
   :mod:`tradelab.experiments.trading.bakeoff_selection`). Per member the (strength,
   epochs) with the largest mean validation PnL over the seeds is chosen
   (:func:`tradelab.experiments.trading.bakeoff_tables.choose`); the baseline (lambda 0)
   chooses its epochs the same way. Every candidate's score is recorded.
2. **Report** on walk-forward folds (:class:`backtests.walkforward.FoldSpec`, laid out
   back from ``report_end`` by :func:`backtests.walkforward.make_folds`) whose test
   windows start at or after val_end, so their bars took part in no choice (checked: the
   folds that would start earlier are dropped and listed): each member at its chosen
   strength and epochs and the baseline at its chosen epochs, ``seeds`` seeds, every fold
   trained on its own training bars (rolling or anchored as the walk-forward does, each
   fold's panel and feature statistics built by
   :func:`tradelab.experiments.trading.walkforward.fold_panel`).
3. The tables (:mod:`tradelab.experiments.trading.bakeoff_tables`): the selection's
   candidates and choices, per member the test PnL per fold and stitched, its difference
   to the baseline with a bootstrap interval and P(better)
   (:func:`backtests.stats.compare` across seeds), the measured gradient ratio and the
   diagnostics the runs record.

No bar opening at or after ``holdout_from`` is loaded (the candles are read up to it; the
last bar loaded is recorded), and ``report_end`` may not pass it.

A bake-off folder::

    OUT/bakeoff.json                 the spec, the selection window, the report folds (and
                                     those dropped), the holdout and the provenance
    OUT/selection/features/          the selection panel: train before val_start, test =
                                     the inner validation window
    OUT/selection/runs/<member>_lambda<L>_seed<S>/   one run per candidate and seed
                                     (tradelab.experiments.trading.bakeoff_selection:
                                     its validation.csv, no backtest folders)
    OUT/report/folds/foldNN/features/    each report fold's panel
    OUT/report/runs/foldNN_<member>_lambda<L>_epochs<E>_seed<S>/   one run per fold,
                                     member and seed at the member's choice
    OUT/bakeoff_selection.parquet    one row per (member, lambda, evaluated epoch, seed)
    OUT/bakeoff_candidates.parquet   one row per (member, lambda, epoch): the score
    OUT/bakeoff_runs.parquet         one row per (member, fold, seed) of the report
    OUT/bakeoff_summary.json, OUT/bakeoff.md   the tables with their units

Runs go through :func:`tradelab.runner.run_grid` and train as populations
(:func:`tradelab.experiments.trading.grid.population_batching`: the selection's runs share
one panel and epoch count; the report's runs share a fold's panel and their chosen
epochs), so rerunning the same command resumes: finished runs are skipped, an interrupted
one continues from its last checkpoint; a folder holding another spec is refused.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from backtests.json_safe import write_json
from backtests.walkforward import Fold, FoldSpec, make_folds, parse_length
from tradelab.errors import ConfigError
from tradelab.experiments.trading.bakeoff_members import Member

log = logging.getLogger(__name__)

BAKEOFF_FILE = "bakeoff.json"
SELECTION_DIR = "selection"
REPORT_DIR = "report"
RUNS_DIR = "runs"
FEATURES_DIR = "features"
FOLDS_DIR = "folds"
JOB_TARGET = "tradelab.experiments.trading.grid:train_and_evaluate"
# The selection fold's index in its panel's meta (report folds count from 0).
SELECTION_INDEX = -1

# Windows for the development data (bars to 2021-03-14): validation 2019-03-15 ..
# 2020-03-15, report folds in 2020-03-15 .. 2021-03-15, nothing from 2021-03-15 loaded.
DEFAULT_VAL_START = "2019-03-15"
DEFAULT_VAL_END = "2020-03-15"
DEFAULT_REPORT_END = "2021-03-15"


@dataclass
class BakeoffSpec:
    """A bake-off (module docstring).

    Attributes:
        config: the TrainConfig as a dict (``ppo.lam``, ``ppo.seed``, ``ppo.epochs``,
            ``ppo.regularizer`` and ``run.eval_every`` are set per run).
        members: the members (:meth:`Member.to_dict`), the baseline first.
        select_seeds, seeds: the selection's and the report's training seeds.
        epochs: the selection's epochs per run (the most a member can choose).
        eval_every: epochs between the selection's validation evaluations (and at the
            end): the epochs a member can choose are its multiples.
        val_start, val_end: the inner validation window [val_start, val_end) (UTC dates).
        train: the training length before val_start and before each report fold's test
            window (``"18M"``; :func:`backtests.walkforward.parse_length`).
        test, step: the report folds' test length and the distance between them.
        anchored: every training window starts at the data's first bar.
        folds: keep the last N report folds (None: all that start at or after val_end).
        report_end: the end of the last report fold (exclusive, UTC date).
        holdout_from: no bar opening at or after it is loaded (UTC date).
        data: ``{"kind": "candles", "store": DIR, "timeframe": "1h"}`` or
            ``{"kind": "synthetic", "preset": ..., "seed": ..., "signal": ...}``.
        min_train_bars: available training bars a pair needs in a panel.
    """

    config: dict
    members: list[dict]
    select_seeds: list[int] = field(default_factory=lambda: [0, 1])
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2, 3, 4])
    epochs: int = 100
    eval_every: int = 25
    val_start: str = DEFAULT_VAL_START
    val_end: str = DEFAULT_VAL_END
    train: str = "18M"
    test: str = "6M"
    step: str = "6M"
    anchored: bool = False
    folds: int | None = None
    report_end: str = DEFAULT_REPORT_END
    holdout_from: str = DEFAULT_REPORT_END
    data: dict = field(default_factory=lambda: {"kind": "synthetic", "preset": "tiny",
                                                "seed": 0, "signal": None})
    min_train_bars: int = 720

    def __post_init__(self) -> None:
        import pandas as pd

        for name in ("select_seeds", "seeds"):
            seeds = getattr(self, name)
            if not seeds or len(set(seeds)) != len(seeds):
                raise ConfigError(f"--{name.replace('_', '-')} {seeds}: need at least one "
                                  "seed, each once")
        if not self.members or not Member.from_dict(self.members[0]).is_baseline:
            raise ConfigError("a bake-off's members start with the baseline")
        if self.epochs < 1 or not 1 <= self.eval_every <= self.epochs:
            raise ConfigError(f"--eval-every {self.eval_every} must lie in 1..--epochs "
                              f"{self.epochs}: the selection evaluates every --eval-every "
                              "epochs")
        try:
            FoldSpec(self.train, self.test, self.step, self.anchored, self.folds)
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        dates = {}
        for name in ("val_start", "val_end", "report_end", "holdout_from"):
            try:
                dates[name] = pd.Timestamp(getattr(self, name))
            except (ValueError, TypeError):
                raise ConfigError(f"--{name.replace('_', '-')} {getattr(self, name)!r}: use "
                                  "a date such as 2020-03-15") from None
            if dates[name].tzinfo is not None:
                dates[name] = dates[name].tz_convert("UTC").tz_localize(None)
        if not dates["val_start"] < dates["val_end"] < dates["report_end"]:
            raise ConfigError(f"--val-start {self.val_start}, --val-end {self.val_end} and "
                              f"--report-end {self.report_end} must be in that order: the "
                              "report folds lie after the inner validation window")
        if dates["report_end"] > dates["holdout_from"]:
            raise ConfigError(f"--report-end {self.report_end} is after --holdout-from "
                              f"{self.holdout_from}: the report folds would need held-out "
                              "bars; move --report-end to the holdout date or before")
        if self.data.get("kind") not in ("candles", "synthetic"):
            raise ConfigError(f"bake-off data must be candles or synthetic, got "
                              f"{self.data.get('kind')!r}")

    @property
    def member_list(self) -> list[Member]:
        return [Member.from_dict(m) for m in self.members]

    @property
    def fold_spec(self) -> FoldSpec:
        """The report folds' :class:`FoldSpec` (ending at ``report_end``)."""
        return FoldSpec(self.train, self.test, self.step, self.anchored, self.folds,
                        None, self.report_end)

    @property
    def feature_spec(self):
        from data_pipeline.feature_spec import FeatureSpec

        return FeatureSpec.from_table(self.config.get("features"), "the bake-off config")

    @property
    def timeframe(self) -> str:
        return str(self.data.get("timeframe", "1h"))

    def n_selection_runs(self) -> int:
        return len(self.select_seeds) * sum(len(m.strengths) for m in self.member_list)

    def n_report_runs(self, n_folds: int) -> int:
        return len(self.members) * len(self.seeds) * n_folds

    def to_dict(self) -> dict:
        return asdict(self)


# ------------------------------------------------------------------ the bars
def _utc(text) -> np.datetime64:
    import pandas as pd

    t = pd.Timestamp(text)
    t = t.tz_convert("UTC").tz_localize(None) if t.tzinfo is not None else t
    return np.datetime64(t, "ns")


def load_bars(data: dict, holdout_from: str, timeframe: str = "1h") -> dict:
    """``{pair: bars}`` at ``timeframe`` from the bake-off's data, none opening at or after
    ``holdout_from``: a candle store's candles are read up to it
    (:meth:`data_pipeline.store.CandleStore.read`'s ``end``), the synthetic market's
    minutes are cut there before they are resampled; a pair without a bar before it is
    left out."""
    import pandas as pd

    from data_pipeline.errors import DataError
    from data_pipeline.panels import coarsest_source, resample_pairs

    end = pd.Timestamp(holdout_from, tz="UTC") if pd.Timestamp(holdout_from).tzinfo is None \
        else pd.Timestamp(holdout_from).tz_convert("UTC")
    if data["kind"] == "synthetic":
        from data_pipeline.synthetic import iter_minutes, preset_config

        cfg = preset_config(data.get("preset", "tiny"), signal=data.get("signal"))
        candles = [(p, f[f["timestamp"] < end].reset_index(drop=True), "1m")
                   for p, f in iter_minutes(cfg, int(data.get("seed", 0)))]
    else:
        from data_pipeline.store import CandleStore

        store = CandleStore(data["store"])
        candles = []
        for pair in store.pairs():
            tf = coarsest_source(store.timeframes(pair), timeframe, [0])
            if tf is not None:
                candles.append((pair, store.read(pair, tf, end=end), tf))
    candles = [c for c in candles if len(c[1])]
    if not candles:
        raise DataError(f"no {timeframe} bar of the bake-off's data opens before "
                        f"--holdout-from {holdout_from}")
    bars = resample_pairs(iter(candles), timeframe, [0])[0]
    last = max(_utc(b["timestamp"].iloc[-1]) for b in bars.values())
    if last >= _utc(holdout_from):  # the reads above cut there; a guard, not a filter
        raise AssertionError(f"a bar at {last} was loaded despite --holdout-from")
    return bars


def data_span(bars: dict) -> tuple[np.datetime64, np.datetime64]:
    """The first bar's open and one bar after the last bar's open over all pairs (UTC)."""
    import pandas as pd

    first = min(_utc(b["timestamp"].iloc[0]) for b in bars.values())
    last = max(_utc(b["timestamp"].iloc[-1]) for b in bars.values())
    step = min(pd.Series(b["timestamp"]).diff().min() for b in bars.values() if len(b) > 1)
    return first, last + np.timedelta64(step.value, "ns")


# ------------------------------------------------------------------ the windows
def selection_fold(spec: BakeoffSpec, data_start: np.datetime64) -> Fold:
    """The selection's window as a fold: train from ``train`` before val_start (the data's
    start with ``anchored``), test = [val_start, val_end). A training window that would
    begin before the data is refused (rolling windows are whole, as the report folds')."""
    import pandas as pd

    val_start, val_end = _utc(spec.val_start), _utc(spec.val_end)
    if spec.anchored:
        start = data_start
    else:
        start = np.datetime64(pd.Timestamp(val_start) - parse_length(spec.train, "--train"),
                              "ns")
        if start < data_start:
            raise ConfigError(f"--train {spec.train} before --val-start {spec.val_start} "
                              f"starts at {str(start)[:10]}, before the data's first bar "
                              f"({str(data_start)[:16]}): shorten --train, move --val-start "
                              "later or pass --anchored")
    if val_start <= start:
        raise ConfigError(f"--val-start {spec.val_start} is not after the data's first bar "
                          f"({str(data_start)[:16]}): the selection has no training bars")
    return Fold(SELECTION_INDEX, start, val_start, val_end)


def report_folds(spec: BakeoffSpec, span: tuple[np.datetime64, np.datetime64]
                 ) -> tuple[list[Fold], list[dict]]:
    """The report folds (laid out back from ``report_end``) whose test windows start at or
    after val_end, renumbered from 0, and the folds dropped because theirs start earlier
    (each as its dict with ``why``). A layout that leaves no fold is refused in one line
    naming the options."""
    try:
        laid = make_folds(spec.fold_spec, *span)
    except ValueError as exc:
        raise ConfigError(f"{exc} (--train/--test/--step/--report-end)") from None
    val_end = _utc(spec.val_end)
    kept = [f for f in laid if f.test_start >= val_end]
    dropped = [{**f.to_dict(), "why": f"its test window starts before --val-end "
                f"{spec.val_end}: those bars chose the strengths and epochs"}
               for f in laid if f.test_start < val_end]
    if not kept:
        raise ConfigError(f"no report fold of --test {spec.test} fits between --val-end "
                          f"{spec.val_end} and --report-end {spec.report_end}: shorten "
                          "--test or --step, or move the dates")
    return [Fold(i, f.train_start, f.test_start, f.test_end) for i, f in enumerate(kept)], \
        dropped


# ------------------------------------------------------------------ the panels
def _features_dir(root: Path, fold: Fold) -> Path:
    if fold.index == SELECTION_INDEX:
        return root / SELECTION_DIR / FEATURES_DIR
    return root / REPORT_DIR / FOLDS_DIR / fold.name / FEATURES_DIR


def build_panels(spec: BakeoffSpec) -> dict:
    """The bake-off's windows and panels, in memory (a window that does not fit fails here,
    before a file is written): ``{"selection": Fold, "folds": [Fold], "dropped": [...],
    "panels": {fold index: (panel, stats, skipped)}, "last_bar": str}``."""
    from tradelab.experiments.trading.walkforward import fold_panel

    bars = load_bars(spec.data, spec.holdout_from, spec.timeframe)
    span = data_span(bars)
    sel = selection_fold(spec, span[0])
    folds, dropped = report_folds(spec, span)
    synthetic = spec.data["kind"] == "synthetic"
    panels = {}
    for fold in (sel, *folds):
        try:
            panels[fold.index] = fold_panel(bars, fold, spec.timeframe, spec.min_train_bars,
                                            synthetic, spec.feature_spec)
        except ValueError as exc:
            raise ConfigError(str(exc).replace(f"{fold.name}:", "the selection window:")
                              if fold.index == SELECTION_INDEX else str(exc)) from None
    last = max(_utc(b["timestamp"].iloc[-1]) for b in bars.values())
    return {"selection": sel, "folds": folds, "dropped": dropped, "panels": panels,
            "last_bar": str(last)}


def write_panels(spec: BakeoffSpec, root: Path, built: dict) -> dict:
    """Write (or check) every panel under ``root``; returns per window (``selection``,
    ``foldNN``) its bounds, pairs, skipped pairs and bar counts. A stored panel that
    differs from the rebuilt one (other data) is an error."""
    from data_pipeline.features import stats_path
    from data_pipeline.panel import MarketPanel, panel_path

    info = {}
    for fold in (built["selection"], *built["folds"]):
        panel, stats, skipped = built["panels"][fold.index]
        path = panel_path(_features_dir(root, fold), spec.timeframe, 0)
        if path.exists():
            if MarketPanel.load(path).fingerprint() != panel.fingerprint():
                raise ConfigError(f"{path} holds another panel than the data gives now: the "
                                  "data changed since the bake-off started; use another --out")
        else:
            path.parent.mkdir(parents=True, exist_ok=True)
            panel.save(path)
            stats.save(stats_path(path))
        name = "selection" if fold.index == SELECTION_INDEX else fold.name
        info[name] = {**fold.to_dict(), "name": name, "pairs": list(panel.pairs),
                      "skipped": skipped, "train_bars": int(panel.split("train").n_bars),
                      "test_bars": int(panel.split("test").n_bars)}
    return info


# ------------------------------------------------------------------ the runs
def _data_of(spec: BakeoffSpec, root: Path, fold: Fold) -> dict:
    data = {"kind": "features", "preset": "tiny", "seed": 0, "signal": None,
            "features": str(_features_dir(root, fold).resolve()),
            "timeframe": spec.timeframe}
    if "features" in spec.config:  # not the paper's: the panels were built with it
        data["feature_spec"] = spec.config["features"]
    return data


def member_config(spec: BakeoffSpec, member: Member) -> dict:
    """The config of a member's runs: the spec's with its ``[ppo.regularizer]`` and no
    evaluation during training (``run.eval_every = 0``: the selection evaluates the
    validation window itself, the report backtests the final policy)."""
    cfg = json.loads(json.dumps(spec.config))
    ppo = {k: v for k, v in cfg["ppo"].items() if k != "regularizer"}
    if not member.is_baseline:
        ppo["regularizer"] = dict(member.regularizer)
    cfg["ppo"] = ppo
    cfg["run"] = {**cfg.get("run", {}), "eval_every": 0}
    return cfg


def selection_name(member: Member, lam: float, seed: int) -> str:
    return f"{member.slug}_lambda{lam:g}_seed{seed}"


def report_name(fold: Fold, member: Member, lam: float, epochs: int, seed: int) -> str:
    return f"{fold.name}_{member.slug}_lambda{lam:g}_epochs{epochs}_seed{seed}"


def selection_jobs(spec: BakeoffSpec, root: Path, sel: Fold):
    """One runner job per member, strength and selection seed, each evaluated on the
    validation window every ``eval_every`` epochs
    (:func:`tradelab.experiments.trading.bakeoff_selection.select_run`)."""
    from tradelab.experiments.trading.bakeoff_selection import RUN_TARGET
    from tradelab.runner import Job

    data = _data_of(spec, root, sel)
    return [Job(selection_name(m, lam, seed), RUN_TARGET,
                {"config": member_config(spec, m), "data": data, "lam": float(lam),
                 "seed": int(seed), "epochs": int(spec.epochs),
                 "every": int(spec.eval_every)})
            for m in spec.member_list for lam in m.strengths for seed in spec.select_seeds]


def report_jobs(spec: BakeoffSpec, root: Path, folds: list[Fold], choices: dict):
    """One runner job per report fold, member and seed at the member's choice
    (``choices``: member name -> ``{"lam", "epochs"}``); no evaluation during training
    (the run's final backtests give the fold's test PnL)."""
    from tradelab.runner import Job

    out = []
    for fold in folds:
        data = _data_of(spec, root, fold)
        for m in spec.member_list:
            lam, epochs = float(choices[m.name]["lam"]), int(choices[m.name]["epochs"])
            for seed in spec.seeds:
                out.append(Job(report_name(fold, m, lam, epochs, seed), JOB_TARGET,
                               {"config": member_config(spec, m), "data": data, "lam": lam,
                                "seed": int(seed), "epochs": epochs}))
    return out


def _check_spec(root: Path, spec: BakeoffSpec) -> None:
    path = root / BAKEOFF_FILE
    if path.exists():
        old = json.loads(path.read_text())["spec"]
        mine = json.loads(json.dumps(spec.to_dict()))
        if old != mine:
            diff = sorted(k for k in mine if old.get(k) != mine[k])
            raise ConfigError(f"{root} holds a bake-off with a different spec (differs in "
                              f"{diff}); resume it with the same options or use another --out")


def holdout_text(spec: BakeoffSpec, last_bar: str) -> str:
    return (f"no bar opening at or after {spec.holdout_from} was loaded (--holdout-from); "
            f"the last bar loaded opens at {last_bar[:16]}")


PhaseHook = Callable[[str, list, Path], None]


def run_bakeoff(spec: BakeoffSpec, root: str | Path, engine: str = "local",
                workers: int | None = None, address: str | None = None,
                on_phase: PhaseHook | None = None, on_done: Callable | None = None,
                built: dict | None = None, population: bool = True,
                device: str = "cpu") -> dict:
    """Run (or resume) the bake-off of ``spec`` under ``root`` (module docstring) and write
    its tables; returns the summary. ``on_phase(phase, jobs, runs_dir)`` is called before
    each phase ('selection', 'report') runs its jobs, ``on_done(job, result)`` after each
    job (progress). ``built``: :func:`build_panels`'s result when the caller built it."""
    from tradelab.experiments.trading import bakeoff_tables as tables
    from tradelab.experiments.trading.bakeoff_selection import selection_batching
    from tradelab.experiments.trading.grid import population_batching
    from tradelab.provenance import provenance
    from tradelab.runner import run_grid

    batching = population_batching(population, device)
    sel_batching = selection_batching(population, device)
    root = Path(root)
    _check_spec(root, spec)
    if built is None:
        built = build_panels(spec)
    root.mkdir(parents=True, exist_ok=True)
    info = write_panels(spec, root, built)
    if not (root / BAKEOFF_FILE).exists():
        write_json(root / BAKEOFF_FILE, {
            "spec": spec.to_dict(), "windows": info, "dropped_folds": built["dropped"],
            "holdout": holdout_text(spec, built["last_bar"]), "last_bar": built["last_bar"],
            "provenance": provenance(backend=spec.config.get("ppo", {}).get("backend",
                                                                            "auto"))})
    sel_jobs = selection_jobs(spec, root, built["selection"])
    if on_phase:
        on_phase("selection", sel_jobs, root / SELECTION_DIR / RUNS_DIR)
    run_grid(sel_jobs, root / SELECTION_DIR / RUNS_DIR, engine=engine, workers=workers,
             address=address, on_done=on_done, batching=sel_batching)
    choices = tables.write_selection(root)
    rep_jobs = report_jobs(spec, root, built["folds"], choices)
    if on_phase:
        on_phase("report", rep_jobs, root / REPORT_DIR / RUNS_DIR)
    run_grid(rep_jobs, root / REPORT_DIR / RUNS_DIR, engine=engine, workers=workers,
             address=address, on_done=on_done, batching=batching)
    return tables.tabulate(root)


def read_bakeoff(root: str | Path) -> tuple[BakeoffSpec, dict]:
    """The spec and the whole ``bakeoff.json`` of the bake-off at ``root``."""
    doc = json.loads((Path(root) / BAKEOFF_FILE).read_text())
    return BakeoffSpec(**doc["spec"]), doc


def windows_of(doc: dict) -> tuple[Fold, list[Fold]]:
    """The selection fold and the report folds recorded in a ``bakeoff.json``."""
    def fold(d: dict, index: int) -> Fold:
        return Fold(index, np.datetime64(d["train_start"], "ns"),
                    np.datetime64(d["test_start"], "ns"), np.datetime64(d["test_end"], "ns"))

    sel = fold(doc["windows"]["selection"], SELECTION_INDEX)
    folds = [fold(d, int(d["index"])) for k, d in doc["windows"].items() if k != "selection"]
    return sel, sorted(folds, key=lambda f: f.index)


__all__ = ["BAKEOFF_FILE", "BakeoffSpec", "build_panels", "data_span", "load_bars",
           "member_config", "read_bakeoff", "report_folds", "report_jobs", "run_bakeoff",
           "selection_fold", "selection_jobs", "windows_of", "write_panels"]
