"""A resumable PPO training run on the trading env: metrics CSV, TensorBoard, checkpoints.

Run folder layout::

    DIR/config.json        the TrainConfig of the run, and under ``backend`` the backend
                           that ran it (:func:`tradelab.provenance.backend_record`; for a
                           member of a population also ``backend.population``, the
                           population it trained in: :mod:`tradelab.population_training`)
    DIR/provenance.json    versions, git commit, data fingerprint and the backend
                           (:func:`tradelab.provenance.provenance`), and ``regularizer``:
                           what ran (:meth:`strategies.regularizers.Regularizer.record`);
                           a resumed run adds ``resumed``: the epoch and backend (and a
                           regularizer other than the paper's) of each resumption
    DIR/metrics.csv        one row per epoch (see strategies.ppo.EpochMetrics, + eval PnL),
                           its last two columns the reading of every PnL/reward figure
                           in it (:func:`reading_fields`: return_reading, pnl_unit)
    DIR/tb/                TensorBoard event files: tags grouped train/, rollout/, eval/,
                           and the run's hyperparameters with its final PnL
                           (:mod:`tradelab.tensorboard`)
    DIR/last.pt            latest checkpoint (every ``run.checkpoint_every`` epochs)
    DIR/final.pt           checkpoint at the end of the run

The files and the bookkeeping of each epoch (metrics row, TensorBoard scalars, periodic
evaluation, checkpoints, the final checkpoint, hyperparameters, divergence) are
:class:`RunFolder`'s, shared by a run alone (:class:`TrainingRun`, one
:class:`~strategies.ppo.RecurrentPPO`) and by each member of a population
(:class:`tradelab.population_training.PopulationRun`), so both leave the same folder.

``resume`` reloads ``last.pt`` and continues; because the env of epoch e is reset with a
seed derived from (seed, e) and every RNG state is in the checkpoint, a resumed run ends
with exactly the weights of an uninterrupted one. A NaN/inf loss stops the run with
:class:`TrainingDivergedError`; the last good checkpoint stays on disk.
"""

from __future__ import annotations

import csv
import json
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from data_pipeline.atomic import atomic_path, write_text_atomic
from strategies.checkpoint import (
    FINAL,
    LAST,
    RESUMABLE_FORMATS,
    checkpoint_payload,
    load_checkpoint,
    resumable,
    save_checkpoint,
    source_format,
    trained_on,
)
from strategies.ppo import EpochMetrics, NonFiniteLossError, RecurrentPPO
from tradelab.config import TrainConfig, with_legacy_returns
from tradelab.errors import ConfigError, TradelabError

log = logging.getLogger(__name__)

BACKEND_KEY = "backend"  # config.json: the backend that ran, beside the TrainConfig tables
PROVENANCE_FILE = "provenance.json"
METRICS_FILE = "metrics.csv"
PNL_KEYS = ("train_pnl", "test_pnl")


def read_run_config(path: str | Path) -> dict:
    """A run's config.json as a TrainConfig dict (the record of the backend left out)."""
    data = json.loads(Path(path).read_text())
    data.pop(BACKEND_KEY, None)
    return data


class TrainingDivergedError(TradelabError):
    """The loss became NaN/inf; training stopped and the last good checkpoint was kept."""


def build_trading_ppo(panel, cfg: TrainConfig) -> RecurrentPPO:
    """Recurrent PPO on a training-mode :class:`tradelab.envs.trading.TradingVectorEnv` over the
    panel's train split."""
    from dataclasses import replace

    from tradelab.envs.trading import TradingVectorEnv

    env = TradingVectorEnv(panel, num_envs=cfg.ppo.n_envs, config=replace(cfg.env, split="train"),
                           seed=cfg.ppo.seed)
    return RecurrentPPO(env, cfg.ppo, cfg.network)


