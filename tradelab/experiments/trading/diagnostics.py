"""Collapse diagnostics of a trained run: does the policy use the market, or has the
contractive penalty been met by shrinking the actor's features?

From the run's ``metrics.csv`` (:class:`strategies.ppo.EpochMetrics` per epoch), averaged
over the last :data:`LAST_EPOCHS` epochs (single epochs are noisy):

- ``z_abs``: mean |z| of the actor LSTM's output over the rollout. The penalty of Eq. 4
  is the Jacobian of z * z, i.e. 2 z dz/dx: it is smallest when z is near 0, so it can be
  met by shrinking z instead of by making it smooth; |z| falling below its value at
  initialisation (~0.065 for the trading network) is that.
- ``entropy``: the policy's entropy over the states the rollout visits (nats; a uniform
  policy over the three actions has ln 3 = 1.0986). Staying at ln 3 means the policy
  barely depends on its input.
- ``penalty_ratio``: lambda * L_contractive / |PPO loss| (the trainer's
  ``contractive_ratio``), computed from the epoch means (the trainer's own column is a mean
  of per-minibatch ratios, which one minibatch with a loss near 0 can blow up). The PPO
  loss includes the critic's value loss, which the actor never sees (separate networks),
  so also:
- ``penalty_actor_ratio``: lambda * L_contractive / |L_clip - c2 * entropy|, the penalty
  against the part of the objective that trains the actor: what decides whether the
  penalty or the policy gradient dominates the actor's update.
Both are 0 for lambda 0.

Beside them, in the tables, the share of bars long, short and flat on each split comes
from the backtests (``long_exposure``, ``short_exposure``, 1 - ``exposure``).

See docs/experiments.md.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

LAST_EPOCHS = 10
# metrics.csv column of each diagnostic, preferred first
COLUMNS: dict[str, tuple[str, ...]] = {
    "z_abs": ("z_abs_mean",),
    "entropy": ("rollout_entropy", "entropy"),
}


def _float(text) -> float | None:
    try:
        x = float(text)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def _mean(vals: list) -> float | None:
    vals = [v for v in vals if v is not None]
    return sum(vals) / len(vals) if vals else None


def training_diagnostics(metrics_csv: str | Path, last: int = LAST_EPOCHS,
                         lam: float | None = None, c2: float | None = None) -> dict:
    """``{"z_abs", "entropy", "penalty_ratio", "penalty_actor_ratio", "epochs"}``: each the
    mean over the last ``last`` epochs of ``metrics_csv`` (None if the file or a column is
    missing); ``epochs`` the number of epochs averaged. ``lam`` and ``c2`` (the penalty's
    and the entropy bonus's weights) default to the run's ``config.json`` beside the file."""
    path = Path(metrics_csv)
    rows = []
    if path.exists():
        with open(path, newline="") as fh:
            rows = list(csv.DictReader(fh))
    if lam is None or c2 is None:
        cfg = path.with_name("config.json")
        ppo = json.loads(cfg.read_text()).get("ppo", {}) if cfg.exists() else {}
        lam = ppo.get("lam") if lam is None else lam
        c2 = ppo.get("c2") if c2 is None else c2
    tail = rows[-last:] if last > 0 else rows
    out: dict = {"epochs": len(tail)}
    for key, names in COLUMNS.items():
        col = next((n for n in names if tail and n in tail[0]), None)
        out[key] = _mean([_float(r.get(col)) for r in tail] if col else [])
    ratio, actor = [], []
    for r in tail:
        if lam is None:
            break
        if lam == 0:
            ratio.append(0.0)
            actor.append(0.0)
            continue
        penalty = _float(r.get("contractive"))
        loss, pol, ent = (_float(r.get(k)) for k in ("loss", "policy_loss", "entropy"))
        if penalty is None:
            continue
        penalty *= lam
        if loss is not None and abs(loss - penalty) > 0:
            ratio.append(penalty / abs(loss - penalty))   # "loss" is J, penalty included
        if pol is not None and ent is not None and c2 is not None and abs(pol - c2 * ent) > 0:
            actor.append(penalty / abs(pol - c2 * ent))
    out["penalty_ratio"] = _mean(ratio)
    out["penalty_actor_ratio"] = _mean(actor)
    return out


def position_shares(overall: dict) -> dict:
    """``{"long", "short", "flat"}`` shares of bars from a backtest's overall metrics
    (:func:`backtests.metrics.compute_metrics`); None where they are missing."""
    long_, short = overall.get("long_exposure"), overall.get("short_exposure")
    exposure = overall.get("exposure")
    return {"long": long_, "short": short,
            "flat": None if exposure is None else 1.0 - exposure}
