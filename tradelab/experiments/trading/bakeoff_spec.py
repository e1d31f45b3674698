"""The bake-off's spec and folder layout (:mod:`tradelab.experiments.trading.bakeoff`
runs it, :mod:`tradelab.experiments.trading.bakeoff_tables` tabulates it): the
:class:`BakeoffSpec`, its windows (the selection fold before the report folds), the run
folders' names and the runner jobs of both phases."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from backtests.walkforward import Fold, FoldSpec, make_folds, parse_length
from tradelab.errors import ConfigError
from tradelab.experiments.trading.bakeoff_members import Member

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


# ------------------------------------------------------------------ dates
def utc(text) -> np.datetime64:
    import pandas as pd

    t = pd.Timestamp(text)
    t = t.tz_convert("UTC").tz_localize(None) if t.tzinfo is not None else t
    return np.datetime64(t, "ns")


# ------------------------------------------------------------------ the windows
def selection_fold(spec: BakeoffSpec, data_start: np.datetime64) -> Fold:
    """The selection's window as a fold: train from ``train`` before val_start (the data's
    start with ``anchored``), test = [val_start, val_end). A training window that would
    begin before the data is refused (rolling windows are whole, as the report folds')."""
    import pandas as pd

    val_start, val_end = utc(spec.val_start), utc(spec.val_end)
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
    val_end = utc(spec.val_end)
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


# ------------------------------------------------------------------ the folders
def features_dir(root: Path, fold: Fold) -> Path:
    if fold.index == SELECTION_INDEX:
        return root / SELECTION_DIR / FEATURES_DIR
    return root / REPORT_DIR / FOLDS_DIR / fold.name / FEATURES_DIR


# ------------------------------------------------------------------ the runs
def _data_of(spec: BakeoffSpec, root: Path, fold: Fold) -> dict:
    data = {"kind": "features", "preset": "tiny", "seed": 0, "signal": None,
            "features": str(features_dir(root, fold).resolve()),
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


def check_spec(root: Path, spec: BakeoffSpec) -> None:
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


__all__ = ["BAKEOFF_FILE", "BakeoffSpec", "check_spec", "features_dir", "holdout_text",
           "member_config", "read_bakeoff", "report_folds", "report_jobs", "report_name",
           "selection_fold", "selection_jobs", "selection_name", "utc", "windows_of"]
