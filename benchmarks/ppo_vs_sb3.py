"""Training throughput of our recurrent PPO vs sb3-contrib's RecurrentPPO, side by side.

Same trading env and settings for both: 128 envs x 256 steps per rollout, 4 passes,
minibatches of 32 whole env sequences (sb3: batch_size = 32 * 256 steps), RAdam lr 5e-5,
gamma 0.99, GAE 0.95, clip 0.2, c1 1, c2 0.02, grad clip 0.5, separate actor/critic LSTMs
of 32 units, an MLP of 32 SiLU units. sb3 steps 128 single ``TradingEnv`` instances in a
``DummyVecEnv``; ours steps one batched ``TradingVectorEnv``. sb3 has no contractive loss,
so the like-for-like ratio uses our lambda = 0; lambda = 0.3 is printed too. Ours runs on
every implementation path (benchmarks/_paths.py: native, each ISA variant forced, the
PyTorch reference); the target is >= 5x sb3-contrib.

    python benchmarks/ppo_vs_sb3.py              # 1 timed iteration each after a warm-up
    python benchmarks/ppo_vs_sb3.py --envs 32    # smaller, for a busy machine
    python benchmarks/ppo_vs_sb3.py --paths native,reference

Env steps/s = (rollout + update) steps per wall second of whole training iterations.
"""

from __future__ import annotations

import argparse
import time

import _paths
import torch

TARGET = 5.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--envs", type=int, default=128)
    ap.add_argument("--steps", type=int, default=256)
    ap.add_argument("--iterations", type=int, default=1, help="timed iterations each")
    ap.add_argument("--paths", default="native,avx512,avx2,baseline,reference")
    args = ap.parse_args()
    torch.set_num_threads(1)
    paths = _paths.announce(args.paths)

    from data_pipeline.synthetic import synthetic_panel
    from strategies.config import PPOConfig
    from tradelab.config import EnvSettings, TrainConfig
    from tradelab.training import build_trading_ppo

    n, t_len, mb = args.envs, args.steps, min(32, args.envs)
    panel = synthetic_panel("small", seed=0)
    steps = n * t_len

    # --- ours ---------------------------------------------------------------------
    ours, labels = {}, {}
    for path in paths:
        labels[path] = _paths.use(path)
        for lam in (0.0, 0.3):
            cfg = TrainConfig(ppo=PPOConfig(n_envs=n, rollout_len=t_len, minibatch_envs=mb,
                                            ppo_passes=4, lam=lam, seed=0),
                              env=EnvSettings(episode_length=t_len))
            ppo = build_trading_ppo(panel, cfg)
            ppo.train_epoch()  # warm-up
            t0, c0 = time.perf_counter(), time.process_time()
            for _ in range(args.iterations):
                ppo.train_epoch()
            ours[path, lam] = (steps * args.iterations / (time.perf_counter() - t0),
                               steps * args.iterations / (time.process_time() - c0))

    # --- sb3-contrib --------------------------------------------------------------
    from sb3_contrib import RecurrentPPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    from tradelab.envs.trading import EnvConfig, TradingEnv

    env_cfg = EnvConfig(episode_length=t_len, split="train")   # the paper's commission
    venv = DummyVecEnv([lambda: TradingEnv(panel, env_cfg) for _ in range(n)])
    venv.seed(0)
    model = RecurrentPPO(
        "MultiInputLstmPolicy", venv, learning_rate=5e-5, n_steps=t_len,
        batch_size=mb * t_len, n_epochs=4, gamma=0.99, gae_lambda=0.95, clip_range=0.2,
        ent_coef=0.02, vf_coef=1.0, max_grad_norm=0.5, seed=0, device="cpu", verbose=0,
        policy_kwargs=dict(lstm_hidden_size=32, n_lstm_layers=1, shared_lstm=False,
                           enable_critic_lstm=True, net_arch=dict(pi=[32], vf=[32]),
                           activation_fn=torch.nn.SiLU, optimizer_class=torch.optim.RAdam),
    )
    model.learn(total_timesteps=steps)  # warm-up iteration
    t0, c0 = time.perf_counter(), time.process_time()
    model.learn(total_timesteps=steps * args.iterations, reset_num_timesteps=False)
    sb3 = (steps * args.iterations / (time.perf_counter() - t0),
           steps * args.iterations / (time.process_time() - c0))

    print(f"{n} envs x {t_len} steps, 4 passes, minibatches of {mb} sequences, "
          f"{args.iterations} timed iteration(s) each, torch threads 1")
    print("env steps per second of wall time / of CPU time (the steadier one when other work "
          "shares the cores)")
    print(f"{'sb3-contrib RecurrentPPO':<40}: {sb3[0]:9,.0f} / {sb3[1]:9,.0f}")
    for path in paths:
        for lam in (0.0, 0.3):
            name = f"ours {path} ({labels[path]}), lambda {lam:g}"
            wall, cpu = (ours[path, lam][k] / sb3[k] for k in (0, 1))
            met = "met" if min(wall, cpu) >= TARGET else "NOT met"
            verdict = f" (target >= {TARGET:g}x: {met})" if lam == 0 else ""
            print(f"{name:<40}: {ours[path, lam][0]:9,.0f} / {ours[path, lam][1]:9,.0f}  "
                  f"ratio {wall:.2f}x wall, {cpu:.2f}x cpu{verdict}")


if __name__ == "__main__":
    main()