def evaluate_pnl(ppo: RecurrentPPO, panel, env) -> dict[str, float]:
    """Eq. 6 PnL (sum over pairs) of the deterministic policy on the train and test splits,
    run in the env of ``env`` (the run's :class:`~tradelab.envs.trading.EnvConfig`) and
    backtested with its cost model."""
    from strategies.agent import RecurrentAgent
    from tradelab.policies import agent_positions

    agent = RecurrentAgent(ppo.actor, None, ppo.adapter)
    return split_pnl(panel, env, lambda part: agent_positions(agent, part, env))


def split_pnl(panel, env, positions_fn: Callable) -> dict[str, float]:
    """``{"train_pnl", "test_pnl"}``: Eq. 6 PnL (sum over pairs) of
    ``positions_fn(split_panel) -> (T_split, P)`` on each split of ``panel``, backtested
    with ``env``'s cost model (NaN for a split of fewer than 2 bars)."""
    from backtests.engine import backtest_panel

    out = {}
    for split in ("train", "test"):
        part = panel.split(split)
        if part.n_bars < 2:
            out[f"{split}_pnl"] = math.nan
            continue
        out[f"{split}_pnl"] = backtest_panel(panel, positions_fn(part), split,
                                             env.cost_model).total
    return out


def reading_fields(cost_model) -> dict[str, str]:
    """What a result file's PnL and reward figures are in, as two fields: the return
    reading of Eq. 6 (``return_reading``: "log" or "simple", the run's ``[env] returns``)
    and its unit in words (``pnl_unit``: :attr:`backtests.costs.CostModel.pnl_unit`, e.g.
    "sum of log returns on 1 unit of notional per pair"). The same keys as a backtest's
    metrics.json meta."""
    return {"return_reading": cost_model.returns, "pnl_unit": cost_model.pnl_unit}


@dataclass
class TrainResult:
    epochs: int
    final_checkpoint: Path
    last_metrics: dict


