"""The bake-off's selection runs (:mod:`tradelab.experiments.trading.bakeoff`): trained on
the bars before the inner validation window, their deterministic policy evaluated on that
window alone every ``every`` epochs and at the end.

The selection panel's test split is the validation window, so a run's validation PnL at an
epoch is the ``test_pnl`` a run with ``run.eval_every = every`` would log; the training
split is not evaluated (the choice needs none of it, and on the development data it is
the larger part of an evaluation's cost) and no final backtest is written. Each
evaluation appends ``epoch,val_pnl`` to the run folder's ``validation.csv``; a resumed run
first drops the rows past the epoch it resumes from (a killed run may have logged past its
last checkpoint), so its file is what an uninterrupted run writes.

Runs alone (:func:`select_run`) and populations (:func:`select_population`, the runner's
:class:`tradelab.runner.Batching` target, grouped by :func:`select_key`) leave the same
folder: the run folder of :mod:`tradelab.training` plus ``validation.csv`` and
``done.json``.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Callable
from pathlib import Path

VALIDATION_FILE = "validation.csv"
KEY_TARGET = "tradelab.experiments.trading.bakeoff_selection:select_key"
RUN_TARGET = "tradelab.experiments.trading.bakeoff_selection:select_run"
POPULATION_TARGET = "tradelab.experiments.trading.bakeoff_selection:select_population"


def validation_due(epoch: int, every: int, total: int) -> bool:
    return epoch % every == 0 or epoch == total


def read_validation(run_dir: str | Path) -> list[tuple[int, float]]:
    """``[(epoch, val_pnl), ...]`` of a run's validation.csv (empty if there is none)."""
    path = Path(run_dir) / VALIDATION_FILE
    if not path.exists():
        return []
    with open(path, newline="") as fh:
        return [(int(r["epoch"]), float(r["val_pnl"])) for r in csv.DictReader(fh)]


class _Log:
    """A run's validation.csv, truncated to the epochs up to ``start`` when opened."""

    def __init__(self, run_dir: Path, start: int):
        from data_pipeline.atomic import write_text_atomic

        self.path = Path(run_dir) / VALIDATION_FILE
        kept = [(e, v) for e, v in read_validation(run_dir) if e <= start]
        write_text_atomic(self.path, "epoch,val_pnl\n"
                          + "".join(f"{e},{v!r}\n" for e, v in kept))
        self.rows = kept

    def add(self, epoch: int, pnl: float) -> None:
        with open(self.path, "a", newline="") as fh:
            fh.write(f"{epoch},{pnl!r}\n")
        self.rows.append((epoch, pnl))


def _val_pnl(panel, env, positions: Callable) -> float:
    """Eq. 6 PnL (sum over pairs) of ``positions(test split)`` on the panel's test split,
    with ``env``'s cost model (NaN for a split of fewer than 2 bars)."""
    from backtests.engine import backtest_panel

    part = panel.split("test")
    if part.n_bars < 2:
        return math.nan
    return float(backtest_panel(panel, positions(part), "test", env.cost_model).total)


def _result(cfg, epochs: int, rows: list[tuple[int, float]], out_dir: Path) -> dict:
    from backtests.json_safe import json_safe
    from tradelab.experiments.trading.diagnostics import training_diagnostics
    from tradelab.training import reading_fields

    return json_safe({"lam": cfg.ppo.lam, "seed": cfg.ppo.seed, "epochs": epochs,
                      **reading_fields(cfg.env.cost_model),
                      "validation": [[e, v] for e, v in rows],
                      "val_pnl": rows[-1][1] if rows else None,
                      "diagnostics": training_diagnostics(Path(out_dir) / "metrics.csv")})


def select_key(out_dir: Path, config: dict, data: dict, lam: float, seed: int,
               epochs: int | None = None, every: int = 1) -> tuple | None:
    """The population key of a selection run: the trading grid's
    (:func:`tradelab.experiments.trading.grid.population_key`) and ``every``."""
    from tradelab.experiments.trading.grid import population_key

    key = population_key(out_dir, config, data, lam, seed, epochs)
    return None if key is None else (*key, int(every))


def select_run(out_dir: Path, config: dict, data: dict, lam: float, seed: int,
               epochs: int | None = None, every: int = 1) -> dict:
    """One selection run alone (module docstring); returns its done.json result: lam,
    seed, epochs, the return reading, ``validation`` ([[epoch, val_pnl], ...]), the last
    ``val_pnl`` and the training diagnostics."""
    from strategies.agent import RecurrentAgent
    from strategies.checkpoint import LAST
    from tradelab.experiments.trading.data import experiment_panel
    from tradelab.experiments.trading.grid import panel_info, run_config
    from tradelab.policies import agent_positions
    from tradelab.training import TrainingRun

    out_dir = Path(out_dir)
    cfg = run_config(out_dir, config, lam, seed, epochs)
    panel = experiment_panel(data)
    out_dir.mkdir(parents=True, exist_ok=True)
    run = TrainingRun(out_dir, cfg, panel, panel_info=panel_info(data),
                      resume=(out_dir / LAST).exists(), provenance={"data_spec": data})
    log = _Log(out_dir, run.ppo.epoch)
    total = cfg.ppo.epochs

    def on_epoch(row: dict) -> None:
        epoch = int(row["epoch"])
        if validation_due(epoch, every, total):
            actor = run.ppo.actor
            mode = actor.training
            agent = RecurrentAgent(actor, None, run.ppo.adapter)
            log.add(epoch, _val_pnl(panel, cfg.env,
                                    lambda part: agent_positions(agent, part, cfg.env)))
            actor.train(mode)

    result = run.run(total, on_epoch=on_epoch, hparams=False)
    return _result(cfg, result.epochs, log.rows, out_dir)


def select_population(out_dirs: list[Path], kwargs: list[dict], device: str = "cpu",
                      update: str = "auto") -> list[dict]:
    """:func:`select_run` for several runs of one :func:`select_key` at once, trained as
    one population (:class:`tradelab.population_training.PopulationRun`), the members'
    validation positions computed all at once."""
    from tradelab.experiments.trading.grid import open_population

    out_dirs = [Path(d) for d in out_dirs]
    every = int(kwargs[0].get("every", 1))
    run, cfgs, panel = open_population(out_dirs, kwargs, device, update)
    logs = [_Log(d, run.epoch) for d in out_dirs]
    total, env = cfgs[0].ppo.epochs, cfgs[0].env

    def on_epoch(rows: list[dict]) -> None:
        epoch = int(rows[0]["epoch"])
        if validation_due(epoch, every, total):
            for p, log in enumerate(logs):
                log.add(epoch, _val_pnl(panel, env,
                                        lambda part, p=p: run.positions(part)[p]))

    results = run.run(on_epoch=on_epoch, hparams=False)
    return [_result(cfg, res.epochs, log.rows, d)
            for cfg, res, log, d in zip(cfgs, results, logs, out_dirs, strict=True)]


def selection_batching(population: bool = True, device: str = "cpu"):
    """The runner's :class:`tradelab.runner.Batching` of the selection runs (None: one
    process per run), as :func:`tradelab.experiments.trading.grid.population_batching`
    decides it."""
    import dataclasses

    from tradelab.experiments.trading.grid import population_batching

    batching = population_batching(population, device)
    if batching is None:
        return None
    return dataclasses.replace(batching, key=KEY_TARGET, target=POPULATION_TARGET)


__all__ = ["POPULATION_TARGET", "RUN_TARGET", "VALIDATION_FILE", "read_validation",
           "select_key", "select_population", "select_run", "selection_batching",
           "validation_due"]

