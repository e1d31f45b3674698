"""Multi-seed experiments (paper III-A-4, Table I): train every (lambda, seed), evaluate the
deterministic policy on the train and test periods of every pair, tabulate across seeds.

An experiment folder (formats: docs/result-files.md)::

    OUT/experiment.json            the spec: config, lambdas, seeds, epochs, data, provenance
    OUT/runs/lambda<L>_seed<S>/    one run per (lambda, seed):
        config.json, metrics.csv, tb/, last.pt, final.pt   (tradelab.training.TrainingRun)
        provenance.json            package versions, git commit, backend, data fingerprint
        eval/train/, eval/test/    backtest result folders (backtests.results.write_result)
        done.json                  the run's summary (with its policy diagnostics on the
                                   test split); its presence marks the run finished
    OUT/table1.json, OUT/table1.md the table across seeds (backtests.table_one), with the
                                   references (buy-and-hold, one-bar momentum, flat,
                                   perfect foresight) on the same panel and costs, and the
                                   policy diagnostics' table (tradelab.experiments.trading.
                                   policy_diagnostics)
    OUT/table1-<returns>.json/.md  the same agents' positions under the other reading of
                                   Eq. 6's return (:func:`retabulate`)
    OUT/market.parquet             close prices of the panel (timestamp + one column per
                                   pair), for the dashboard's price chart

Runs go through :func:`tradelab.runner.run_grid` (local process pool or Ray), so an
interrupted grid resumes: finished runs are skipped and an unfinished run continues from
its last checkpoint. By default the runs that can train together do, as populations
(:func:`population_batching`: one process per population, the runs split evenly over the
workers, each run's folder as a run alone leaves it); ``population=False`` trains one
run per process.

PnL units everywhere: Eq. 6 PnL (additive sum of per-bar returns on one unit of notional
per pair), summed over the pairs of the panel; 0.10 = 10 % of one unit.

This module imports no torch at import time; the job function imports the trainer lazily.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

from backtests.json_safe import json_safe, write_json
from backtests.table_one import table_one
from dashboards.result_files import experiment_is_synthetic
from data_pipeline.atomic import atomic_path
from tradelab.errors import ConfigError
from tradelab.experiments.trading.data import (
    DataSpec,
    check_episode_fits,
    experiment_panel,
    require_available,
)
from tradelab.experiments.trading.policy_diagnostics import add_to_table, write_experiment_table

log = logging.getLogger(__name__)

JOB_TARGET = "tradelab.experiments.trading.grid:train_and_evaluate"
POPULATION_KEY = "tradelab.experiments.trading.grid:population_key"
POPULATION_TARGET = "tradelab.experiments.trading.grid:train_population"
DEVICES = ("cpu", "cuda")
SPEC_FILE = "experiment.json"
MARKET_FILE = "market.parquet"
RUNS_DIR = "runs"
EVAL_DIR = "eval"  # a run's backtest result folders: eval/train/, eval/test/


def run_name(lam: float, seed: int) -> str:
    """The run folder's name of one (lambda, seed), e.g. ``lambda0.3_seed2``."""
    return f"lambda{lam:g}_seed{seed}"


def run_config(out_dir: Path, config: dict, lam: float, seed: int,
               epochs: int | None = None):
    """The TrainConfig of one (lambda, seed) run."""
    from tradelab.config import TrainConfig

    cfg = TrainConfig.from_dict(config, source=f"{out_dir}/config").replace(
        lam=float(lam), seed=int(seed))
    return cfg if epochs is None else cfg.replace(epochs=int(epochs))


def panel_info(data: dict) -> dict:
    """What every checkpoint of a run on ``data`` records of its panel: the data spec and
    the feature statistics (what the shift sweep normalises with)."""
    from tradelab.experiments.trading.data import data_stats

    info: dict[str, object] = {"data_spec": data}
    stats = data_stats(data)
    if stats is not None:
        info["feature_stats_json"] = json.dumps(stats.to_dict())
    return info


