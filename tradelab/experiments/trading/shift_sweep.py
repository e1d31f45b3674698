"""The temporal-shift sweep of an experiment's trained agents (paper III-A-4, Fig. 1):
every finished run evaluated, without retraining, on hourly bars shifted by k minutes,
k in -15..+15, with features z-scored by the training statistics of the *unshifted* bars.

The data comes from the experiment's own data (:func:`tradelab.experiments.trading.data.
shifted_panels`: synthetic, or a features folder holding every shifted panel) or from a
candle store (``candles``: :func:`tradelab.experiments.trading.data.candle_shifted_panels`, e.g.
the 1m or 5m windows of real data). Either way every shifted panel is normalised with the
statistics stored with the trained agents (their checkpoints' ``feature_stats_json``), so
that a shift changes the bars and nothing else: panels built with other statistics are
refused, and candles are never used to refit them. The batched PnL, the share of bars
whose position changes with the shift and the summaries across seeds are
:mod:`backtests.shift`. Here: loading the agents, running them (in this process or on a
spawned process pool), writing the result files.

Outputs of :func:`run_shift_sweep` in ``EXPERIMENT/shift/`` (formats: docs/result-files.md):
    shift.json      shifts, period, per method: mean/std across seeds of the summed train and
                    test PnL per shift (Fig. 1), per-seed values, and the stability summary
                    (spread of PnL across shifts); a buy-and-hold reference
    shift_pnl.parquet  long format: method, lam, seed, split, shift, pair, pnl (full detail)
    shift.md        the stability table in Markdown

PnL units: Eq. 6 PnL summed over pairs (additive, one unit of notional per pair).
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

from backtests.costs import CostModel
from backtests.json_safe import json_safe
from backtests.shift import (
    SPLITS,
    ShiftBatch,
    batch_pnl,
    pnl_frame,
    position_change,
    stability_markdown,
    stack_shifts,
    summarize,
)
from backtests.table_one import method_name
from data_pipeline.atomic import atomic_path, write_text_atomic
from data_pipeline.features import FeatureStats
from tradelab.experiments.trading.data import (
    candle_shifted_panels,
    data_stats,
    shifted_panels,
)
from tradelab.experiments.trading.grid import RUNS_DIR, read_spec
from tradelab.items import parse_period

log = logging.getLogger(__name__)

SHIFT_DIR = "shift"
SHIFT_JSON = "shift.json"
SHIFT_PNL = "shift_pnl.parquet"
SHIFT_MD = "shift.md"


def _agent_fn(run_dir: Path) -> tuple[Callable, CostModel]:
    """The run's final agent as ``positions_fn(panel) -> (T, P)``, in the env it trained in,
    and the cost model it was trained with (:func:`tradelab.policies.checkpoint_policy`)."""
    from strategies.checkpoint import FINAL
    from tradelab.policies import checkpoint_policy

    return checkpoint_policy(run_dir / FINAL)


def run_stats(runs_dir: Path, jobs) -> FeatureStats | None:
    """The feature statistics stored with the finished runs' checkpoints (one set: the runs
    of an experiment train on one panel), or None if they predate storing them."""
    from strategies.checkpoint import FINAL, load_checkpoint

    found: dict[str, FeatureStats] = {}
    for job in jobs:
        text = load_checkpoint(runs_dir / job.name / FINAL).get("panel", {}).get(
            "feature_stats_json")
        if text:
            found[job.name] = FeatureStats.from_dict(json.loads(text))
    if len({json.dumps(st.to_dict(), sort_keys=True) for st in found.values()}) > 1:
        raise ValueError(f"the runs in {runs_dir} were trained with different feature "
                         f"statistics ({', '.join(sorted(found))}): sweep them separately")
    return next(iter(found.values()), None)


def _check_stats(panels: dict, data: dict, stats: FeatureStats | None) -> None:
    """A features folder's shifted panels must carry the agents' statistics (their
    ``.stats.json``): panels refitted on other bars would change the inputs' scale."""
    from data_pipeline.features import stats_path
    from data_pipeline.panel import panel_path

    if stats is None or data.get("kind") != "features":
        return
    want = json.dumps(stats.to_dict(), sort_keys=True)
    for k in panels:
        path = stats_path(panel_path(data["features"], data.get("timeframe", "1h"), k))
        if path.exists() and json.dumps(FeatureStats.load(path).to_dict(),
                                        sort_keys=True) != want:
            raise ValueError(
                f"the shift {k:+d} panel in {data['features']} was normalised with other "
                f"statistics ({path}) than the agents trained with: build the shifted "
                "panels with the agents' (tradelab data build --all-shifts --stats "
                "FEATURES/1h_shift+0.stats.json) or let the sweep build them from the "
                "candles (tradelab shift --candles STORE)")


