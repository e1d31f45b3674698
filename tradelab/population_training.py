"""P run folders trained as one population: one
:class:`strategies.population.PopulationPPO` on one panel, each member's folder kept by a
:class:`tradelab.training.RunFolder` exactly as a run alone keeps its own.

Each member's folder holds what a run alone's holds (config.json, provenance.json,
metrics.csv, tb/, last.pt, final.pt: :mod:`tradelab.training`), with one addition: the
``backend`` record of config.json and provenance.json carries ``population``, the
population it trained in (size, update path, label, device, its index and the runs beside
it). Every member's checkpoint is a run alone's (:meth:`PopulationPPO.member_state`), so a
member continues alone, loads for backtests, or continues in a population.

Resume: every member continues from its own ``last.pt``; the members of one population
must be at one epoch (the runner groups them so: ``tradelab.experiments.trading.grid``).
Because each member's env seeds, generators and optimizer state are its own and in its
checkpoint, a population resumed after ``kill -9`` ends with the weights of an
uninterrupted one (tests/test_population_grid.py).

The periodic train/test PnL and the final positions are evaluated for all members at once
(:func:`tradelab.population_policies.members_positions`: one network call per bar for all
members), each with its own actor.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import replace
from functools import partial
from pathlib import Path

import numpy as np

from strategies.checkpoint import FINAL, LAST
from strategies.ppo import NonFiniteLossError
from tradelab.config import TrainConfig
from tradelab.errors import ConfigError
from tradelab.training import (
    RunFolder,
    TrainingDivergedError,
    TrainResult,
    saved_epoch,
    split_pnl,
)

log = logging.getLogger(__name__)


def member_key(cfg: TrainConfig) -> dict:
    """A config as a dict without what may differ between the members of one population
    (``ppo.seed``, ``ppo.lam``, ``ppo.regularizer``): configs with one key train
    together."""
    from strategies.population import MEMBER_FIELDS

    doc = cfg.to_dict()
    doc["ppo"] = {k: v for k, v in doc["ppo"].items() if k not in MEMBER_FIELDS}
    return doc


class PopulationRun:
    """P run folders trained together (module docstring).

    Args:
        out_dirs: the members' run folders. cfgs: their configs, one per folder, equal but
            for ``ppo.seed`` and ``ppo.lam``. panel: the market panel all train on.
        panel_info, provenance: as :class:`tradelab.training.TrainingRun`'s (the same for
            every member). resume: continue every member from its ``last.pt`` (all at one
            epoch); False: every folder is a fresh run.
        device: where the population's networks run ('cpu', or 'cuda' where torch sees a
            GPU: the batched reference update). update: the population's update path
            (:class:`strategies.population.PopulationPPO`'s ``update``).
    """

    def __init__(self, out_dirs: Sequence[str | Path], cfgs: Sequence[TrainConfig], panel, *,
                 panel_info: dict | None = None, provenance: dict | None = None,
                 resume: bool = False, device: str = "cpu", update: str = "auto"):
        from strategies.population import PopulationPPO
        from tradelab.envs.trading import TradingVectorEnv

        out_dirs, cfgs = [Path(d) for d in out_dirs], list(cfgs)
        if not cfgs or len(out_dirs) != len(cfgs):
            raise ValueError("a population run needs one config per run folder")
        key = member_key(cfgs[0])
        for d, c in zip(out_dirs, cfgs, strict=True):
            if member_key(c) != key:
                raise ConfigError(f"{d} cannot train in this population: its config differs "
                                  f"from {out_dirs[0]}'s in more than ppo.seed, ppo.lam and "
                                  "ppo.regularizer")
        self.cfgs, self.panel, self.size = cfgs, panel, len(cfgs)
        self.total = cfgs[0].ppo.epochs
        self.folders = [RunFolder(d, c, panel, panel_info=panel_info, provenance=provenance)
                        for d, c in zip(out_dirs, cfgs, strict=True)]
        payloads = []
        if resume:
            payloads = [f.saved() for f in self.folders]
            epochs = {int(p["epoch"]) for p in payloads}
            if len(epochs) > 1:
                raise ConfigError(f"cannot resume {', '.join(map(str, out_dirs))} as one "
                                  f"population: their last checkpoints are at epochs "
                                  f"{sorted(epochs)}; resume each epoch's runs apart")
        else:
            for f in self.folders:
                f.refuse_existing()
        cfg = cfgs[0]
        env = TradingVectorEnv(panel, num_envs=self.size * cfg.ppo.n_envs,
                               config=replace(cfg.env, split="train"), members=self.size)
        self.ppo = PopulationPPO(env, [c.ppo for c in cfgs], cfg.network, device=device,
                                 update=update)
        names = [d.name for d in out_dirs]
        for p, folder in enumerate(self.folders):
            shell = self.ppo.members[p]
            folder.backend = {**shell.backend.record(),
                              "population": self.record(p, names)}
            folder.backend_obj = shell.backend
            folder.regularizer = shell.regularizer.record()
        if resume:
            for p, (folder, payload) in enumerate(zip(self.folders, payloads, strict=True)):
                state = dict(payload["trainer"])
                if state.get("backend") == self.ppo.label:  # saved by this same path
                    state["backend"] = self.ppo.members[p].backend.label
                self.ppo.load_member_state(p, state)
                folder.resumed(payload, self.ppo.epoch)
        else:
            for folder in self.folders:
                folder.create()
        self._positions: dict[tuple, list[np.ndarray]] = {}
        log.info("%s: %d members from epoch %d", self.ppo.label, self.size, self.ppo.epoch)

    def record(self, p: int, names: Sequence[str]) -> dict:
        """What member p's folder records of its population: the population's
        :meth:`~strategies.population.PopulationPPO.record` with its members as run
        folder, seed and lambda, and ``member``: p."""
        rec = self.ppo.record()
        rec["members"] = [{"run": name, "seed": c.ppo.seed, "lam": c.ppo.lam}
                          for name, c in zip(names, self.cfgs, strict=True)]
        rec["member"] = p
        return rec

    @property
    def epoch(self) -> int:
        return self.ppo.epoch

    @property
    def finished(self) -> bool:
        """Every member has trained all its epochs and written ``final.pt``."""
        return self.ppo.epoch >= self.total and all((f.out / FINAL).exists()
                                                    for f in self.folders)

    def payload(self, p: int) -> dict:
        """Member p's checkpoint payload (a run alone's: its trainer state is
        :meth:`~strategies.population.PopulationPPO.member_state`)."""
        return self.folders[p].payload(self.ppo.member_state(p), self.ppo.epoch,
                                       self.ppo.net_config, self.ppo.n_actions)

    def checkpoint(self, final: bool = False) -> None:
        for p, folder in enumerate(self.folders):
            folder.checkpoint(self.payload(p), final)

    # ------------------------------------------------------------------ evaluation
    def actors(self):
        """The members' current actors as one :class:`strategies.stacked.StackedNet`."""
        from strategies.stacked import StackedNet

        if self.ppo.update_path == "batched":  # the stacked weights are the trained ones
            return self.ppo.actor
        return StackedNet([m.actor for m in self.ppo.members], self.ppo.device)

    def positions(self, part) -> list[np.ndarray]:
        """Each member's deterministic positions over ``part`` (a split of the panel) with
        its current weights, all members at once (kept for the epoch: the final
        evaluation reuses those of the last epoch's)."""
        from tradelab.population_policies import members_positions

        key = (self.ppo.epoch, part.n_bars, str(part.timestamps[0]) if part.n_bars else "")
        if key not in self._positions:  # those of earlier epochs are dropped
            self._positions = {k: v for k, v in self._positions.items()
                               if k[0] == self.ppo.epoch}
            self._positions[key] = members_positions(self.actors(), self.ppo.adapter, part,
                                                     self.cfgs[0].env)
        return self._positions[key]

    def evaluate_pnl(self) -> list[dict[str, float]]:
        """Each member's train/test PnL (:func:`tradelab.training.evaluate_pnl`'s)."""
        env = self.cfgs[0].env
        return [split_pnl(self.panel, env, lambda part, p=p: self.positions(part)[p])
                for p in range(self.size)]

    # ------------------------------------------------------------------ training
    def run(self, on_epoch: Callable[[list[dict]], None] | None = None,
            hparams: bool = True) -> list[TrainResult]:
        """Train every member to ``ppo.epochs`` (a population whose members have all
        finished and written ``final.pt`` is left as it is). Each epoch: one row per
        member in its metrics.csv and TensorBoard, the evaluation when due, ``last.pt``
        when due; at the end every member's ``final.pt``. ``hparams``: as
        :meth:`tradelab.training.TrainingRun.run`'s."""
        total, folders = self.total, self.folders
        if self.finished:
            return [TrainResult(self.ppo.epoch, f.out / FINAL, {}) for f in folders]
        for folder in folders:
            folder.open(self.ppo.epoch)
        try:
            while self.ppo.epoch < total:
                try:
                    rows = self.ppo.train_epoch()
                except NonFiniteLossError as exc:
                    raise self._diverged(exc) from exc
                epoch = rows[0].epoch
                due: list = (self.evaluate_pnl() if folders[0].eval_due(epoch, total)
                              else [None] * self.size)
                written = [f.record(m, pnl) for f, m, pnl in zip(folders, rows, due,
                                                                 strict=True)]
                if folders[0].checkpoint_due(epoch, total):
                    for folder in folders:
                        folder.flush()
                    self.checkpoint()
                if on_epoch is not None:
                    on_epoch(written)
        finally:
            for folder in folders:
                folder.close()
        self.checkpoint(final=True)
        if hparams:
            pnls: list[dict[str, float]] = []

            def evaluate(p: int) -> dict[str, float]:  # once for all members, if at all
                if not pnls:
                    pnls.extend(self.evaluate_pnl())
                return pnls[p]

            for p, folder in enumerate(folders):
                folder.write_hparams(folder.final_pnl(partial(evaluate, p)), self.ppo.epoch)
        return [TrainResult(self.ppo.epoch, f.out / FINAL, f.row) for f in folders]

    def _diverged(self, exc: NonFiniteLossError) -> TrainingDivergedError:
        first = self.folders[0].out / LAST
        kept = (f"Each member's last good checkpoint is its {LAST} (epoch "
                f"{saved_epoch(first)}), e.g. {first}" if first.exists()
                else "No checkpoint was written yet")
        return TrainingDivergedError(f"training stopped: {exc}. {kept}")


__all__ = ["PopulationRun", "member_key"]