def _summary(cfg, epochs: int, overall: dict, out_dir: Path,
             policy: dict | None = None) -> dict:
    """A run's done.json result (:func:`train_and_evaluate`); ``policy``: its policy
    diagnostics (:mod:`tradelab.experiments.trading.policy_diagnostics`)."""
    from tradelab.experiments.trading.diagnostics import training_diagnostics
    from tradelab.experiments.trading.policy_diagnostics import KEY
    from tradelab.training import reading_fields

    pnl = {split: overall.get(split, {}).get("total_pnl", math.nan)
           for split in ("train", "test")}
    return json_safe({"lam": cfg.ppo.lam, "seed": cfg.ppo.seed, "epochs": epochs,
                      "returns": cfg.env.cost_model.returns, **reading_fields(cfg.env.cost_model),
                      "train_pnl": pnl["train"], "test_pnl": pnl["test"],
                      "train": overall.get("train", {}), "test": overall.get("test", {}),
                      "diagnostics": training_diagnostics(out_dir / "metrics.csv"),
                      KEY: policy})


def _eval_meta(cfg, epochs: int) -> dict:
    return {"strategy": f"ppo lambda={cfg.ppo.lam:g}", "lam": cfg.ppo.lam,
            "seed": cfg.ppo.seed, "epochs": epochs}


def _final_pnl(overall: dict) -> dict[str, float]:
    return {f"{split}_pnl": overall.get(split, {}).get("total_pnl", math.nan)
            for split in ("train", "test")}


def train_and_evaluate(out_dir: Path, config: dict, data: dict, lam: float, seed: int,
                       epochs: int | None = None) -> dict:
    """One (lambda, seed) run: train (resuming an interrupted run), then backtest the
    deterministic policy on the train and test split of every pair.

    Args:
        out_dir: the run folder. config: a TrainConfig as a dict (``to_dict()``).
        data: a :class:`DataSpec` as a dict. lam, seed: override ``config.ppo``.
        epochs: total epochs (default ``config.ppo.epochs``).

    Returns:
        JSON-able summary: lam, seed, epochs, the return reading (``returns`` and
        ``return_reading``: "log" or "simple") and the unit of its PnL figures
        (``pnl_unit``), train_pnl, test_pnl, each split's overall backtest metrics and the
        training's collapse diagnostics
        (:func:`tradelab.experiments.trading.diagnostics.training_diagnostics`).
    """
    from backtests.evaluation import evaluate_positions
    from strategies.checkpoint import FINAL, LAST
    from tradelab.experiments.trading.policy_diagnostics import agent_diagnostics, shifted_panel
    from tradelab.policies import agent_positions, load_agent
    from tradelab.training import TrainingRun

    out_dir = Path(out_dir)
    cfg = run_config(out_dir, config, lam, seed, epochs)
    panel = experiment_panel(data)
    out_dir.mkdir(parents=True, exist_ok=True)
    resume = (out_dir / LAST).exists()
    run = TrainingRun(out_dir, cfg, panel, panel_info=panel_info(data), resume=resume,
                      provenance={"data_spec": data})
    result = run.run(cfg.ppo.epochs, hparams=False)  # written below, from the backtests
    agent, env = load_agent(out_dir / FINAL)
    overall = evaluate_positions(panel, lambda part: agent_positions(agent, part, env),
                                 out_dir / EVAL_DIR, env.cost_model,
                                 _eval_meta(cfg, result.epochs))
    run.write_hparams(_final_pnl(overall))
    policy = agent_diagnostics(agent, panel, env, shifted=shifted_panel(data))
    return _summary(cfg, result.epochs, overall, out_dir, policy)


def population_key(out_dir: Path, config: dict, data: dict, lam: float, seed: int,
                   epochs: int | None = None) -> tuple | None:
    """The runner's population key of one :func:`train_and_evaluate` job
    (:class:`tradelab.runner.Batching`): runs with one key train as one population
    (:func:`train_population`). The key is the config but for ``ppo.seed`` and
    ``ppo.lam`` (:func:`strategies.population.batch_key` of its [ppo], every other table,
    and the total of epochs: a population trains to one), the data spec (one panel) and
    the epoch the run resumes from (its ``last.pt``'s; 0 for a fresh run). None (the run
    trains alone): envs carried across epochs (``ppo.reset_each_epoch = false``, whose
    env state a member's checkpoint does not hold) or a checkpoint that cannot be read
    here (the run alone reports why)."""
    from strategies.checkpoint import LAST, load_checkpoint
    from strategies.population import batch_key
    from tradelab.population_training import member_key

    out_dir = Path(out_dir)
    cfg = run_config(out_dir, config, lam, seed, epochs)
    if not cfg.ppo.reset_each_epoch:
        return None
    start = 0
    if (out_dir / LAST).exists():
        try:
            start = int(load_checkpoint(out_dir / LAST).get("epoch", 0))
        except (ValueError, OSError):
            return None
    rest = {k: v for k, v in member_key(cfg).items() if k != "ppo"}
    return (batch_key(cfg.ppo), cfg.ppo.epochs, json.dumps(rest, sort_keys=True),
            json.dumps(data, sort_keys=True, default=str), start)


