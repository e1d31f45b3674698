"""Readers of the result files the layers below write, so that a dashboard is built from a
result folder alone (no retraining, no import of the code that wrote it: dashboards import
nothing of ours but ``data_pipeline``).

The formats are documented in ``docs/result-files.md``; the writers are
:mod:`backtests.results` (a backtest folder), :mod:`tradelab.experiments.trading.grid` (an
experiment folder: spec, runs, market prices), :mod:`backtests.table_one` (Table I),
:mod:`tradelab.experiments.trading.shift_sweep` (the shift sweep),
:mod:`tradelab.experiments.trading.compare` (a comparison of strategies),
:mod:`backtests.param_grid` (a parameter grid) and
:mod:`tradelab.experiments.cartpole.table_two`
with :mod:`tradelab.experiments.cartpole.grid` (a CartPole grid). The file names below are
repeated from the writers on purpose (this package must not import them);
``tests/test_result_files.py`` holds both sides to the same names.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import pandas as pd

# A backtest result folder (backtests.results.write_result).
METRICS_FILE = "metrics.json"
CURVES_FILE = "curves.parquet"
PORTFOLIO_FILE = "portfolio.parquet"
TRADES_FILE = "trades.parquet"
# An experiment folder (tradelab.experiments.trading.grid, tradelab.runner).
EXPERIMENT_FILE = "experiment.json"
MARKET_FILE = "market.parquet"
RUNS_DIR = "runs"
DONE_FILE = "done.json"
TRAINING_METRICS_FILE = "metrics.csv"
EVAL_DIR = "eval"
TRAIN_DIAGNOSTICS_FILE = "policy_diagnostics.json"   # a train run's, under EVAL_DIR
TABLE_ONE_FILE = "table1.json"
SHIFT_SUMMARY_FILE = "shift/shift.json"
# The perturbation suite (tradelab.experiments.trading.robustness) inside an experiment folder.
ROBUSTNESS_SUMMARY_FILE = "robustness/robustness.json"
ROBUSTNESS_FILE = "robustness/robustness.parquet"
# A walk-forward folder (tradelab.experiments.trading.walkforward).
WALKFORWARD_FILE = "walkforward.json"
WALKFORWARD_SUMMARY_FILE = "walkforward_summary.json"
WALKFORWARD_OOS_FILE = "walkforward_oos.parquet"
# A parameter grid folder (backtests.param_grid, tradelab.experiments.trading.grid_search):
# these beside the best combination's backtest files.
GRID_FILE = "grid.json"
GRID_TABLE_FILE = "grid.parquet"
# Reference backtests next to a result (tradelab.experiments.trading.references).
REFERENCE_DIR = "reference"
REFERENCES = ("buy_and_hold", "perfect_foresight")
# A `tradelab train` run folder (tradelab.training.TrainingRun).
TRAIN_CONFIG_FILE = "config.json"
# A CartPole grid folder (tradelab.experiments.cartpole.table_two.write_summary).
CARTPOLE_EVALS_FILE = "evals.csv"
CARTPOLE_SUMMARY_FILE = "summary.json"


# ------------------------------------------------------------------ backtest folders
@dataclass
class ResultFolder:
    """A backtest result folder read back: ``metrics`` as written (``meta``, ``overall``,
    ``per_pair``), the long per-(bar, pair) ``curves``, the per-bar ``portfolio`` and the
    round ``trades`` (None in folders written before trades.parquet existed). Timestamps
    are UTC-aware."""

    path: Path
    metrics: dict
    curves: pd.DataFrame
    portfolio: pd.DataFrame
    trades: pd.DataFrame | None = None

    @property
    def meta(self) -> dict:
        return self.metrics["meta"]

    def wide(self, column: str = "cum_pnl") -> pd.DataFrame:
        """One curve column as (timestamp x pair), pairs in the backtest's order."""
        df = self.curves.pivot(index="timestamp", columns="pair", values=column)
        order = [p for p in self.meta.get("pairs", []) if p in df.columns]
        return df[order + [p for p in df.columns if p not in order]]