def _sweep_panels(source: dict, shifts: list[int]) -> tuple[dict, dict]:
    """The shifted panels of a sweep and a description of where they came from.
    ``source``: {"data": DataSpec dict, "stats": stats dict or None, "candles": store
    folder or None}."""
    stats = None if source.get("stats") is None else FeatureStats.from_dict(source["stats"])
    if source.get("candles"):
        if stats is None:
            raise ValueError("a sweep from candles needs the agents' feature statistics, "
                             "and neither their checkpoints nor the experiment's data hold "
                             "them")
        panels, where = candle_shifted_panels(source["candles"], stats, shifts,
                                              source["data"].get("timeframe", "1h"))
        return panels, {"candles": str(source["candles"]), "source_timeframes": where.pairs,
                        "skipped_pairs": where.skipped}
    panels = shifted_panels(source["data"], shifts)
    _check_stats(panels, source["data"], stats)
    return panels, {"data": source["data"]}


_WORKER_BATCH: ShiftBatch | None = None


def _init_worker(parent: int, source: dict, shifts: list[int], period: str | None) -> None:
    """Process-pool initializer: end with the sweep's process (``parent``), build the
    stacked batch once per worker process."""
    global _WORKER_BATCH
    import torch

    from tradelab.runner import end_with_parent

    end_with_parent(parent)
    torch.set_num_threads(1)
    _WORKER_BATCH = stack_shifts(_sweep_panels(source, shifts)[0], SPLITS,
                                 parse_period(period))


def _worker_pnl(run_dir: str) -> tuple[np.ndarray, np.ndarray, CostModel]:
    """(S, K, P) PnL and (S, K) position change of one run on the worker's batch, and the
    run's cost model."""
    batch = _WORKER_BATCH
    assert batch is not None, "the pool's initializer (_init_worker) builds it"
    fn, cost_model = _agent_fn(Path(run_dir))
    positions = fn(batch.panel)
    return (batch_pnl(batch, positions, cost_model),
            position_change(batch, positions), cost_model)