def open_population(out_dirs: list[Path], kwargs: list[dict], device: str = "cpu",
                    update: str = "auto"):
    """The :class:`tradelab.population_training.PopulationRun` of the runs ``out_dirs``
    (each run's keyword arguments of :func:`train_and_evaluate` in ``kwargs``, one data
    spec), fresh or resumed (all members or none), with their configs and panel:
    ``(run, cfgs, panel)``."""
    from strategies.checkpoint import LAST
    from tradelab.population_training import PopulationRun

    data = kwargs[0]["data"]
    cfgs = [run_config(d, kw["config"], kw["lam"], kw["seed"], kw.get("epochs"))
            for d, kw in zip(out_dirs, kwargs, strict=True)]
    panel = experiment_panel(data)
    resumed = [(d / LAST).exists() for d in out_dirs]
    if len(set(resumed)) > 1:
        raise ValueError("a population resumes all its members or none: "
                         f"{[str(d) for d, r in zip(out_dirs, resumed, strict=True) if r]} "
                         "hold a last.pt, the others not")
    run = PopulationRun(out_dirs, cfgs, panel, panel_info=panel_info(data),
                        provenance={"data_spec": data}, resume=resumed[0], device=device,
                        update=update)
    return run, cfgs, panel


def train_population(out_dirs: list[Path], kwargs: list[dict], device: str = "cpu",
                     update: str = "auto") -> list[dict]:
    """:func:`train_and_evaluate` for several runs of one :func:`population_key` at once:
    trained as one population (:class:`tradelab.population_training.PopulationRun`, on
    ``device``), each run's folder and summary those of the run alone, the members'
    backtests run all at once. ``kwargs``: each run's keyword arguments of
    :func:`train_and_evaluate`."""
    from backtests.evaluation import evaluate_positions
    from tradelab.experiments.trading.policy_diagnostics import members_diagnostics, shifted_panel

    out_dirs = [Path(d) for d in out_dirs]
    data = kwargs[0]["data"]
    run, cfgs, panel = open_population(out_dirs, kwargs, device, update)
    results = run.run(hparams=False)  # written below, from the backtests
    # every member's diagnostics in one pass (one network call per bar for all of them)
    policies = members_diagnostics(run.actors(), run.ppo.adapter, panel, cfgs[0].env,
                                   shifted=shifted_panel(data))
    summaries = []
    for p, (d, cfg, res) in enumerate(zip(out_dirs, cfgs, results, strict=True)):
        overall = evaluate_positions(panel, lambda part, p=p: run.positions(part)[p],
                                     d / EVAL_DIR, cfg.env.cost_model,
                                     _eval_meta(cfg, res.epochs))
        run.folders[p].write_hparams(_final_pnl(overall), res.epochs)
        summaries.append(_summary(cfg, res.epochs, overall, d, policies[p]))
    return summaries


def check_device(device: str, population: bool = True) -> None:
    """Refuse a ``--device`` this grid cannot use, in one line: 'cuda' where torch sees no
    GPU, or beside ``--no-population`` (a run alone trains on the CPU)."""
    if device not in DEVICES:
        raise ConfigError(f"--device {device!r} unknown: use cpu or cuda")
    if device == "cpu":
        return
    if not population:
        raise ConfigError("--device cuda trains populations on the GPU; runs alone "
                          "(--no-population) train on the CPU: leave out one of the two")
    import torch

    if not torch.cuda.is_available():
        raise ConfigError("--device cuda: torch sees no CUDA GPU here (use --device cpu, "
                          "the default)")