def has_result(path: str | Path) -> bool:
    """Whether ``path`` holds a complete backtest result (its metrics file is written
    last)."""
    return (Path(path) / METRICS_FILE).exists()


def read_result(path: str | Path) -> ResultFolder:
    """Read a backtest result folder (``tradelab backtest --out DIR`` or an experiment
    run's ``eval/<split>/``)."""
    import pandas as pd

    path = Path(path)
    if not has_result(path):
        raise FileNotFoundError(f"no backtest result at {path} ({METRICS_FILE} missing); "
                                "write one with `tradelab backtest --out DIR`")
    metrics = upgrade_metrics(json.loads((path / METRICS_FILE).read_text()))
    trades = None
    if (path / TRADES_FILE).exists():
        trades = _utc_column(_utc_column(pd.read_parquet(path / TRADES_FILE), "entry_time"),
                             "exit_time")
    return ResultFolder(path, metrics, _utc_column(pd.read_parquet(path / CURVES_FILE)),
                        _utc_column(pd.read_parquet(path / PORTFOLIO_FILE)), trades)


# What a PnL figure is in, per return reading (repeated from backtests.costs.PNL_UNITS:
# this package must not import it; tests/test_result_files.py holds them equal).
PNL_UNITS = {"log": "sum of log returns on 1 unit of notional per pair",
             "simple": "sum of simple returns on 1 unit of notional per pair"}
# Result folders from before the meta said: those that predate the key trained and
# backtested on simple returns.
LEGACY_RETURNS = "simple"


def _upgrade_row(row: dict) -> dict:
    """One metrics row (``{metric: value}``) in today's names: rows written before round
    trips were counted held the position changes under ``n_trades``."""
    if "n_trades" in row and "n_position_changes" not in row:
        row = dict(row)
        row["n_position_changes"] = row.pop("n_trades")
        row["n_trades"] = None                       # round trips: not recorded then
    return row


def upgrade_metrics(doc: dict) -> dict:
    """A metrics.json document in today's names and with its reading stated: old
    ``n_trades`` (position changes) renamed :func:`_upgrade_row`, and ``meta`` given
    ``return_reading`` and ``pnl_unit`` from its cost model where it predates them."""
    meta = dict(doc.get("meta", {}))
    reading = meta.get("return_reading") or (meta.get("cost_model") or {}).get(
        "returns", LEGACY_RETURNS)
    meta.setdefault("return_reading", reading)
    meta.setdefault("pnl_unit", PNL_UNITS.get(reading, reading))
    out = {**doc, "meta": meta}
    if isinstance(doc.get("overall"), dict):
        out["overall"] = _upgrade_row(doc["overall"])
    if isinstance(doc.get("per_pair"), dict):
        out["per_pair"] = {k: _upgrade_row(v) for k, v in doc["per_pair"].items()}
    return out


def _with_reading(summary: dict, reading: str | None = None) -> dict:
    """A run's summary (done.json's ``result``) or metrics row with ``return_reading`` and
    ``pnl_unit`` stated: from its ``returns`` (or ``reading``) where it predates them, a
    summary with neither being one of a run on simple returns (:data:`LEGACY_RETURNS`)."""
    if summary.get("return_reading") and summary.get("pnl_unit"):
        return summary
    out = dict(summary)
    got = out.get("return_reading") or out.get("returns") or reading or LEGACY_RETURNS
    out.setdefault("return_reading", got)
    out["pnl_unit"] = out.get("pnl_unit") or PNL_UNITS.get(got, got)
    return out


def _utc_column(df: pd.DataFrame, column: str = "timestamp") -> pd.DataFrame:
    """``df`` with ``column`` UTC-aware (files written before timestamps carried their zone
    hold naive UTC times)."""
    from data_pipeline.utc import utc_index

    if column in df and (df[column].dtype.kind == "M" or str(df[column].dtype).startswith(
            "datetime64")):
        df[column] = utc_index(df[column], name=None)
    return df


