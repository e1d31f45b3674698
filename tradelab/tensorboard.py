"""What a training run writes to TensorBoard, so runs compare there: scalar tags grouped
by what they measure, and the run's hyperparameters with its final PnL (the HPARAMS tab:
filter and sort runs by lambda, seed, learning rate, ...).

Groups (:func:`tag`):
    ``rollout/``  what the rollout collected: rollout_reward (= rollout_pnl, Eq. 6 PnL per
                  env and rollout), episode_return, episodes, rollout_entropy, z_abs_mean,
                  env_steps, rollout_seconds;
    ``train/``    the update: loss, policy_loss, value_loss, entropy, contractive,
                  contractive_ratio, approx_kl, clip_fraction, explained_variance,
                  grad_norm, ppo_grad_norm, penalty_grad_norm, grad_ratio (NaN, and so
                  not written, without a penalty term), lr, clip_eps, update_seconds
                  (and any metric not listed);
    ``eval/``     the deterministic policy's Eq. 6 PnL summed over pairs: train_pnl,
                  test_pnl (when evaluated);
    ``hparams/``  the final train_pnl and test_pnl, the HPARAMS tab's metrics.

Hyperparameters (:func:`hparams_of`): ``lambda`` and ``seed`` first, then every scalar of
the config's [ppo], [network] and [env] tables as ``ppo.lr``, ``network.lstm_hidden``,
``env.commission``, ...

See docs/experiments.md.
"""

from __future__ import annotations

import math
from pathlib import Path

GROUPS: dict[str, tuple[str, ...]] = {
    "rollout": ("rollout_reward", "rollout_pnl", "episode_return", "episodes",
                "rollout_entropy", "z_abs_mean", "env_steps", "rollout_seconds"),
    "eval": ("train_pnl", "test_pnl"),
}
_GROUP_OF = {key: group for group, keys in GROUPS.items() for key in keys}
HPARAM_METRICS: tuple[str, ...] = ("hparams/train_pnl", "hparams/test_pnl")


def tag(key: str) -> str:
    """The TensorBoard tag of a metrics.csv column, e.g. 'policy_loss' -> 'train/policy_loss'."""
    return f"{_GROUP_OF.get(key, 'train')}/{key}"


def hparams_of(config: dict) -> dict[str, float | int | str | bool]:
    """The hyperparameters of a run from its TrainConfig as a dict (``to_dict()``): lambda
    and seed, then the scalars of the ppo, network and env tables (None values left out)."""
    out: dict[str, float | int | str | bool] = {"lambda": float(config["ppo"]["lam"]),
                                                "seed": int(config["ppo"]["seed"])}
    for table in ("ppo", "network", "env"):
        for key, value in config.get(table, {}).items():
            if table == "ppo" and key in ("lam", "seed"):
                continue
            if isinstance(value, bool | int | float | str):
                out[f"{table}.{key}"] = value
    return out


def write_hparams(tb_dir: str | Path, config: dict, final: dict[str, float], step: int) -> None:
    """Add the run's hyperparameters and final PnL to its TensorBoard folder ``tb_dir``
    (the same run: no sub-folder). ``final``: ``{"train_pnl": x, "test_pnl": y}`` (NaN or
    missing: left out)."""
    from torch.utils.tensorboard import SummaryWriter
    from torch.utils.tensorboard.summary import hparams

    metrics = {f"hparams/{k}": float(v) for k, v in final.items()
               if k in ("train_pnl", "test_pnl") and v is not None and math.isfinite(v)}
    exp, ssi, sei = hparams(hparams_of(config), metrics)
    writer = SummaryWriter(str(tb_dir))
    try:
        for summary in (exp, ssi, sei):
            writer.file_writer.add_summary(summary)  # type: ignore[attr-defined]  # made by SummaryWriter(); torch types it None
        for key, value in metrics.items():
            writer.add_scalar(key, value, step)
    finally:
        writer.close()