def population_batching(population: bool = True, device: str = "cpu"):
    """The runner's :class:`tradelab.runner.Batching` of the trading grids' runs (keys
    :func:`population_key`, populations :func:`train_population` on ``device``), or None:
    ``population`` False (``--no-population``), or population training unavailable here
    (:func:`strategies.population.unavailable_reason`; one warning, and every run trains
    in a process of its own)."""
    from strategies.population import unavailable_reason
    from tradelab.runner import Batching

    check_device(device, population)
    if not population:
        return None
    why = unavailable_reason()
    if why is not None:
        log.warning("population training is unavailable here (%s): one process per run"
                    "%s", why, " on the CPU" if device != "cpu" else "")
        return None
    return Batching(key=POPULATION_KEY, target=POPULATION_TARGET,
                    options={"device": device})


def reference_metrics(panel, cost_model) -> dict:
    """``{name: {split: overall metrics}}`` of the reference strategies of Table I
    (:data:`backtests.table_one.REFERENCE_NAMES`: buy-and-hold, one-bar momentum, flat,
    perfect foresight) on each split of ``panel`` with ``cost_model``."""
    from backtests.evaluation import evaluate_positions
    from backtests.table_one import REFERENCE_NAMES
    from strategies.baselines import baseline_positions

    return {name: evaluate_positions(
        panel, lambda part, n=name: baseline_positions(n, part), None, cost_model)
        for name in REFERENCE_NAMES}


def write_market(panel, path: Path) -> Path:
    """The panel's close prices as Parquet (timestamp, UTC-aware bar open time, + one
    float64 column per pair, NaN where a pair has no bar), atomically."""
    import pandas as pd

    from data_pipeline.utc import utc_index

    df = pd.DataFrame(panel.close, columns=list(panel.pairs))
    df.insert(0, "timestamp", utc_index(panel.timestamps, name=None))
    df.attrs["synthetic"] = bool(panel.synthetic)
    with atomic_path(path) as tmp:
        df.to_parquet(tmp, index=False)
    return path


@dataclass
class ExperimentSpec:
    """A grid of (lambda, seed) runs on one data source.

    Attributes:
        config: the TrainConfig as a dict (lambda and seed are set per run).
        lambdas: contractive weights; 0 is the baseline PPO.
        seeds: training seeds (the paper: 5).
        epochs: total epochs per run (None: the config's).
        data: the :class:`DataSpec` as a dict.
    """

    config: dict
    lambdas: list[float] = field(default_factory=lambda: [0.0, 0.3])
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2, 3, 4])
    epochs: int | None = None
    data: dict = field(default_factory=lambda: DataSpec().to_dict())

    def __post_init__(self) -> None:
        if not self.lambdas or not self.seeds:
            raise ValueError("an experiment needs at least one lambda and one seed")
        if len(set(self.lambdas)) != len(self.lambdas) or len(set(self.seeds)) != len(
                self.seeds):
            raise ValueError(f"duplicate lambdas {self.lambdas} or seeds {self.seeds}")
        if self.epochs is not None and self.epochs < 1:
            raise ValueError(f"epochs must be >= 1, got {self.epochs}")

    def jobs(self):
        from tradelab.runner import Job

        return [Job(run_name(lam, seed), JOB_TARGET,
                    {"config": self.config, "data": self.data, "lam": float(lam),
                     "seed": int(seed), "epochs": self.epochs})
                for lam in self.lambdas for seed in self.seeds]

    def to_dict(self) -> dict:
        return asdict(self)


def read_spec(root: str | Path) -> ExperimentSpec:
    path = Path(root) / SPEC_FILE
    if not path.exists():
        raise FileNotFoundError(f"{root} is not an experiment folder ({SPEC_FILE} missing); "
                                "run `tradelab experiment --out DIR` first")
    doc = json.loads(path.read_text())
    return ExperimentSpec(**doc["spec"])


