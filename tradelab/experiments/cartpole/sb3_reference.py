"""The external reference of Table II: sb3-contrib's ``RecurrentPPO`` trained with a
CartPole protocol (by default ``zoo``: RL Baselines3 Zoo's ``ppo_lstm`` CartPoleNoVel-v1
entry, ``VecNormalize`` included) and evaluated exactly like our runs.

:func:`sb3_settings` maps a protocol onto sb3-contrib's arguments: ``n_envs``,
``n_steps = rollout_len``, ``batch_size = minibatch_envs * rollout_len``,
``n_epochs = ppo_passes``, ``learning_rate`` / ``clip_range`` (a linear schedule is
``value * progress_remaining``, the zoo's ``lin_X``), ``gamma``, ``gae_lambda``,
``ent_coef = c2``, ``vf_coef = c1``, ``max_grad_norm``, ``normalize_advantage``;
``MlpLstmPolicy`` with ``lstm_hidden_size``, ``enable_critic_lstm=True`` (a separate critic
LSTM), ``net_arch=dict(pi=[mlp_hidden], vf=[mlp_hidden])``, the activation,
``ortho_init=False`` and Adam's ``eps``; the training env is a ``DummyVecEnv`` of
gymnasium CartPole-v1 with our observation wrapper
(:func:`tradelab.experiments.cartpole.env.make_cartpole`),
seeded like the zoo's ``make_vec_env`` (env i gets seed + i), wrapped in sb3's own
``VecNormalize`` when the protocol normalises. What does not map (a contractive weight,
RAdam, resets per rollout, reward scaling, dropout) is refused.

Evaluation: the same :func:`tradelab.experiments.cartpole.grid.evaluate_policy` batches,
seeds and schedule as our runs (after the update of the rollout that crossed each
``eval_every`` multiple, and at the end), the deterministic ``model.predict`` on
observations normalised by the training ``VecNormalize``'s current statistics
(``normalize_obs``, which never updates them).

sb3-contrib is an optional dependency (``pip install -e '.[sb3]'``, also in ``[dev]``).

See docs/cartpole.md.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from data_pipeline.atomic import write_text_atomic
from data_pipeline.errors import ConfigError
from tradelab.experiments.cartpole.table_two import csv_text

log = logging.getLogger(__name__)

JOB_TARGET = "tradelab.experiments.cartpole.sb3_reference:run_sb3_cartpole"
METHOD = "sb3-contrib"


def require_sb3() -> None:
    """Raise a :class:`ConfigError` saying how to install sb3-contrib when it is missing."""
    try:
        import sb3_contrib  # noqa: F401
    except ImportError:
        raise ConfigError("the sb3-contrib reference runs need sb3-contrib: "
                          "pip install -e '.[sb3]' (or drop --sb3-seeds)") from None


def sb3_settings(protocol) -> dict:
    """sb3-contrib ``RecurrentPPO`` keyword arguments of ``protocol`` (module docstring),
    without ``env``/``seed``; plus ``"vec_normalize"``: ``VecNormalize`` keyword arguments
    or None."""
    import torch

    p, net, norm = protocol.ppo, protocol.network, protocol.normalize
    unsupported = [msg for bad, msg in (
        (p.optimizer != "adam", f"optimizer {p.optimizer!r} (sb3: Adam)"),
        (p.reset_each_epoch, "reset_each_epoch = true"),
        (p.reward_scale != 1.0, f"reward_scale = {p.reward_scale}"),
        (net.mlp_dropout > 0 or net.head_dropout > 0, "dropout"),
        (net.pos_dim != 0, "a position input"),
    ) if bad]
    if unsupported:
        raise ConfigError(f"protocol {protocol.name!r} has no sb3-contrib equivalent: "
                          f"{', '.join(unsupported)}")
    activation = {"relu": torch.nn.ReLU, "tanh": torch.nn.Tanh, "silu": torch.nn.SiLU}

    def schedule(value: float, kind: str):
        return value if kind == "constant" else _Linear(value)

    return {
        "n_steps": p.rollout_len, "batch_size": p.minibatch_envs * p.rollout_len,
        "n_epochs": p.ppo_passes, "learning_rate": schedule(p.lr, p.lr_schedule),
        "clip_range": schedule(p.clip_eps, p.clip_schedule), "gamma": p.gamma,
        "gae_lambda": p.gae_lambda, "ent_coef": p.c2, "vf_coef": p.c1,
        "max_grad_norm": p.max_grad_norm if p.max_grad_norm > 0 else float("inf"),
        "normalize_advantage": p.normalize_advantages,
        "policy_kwargs": {
            "lstm_hidden_size": net.lstm_hidden, "n_lstm_layers": 1, "shared_lstm": False,
            "enable_critic_lstm": True,
            "net_arch": {"pi": [net.mlp_hidden], "vf": [net.mlp_hidden]},
            "activation_fn": activation[net.activation], "ortho_init": False,
            "optimizer_kwargs": {"eps": protocol.optimizer.adam_eps},
        },
        "vec_normalize": ({"norm_obs": norm.obs, "norm_reward": norm.reward,
                           "clip_obs": norm.clip_obs, "clip_reward": norm.clip_reward,
                           "gamma": norm.gamma, "epsilon": norm.epsilon}
                          if norm.active else None),
    }


class _Linear:
    """The zoo's ``lin_X`` schedule: ``X * progress_remaining`` (picklable)."""

    def __init__(self, value: float):
        self.value = float(value)

    def __call__(self, progress_remaining: float) -> float:
        return progress_remaining * self.value