# ---------------------------------------------------------------- experiment folders
@dataclass(frozen=True)
class FinishedRun:
    """One finished (lambda, seed) run of an experiment: its folder and the summary its
    ``done.json`` holds (lam, seed, epochs, train_pnl, test_pnl, train, test)."""

    lam: float
    seed: int
    dir: Path
    summary: dict


def is_experiment(root: str | Path) -> bool:
    return (Path(root) / EXPERIMENT_FILE).exists()


def is_cartpole_grid(root: str | Path) -> bool:
    return (Path(root) / CARTPOLE_EVALS_FILE).exists()


def is_backtest_folder(root: str | Path) -> bool:
    """A backtest result folder (``tradelab backtest --out DIR``), not an experiment."""
    return has_result(root) and not is_experiment(root)


def is_train_run(root: str | Path) -> bool:
    """A `tradelab train` run folder: its config and per-epoch metrics, not an experiment."""
    p = Path(root)
    return ((p / TRAIN_CONFIG_FILE).exists() and (p / TRAINING_METRICS_FILE).exists()
            and not is_experiment(p))


def read_train_config(root: str | Path) -> dict:
    """The TrainConfig of a run folder as a dict (``config.json``)."""
    return json.loads((Path(root) / TRAIN_CONFIG_FILE).read_text())


def train_run_evaluations(root: str | Path) -> dict[str, ResultFolder]:
    """The backtests of a train run's checkpoint (``eval/<split>/``), by split (empty when
    they were not written: `tradelab dashboard` writes them)."""
    out = {}
    for split in ("train", "test"):
        folder = Path(root) / EVAL_DIR / split
        if has_result(folder):
            out[split] = read_result(folder)
    return out


def read_train_run_diagnostics(root: str | Path) -> dict | None:
    """A train run's policy diagnostics, a one-row table (``eval/policy_diagnostics.json``:
    the layout of ``table1.json``'s), None when they were not written."""
    return _json_if_exists(Path(root) / EVAL_DIR / TRAIN_DIAGNOSTICS_FILE)


def read_references(root: str | Path) -> dict[str, dict[str, ResultFolder]]:
    """The reference backtests written next to a result (``reference/<name>/<split>/``):
    ``{name: {split: ResultFolder}}``, only those present."""
    out: dict[str, dict[str, ResultFolder]] = {}
    for name in REFERENCES:
        for split in ("train", "test", "all"):
            folder = Path(root) / REFERENCE_DIR / name / split
            if has_result(folder):
                out.setdefault(name, {})[split] = read_result(folder)
    return out


def experiment_is_synthetic(root: str | Path) -> bool:
    """Whether an experiment ran on synthetic data: generated (``spec.data.kind``), or
    panels built from the synthetic market's store (``provenance.data.synthetic``)."""
    path = Path(root) / EXPERIMENT_FILE
    if not path.exists():
        return False
    doc = json.loads(path.read_text())
    return (doc["spec"]["data"].get("kind") == "synthetic"
            or bool(doc.get("provenance", {}).get("data", {}).get("synthetic")))


def finished_runs(root: str | Path) -> list[FinishedRun]:
    """The finished runs of an experiment folder, sorted by lambda then seed."""
    out = []
    for done in sorted((Path(root) / RUNS_DIR).glob(f"*/{DONE_FILE}")):
        res = _with_reading(json.loads(done.read_text())["result"])
        for split in ("train", "test"):
            if isinstance(res.get(split), dict):
                res[split] = _upgrade_row(res[split])
        out.append(FinishedRun(float(res["lam"]), int(res["seed"]), done.parent, res))
    return sorted(out, key=lambda r: (r.lam, r.seed))


def run_evaluation(run: FinishedRun, split: str) -> ResultFolder | None:
    """The run's backtest of ``split`` ('train' or 'test'), None if it has none (a split
    without bars is not evaluated)."""
    folder = run.dir / EVAL_DIR / split
    return read_result(folder) if has_result(folder) else None