class RunFolder:
    """One run folder (module docstring) and the bookkeeping of each epoch, whoever trains
    the agent: :class:`TrainingRun` (a run alone) or
    :class:`tradelab.population_training.PopulationRun` (a member of a population).

    Args:
        out_dir: the run folder. cfg: the run's config. panel: the market panel.
        panel_info: extra provenance (path, feature stats) to store in checkpoints.
        backend: the record of the path that trains it (config.json's and
            provenance.json's ``backend``). backend_obj: the
            :class:`strategies.backend.Backend` whose provenance is written.
        provenance: extra keys for provenance.json (e.g. the data spec).
    Attributes:
        regularizer: the record of the regularizer that trains it (provenance.json's
            ``regularizer``), set by the trainer as ``backend`` is.
    """

    def __init__(self, out_dir: str | Path, cfg: TrainConfig, panel, *,
                 panel_info: dict | None = None, backend: dict | None = None,
                 backend_obj=None, provenance: dict | None = None):
        from data_pipeline.features import check_panel_features

        # the config's [features] must be what the panel carries (config.json records it)
        check_panel_features(panel, cfg.features, f"of the run {out_dir}",
                             "the run's config")
        self.out = Path(out_dir)
        self.cfg, self.panel = cfg, panel
        self.fingerprint = panel.fingerprint()
        self.panel_info = {"fingerprint": self.fingerprint,
                           "meta_json": json.dumps(panel.meta, sort_keys=True, default=str),
                           **{k: json.dumps(v, default=str) if not isinstance(v, str) else v
                              for k, v in (panel_info or {}).items()}}
        stats = self.panel_info.get("feature_stats_json")
        self.trained_on = trained_on(panel, returns=cfg.env.cost_model.returns,
                                     feature_stats=json.loads(stats) if stats else None)
        self.backend, self.backend_obj = backend, backend_obj
        self.regularizer: dict | None = None
        self.extra = provenance or {}
        self.reading = reading_fields(cfg.env.cost_model)  # constant columns of each row
        self.writer: Any = None  # a SummaryWriter while open
        self.row: dict = {}

    # ------------------------------------------------------------------ fresh or resumed
    def refuse_existing(self) -> None:
        """A fresh run cannot start in a folder that holds a run's checkpoint."""
        if (self.out / LAST).exists() or (self.out / FINAL).exists():
            raise ConfigError(f"{self.out} already holds a run: pass --resume {self.out} "
                              "to continue it or choose another --out")

    def create(self) -> None:
        """A fresh run: refuse a folder that holds one, write config.json and
        provenance.json, drop a metrics.csv left by a run that never checkpointed."""
        self.refuse_existing()
        self.out.mkdir(parents=True, exist_ok=True)
        self.write_config(self.backend)
        write_text_atomic(self.out / PROVENANCE_FILE,
                          json.dumps(self._provenance_doc(), indent=2))
        if (self.out / METRICS_FILE).exists():
            (self.out / METRICS_FILE).unlink()

    def _provenance_doc(self) -> dict:
        from tradelab.provenance import provenance as run_provenance

        doc = run_provenance(self.panel, self.backend_obj)
        if self.backend is not None:
            doc["backend"] = self.backend
        if self.regularizer is not None:
            doc["regularizer"] = self.regularizer
        return {**doc, **self.extra}

    def write_config(self, backend: dict | None) -> None:
        doc = self.cfg.to_dict()
        if backend is not None:
            doc[BACKEND_KEY] = backend
        write_text_atomic(self.out / "config.json", json.dumps(doc, indent=2))

    def saved(self) -> dict:
        """The checkpoint ``last.pt`` to resume from, checked against this run's config
        (all but ``ppo.epochs``) and panel; its ``trainer`` is the training state."""
        path = self.out / LAST
        if not path.exists():
            raise FileNotFoundError(f"cannot resume: no {LAST} in {self.out}")
        payload = load_checkpoint(path)
        done = int(payload.get("epoch", 0))
        if self.cfg.ppo.epochs < done:
            raise ConfigError(f"cannot resume {self.out} with {self.cfg.ppo.epochs} epochs: "
                              f"it has trained {done} already and --epochs is the new total; "
                              f"give --epochs {done + 1} or more to extend it (nothing was "
                              "changed)")
        if not resumable(payload):
            raise ConfigError(f"cannot resume {self.out}: its checkpoint is "
                              f"{source_format(payload)!r}, written by an older tradelab; "
                              f"this version resumes {', '.join(map(repr, RESUMABLE_FORMATS))} "
                              "runs only. The checkpoint still loads for backtests (tradelab "
                              "backtest --strategy); start a new run to continue training")
        saved = with_legacy_returns(json.loads(payload["config_json"]))
        mine = self.cfg.to_dict()
        saved["ppo"].pop("epochs", None)
        mine["ppo"].pop("epochs", None)
        if saved != mine:
            diff = sorted(f"{sec}.{k}" for sec in mine for k in mine[sec]
                          if saved.get(sec, {}).get(k) != mine[sec][k])
            raise ConfigError(f"cannot resume {self.out}: config differs from the saved run "
                              f"in {diff}")
        if payload["panel"]["fingerprint"] != self.fingerprint:
            was = payload["panel"].get("path")
            hint = (f"; it trained on {was}: pass --features {Path(was).parent}"
                    if was else "")
            raise ConfigError(f"cannot resume {self.out}: the market panel differs from the "
                              f"one it was trained on (fingerprint "
                              f"{payload['panel']['fingerprint']} vs {self.fingerprint})"
                              f"{hint}")
        return payload

    def resumed(self, payload: dict, epoch: int) -> None:
        """After the trainer loaded ``payload``'s state (now at ``epoch``): drop metrics
        rows past it, rewrite config.json for a new total of epochs, and record the
        resumption in provenance.json (not for a finished run looked at again)."""
        _truncate_csv(self.out / METRICS_FILE, epoch, self.reading)
        saved_total = json.loads(payload["config_json"])["ppo"].get("epochs")
        if saved_total != self.cfg.ppo.epochs:  # an explicit new total: the run is that now
            try:
                ran = json.loads((self.out / "config.json").read_text()).get(BACKEND_KEY)
            except (OSError, ValueError):
                ran = None
            self.write_config(ran)
        log.info("resumed %s at epoch %d", self.out, epoch)
        if epoch < self.cfg.ppo.epochs:
            self._record_resume(epoch)

    def _record_resume(self, epoch: int) -> None:
        """Add this resumption's epoch and backend to provenance.json (written fresh, with
        this backend, for a run from before the file)."""
        path = self.out / PROVENANCE_FILE
        try:
            doc = json.loads(path.read_text())
        except (OSError, ValueError):
            doc = self._provenance_doc()
        entry = {"epoch": epoch, "backend": self.backend}
        if not self.cfg.ppo.regularizer.is_paper and self.regularizer is not None:
            entry["regularizer"] = self.regularizer  # e.g. a custom function's digest
        doc.setdefault("resumed", []).append(entry)
        write_text_atomic(path, json.dumps(doc, indent=2))

    # ------------------------------------------------------------------ each epoch
    def open(self, epoch: int) -> None:
        """Open the TensorBoard writer before training on from ``epoch`` (events logged
        past it by a killed run are purged)."""
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(str(self.out / "tb"), purge_step=epoch + 1)
        self.row = {}

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None

    def eval_due(self, epoch: int, total: int) -> bool:
        """Whether the deterministic train/test PnL is evaluated after ``epoch``."""
        every = self.cfg.run.eval_every
        return bool(every) and (epoch % every == 0 or epoch == total)

    def checkpoint_due(self, epoch: int, total: int) -> bool:
        """Whether ``last.pt`` is written after ``epoch`` (the end writes its own)."""
        return epoch % self.cfg.run.checkpoint_every == 0 and epoch < total

    def record(self, m: EpochMetrics, pnl: dict[str, float] | None) -> dict:
        """The epoch's metrics row (``pnl``: the evaluation's train/test PnL, None when
        none was due) appended to metrics.csv and written to TensorBoard; returns it."""
        from tradelab.tensorboard import tag

        row = m.as_dict()
        row["rollout_pnl"] = row["rollout_reward"]
        row.update(pnl if pnl is not None else dict.fromkeys(PNL_KEYS, math.nan))
        row.update(self.reading)
        _append_csv(self.out / METRICS_FILE, row)
        assert self.writer is not None, "open() the run folder first"
        for key, val in row.items():
            if key != "epoch" and isinstance(val, float) and math.isfinite(val):
                self.writer.add_scalar(tag(key), val, m.epoch)
        self.row = row
        return row

    def flush(self) -> None:
        if self.writer is not None:
            self.writer.flush()

    def payload(self, trainer: dict, epoch: int, net_config, n_actions: int) -> dict:
        return checkpoint_payload(
            config=self.cfg.to_dict(), network=net_config.to_dict(), n_actions=n_actions,
            adapter=["features", "position"], trainer=trainer, epoch=epoch,
            panel=self.panel_info, trained_on=self.trained_on)

    def checkpoint(self, payload: dict, final: bool = False) -> Path:
        """``last.pt`` (and ``final.pt`` when ``final``), each written atomically."""
        path = save_checkpoint(self.out / LAST, payload)
        if final:
            path = save_checkpoint(self.out / FINAL, payload)
        return path

    def diverged(self, exc: NonFiniteLossError) -> TrainingDivergedError:
        """The error that stops the run, naming its last good checkpoint."""
        kept = (f"The last good checkpoint is {self.out / LAST} (epoch "
                f"{saved_epoch(self.out / LAST)})" if (self.out / LAST).exists()
                else "No checkpoint was written yet")
        return TrainingDivergedError(f"training stopped: {exc}. {kept}")

    def final_pnl(self, evaluate: Callable[[], dict[str, float]]) -> dict[str, float]:
        """The last row's train/test PnL, or ``evaluate()`` when it has none."""
        pnl = {k: self.row.get(k, math.nan) for k in PNL_KEYS}
        if not all(isinstance(v, float) and math.isfinite(v) for v in pnl.values()):
            pnl = evaluate()
        return pnl

    def write_hparams(self, final: dict[str, float], epoch: int) -> None:
        """The run's hyperparameters (lambda, seed, the config's values) with ``final``
        train/test PnL as the metrics of TensorBoard's HPARAMS tab."""
        from tradelab.tensorboard import write_hparams

        write_hparams(self.out / "tb", self.cfg.to_dict(), final, epoch)


