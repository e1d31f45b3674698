"""Walk-forward evaluation (``tradelab walkforward``): rolling or anchored folds
(:mod:`backtests.walkforward`), a retraining per fold and per (lambda, seed) through the
runner (local process pool or Ray, resumable), feature statistics fitted per fold on that
fold's training bars only, and per-fold and stitched out-of-sample PnL.

Per fold, its panel is built from the hourly bars opening in [train_start, test_end) alone
(``build_panel`` with the split at test_start: the z-score statistics come from the fold's
training bars), and the last training bar is made unavailable (its return C_{t+1}/C_t - 1
would need the close of the first test bar), so nothing a fold trains on depends on a bar
opening at or after its test start. Pairs with fewer than ``min_train_bars`` available
training bars in a fold (late listings) are left out of that fold and listed.

A walk-forward folder::

    WF/walkforward.json            the spec (config, folds, lambdas, seeds, epochs, data) and
                                   the folds with their pairs
    WF/folds/foldNN/features/      the fold's panel (1h_shift+0.npz) and its statistics
    WF/runs/foldNN_lambda<L>_seed<S>/   one experiment run per fold and (lambda, seed)
                                   (tradelab.experiments.trading.grid.train_and_evaluate:
                                   checkpoints, eval/train/, eval/test/, done.json)
    WF/walkforward_folds.parquet   one row per (fold, lambda, seed): train/test PnL, Sharpe,
                                   flip rate and the run's other policy diagnostics
    WF/walkforward_oos.parquet     the stitched out-of-sample series: one row per (lambda,
                                   seed, bar): fold, timestamp, pnl, cum_pnl
    WF/walkforward_summary.json, WF/walkforward.md   the table, the comparisons and the
                                   policy diagnostics per fold and method

Rerunning the same command resumes (finished runs are skipped, an interrupted one continues
from its last checkpoint); a folder holding another spec is refused. By default each fold's
runs train as populations (one panel per fold, so one population per fold or more);
``population=False`` trains one run per process.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from backtests.json_safe import write_json
from backtests.walkforward import Fold, FoldSpec, make_folds, summarize, walkforward_markdown
from data_pipeline.atomic import atomic_path, write_text_atomic

log = logging.getLogger(__name__)

WF_FILE = "walkforward.json"
WF_SUMMARY = "walkforward_summary.json"
WF_MD = "walkforward.md"
WF_RUNS = "walkforward_folds.parquet"
WF_OOS = "walkforward_oos.parquet"
FOLDS_DIR = "folds"
RUNS_DIR = "runs"
JOB_TARGET = "tradelab.experiments.trading.grid:train_and_evaluate"
# A month of hourly bars: fewer training bars than this and a pair's statistics (and its
# 256-bar training windows) say little.
MIN_TRAIN_BARS = 720


@dataclass
class WalkForwardSpec:
    """A walk-forward grid.

    Attributes:
        config: the TrainConfig as a dict (lambda and seed are set per run).
        folds: the :class:`~backtests.walkforward.FoldSpec` as a dict.
        lambdas, seeds: the methods and training seeds; every fold trains each pair.
        epochs: epochs per run (None: the config's).
        data: where the hourly bars come from: ``{"kind": "candles", "store": DIR,
            "timeframe": "1h"}`` (a candle store; finer candles are resampled) or
            ``{"kind": "synthetic", "preset": ..., "seed": ..., "signal": ...}``.
        min_train_bars: available training bars a pair needs in a fold.
    """

    config: dict
    folds: dict = field(default_factory=lambda: asdict(FoldSpec()))
    lambdas: list[float] = field(default_factory=lambda: [0.0, 0.3])
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    epochs: int | None = None
    data: dict = field(default_factory=lambda: {"kind": "synthetic", "preset": "tiny",
                                                "seed": 0, "signal": None})
    min_train_bars: int = MIN_TRAIN_BARS

    def __post_init__(self) -> None:
        FoldSpec(**self.folds)                        # validates the lengths
        if not self.lambdas or not self.seeds:
            raise ValueError("a walk-forward needs at least one lambda and one seed")
        if len(set(self.lambdas)) != len(self.lambdas) or len(set(self.seeds)) != len(
                self.seeds):
            raise ValueError(f"duplicate lambdas {self.lambdas} or seeds {self.seeds}")
        if self.data.get("kind") not in ("candles", "synthetic"):
            raise ValueError(f"walk-forward data must be candles or synthetic, got "
                             f"{self.data.get('kind')!r}")
        if self.epochs is not None and self.epochs < 1:
            raise ValueError(f"epochs must be >= 1, got {self.epochs}")

    @property
    def fold_spec(self) -> FoldSpec:
        return FoldSpec(**self.folds)

    @property
    def feature_spec(self):
        """The :class:`~data_pipeline.feature_spec.FeatureSpec` of the config's
        [features]: every fold's panel is built with it."""
        from data_pipeline.feature_spec import FeatureSpec

        return FeatureSpec.from_table(self.config.get("features"), "the walk-forward config")

    def to_dict(self) -> dict:
        return asdict(self)


def hourly_bars(data: dict, timeframe: str = "1h") -> dict:
    """``{pair: bars}`` (timestamp, open, high, low, close, volume) at ``timeframe`` from
    the walk-forward's data source: the store's candles of each pair (its coarsest stored
    timeframe that tiles the bars, resampled), or the synthetic market's minutes."""
    from data_pipeline.panels import coarsest_source, resample_pairs

    if data["kind"] == "synthetic":
        from data_pipeline.synthetic import iter_minutes, preset_config

        cfg = preset_config(data.get("preset", "tiny"), signal=data.get("signal"))
        candles = ((p, f, "1m") for p, f in iter_minutes(cfg, int(data.get("seed", 0))))
        return resample_pairs(candles, timeframe, [0])[0]
    from data_pipeline.errors import DataError
    from data_pipeline.store import CandleStore

    store = CandleStore(data["store"])
    sources = {}
    for pair in store.pairs():
        tf = coarsest_source(store.timeframes(pair), timeframe, [0])
        if tf is not None:
            sources[pair] = tf
    if not sources:
        raise DataError(f"the store at {store.root} has no candles that make {timeframe} bars")
    return resample_pairs(((p, store.read(p, tf), tf) for p, tf in sources.items()),
                          timeframe, [0])[0]


def _span(bars: dict) -> tuple[np.datetime64, np.datetime64]:
    """First bar's open and one bar after the last bar's open over all pairs (UTC)."""
    import pandas as pd

    def naive(t) -> np.datetime64:
        t = pd.Timestamp(t)
        return np.datetime64(t.tz_convert("UTC").tz_localize(None) if t.tzinfo else t, "ns")

    first = min(naive(b["timestamp"].iloc[0]) for b in bars.values())
    last = max(naive(b["timestamp"].iloc[-1]) for b in bars.values())
    step = min(pd.Series(b["timestamp"]).diff().min() for b in bars.values() if len(b) > 1)
    return first, last + np.timedelta64(step.value, "ns")


def fold_panel(bars: dict, fold: Fold, timeframe: str = "1h",
               min_train_bars: int = MIN_TRAIN_BARS, synthetic: bool = False,
               features=None):
    """The fold's panel: the bars opening in [train_start, test_end) only, split at
    test_start with feature statistics fitted on its training bars, the last training bar
    made unavailable (no training return needs a test bar's close), pairs with fewer than
    ``min_train_bars`` available training bars (or no test bar) left out; its features
    those of ``features`` (a :class:`~data_pipeline.feature_spec.FeatureSpec`; None: the
    paper's three). Returns (panel, stats, skipped) with ``skipped`` {pair: why}."""
    import pandas as pd

    lo, mid, hi = (pd.Timestamp(x, tz="UTC") for x in
                   (fold.train_start, fold.test_start, fold.test_end))
    kept, skipped = {}, {}
    for pair, b in bars.items():
        ts = pd.to_datetime(b["timestamp"], utc=True)
        inside = (ts >= lo) & (ts < hi)
        if (inside & (ts < mid)).sum() < 2 or not (inside & (ts >= mid)).any():
            skipped[pair] = f"no bars in the train or the test window of {fold.name}"
        else:
            kept[pair] = b[inside].reset_index(drop=True)
    panel, stats = _masked_panel(kept, fold, timeframe, synthetic, features)
    counts = panel.split("train").available.sum(axis=0)
    few = {p: int(n) for p, n in zip(panel.pairs, counts, strict=True) if n < min_train_bars}
    if few:  # each pair's statistics and availability are its own: rebuild without them
        skipped.update({p: f"{n} available training bars in {fold.name} (< {min_train_bars})"
                        for p, n in few.items()})
        kept = {p: b for p, b in kept.items() if p not in few}
        if not kept:  # say which option decides it, and by how much
            raise ValueError(f"{fold.name}: no pair has {min_train_bars:,} available "
                             f"training bars (--min-train-bars; the most is "
                             f"{max(few.values()):,}): lengthen --train or lower "
                             "--min-train-bars")
        panel, stats = _masked_panel(kept, fold, timeframe, synthetic, features)
    return panel, stats, skipped


def _masked_panel(bars: dict, fold: Fold, timeframe: str, synthetic: bool, features=None):
    """build_panel of ``bars`` split at the fold's test start, the last training bar made
    unavailable (features, returns 0)."""
    from data_pipeline.features import build_panel

    if not bars:
        raise ValueError(f"{fold.name}: no pair has enough training bars")
    panel, stats = build_panel(bars, fold.test_start, timeframe=timeframe,
                               synthetic=synthetic, meta={"walkforward_fold": fold.to_dict()},
                               features=features)
    last_train = int(np.searchsorted(panel.timestamps, fold.test_start)) - 1
    if last_train >= 0:
        avail, feats, rets = (panel.available.copy(), panel.features.copy(),
                              panel.returns.copy())
        avail[last_train], feats[last_train], rets[last_train] = False, 0.0, 0.0
        panel = replace(panel, available=avail, features=feats, returns=rets)
    return panel, stats


def _fold_dir(root: Path, fold: Fold) -> Path:
    return root / FOLDS_DIR / fold.name / "features"


def build_fold_panels(spec: WalkForwardSpec) -> tuple[list[Fold], list[tuple]]:
    """Every fold's (panel, stats, skipped), built in memory: a window longer than the data
    or a fold without pairs fails here, before anything is written."""
    tf = spec.data.get("timeframe", "1h")
    bars = hourly_bars(spec.data, tf)
    folds = make_folds(spec.fold_spec, *_span(bars))
    return folds, [fold_panel(bars, fold, tf, spec.min_train_bars,
                              spec.data["kind"] == "synthetic", spec.feature_spec)
                   for fold in folds]


def write_fold_panels(spec: WalkForwardSpec, root: Path, built: tuple | None = None
                      ) -> tuple[list[Fold], dict]:
    """Write (or check) every fold's panel under ``root/folds/`` (``built``: the result of
    :func:`build_fold_panels`, else built here); returns the folds and per fold its pairs
    and skipped pairs. A stored panel that differs from the rebuilt one (other data) is an
    error."""
    from data_pipeline.features import stats_path
    from data_pipeline.panel import MarketPanel, panel_path

    tf = spec.data.get("timeframe", "1h")
    folds, panels = built if built is not None else build_fold_panels(spec)
    info = {}
    for fold, (panel, stats, skipped) in zip(folds, panels, strict=True):
        path = panel_path(_fold_dir(root, fold), tf, 0)
        if path.exists():
            if MarketPanel.load(path).fingerprint() != panel.fingerprint():
                raise ValueError(f"{path} holds another panel than the data gives now: the "
                                 "data changed since the walk-forward started; use another "
                                 "--out")
        else:
            path.parent.mkdir(parents=True, exist_ok=True)
            panel.save(path)
            stats.save(stats_path(path))
        info[fold.name] = {**fold.to_dict(), "pairs": list(panel.pairs), "skipped": skipped,
                           "train_bars": int(panel.split("train").n_bars),
                           "test_bars": int(panel.split("test").n_bars)}
    return folds, info


def jobs(spec: WalkForwardSpec, root: Path, folds: list[Fold]):
    """One runner job per fold and (lambda, seed): an experiment run on the fold's panel."""
    from tradelab.runner import Job

    out = []
    for fold in folds:
        data = {"kind": "features", "preset": "tiny", "seed": 0, "signal": None,
                "features": str(_fold_dir(root, fold).resolve()),
                "timeframe": spec.data.get("timeframe", "1h")}
        if "features" in spec.config:  # not the paper's: the folds were built with it
            data["feature_spec"] = spec.config["features"]
        for lam in spec.lambdas:
            for seed in spec.seeds:
                out.append(Job(f"{fold.name}_lambda{lam:g}_seed{seed}", JOB_TARGET,
                               {"config": spec.config, "data": data, "lam": float(lam),
                                "seed": int(seed), "epochs": spec.epochs}))
    return out


def _check_spec(root: Path, spec: WalkForwardSpec) -> None:
    path = root / WF_FILE
    if path.exists():
        old = json.loads(path.read_text())["spec"]
        mine = json.loads(json.dumps(spec.to_dict()))
        if old != mine:
            diff = sorted(k for k in mine if old.get(k) != mine[k])
            raise ValueError(f"{root} holds a walk-forward with a different spec (differs in "
                             f"{diff}); resume it with the same options or use another --out")


def run_walkforward(spec: WalkForwardSpec, root: str | Path, engine: str = "local",
                    workers: int | None = None, address: str | None = None,
                    on_done: Callable | None = None, on_start: Callable | None = None,
                    built: tuple | None = None, population: bool = True,
                    device: str = "cpu") -> dict:
    """Run (or resume) the walk-forward of ``spec`` under ``root`` and write its tables
    (module docstring); returns the summary. ``on_start(jobs)`` is called with the jobs
    before they run (progress reporting), ``on_done(job, result)`` after each. ``built``:
    the folds' panels of :func:`build_fold_panels` when the caller built them already.
    ``population``: train the runs of each fold that can as populations
    (:func:`tradelab.experiments.trading.grid.population_batching`, on ``device``; the
    folds' panels differ, so a population never spans two folds); False: one process per
    run."""
    from tradelab.experiments.trading.grid import population_batching
    from tradelab.provenance import provenance
    from tradelab.runner import run_grid

    batching = population_batching(population, device)  # a bad --device before any file
    root = Path(root)
    _check_spec(root, spec)
    if built is None:
        built = build_fold_panels(spec)  # a bad window fails before the folder is made
    root.mkdir(parents=True, exist_ok=True)
    folds, info = write_fold_panels(spec, root, built)
    if not (root / WF_FILE).exists():
        write_json(root / WF_FILE, {"spec": spec.to_dict(), "folds": info,
                                    "provenance": provenance(backend=spec.config.get(
                                        "ppo", {}).get("backend", "auto"))})
    todo = jobs(spec, root, folds)
    if on_start:
        on_start(todo)
    run_grid(todo, root / RUNS_DIR, engine=engine, workers=workers, address=address,
             on_done=on_done, batching=batching)
    return tabulate(root)


def tabulate(root: str | Path) -> dict:
    """The walk-forward's tables from its finished runs (also for a partly finished one):
    writes walkforward_folds.parquet, walkforward_oos.parquet, walkforward_summary.json and
    walkforward.md; returns the summary."""
    import pandas as pd

    from backtests.engine import backtest_panel
    from data_pipeline.panel import load_panel
    from data_pipeline.timeframes import periods_per_year
    from strategies.baselines import baseline_positions
    from tradelab.config import env_cost_model
    from tradelab.experiments.trading import policy_diagnostics as diagnostics
    from tradelab.runner import is_done, read_result

    root = Path(root)
    doc = json.loads((root / WF_FILE).read_text())
    spec = WalkForwardSpec(**doc["spec"])
    folds = [Fold(f["index"], np.datetime64(f["train_start"], "ns"),
                  np.datetime64(f["test_start"], "ns"), np.datetime64(f["test_end"], "ns"))
             for f in doc["folds"].values()]
    by_name = {f.name: f for f in folds}
    rows: list[dict] = []
    oos_parts: list[pd.DataFrame] = []
    refs: list[dict] = []
    costs = env_cost_model(spec.config.get("env"))
    results: list[dict] = []
    diag_rows: list[dict] = []    # per run its policy diagnostics (policy_diagnostics.run_row)
    for job in jobs(spec, root, folds):
        if not is_done(root / RUNS_DIR, job):
            continue
        res = read_result(root / RUNS_DIR, job)["result"]
        fold = by_name[job.name.split("_")[0]]
        results.append(res)
        diag_rows.append({"fold": fold.index, "lam": float(job.kwargs["lam"]),
                          **diagnostics.run_row(res)})
        rows.append({"fold": fold.index, "lam": float(job.kwargs["lam"]),
                     "seed": int(job.kwargs["seed"]), "train_pnl": res.get("train_pnl"),
                     "test_pnl": res.get("test_pnl"),
                     "test_sharpe": (res.get("test") or {}).get("sharpe"),
                     "test_flip_rate": (res.get("test") or {}).get("flip_rate"),
                     **{k: v for k, v in diag_rows[-1].items()
                        if k in diagnostics.NAMES and k not in ("test_pnl", "flip_rate")}})
        port = pd.read_parquet(root / RUNS_DIR / job.name / "eval" / "test" /
                               "portfolio.parquet")
        oos_parts.append(pd.DataFrame({"lam": float(job.kwargs["lam"]),
                                       "seed": int(job.kwargs["seed"]), "fold": fold.index,
                                       "timestamp": port["timestamp"], "pnl": port["pnl"]}))
    if not rows:
        raise FileNotFoundError(f"no finished run in {root / RUNS_DIR}")
    for fold in folds:
        panel = load_panel(_fold_dir(root, fold), spec.data.get("timeframe", "1h"), 0)
        part = panel.split("test")
        bh = backtest_panel(panel, baseline_positions("buy_and_hold", part), "test", costs)
        refs.append({"name": "buy-and-hold", "fold": fold.index, "test_pnl": bh.total})
    runs = pd.DataFrame(rows)
    oos = pd.concat(oos_parts, ignore_index=True)
    tf = spec.data.get("timeframe", "1h")
    summary = summarize(runs, oos, folds, periods_per_year(tf), pd.DataFrame(refs))
    diagnostics.add_to_walkforward(summary, diag_rows, results)
    synthetic = spec.data["kind"] == "synthetic"
    summary.update(synthetic=synthetic, fold_spec=spec.folds, data=spec.data,
                   epochs=spec.epochs, pairs={k: v["pairs"] for k, v in doc["folds"].items()},
                   skipped={k: v["skipped"] for k, v in doc["folds"].items()},
                   returns=costs.returns,
                   units=f"Eq. 6 PnL on {costs.returns} returns summed over each fold's pairs "
                         "(additive, one unit of notional per pair)")
    from backtests.walkforward import stitch

    with atomic_path(root / WF_RUNS) as tmp:
        runs.to_parquet(tmp, index=False)
    with atomic_path(root / WF_OOS) as tmp:
        stitch(oos).to_parquet(tmp, index=False)
    write_json(root / WF_SUMMARY, summary)
    write_text_atomic(root / WF_MD, walkforward_markdown(summary)
                      + diagnostics.walkforward_markdown(summary))
    return summary