def run_experiment(spec: ExperimentSpec, root: str | Path, engine: str = "local",
                   workers: int | None = None, address: str | None = None,
                   on_done: Callable | None = None, population: bool = True,
                   device: str = "cpu") -> dict:
    """Run (or resume) the grid of ``spec`` under ``root`` and write Table I.

    ``population``: train the runs that can as populations (:func:`population_batching`,
    on ``device``); False: one process per run. A folder that already holds a different
    spec is refused (its runs would mix with this one's). Returns the table (see
    :func:`backtests.table_one.table_one`)."""
    from tradelab.provenance import provenance
    from tradelab.runner import run_grid

    batching = population_batching(population, device)  # a bad --device before any file
    root = Path(root)
    spec_path = root / SPEC_FILE
    if spec_path.exists():
        old = json.loads(spec_path.read_text())["spec"]
        mine = spec.to_dict()
        if old != mine:
            diff = sorted(k for k in mine if old.get(k) != mine[k])
            raise ValueError(f"{root} holds an experiment with a different spec (differs in "
                             f"{diff}); resume it with the same options or use another --out")
    panel = None
    if not spec_path.exists():
        panel = experiment_panel(spec.data)  # a bad panel fails before the folder is made
        data = DataSpec.from_dict(spec.data)
        source = (data.describe() if data.kind == "synthetic" else
                  Path(data.features) / "1h_shift+0.npz")  # type: ignore[arg-type]  # kind 'features' has its folder (DataSpec)
        for split in ("train", "test"):  # Table I backtests both: a test of zeros is no row
            require_available(panel, split, source, fix="rebuild it")
        check_episode_fits(spec.config["env"]["episode_length"], panel)
    root.mkdir(parents=True, exist_ok=True)
    if panel is not None:
        write_market(panel, root / MARKET_FILE)
        write_json(spec_path, {"spec": spec.to_dict(), "provenance": provenance(
            panel, spec.config.get("ppo", {}).get("backend", "auto"))})
    if not _references_written(root):  # buy-and-hold / perfect foresight for the dashboard
        from tradelab.config import env_cost_model
        from tradelab.experiments.trading.references import write_references

        write_references(panel if panel is not None else experiment_panel(spec.data), root,
                         cost_model=env_cost_model(spec.config["env"]))
    results = run_grid(spec.jobs(), root / RUNS_DIR, engine=engine, workers=workers,
                       address=address, on_done=on_done, batching=batching)
    summaries = [r["result"] for r in results.values()]
    from tradelab.config import env_cost_model

    costs = env_cost_model(spec.config["env"])
    refs = reference_metrics(panel if panel is not None else experiment_panel(spec.data), costs)
    table = add_to_table(table_one(summaries, refs, costs.returns), summaries)
    write_experiment_table(table, root, experiment_is_synthetic(root))
    return table


def retabulate(root: str | Path, returns: str) -> dict:
    """Table I of the experiment at ``root`` with its agents' positions (their
    ``eval/<split>/curves.parquet``) backtested under another reading of Eq. 6's return
    (``returns``: "log" or "simple"; same commission), references included; written as
    ``table1-<returns>.json`` and ``.md``. Nothing is retrained or rerun: the agents, their
    positions and their diagnostics are those of the experiment (the sampled policy's PnL
    is on the experiment's own reading only: absent here, with the reason)."""
    import dataclasses

    import numpy as np
    import pandas as pd

    from backtests.engine import backtest_panel
    from backtests.metrics import compute_metrics
    from backtests.results import CURVES_FILE
    from tradelab.config import env_cost_model
    from tradelab.runner import is_done, read_result

    root = Path(root)
    spec = read_spec(root)
    panel = experiment_panel(spec.data)
    costs = dataclasses.replace(env_cost_model(spec.config["env"]), returns=returns)
    runs = root / RUNS_DIR
    summaries = []
    for job in spec.jobs():
        if not is_done(runs, job):
            continue
        summary = dict(read_result(runs, job)["result"])
        for split in ("train", "test"):
            curves = runs / job.name / EVAL_DIR / split / CURVES_FILE
            if not curves.exists():
                continue
            part = panel.split(split)
            wide = pd.read_parquet(curves).pivot(index="timestamp", columns="pair",
                                                 values="position")
            pos = wide[list(part.pairs)].to_numpy(np.int8)
            res = backtest_panel(panel, pos, split, costs)
            summary[split] = compute_metrics(res)["overall"]
            summary[f"{split}_pnl"] = res.total
        summaries.append(json_safe(summary))
    table = add_to_table(table_one(summaries, reference_metrics(panel, costs), returns),
                         summaries, returns)
    write_experiment_table(table, root, experiment_is_synthetic(root), f"table1-{returns}")
    return table


def _references_written(root: Path) -> bool:
    from backtests.results import METRICS_FILE
    from tradelab.experiments.trading.references import REFERENCES, reference_dir

    return all((reference_dir(root, name, "train") / METRICS_FILE).exists()
               for name in REFERENCES)