class TrainingRun:
    """One run folder: fresh or resumed.

    Args:
        out_dir: the run folder. cfg: the run's config (on resume, must equal the saved
            one except ``ppo.epochs``). panel: the market panel (on resume, must have the
            saved fingerprint). panel_info: extra provenance (path, feature stats) to
            store in checkpoints. resume: continue from ``out_dir/last.pt``.
            provenance: extra keys for provenance.json (e.g. the data spec).
    """

    def __init__(self, out_dir: str | Path, cfg: TrainConfig, panel, *,
                 panel_info: dict | None = None, resume: bool = False,
                 provenance: dict | None = None):
        # the folder's checks (features, an existing run) before the networks are built
        self.folder = RunFolder(out_dir, cfg, panel, panel_info=panel_info,
                                provenance=provenance)
        self.out, self.cfg, self.panel = self.folder.out, cfg, panel
        self.fingerprint, self.panel_info = self.folder.fingerprint, self.folder.panel_info
        self.trained_on = self.folder.trained_on
        if not resume:
            self.folder.refuse_existing()
        self.ppo = build_trading_ppo(panel, cfg)
        self.backend = self.ppo.backend.record()
        self.folder.backend, self.folder.backend_obj = self.backend, self.ppo.backend
        self.folder.regularizer = self.ppo.regularizer.record()
        if resume:
            payload = self.folder.saved()
            self.ppo.load_state_dict(payload["trainer"])
            self.folder.resumed(payload, self.ppo.epoch)
        else:
            self.folder.create()

    @staticmethod
    def resume_config(out_dir: str | Path, asked: dict[str, tuple[str, object]] | None = None,
                      epochs: int | None = None) -> TrainConfig:
        """The config to resume the run in ``out_dir`` with: its saved ``config.json``,
        with ``epochs`` (the new total, to extend the run) when given. ``asked`` maps a
        key (``'ppo.lam'``) to the option that asked for a value and the value
        (``('--lambda', 0.3)``): a run cannot change on the way, so a value other than the
        saved one is refused naming the option."""
        out = Path(out_dir)
        saved = out / "config.json"
        if not saved.exists():
            raise FileNotFoundError(f"cannot resume: {saved} not found (is {out} a "
                                    "`tradelab train` run folder?)")
        cfg = TrainConfig.from_dict(with_legacy_returns(read_run_config(saved)),
                                    source=str(saved))
        for key, (option, value) in (asked or {}).items():
            was = cfg
            for name in key.split("."):  # ppo.lam, ppo.regularizer.kind
                was = getattr(was, name)
            if value != was:
                raise ConfigError(f"{option} cannot change on --resume (the run was trained "
                                  f"with {key} = {was!r})")
        return cfg if epochs is None else cfg.replace(epochs=epochs)

    @property
    def finished(self) -> bool:
        """The run has trained all ``cfg.ppo.epochs`` and written ``final.pt``."""
        return self.ppo.epoch >= self.cfg.ppo.epochs and (self.out / FINAL).exists()

    def payload(self) -> dict:
        return self.folder.payload(self.ppo.state_dict(), self.ppo.epoch,
                                   self.ppo.net_config, self.ppo.n_actions)

    def checkpoint(self, final: bool = False) -> Path:
        return self.folder.checkpoint(self.payload(), final)

    def run(self, epochs: int | None = None,
            on_epoch: Callable[[dict], None] | None = None,
            hparams: bool = True) -> TrainResult:
        """Train until ``epochs`` epochs in total (default ``cfg.ppo.epochs``). A run that
        has already reached them and written ``final.pt`` is left as it is (no checkpoint
        is rewritten). ``hparams``: at the end, write the hyperparameters and the final
        train/test PnL to TensorBoard (:meth:`write_hparams`; evaluated once if the last
        epoch was not); False when the caller backtests the final policy itself and
        writes them then."""
        total = int(epochs if epochs is not None else self.cfg.ppo.epochs)
        if self.ppo.epoch >= total and (self.out / FINAL).exists():
            return TrainResult(self.ppo.epoch, self.out / FINAL, {})
        folder = self.folder
        folder.open(self.ppo.epoch)
        try:
            while self.ppo.epoch < total:
                try:
                    m: EpochMetrics = self.ppo.train_epoch()
                except NonFiniteLossError as exc:
                    raise folder.diverged(exc) from exc
                pnl = (evaluate_pnl(self.ppo, self.panel, self.cfg.env)
                       if folder.eval_due(m.epoch, total) else None)
                row = folder.record(m, pnl)
                if folder.checkpoint_due(m.epoch, total):
                    folder.flush()
                    self.checkpoint()
                if on_epoch is not None:
                    on_epoch(row)
        finally:
            folder.close()
        final = self.checkpoint(final=True)
        if hparams:
            self.write_hparams(folder.final_pnl(
                lambda: evaluate_pnl(self.ppo, self.panel, self.cfg.env)))
        return TrainResult(self.ppo.epoch, final, folder.row)

    def write_hparams(self, final: dict[str, float]) -> None:
        """The run's hyperparameters (lambda, seed, the config's values) with ``final``
        train/test PnL as the metrics of TensorBoard's HPARAMS tab."""
        self.folder.write_hparams(final, self.ppo.epoch)


