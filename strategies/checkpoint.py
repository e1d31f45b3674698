"""Checkpoints of PPO runs and the evaluation of a checkpoint on a panel.

A training checkpoint (``torch.save`` of plain containers, tensors, numbers and strings, so
``torch.load(..., weights_only=True)`` reads it) holds:
    format, epoch, config_json (the full TrainConfig), network, n_actions, adapter,
    trainer (weights of actor and critic, optimiser state, torch / sampling / numpy RNG
    states, epoch and env-step counters), panel (fingerprint, meta, feature statistics).
Writes are atomic (temp file + rename), so a killed run never leaves a torn checkpoint.

:func:`checkpoint_positions` is what ``tradelab backtest --strategy CHECKPOINT`` calls:
the deterministic (argmax) policy over every bar of the given panel, all pairs as one
batch, LSTM states reset at each pair's first available bar.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import torch

from data_pipeline.atomic import atomic_path
from strategies.networks import NetConfig
from strategies.rollout import ObsAdapter

log = logging.getLogger(__name__)

LAST = "last.pt"
FINAL = "final.pt"


def save_checkpoint(path: str | Path, payload: dict) -> Path:
    """``torch.save`` to ``path`` via a temp file and an atomic rename."""
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)
    return Path(path)


def resolve_checkpoint(path: str | Path) -> Path:
    """A checkpoint file, or a run folder (its ``final.pt``, else ``last.pt``)."""
    path = Path(path)
    if path.is_dir():
        for name in (FINAL, LAST):
            if (path / name).exists():
                return path / name
        raise FileNotFoundError(f"no checkpoint ({FINAL} or {LAST}) in run folder {path}")
    if not path.exists():
        raise FileNotFoundError(f"checkpoint {path} not found")
    return path


def load_checkpoint(path: str | Path) -> dict:
    """Read a checkpoint safely (``weights_only=True``); clear error if it is not one."""
    path = resolve_checkpoint(path)
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unpickling failure means "not ours"
        raise ValueError(f"{path} is not a readable tradelab checkpoint: {exc}") from exc
    if not isinstance(payload, dict) or not str(payload.get("format", "")).startswith(
            "tradelab-ppo"):
        raise ValueError(f"{path} is not a tradelab PPO checkpoint (no 'format' tag)")
    return payload


def agent_from_payload(payload: dict):
    """A :class:`strategies.agent.RecurrentAgent` from a loaded checkpoint."""
    from strategies.agent import RecurrentAgent

    net = NetConfig(**payload["network"])
    fkey, pkey = payload["adapter"]
    if "trainer" in payload:
        actor_sd, critic_sd = payload["trainer"]["actor"], payload["trainer"]["critic"]
    else:
        actor_sd, critic_sd = payload["actor"], payload["critic"]
    config = json.loads(payload.get("config_json", "{}"))
    return RecurrentAgent.from_networks(net, int(payload["n_actions"]), actor_sd, critic_sd,
                                        ObsAdapter(fkey, pkey), config)


def checkpoint_positions(path: str | Path, panel) -> np.ndarray:
    """Deterministic positions (T, P) int8 in {-1, 0, 1} of a checkpoint's policy on every
    bar of ``panel`` (row = panel bar, column = pair), all pairs in one batch.

    The env settings (commission, action semantics) come from the checkpoint's config."""
    payload = load_checkpoint(path)
    agent = agent_from_payload(payload)
    return agent_positions(agent, panel, payload_env_config(payload))


def payload_env_config(payload: dict) -> dict:
    cfg = json.loads(payload.get("config_json", "{}"))
    return cfg.get("env", {})


def agent_positions(agent, panel, env_settings: dict | None = None) -> np.ndarray:
    """Positions (T, P) int8 of ``agent``'s argmax policy over all bars of ``panel``."""
    from tradelab.env import EnvConfig, TradingVectorEnv, rollout_positions

    if panel.features.shape[2] != agent.actor.config.obs_dim:
        raise ValueError(f"the panel has {panel.features.shape[2]} features per bar but the "
                         f"checkpoint's network expects {agent.actor.config.obs_dim}")
    env_settings = dict(env_settings or {})
    env_cfg = EnvConfig(commission=float(env_settings.get("commission", 2e-5)), split="all")
    env = TradingVectorEnv.evaluation(panel, split="all", config=env_cfg)
    state = None

    def policy(obs, info):
        nonlocal state
        actions, state = agent.predict(obs, state, episode_start=info["episode_start"],
                                       deterministic=True)
        return actions

    return rollout_positions(env, policy)