def run_shift_sweep(root: str | Path, shifts: Iterable[int] = range(-15, 16),
                    period: str | None = None, progress: Callable | None = None,
                    baselines: Iterable[str] = ("buy_and_hold",),
                    workers: int = 1, candles: str | Path | None = None,
                    out: str | Path | None = None, allow_other_panel: bool = False) -> dict:
    """The shift sweep of every finished run of the experiment at ``root``; writes
    ``out`` (default ``root/shift/``; see the module docstring) and returns the summary
    dict.

    ``candles``: a candle store to build the shifted bars from (each pair from its
    coarsest timeframe that tiles every shift; pairs it cannot build are skipped and
    listed), normalised with the agents' statistics; default: the experiment's own data.
    Candles of another kind than the agents trained on (synthetic vs exchange) are refused
    unless ``allow_other_panel`` (:func:`tradelab.policies.check_runs_on_panel`).
    ``workers`` > 1 evaluates that many agents at once in spawned processes (each builds
    the stacked batch once); 1 runs in this process. ``progress(done, total, name)`` is
    called after each agent."""
    import pandas as pd

    from strategies.baselines import baseline_positions
    from tradelab.runner import is_done

    root = Path(root)
    spec = read_spec(root)
    shifts = sorted({int(k) for k in shifts})
    rng = parse_period(period)
    runs_dir = root / RUNS_DIR
    jobs = [j for j in spec.jobs() if is_done(runs_dir, j)]
    if not jobs:
        raise FileNotFoundError(f"no finished run in {runs_dir}: run `tradelab experiment "
                                f"--out {root}` first")
    stats = run_stats(runs_dir, jobs) or data_stats(spec.data)
    source: dict[str, Any] = {"data": spec.data,
                              "stats": None if stats is None else stats.to_dict(),
              "candles": None if candles is None else str(candles)}
    panels, origin = _sweep_panels(source, shifts)
    if candles is not None:
        from tradelab.policies import check_runs_on_panel

        check_runs_on_panel([runs_dir / j.name for j in jobs], panels[shifts[0]],
                            panel_stats=source["stats"], allow_other_panel=allow_other_panel)
    batch = stack_shifts(panels, SPLITS, rng)
    if int(batch.bars.sum()) == 0:
        raise ValueError(f"--period {period} holds no bar of the data "
                         f"({panels[shifts[0]].timestamps[0]} .. "
                         f"{panels[shifts[0]].timestamps[-1]})")
    log.info("shift sweep: %d runs x %d shifts x %d pairs x 2 splits = %d columns, %d rows",
             len(jobs), len(shifts), len(batch.pairs), batch.panel.n_pairs,
             batch.panel.n_bars)
    pnl: dict[tuple[float, int], np.ndarray] = {}
    changes: dict[tuple[float, int], np.ndarray] = {}
    rows = []
    cost_model = CostModel()
    import torch

    # One thread: the per-bar LSTM steps are tiny, and several threads on busy cores are
    # many times slower (docs/experiments.md).
    threads = torch.get_num_threads()
    torch.set_num_threads(1)

    def record(job, values: np.ndarray, change: np.ndarray) -> None:
        lam, seed = float(job.kwargs["lam"]), int(job.kwargs["seed"])
        pnl[lam, seed] = values
        changes[lam, seed] = change
        rows.append(pnl_frame(values, batch, method_name(lam), lam, seed))
        if progress:
            progress(len(pnl), len(jobs), job.name)

    try:
        if workers > 1 and len(jobs) > 1:
            from concurrent.futures import ProcessPoolExecutor, as_completed
            from multiprocessing import get_context

            with ProcessPoolExecutor(max_workers=min(workers, len(jobs)),
                                     mp_context=get_context("spawn"),
                                     initializer=_init_worker,
                                     initargs=(os.getpid(), source, shifts,
                                               period)) as pool:
                futures = {pool.submit(_worker_pnl, str(runs_dir / j.name)): j for j in jobs}
                for fut in as_completed(futures):
                    values, change, cost_model = fut.result()
                    record(futures[fut], values, change)
            rows.sort(key=lambda f: (f["lam"].iat[0], f["seed"].iat[0]))
        else:
            for job in jobs:
                fn, cost_model = _agent_fn(runs_dir / job.name)
                positions = fn(batch.panel)
                record(job, batch_pnl(batch, positions, cost_model),
                       position_change(batch, positions))
    finally:
        torch.set_num_threads(threads)
    summary = summarize(pnl, shifts, changes=changes)
    ref = {}
    for name in baselines:
        b = batch_pnl(batch, baseline_positions(name, batch.panel), cost_model).sum(axis=2)
        ref[name] = {s: b[si].tolist() for si, s in enumerate(SPLITS)}
    summary.update(period=period, baselines=ref, pairs=list(batch.pairs),
                   bars={s: batch.bars[si].tolist() for si, s in enumerate(SPLITS)},
                   nominal_range={s: [batch.start[si], batch.end[si]]
                                  for si, s in enumerate(SPLITS)},
                   synthetic=bool(batch.panel.synthetic), source=origin,
                   returns=cost_model.returns,
                   stats_train_end=None if stats is None else stats.train_end,
                   units=f"Eq. 6 PnL on {cost_model.returns} returns summed over pairs "
                   "(additive)")
    out = Path(out) if out is not None else root / SHIFT_DIR
    out.mkdir(parents=True, exist_ok=True)
    frame = pd.concat(rows, ignore_index=True)
    with atomic_path(out / SHIFT_PNL) as tmp:
        frame.to_parquet(tmp, index=False)
    write_text_atomic(out / SHIFT_MD, stability_markdown(summary))
    write_text_atomic(out / SHIFT_JSON, json.dumps(json_safe(summary), indent=2))
    return summary
