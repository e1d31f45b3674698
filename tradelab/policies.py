"""Run a trained agent over a market panel through the trading env: its positions.

:func:`checkpoint_positions` is what ``tradelab backtest --strategy CHECKPOINT`` calls:
the deterministic (argmax) policy over every bar of the given panel, all pairs as one
batch, LSTM states reset at each pair's first available bar.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from strategies.agent import RecurrentAgent
from strategies.checkpoint import TRAINED_ON_KEY, load_checkpoint


def checkpoint_positions(path: str | Path, panel, *, allow_other_panel: bool = False,
                         panel_stats: dict | None = None) -> np.ndarray:
    """Deterministic positions (T, P) int8 in {-1, 0, 1} of a checkpoint's policy on every
    bar of ``panel`` (row = panel bar, column = pair), all pairs in one batch.

    The checkpoint's digest is checked (:func:`strategies.checkpoint.load_checkpoint`) and
    the panel against what it trained on (:func:`tradelab.provenance
    .check_checkpoint_panel`: another kind of data, other pairs or another timeframe is
    refused unless ``allow_other_panel``; ``panel_stats``, the panel's feature statistics,
    name a different feature scaling). The env settings (commission, action semantics)
    come from the checkpoint's config."""
    from tradelab.provenance import check_checkpoint_panel

    payload = load_checkpoint(path)
    check_checkpoint_panel(payload.get(TRAINED_ON_KEY), panel, checkpoint=path,
                           panel_stats=panel_stats, allow_other_panel=allow_other_panel)
    agent = RecurrentAgent.from_payload(payload)
    return agent_positions(agent, panel, payload_env_config(payload))


def payload_env_config(payload: dict) -> dict:
    """The ``[env]`` table a checkpoint trained with. A ``RecurrentPPO.save()`` model keeps
    only its PPO config, no env table; its return reading then comes from the record of
    what it trained on (``trained_on.returns``), not from the legacy default (simple),
    so its backtest is in the unit its rewards were."""
    cfg = json.loads(payload.get("config_json", "{}"))
    env = dict(cfg.get("env", {}) or {})
    trained = payload.get(TRAINED_ON_KEY) or {}
    if "returns" not in env and trained.get("returns") in ("log", "simple"):
        env["returns"] = trained["returns"]
    return env


def agent_positions(agent, panel, env_settings: dict | None = None) -> np.ndarray:
    """Positions (T, P) int8 of ``agent``'s argmax policy over all bars of ``panel``."""
    from backtests.costs import PAPER_COMMISSION, CostModel
    from tradelab.envs.trading import EnvConfig, TradingVectorEnv, rollout_positions

    if panel.features.shape[2] != agent.actor.config.obs_dim:
        raise ValueError(f"the panel has {panel.features.shape[2]} features per bar but the "
                         f"checkpoint's network expects {agent.actor.config.obs_dim}")
    env_settings = dict(env_settings or {})
    commission = float(env_settings.get("commission", PAPER_COMMISSION))
    # The gap rule decides the position the policy sees after an outage (held or flat).
    gaps = str(env_settings.get("gaps", "carry"))
    env_cfg = EnvConfig(cost_model=CostModel(commission=commission, gaps=gaps), split="all")
    env = TradingVectorEnv.evaluation(panel, split="all", config=env_cfg)
    state = None

    def policy(obs, info):
        nonlocal state
        actions, state = agent.predict(obs, state, episode_start=info["episode_start"],
                                       deterministic=True)
        return actions

    return rollout_positions(env, policy)


def check_runs_on_panel(checkpoints, panel, *, panel_stats: dict | None = None,
                        allow_other_panel: bool = False) -> None:
    """:func:`tradelab.provenance.check_checkpoint_panel` for each of ``checkpoints`` (files
    or run folders) on ``panel``, before any is evaluated: a sweep or suite over another
    kind of data than the agents trained on is refused unless ``allow_other_panel``."""
    from strategies.checkpoint import resolve_checkpoint
    from tradelab.provenance import check_checkpoint_panel

    for ckpt in checkpoints:
        path = resolve_checkpoint(ckpt)
        check_checkpoint_panel(load_checkpoint(path).get(TRAINED_ON_KEY), panel,
                               checkpoint=path, panel_stats=panel_stats,
                               allow_other_panel=allow_other_panel)
