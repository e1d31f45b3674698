"""Speed of recurrent PPO on the trading env (paper config), measured in one run.

Prints:
  1. training throughput: env steps/s of whole epochs (rollout + PPO update), and each part;
  2. one PPO update (all passes over one rollout) with lambda = 0 and lambda = 0.3 on the
     same rollout and the same starting weights, and their ratio (target <= 1.15);
  3. the closed-form contractive loss (forward + backward) against the autograd oracle
     (vmap(jacfwd) of the single LSTM step) on the same inputs, and their ratio;
  4. the estimated wall time of the full paper run (2000 epochs) on this machine.

    python benchmarks/ppo_speed.py            # paper sizes (128 envs x 256 steps)
    python benchmarks/ppo_speed.py --quick    # smaller, for a busy machine
    python benchmarks/ppo_speed.py --profile  # also print where an update spends its time
"""

from __future__ import annotations

import argparse
import copy
import statistics
import time

import torch


def _time(fn, repeat: int) -> float:
    """Median seconds of ``repeat`` calls (after one warm-up call)."""
    fn()
    out = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return statistics.median(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="32 envs x 128 steps")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--no-compile", action="store_true", help="skip the torch.compile run")
    args = ap.parse_args()
    torch.set_num_threads(1)

    from data_pipeline.synthetic import synthetic_panel
    from strategies.contractive import contractive_loss
    from strategies.networks import lstm_sequence
    from strategies.ppo_config import load_train_config
    from strategies.trainer import build_trading_ppo

    cfg = load_train_config()
    if args.quick:
        cfg = cfg.replace(n_envs=32, rollout_len=128, minibatch_envs=8)
        cfg = type(cfg)(ppo=cfg.ppo, network=cfg.network,
                        env=type(cfg.env)(episode_length=128, commission=cfg.env.commission),
                        run=cfg.run)
    p = cfg.ppo
    panel = synthetic_panel("small", seed=0)
    print(f"config: {p.n_envs} envs x {p.rollout_len} steps, {p.ppo_passes} passes, "
          f"{p.n_envs // p.minibatch_envs} minibatches of {p.minibatch_envs} sequences, "
          f"torch threads {torch.get_num_threads()}")

    # 1. whole epochs.
    ppo = build_trading_ppo(panel, cfg)
    steps = p.n_envs * p.rollout_len
    ppo.train_epoch()  # warm-up
    roll, upd = [], []
    for _ in range(args.repeat):
        m = ppo.train_epoch()
        roll.append(m.rollout_seconds)
        upd.append(m.update_seconds)
    r_s, u_s = statistics.median(roll), statistics.median(upd)
    epoch_s = r_s + u_s
    print(f"[1] training: {steps / epoch_s:,.0f} env steps/s (epoch {epoch_s:.3f} s = "
          f"rollout {r_s:.3f} s [{steps / r_s:,.0f} steps/s] + update {u_s:.3f} s), "
          f"lambda={p.lam}")

    # 2. one update, lambda 0 vs 0.3, same rollout and weights.
    ppo.worker.reset(ppo.env_seed(0))
    ro = ppo.worker.collect(p.rollout_len, ppo.generator, p.reward_scale, p.gamma,
                            p.gae_lambda)
    snapshot = copy.deepcopy(ppo.state_dict())

    def update_with(lam: float) -> float:
        def once():
            ppo.load_state_dict(snapshot)
            ppo.config = type(p)(**{**p.__dict__, "lam": lam})
            ppo.update(ro)
        return _time(once, args.repeat)

    from strategies import contractive

    t0 = update_with(0.0)
    t3 = update_with(0.3)
    t0b = update_with(0.0)  # again: drift of a busy machine shows up here
    base = min(t0, t0b)
    print(f"[2] one PPO update ({p.ppo_passes} passes x {p.n_envs // p.minibatch_envs} "
          f"minibatches): lambda=0 {base * 1e3:.1f} ms (runs {t0 * 1e3:.1f}, "
          f"{t0b * 1e3:.1f}), lambda=0.3 {t3 * 1e3:.1f} ms, ratio {t3 / base:.3f} "
          f"(target <= 1.15)")
    if not args.no_compile:
        contractive.use_compiled_kernels(True)
        t_c = time.perf_counter()
        ppo.load_state_dict(snapshot)
        ppo.config = type(p)(**{**p.__dict__, "lam": 0.3})
        ppo.update(ro)  # compiles
        t_c = time.perf_counter() - t_c
        t3c = update_with(0.3)
        t0c = update_with(0.0)
        contractive.use_compiled_kernels(False)
        print(f"    with compile_contractive: lambda=0.3 {t3c * 1e3:.1f} ms, ratio "
              f"{t3c / min(base, t0c):.3f} (lambda=0 again {t0c * 1e3:.1f} ms; first call "
              f"incl. compilation {t_c:.1f} s)")
    if args.profile:
        from torch.profiler import profile

        ppo.config = type(p)(**{**p.__dict__, "lam": 0.3})
        with profile() as prof:
            ppo.update(ro)
        print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=20))
    ppo.config = p

    # 3. closed form vs autograd oracle on one minibatch.
    from torch.func import jacfwd, vmap

    lstm = ppo.actor.lstm
    idx = torch.arange(p.minibatch_envs)
    x, starts = ro.x[:, idx], ro.starts[:, idx]
    state = (ro.actor_state[0][idx], ro.actor_state[1][idx])
    params = dict(lstm.named_parameters())

    def closed():
        z = lstm_sequence(lstm, x, state, starts)
        contractive_loss(lstm, x, z, state, starts).backward()

    def oracle():
        z = lstm_sequence(lstm, x, state, starts)
        h_prev = torch.cat([state[0][None], z[:-1]]) * (~starts)[..., None]
        # c_{t-1} from a step loop (the oracle's own, independent of the closed form).
        c, cs = state[1], []
        for t in range(x.shape[0]):
            c = c * (~starts[t])[:, None]
            cs.append(c)
            gates = x[t] @ params["weight_ih_l0"].T + h_prev[t] @ params["weight_hh_l0"].T \
                + params["bias_ih_l0"] + params["bias_hh_l0"]
            i, f, g, _ = gates.chunk(4, -1)
            c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
        c_prev = torch.stack(cs)

        def sq(xt, ht, ct):
            gates = xt @ params["weight_ih_l0"].T + ht @ params["weight_hh_l0"].T \
                + params["bias_ih_l0"] + params["bias_hh_l0"]
            i, f, g, o = gates.chunk(4, -1)
            cn = torch.sigmoid(f) * ct + torch.sigmoid(i) * torch.tanh(g)
            return (torch.sigmoid(o) * torch.tanh(cn)) ** 2

        f_dim, hd = x.shape[-1], z.shape[-1]
        jac = vmap(jacfwd(sq))(x.reshape(-1, f_dim), h_prev.reshape(-1, hd),
                               c_prev.reshape(-1, hd))
        jac.square().sum((-2, -1)).sqrt().mean().backward()

    tc = _time(closed, args.repeat)
    to = _time(oracle, args.repeat)
    print(f"[3] contractive loss fwd+bwd on ({p.rollout_len}, {p.minibatch_envs}) steps: "
          f"closed form {tc * 1e3:.1f} ms, autograd vmap(jacfwd) {to * 1e3:.1f} ms, "
          f"speed-up {to / tc:.1f}x")

    # 4. full paper run.
    full = load_train_config()
    if args.quick:
        # Scale the measured epoch to the paper's 128 x 256 epoch (cost ~ linear in steps).
        epoch_s = epoch_s * (full.ppo.n_envs * full.ppo.rollout_len) / steps
    total = epoch_s * full.ppo.epochs
    print(f"[4] estimated full paper run ({full.ppo.epochs} epochs x {full.ppo.n_envs} envs x "
          f"{full.ppo.rollout_len} steps, lambda={full.ppo.lam}): {total / 3600:.2f} h "
          f"({epoch_s:.2f} s/epoch, evaluation excluded)")


if __name__ == "__main__":
    main()