def training_rows(run_dir: str | Path) -> list[dict[str, str]]:
    """The run's per-epoch training metrics (``metrics.csv``, one dict of strings per
    epoch; empty if the file is missing), each with the ``return_reading`` and
    ``pnl_unit`` of its PnL and reward columns: the file's own columns, or for a file
    written before it had them, the run's ``config.json`` ``[env] returns``."""
    path = Path(run_dir) / TRAINING_METRICS_FILE
    if not path.exists():
        return []
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    if rows and not rows[0].get("return_reading"):
        cfg = _json_if_exists(Path(run_dir) / TRAIN_CONFIG_FILE) or {}
        reading = (cfg.get("env") or {}).get("returns")
        rows = [_with_reading(r, reading) for r in rows]
    return rows


def read_market(root: str | Path) -> pd.DataFrame | None:
    """Close prices of the experiment's panel, indexed by timestamp (UTC-aware), one
    float64 column per pair (NaN where a pair has no bar); None if the file is missing."""
    import pandas as pd

    from data_pipeline.utc import utc_index

    path = Path(root) / MARKET_FILE
    if not path.exists():
        return None
    df = pd.read_parquet(path).set_index("timestamp")
    df.index = utc_index(df.index)
    return df


def _json_if_exists(path: Path):
    return json.loads(path.read_text()) if path.exists() else None


def read_table_one(root: str | Path) -> dict | None:
    """Table I of an experiment (``table1.json``), None before any run finished."""
    return _json_if_exists(Path(root) / TABLE_ONE_FILE)


def read_shift_summary(root: str | Path) -> dict | None:
    """The shift sweep's summary (``shift/shift.json``), None if no sweep ran."""
    return _json_if_exists(Path(root) / SHIFT_SUMMARY_FILE)


def read_robustness(root: str | Path) -> tuple[dict, pd.DataFrame] | None:
    """The perturbation suite's summary (``robustness/robustness.json``) and its rows (one
    per method, seed, perturbation and split: ``robustness/robustness.parquet``), None if
    no suite ran. A suite folder itself (``tradelab robustness --out DIR``, the files at
    its top: :func:`is_robustness_folder`) is read the same way."""
    import pandas as pd

    root = Path(root)
    flat = is_robustness_folder(root)
    summary = _json_if_exists(root / (Path(ROBUSTNESS_SUMMARY_FILE).name if flat
                                      else ROBUSTNESS_SUMMARY_FILE))
    path = root / (Path(ROBUSTNESS_FILE).name if flat else ROBUSTNESS_FILE)
    if summary is None or not path.exists():
        return None
    return summary, pd.read_parquet(path)


def is_robustness_folder(root: str | Path) -> bool:
    """A perturbation suite's own folder (``tradelab robustness ... --out DIR``: its files
    at the top), not an experiment."""
    root = Path(root)
    return ((root / Path(ROBUSTNESS_SUMMARY_FILE).name).exists()
            and (root / Path(ROBUSTNESS_FILE).name).exists() and not is_experiment(root))


def is_shift_folder(root: str | Path) -> bool:
    """A shift sweep's own folder (``tradelab shift ... --out DIR``: ``shift.json`` at its
    top), not an experiment."""
    return (Path(root) / Path(SHIFT_SUMMARY_FILE).name).exists() and not is_experiment(root)


def read_shift_folder(root: str | Path) -> dict:
    """The summary of a shift sweep's own folder (:func:`is_shift_folder`)."""
    return json.loads((Path(root) / Path(SHIFT_SUMMARY_FILE).name).read_text())


def is_walkforward(root: str | Path) -> bool:
    """A walk-forward folder (``tradelab walkforward --out``) with its tables written."""
    return (Path(root) / WALKFORWARD_FILE).exists() and (
        Path(root) / WALKFORWARD_SUMMARY_FILE).exists()


