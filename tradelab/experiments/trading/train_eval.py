"""The backtests of a `tradelab train` run folder's checkpoint, written into the folder so
its dashboard (training curves plus the checkpoint's backtest) is built from files alone:
``RUN/eval/train/``, ``RUN/eval/test/`` (the deterministic policy on each split, as an
experiment run's), ``RUN/eval/policy_diagnostics.json`` (the policy's diagnostics on the
test split, :mod:`tradelab.experiments.trading.policy_diagnostics`, as a one-row table) and
``RUN/reference/`` (buy-and-hold, perfect foresight).

The panel is the one the run trained on: the path its checkpoint records (``tradelab
train`` stores it), or ``features`` (a folder of built panels) when given; a panel whose
fingerprint differs from the checkpoint's is refused. Evaluations already written for the
checkpoint's epoch are reused.

See docs/result-files.md.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

log = logging.getLogger(__name__)

EVAL_DIR = "eval"
DIAGNOSTICS_FILE = "policy_diagnostics.json"


def is_train_run(path: str | Path) -> bool:
    """A `tradelab train` folder: config.json and a checkpoint, not an experiment."""
    from strategies.checkpoint import FINAL, LAST

    p = Path(path)
    return ((p / "config.json").exists() and ((p / FINAL).exists() or (p / LAST).exists())
            and not (p / "experiment.json").exists())


def evaluate_train_run(run_dir: str | Path, features: str | Path | None = None) -> Path:
    """Backtest the run's checkpoint (``final.pt``, else ``last.pt``) on the train and
    test split of its panel into ``run_dir/eval/`` and write the references; returns
    ``run_dir``. Raises FileNotFoundError (no panel found) or ConfigError (another panel)."""
    from backtests.evaluation import evaluate_positions
    from backtests.results import METRICS_FILE
    from data_pipeline.panel import MarketPanel, load_panel
    from strategies.checkpoint import load_checkpoint, resolve_checkpoint
    from tradelab.errors import ConfigError
    from tradelab.experiments.trading.policy_diagnostics import (
        agent_diagnostics,
        folder_shifted_panel,
    )
    from tradelab.experiments.trading.references import write_references
    from tradelab.policies import agent_positions, load_agent

    run_dir = Path(run_dir)
    ckpt = resolve_checkpoint(run_dir)
    payload = load_checkpoint(ckpt)
    cfg = json.loads(payload["config_json"])
    epoch = int(payload.get("epoch", 0))
    done = run_dir / EVAL_DIR / "test" / METRICS_FILE
    if (done.exists() and json.loads(done.read_text())["meta"].get("epochs") == epoch
            and (run_dir / EVAL_DIR / DIAGNOSTICS_FILE).exists()):
        return run_dir
    info = payload.get("panel", {})
    if features is not None:
        run = cfg.get("run", {})
        panel = load_panel(features, run.get("timeframe", "1h"),
                                 int(run.get("shift_minutes", 0)))
    elif info.get("path") and Path(info["path"]).exists():
        panel = MarketPanel.load(info["path"])
    else:
        raise FileNotFoundError(
            f"cannot backtest {ckpt} for its dashboard: the panel it trained on "
            f"({info.get('path', 'not recorded')}) is not there; pass --features DIR")
    if info.get("fingerprint") and info["fingerprint"] != panel.fingerprint():
        raise ConfigError(f"{ckpt} was trained on another panel (fingerprint "
                          f"{info['fingerprint']}, this one {panel.fingerprint()}): pass the "
                          "--features folder it trained on")
    log.info("backtesting %s (epoch %d) on the train and test split", ckpt, epoch)
    agent, env = load_agent(payload)
    costs = env.cost_model
    meta = {"strategy": f"ppo lambda={cfg['ppo']['lam']:g}", "lam": cfg["ppo"]["lam"],
            "seed": cfg["ppo"]["seed"], "epochs": epoch, "checkpoint": str(ckpt)}
    overall = evaluate_positions(panel, lambda part: agent_positions(agent, part, env),
                                 run_dir / EVAL_DIR, costs, meta)
    folder = Path(features) if features is not None else Path(info["path"]).parent
    run = cfg.get("run", {})
    write_diagnostics(run_dir, meta, overall, agent_diagnostics(
        agent, panel, env, shifted=folder_shifted_panel(folder, run.get("timeframe", "1h"))))
    write_references(panel, run_dir, cost_model=costs)
    return run_dir


def write_diagnostics(run_dir: Path, meta: dict, overall: dict, diagnostics: dict) -> Path:
    """``RUN/eval/policy_diagnostics.json``: the run's policy diagnostics as a one-row
    table (the experiment's table1.json layout:
    :func:`tradelab.experiments.trading.policy_diagnostics.add_to_table`), its test PnL and
    flip rate those of ``overall`` (the evaluation's)."""
    from backtests.json_safe import json_safe, write_json
    from backtests.table_one import method_name
    from tradelab.experiments.trading.policy_diagnostics import KEY, add_to_table

    summary = json_safe({"lam": meta["lam"], "seed": meta["seed"],
                         "test_pnl": overall.get("test", {}).get("total_pnl"),
                         "test": overall.get("test", {}), KEY: diagnostics})
    table = add_to_table({"methods": [{"method": method_name(meta["lam"]), "lam": meta["lam"],
                                       "seeds": [meta["seed"]]}]}, [summary])
    return write_json(run_dir / EVAL_DIR / DIAGNOSTICS_FILE, table)
