"""The FLOPs of one recurrent-PPO trading epoch, counted from the config (the formulas,
and what is and is not counted: docs/population.md, "Measured against the machine").

One multiply-add is 2 FLOPs. The matmul-like terms (every nn.Linear / LSTM gate product,
and the contraction of the closed-form contractive loss, strategies/contractive.py, with
the input weights) are counted exactly; they are what ``EpochFlops.matmul`` holds and what
an achieved GFLOP/s is computed from; work a path repeats (the reference's contractive loss
recomputes the gates) is not counted. The elementwise work (bias adds, gate and MLP
activations, cell updates, dropout, softmax, the loss, GAE, the optimizer) is estimated
separately (``EpochFlops.elementwise``, one per elementary operation, a transcendental
counted as one) and is not in the GFLOP/s. The count is of the algorithm, not of an
implementation: the same for the native kernels, the reference path and a population, so
GFLOP/s of different paths compare directly.

    python benchmarks/_epoch_flops.py        # the paper config's count, term by term
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from strategies.config import PPOConfig  # noqa: E402
from strategies.networks import NetConfig  # noqa: E402


@dataclass(frozen=True)
class NetFlops:
    """Forward FLOPs of one network on one sample (one env, one step)."""

    lstm: int       # 2 * 4H * (F + H): the gates W_ih x + W_hh h
    pos: int        # 2 * Q * PH: the position encoder (0 without one)
    mlp: int        # 2 * (H + PH) * M
    head: int       # 2 * M * out
    elementwise: int

    @property
    def matmul(self) -> int:
        return self.lstm + self.pos + self.mlp + self.head


def net_flops(net: NetConfig, out_dim: int) -> NetFlops:
    """One sample's forward FLOPs of :class:`strategies.networks.RecurrentNet` with
    ``net`` (``obs_dim`` and ``pos_dim`` set, :meth:`NetConfig.for_inputs`)."""
    if net.obs_dim is None:
        raise ValueError("net.obs_dim is unset: use NetConfig.for_inputs(F, Q)")
    f, h, m = net.obs_dim, net.lstm_hidden, net.mlp_hidden
    ph = net.pos_hidden if net.pos_dim else 0
    # bias 4H, 3 sigmoids + 1 tanh (4H), c = f c + i g (3H), h = o tanh(c) (2H); the MLP's
    # bias and activation (SiLU: 3 per unit), the dropout masks (2 per unit each), the
    # head's bias
    drops = (2 * m if net.mlp_dropout else 0) + (2 * m if net.head_dropout else 0)
    elementwise = 13 * h + ph + 4 * m + drops + out_dim
    return NetFlops(lstm=2 * 4 * h * (f + h), pos=2 * net.pos_dim * ph,
                    mlp=2 * (h + ph) * m, head=2 * m * out_dim, elementwise=elementwise)


@dataclass(frozen=True)
class EpochFlops:
    """FLOPs of one epoch of one agent, by phase; ``matmul`` is what GFLOP/s count."""

    rollout: int            # actor + critic forward on every env step, + the critic's
                            # bootstrap steps
    update: int             # ppo_passes x (forward + backward) of both networks
    contractive: int        # the closed-form contractive loss, forward + backward
    elementwise: int        # estimated, not in ``matmul``
    bootstrap_steps: int    # the critic's extra one-step forwards (per epoch)
    samples: int            # T x N env steps

    @property
    def matmul(self) -> int:
        return self.rollout + self.update + self.contractive

    def lines(self) -> list[str]:
        g = 1e9
        return [f"rollout     {self.rollout / g:7.3f} GFLOP  (actor + critic on "
                f"{self.samples:,} env steps, critic on {self.bootstrap_steps:,} bootstrap "
                "steps)",
                f"update      {self.update / g:7.3f} GFLOP  (passes x forward + backward, "
                "backward = 2 x forward)",
                f"contractive {self.contractive / g:7.3f} GFLOP  (closed-form Jacobian "
                "contraction, forward + backward)",
                f"total       {self.matmul / g:7.3f} GFLOP of multiply-adds; elementwise "
                f"about {self.elementwise / g:.3f} G operations more, not counted"]


def contractive_flops(net: NetConfig) -> tuple[int, int]:
    """(matmul-like, elementwise) forward FLOPs of the closed-form contractive loss on one
    sample (strategies.contractive.contractive_norms) beyond what the LSTM forward
    already computed: each of the F Jacobian columns as sum_k alpha_k * W_k[:, j], 4 H
    multiply-adds, so 2 * 4H * F; the rest elementwise (the four alpha coefficients,
    squares, sum and square root). The gates and cell states are the LSTM forward's own
    (the native kernels reuse them; the reference recomputes the gate pre-activations,
    2 * 4H * (F + H) more, and solves the cell-state scan again: work a path repeats is
    not counted, it shows as a lower GFLOP/s). Its backward (2 x forward) adds its
    gradient at the gates to the LSTM's own, so the gate matmul's backward is the LSTM's,
    counted once."""
    f, h = net.obs_dim or 0, net.lstm_hidden
    # tanh(c) and dz/dc 3H, the alphas 15H, per column square and sum 2H, then
    # 4 z^2 |row|^2 summed and the square root ~5H
    elementwise = 3 * h + 15 * h + 2 * f * h + 5 * h
    return 2 * 4 * h * f, elementwise


def epoch_flops(ppo: PPOConfig, net: NetConfig, n_actions: int,
                episode_length: int) -> EpochFlops:
    """FLOPs of one epoch of one agent with ``ppo`` and ``net`` (its ``obs_dim`` and
    ``pos_dim`` set) on an env of ``n_actions`` actions whose episodes last
    ``episode_length`` steps (the critic bootstraps each truncation from the final
    observation, for all N envs, and the rollout's last step)."""
    t, n = ppo.rollout_len, ppo.n_envs
    samples = t * n
    actor, critic = net_flops(net, n_actions), net_flops(net, 1)
    # reset_each_epoch: every env starts at step 0 and truncates at L-1, 2L-1, ...;
    # otherwise episodes run across rollouts, T / L truncations per env on average
    truncations = t // episode_length if ppo.reset_each_epoch else t / episode_length
    bootstrap = int(round(n * (truncations + 1)))
    rollout = samples * (actor.matmul + critic.matmul) + bootstrap * critic.matmul
    seen = ppo.ppo_passes * samples            # every sample once per pass
    update = 3 * seen * (actor.matmul + critic.matmul)
    c_mm, c_el = contractive_flops(net)
    contractive = 3 * seen * c_mm if ppo.lam > 0 else 0
    # forward elementwise in the rollout, 3 x in the update (forward + backward); the loss
    # (log-softmax, ratio, clip, value error, entropy: ~10 per action and sample); GAE (~6
    # per sample); the optimizer (RAdam: ~15 per weight and step)
    n_weights = sum(_weights(net, out) for out in (n_actions, 1))
    steps = ppo.ppo_passes * (n // ppo.minibatch_envs)
    elementwise = (samples * (actor.elementwise + critic.elementwise)
                   + 3 * seen * (actor.elementwise + critic.elementwise)
                   + seen * 10 * n_actions + 6 * samples + 15 * n_weights * steps
                   + (3 * seen * c_el if ppo.lam > 0 else 0))
    return EpochFlops(rollout=rollout, update=update, contractive=contractive,
                      elementwise=elementwise, bootstrap_steps=bootstrap, samples=samples)


def _weights(net: NetConfig, out_dim: int) -> int:
    f, h, m = net.obs_dim or 0, net.lstm_hidden, net.mlp_hidden
    ph = net.pos_hidden if net.pos_dim else 0
    return (4 * h * (f + h) + 8 * h + (net.pos_dim * ph + ph) + ((h + ph) * m + m)
            + (m * out_dim + out_dim))


def check_heads(net: NetConfig, out_dim: int, t_len: int = 16, batch: int = 8
                ) -> tuple[int, int, int]:
    """The count of the layers after the LSTM (position encoder, MLP, head) against
    ``torch.utils.flop_counter`` on the reference network: (formula, counted forward,
    counted backward) FLOPs per sample of one sequence forward and backward. The LSTM
    itself runs as one ``aten.lstm`` call the counter does not see into."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from strategies.networks import RecurrentNet

    model = RecurrentNet(net, out_dim)
    x = torch.randn(t_len, batch, net.obs_dim or 1)
    pos = torch.randn(t_len, batch, net.pos_dim) if net.pos_dim else None
    starts = torch.zeros(t_len, batch, dtype=torch.bool)
    with FlopCounterMode(display=False) as counter:
        out, _ = model.forward_sequence(x, pos, model.initial_state(batch), starts)
        forward = counter.get_total_flops()
        out.sum().backward()
        total = counter.get_total_flops()
    f = net_flops(net, out_dim)
    n = t_len * batch
    return f.pos + f.mlp + f.head, forward // n, (total - forward) // n


def trading_epoch_flops(ppo: PPOConfig, net: NetConfig, n_features: int, n_actions: int,
                        pos_dim: int, episode_length: int) -> EpochFlops:
    """:func:`epoch_flops` of the trading networks on a panel of ``n_features`` features
    per bar and a position one-hot of ``pos_dim``."""
    return epoch_flops(ppo, net.for_inputs(n_features, pos_dim), n_actions, episode_length)


if __name__ == "__main__":
    from dataclasses import replace

    from tradelab.config import load_train_config

    cfg = load_train_config()
    for lam in (0.0, 0.3):
        e = trading_epoch_flops(replace(cfg.ppo, lam=lam), cfg.network, 3, 3, 3,
                                cfg.env.episode_length)
        print(f"lambda {lam:g}: {cfg.ppo.n_envs} envs x {cfg.ppo.rollout_len} steps, "
              f"{cfg.ppo.ppo_passes} passes")
        for line in e.lines():
            print("  " + line)
