"""sb3-contrib RecurrentPPO on CartPole with the paper's configuration (the speed baseline
of benchmarks/cartpole_vs_sb3.py). Kept separate so the benchmark can run it in its own
process with one torch thread."""

from __future__ import annotations

import time

import numpy as np


def train_sb3(timesteps: int, seed: int, noise: bool = False, no_velocity: bool = False,
              eval_episodes: int = 10) -> dict:
    import torch
    from sb3_contrib import RecurrentPPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    from tradelab.experiments.cartpole.env import CartPoleConfig, make_cartpole

    torch.set_num_threads(1)
    cfg = CartPoleConfig(noise=noise, no_velocity=no_velocity)
    env = DummyVecEnv([lambda: make_cartpole(cfg) for _ in range(8)])
    env.seed(seed)
    model = RecurrentPPO(
        "MlpLstmPolicy", env, n_steps=32, batch_size=256, n_epochs=20, learning_rate=1e-3,
        clip_range=0.2, ent_coef=0.0, vf_coef=0.5, gamma=0.98, gae_lambda=0.8, seed=seed,
        policy_kwargs={"lstm_hidden_size": 64, "n_lstm_layers": 1, "shared_lstm": False,
                       "enable_critic_lstm": True, "net_arch": {"pi": [64], "vf": [64]},
                       "activation_fn": torch.nn.ReLU, "ortho_init": False},
        device="cpu", verbose=0,
    )
    start = time.perf_counter()
    model.learn(total_timesteps=timesteps)
    wall = time.perf_counter() - start

    # Final score: 10 deterministic episodes, as for our agent.
    eval_env = DummyVecEnv([lambda: make_cartpole(cfg) for _ in range(eval_episodes)])
    eval_env.seed(seed + 10_000)
    obs = eval_env.reset()
    state, starts = None, np.ones(eval_episodes, dtype=bool)
    returns = np.zeros(eval_episodes)
    finished = np.zeros(eval_episodes, dtype=bool)
    while not finished.all():
        action, state = model.predict(obs, state=state, episode_start=starts,
                                      deterministic=True)
        obs, reward, done, _ = eval_env.step(action)
        returns += reward * ~finished
        finished |= done
        starts = done
    return {"wall_s": wall, "steps_per_s": timesteps / wall, "score": float(returns.mean())}