def read_walkforward(root: str | Path) -> tuple[dict, pd.DataFrame]:
    """A walk-forward's summary (``walkforward_summary.json``) and its stitched
    out-of-sample series (``walkforward_oos.parquet``: lam, seed, fold, timestamp (UTC),
    pnl, cum_pnl)."""
    import pandas as pd

    from data_pipeline.utc import utc_index

    summary = json.loads((Path(root) / WALKFORWARD_SUMMARY_FILE).read_text())
    oos = pd.read_parquet(Path(root) / WALKFORWARD_OOS_FILE)
    oos["timestamp"] = utc_index(oos["timestamp"])
    return summary, oos


# A bake-off folder (tradelab.experiments.trading.bakeoff, `tradelab bakeoff`).
BAKEOFF_FILE = "bakeoff.json"
BAKEOFF_SUMMARY_FILE = "bakeoff_summary.json"


def is_bakeoff(root: str | Path) -> bool:
    """A bake-off folder (``tradelab bakeoff --out``) with its tables written."""
    return (Path(root) / BAKEOFF_FILE).exists() and (Path(root) / BAKEOFF_SUMMARY_FILE).exists()


def read_bakeoff_summary(root: str | Path) -> dict:
    """A bake-off's summary (``bakeoff_summary.json``)."""
    return json.loads((Path(root) / BAKEOFF_SUMMARY_FILE).read_text())


# A comparison folder (tradelab.experiments.trading.compare, `tradelab compare`).
COMPARE_FILE = "compare.json"
COMPARE_PNL_FILE = "compare.parquet"


def is_compare(root: str | Path) -> bool:
    """A comparison folder (``tradelab compare --out``), complete (compare.json is written
    last)."""
    return (Path(root) / COMPARE_FILE).exists() and (Path(root) / COMPARE_PNL_FILE).exists()


def read_compare(root: str | Path) -> tuple[dict, pd.DataFrame]:
    """A comparison's document (``compare.json``) and its per-bar portfolio PnL
    (``compare.parquet``: strategy, seed (null for a deterministic strategy), timestamp
    (UTC), pnl, cum_pnl)."""
    import pandas as pd

    from data_pipeline.utc import utc_index

    doc = json.loads((Path(root) / COMPARE_FILE).read_text())
    frame = pd.read_parquet(Path(root) / COMPARE_PNL_FILE)
    frame["timestamp"] = utc_index(frame["timestamp"])
    return doc, frame


def is_param_grid(root: str | Path) -> bool:
    """A parameter grid folder (``tradelab backtest --param fast=5,10,20 ...``): its
    grid.json (written last) and grid.parquet."""
    return (Path(root) / GRID_FILE).exists() and (Path(root) / GRID_TABLE_FILE).exists()


def read_param_grid(root: str | Path) -> tuple[dict, pd.DataFrame]:
    """A parameter grid's record (``grid.json``: axes, trials, the selection-bias report,
    units) and its table (``grid.parquet``: one row per combination, its parameters,
    ``evaluated``, ``skipped_reason`` and every metric)."""
    import pandas as pd

    doc = json.loads((Path(root) / GRID_FILE).read_text())
    return doc, pd.read_parquet(Path(root) / GRID_TABLE_FILE)


# --------------------------------------------------------------- CartPole grid folders
def read_cartpole_evals(root: str | Path) -> list[dict]:
    """Every evaluation of every run of a CartPole grid (``evals.csv``), with
    ``env_steps`` and ``mean`` as floats and ``seed`` as int (other columns as text)."""
    with open(Path(root) / CARTPOLE_EVALS_FILE, newline="") as fh:
        rows = list(csv.DictReader(fh))
    for r in rows:
        r["env_steps"] = float(r["env_steps"])
        r["mean"] = float(r["mean"])
        r["seed"] = int(r["seed"])
    return rows


def read_cartpole_summary(root: str | Path) -> list[dict] | None:
    """Table II rows of a CartPole grid (``summary.json``), None if missing."""
    return _json_if_exists(Path(root) / CARTPOLE_SUMMARY_FILE)