def run_sb3_cartpole(out_dir: str | Path | None, seed: int, noise: bool = False,
                     no_velocity: bool = False, timesteps: int | None = None,
                     eval_every: int | None = None, eval_episodes: int | None = None,
                     protocol="zoo") -> dict:
    """Train sb3-contrib's ``RecurrentPPO`` with ``protocol``'s settings and evaluate it like
    :func:`tradelab.experiments.cartpole.grid.run_cartpole`; the same result keys (method
    ``"sb3-contrib"``, lam 0). Writes ``evals.csv``, ``sb3_model.zip`` and, when
    normalising, ``vecnormalize.pkl`` (sb3's own files) into ``out_dir`` (None: nothing)."""
    require_sb3()
    import sb3_contrib
    import stable_baselines3
    import torch
    from sb3_contrib import RecurrentPPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.logger import Logger
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    from tradelab.experiments.cartpole.env import CartPoleConfig, make_cartpole
    from tradelab.experiments.cartpole.grid import (
        EVAL_SEED,
        EvalRow,
        as_protocol,
        eval_configs,
        evaluate_policy,
        summarize_evals,
    )

    proto = as_protocol(protocol).with_overrides(timesteps=timesteps, eval_every=eval_every,
                                                 eval_episodes=eval_episodes)
    run = proto.run
    kwargs = sb3_settings(proto)
    vec_kwargs = kwargs.pop("vec_normalize")
    env_cfg = CartPoleConfig(noise=noise, no_velocity=no_velocity)
    venv = DummyVecEnv([lambda: make_cartpole(env_cfg) for _ in range(proto.ppo.n_envs)])
    venv.seed(seed)
    vec = VecNormalize(venv, **vec_kwargs) if vec_kwargs is not None else None
    model = RecurrentPPO("MlpLstmPolicy", vec or venv, seed=seed, device="cpu", verbose=0,
                         **kwargs)
    # sb3's default logger makes an empty SB3-<time> folder in the temp dir per learn().
    model.set_logger(Logger(folder=None, output_formats=[]))
    targets = eval_configs(env_cfg)
    evals: list[EvalRow] = []
    clock = {"eval": 0.0, "next": run.eval_every, "start": 0.0, "rollouts": 0}

    def evaluate(steps: int) -> None:
        t0 = time.perf_counter()
        train_s = t0 - clock["start"] - clock["eval"]
        for name, target in targets.items():
            scores = evaluate_policy(_sb3_policy(model, vec), target, run.eval_episodes,
                                     EVAL_SEED + seed)
            evals.append(EvalRow(clock["rollouts"], steps, train_s, name,
                                 float(scores.mean()), float(scores.std()),
                                 float(scores.min()), float(scores.max())))
        while clock["next"] <= steps:
            clock["next"] += run.eval_every
        clock["eval"] += time.perf_counter() - t0

    class Evaluations(BaseCallback):
        """Evaluate after the update of the rollout that crossed each multiple of
        eval_every (= at the start of the next rollout) and at the end."""

        def _on_rollout_start(self) -> None:
            if self.num_timesteps >= clock["next"]:
                evaluate(self.num_timesteps)

        def _on_rollout_end(self) -> None:
            clock["rollouts"] += 1

        def _on_step(self) -> bool:
            return True

        def _on_training_end(self) -> None:
            if not evals or evals[-1].env_steps != self.num_timesteps:
                evaluate(self.num_timesteps)

    clock["start"] = time.perf_counter()
    model.learn(total_timesteps=run.timesteps, callback=Evaluations())
    wall = time.perf_counter() - clock["start"]
    by_env = {name: summarize_evals(evals, name) for name in targets}
    result = {
        "env": env_cfg.env_id, "protocol": proto.name, "method": METHOD, "lam": 0.0,
        "seed": seed, "noise": noise, "no_velocity": no_velocity,
        "timesteps": run.timesteps, "eval_every": run.eval_every,
        "eval_episodes": run.eval_episodes, "ppo_passes": proto.ppo.ppo_passes,
        "epochs": clock["rollouts"], "env_steps": int(model.num_timesteps),
        **by_env["noisy" if noise else "clean"], "by_eval_env": by_env,
        "train_seconds": wall - clock["eval"], "eval_seconds": clock["eval"],
        "steps_per_s": model.num_timesteps / (wall - clock["eval"]),
        "torch_threads": torch.get_num_threads(),
        "versions": {"sb3_contrib": sb3_contrib.__version__,
                     "stable_baselines3": stable_baselines3.__version__},
        "protocol_config": proto.to_dict(), "evals": [asdict(e) for e in evals],
    }
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        write_text_atomic(out / "evals.csv", csv_text([asdict(e) for e in evals]))
        model.save(out / "sb3_model.zip")
        if vec is not None:
            vec.save(str(out / "vecnormalize.pkl"))
    return result


def _sb3_policy(model, vec):
    """The deterministic policy of an sb3-contrib model on raw observations (N, F),
    normalised by ``vec``'s current statistics (no update), carrying the LSTM state."""
    state = [None]

    def policy(obs: np.ndarray, start: np.ndarray) -> np.ndarray:
        x = vec.normalize_obs(obs) if vec is not None else obs
        actions, state[0] = model.predict(x, state=state[0], episode_start=start,
                                          deterministic=True)
        return np.asarray(actions)

    return policy
