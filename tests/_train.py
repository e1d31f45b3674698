"""The small training budgets the tests train with, and the tiny synthetic market they
train on: one place for the numbers, each test names only what it changes."""

from __future__ import annotations

from pathlib import Path

# A `tradelab train` in about a second on one core: 4 envs x 32 bars, one PPO pass, one
# epoch, episodes of one rollout; a checkpoint every epoch, no evaluation during training.
SMALL = {
    "ppo": {"n_envs": 4, "minibatch_envs": 4, "rollout_len": 32, "ppo_passes": 1,
            "epochs": 1, "lr": 1e-3},
    "env": {"episode_length": 32},
    "run": {"checkpoint_every": 1, "eval_every": 0},
}
_TABLE = {key: table for table, keys in SMALL.items() for key in keys}


def small_toml(**changes) -> str:
    """The SMALL training config as TOML text, with ``changes`` (``epochs=2``,
    ``eval_every=2``; a key of any of its tables, or a new ``[ppo]`` key such as
    ``lam=0.3``); a change to ``None`` leaves the key out (the shipped default)."""
    tables = {name: dict(keys) for name, keys in SMALL.items()}
    for key, value in changes.items():
        table = tables[_TABLE.get(key, "ppo")]
        if value is None:
            table.pop(key)
        else:
            table[key] = value
    lines = []
    for name, keys in tables.items():
        if keys:
            lines.append(f"[{name}]")
            lines += [f"{k} = {_toml(v)}" for k, v in keys.items()]
    return "\n".join(lines) + "\n"


def _toml(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    return repr(value)


def write_small_toml(path: Path, **changes) -> Path:
    """:func:`small_toml` written to ``path``; returns ``path``."""
    path.write_text(small_toml(**changes))
    return path


def tiny_config() -> dict:
    """The SMALL budget with 2 epochs as a TrainConfig dict (a run in ~1-2 s on one
    core), for the Python APIs that take one."""
    from tradelab.config import TrainConfig

    cfg = {name: dict(keys) for name, keys in SMALL.items()}
    cfg["ppo"]["epochs"] = 2
    return TrainConfig.from_dict(cfg).to_dict()


def save_tiny_features(root: Path) -> Path:
    """The tiny synthetic market (seed 0) as `tradelab data build` lays out a features
    folder (the 1h panel, no shift) under ``root``; returns the panel's path."""
    from data_pipeline.panel import panel_path
    from data_pipeline.synthetic import synthetic_panel

    return synthetic_panel("tiny", seed=0).save(panel_path(root, "1h", 0))