def saved_epoch(path: Path) -> str:
    """The epoch of the checkpoint at ``path``, in words where there is none or it is
    unreadable (for error messages)."""
    if not path.exists():
        return "none written yet"
    try:
        return str(load_checkpoint(path)["epoch"])
    except ValueError:
        return "unreadable"


def _append_csv(path: Path, row: dict) -> None:
    """Append ``row`` under the file's own header (a file from an older version keeps its
    columns: values it has no column for are left out, columns the row lacks are
    empty), or write the header first."""
    header = None
    if path.exists() and path.stat().st_size:
        with open(path, newline="") as fh:
            header = next(csv.reader(fh), None)
    with open(path, "a", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=header or list(row), restval="",
                           extrasaction="ignore")
        if header is None:
            w.writeheader()
        w.writerow({k: (f"{v:.9g}" if isinstance(v, float) else v) for k, v in row.items()})


def _truncate_csv(path: Path, epoch: int, constants: dict | None = None) -> None:
    """Keep only rows of epochs <= ``epoch`` (a killed run may have logged past its last
    checkpoint); ``constants`` (the run's :func:`reading_fields`) are added as columns
    where the file, written by an older version, lacks them, so that a resumed run's
    rows state their reading too."""
    if not path.exists():
        return
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        rows = list(reader)
        fields = list(reader.fieldnames or [])
    if not rows:
        return
    extra = {k: v for k, v in (constants or {}).items() if k not in fields}
    keep = [{**r, **extra} for r in rows if int(r["epoch"]) <= epoch]
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=fields + list(extra))
        w.writeheader()
        w.writerows(keep)


def weights_digest(ppo: RecurrentPPO) -> str:
    """Hash of all actor/critic weights (for determinism checks)."""
    import hashlib

    h = hashlib.sha256()
    for net in (ppo.actor, ppo.critic):
        for name, t in sorted(net.state_dict().items()):
            h.update(name.encode())
            h.update(np.ascontiguousarray(t.detach().numpy()).tobytes())
    return h.hexdigest()[:16]


__all__ = ["RunFolder", "TrainingRun", "TrainingDivergedError", "build_trading_ppo",
           "evaluate_pnl", "split_pnl", "weights_digest"]
