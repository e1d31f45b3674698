"""Per-network speed of the fused C LSTM (strategies/accel/lstm.py), every ISA variant this
CPU runs side by side against nn.LSTM, one thread, one process.

For each shape (CartPole T 32, B 8, H 64, F 4; trading T 32, B 8, H 32, F 3; float32):
  fwd      ``lstm_run`` forward with autograd on (what the update's forward costs)
  fwd+bwd  forward + ``backward`` into ``.grad`` views of one flat buffer (the trainer's
           layout)
  step     one no-grad ``lstm_step`` (the rollout path), weights unchanged between calls
  step+upd the same after an in-place weight update (the first rollout step after an
           optimizer step)
The named baseline ``nn.LSTM`` runs the reference path on the same inputs and resets:
``strategies.networks.lstm_sequence`` (packed segments) for fwd / fwd+bwd, one
``nn.LSTM`` step from the reset state for step / step+upd. Best wall and CPU
(process_time) microseconds of interleaved rounds, after one large allocation that puts
glibc's allocator in a trainer's steady state (no page faults); ratios are nn.LSTM's
time over each variant's (> 1: faster than nn.LSTM) and, per variant, its time over the
best variant's.

    python benchmarks/lstm_kernel_speed.py [--repeat 60] [--inner 5] [--variants avx2,baseline]
    python benchmarks/lstm_kernel_speed.py --direct
        # also one CartPole PPO gradient step (actor and critic, T 32, B 8, lambda 0 and
        # 0.3) as strategies.accel.direct computes it, per variant: the two LSTMs' forward
        # + backward alone (forward_kept + backward_into) and the whole step, against
        # autograd through the plain PyTorch reference (nn.LSTM, torch-op heads, the
        # loss formula, the reference contractive norms)
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import time
from pathlib import Path

import torch
from torch import nn

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from _cpu import start_kernel_bench  # noqa: E402


def _flat_grads(lstm: nn.LSTM) -> torch.Tensor:
    """Make every parameter's data and .grad views of two flat buffers (as a flat-parameter
    optimizer does); returns the flat gradient."""
    params = list(lstm.parameters())
    sizes = [p.numel() for p in params]
    data = torch.empty(sum(sizes))
    grad = torch.zeros(sum(sizes))
    for p, d, g in zip(params, data.split(sizes), grad.split(sizes), strict=True):
        d.copy_(p.detach().reshape(-1))
        p.data = d.view(p.shape)
        p.grad = g.view(p.shape)
    return grad


def _cases(run, step, t_len: int, b: int, f: int, hidden: int) -> dict:
    """The four timed calls for one implementation: ``run(lstm, x, state, starts)`` and
    ``step(lstm, x, state, start)``."""
    torch.manual_seed(0)
    lstm = nn.LSTM(f, hidden)
    grad = _flat_grads(lstm)
    x = torch.randn(t_len, b, f)
    starts = torch.rand(t_len, b) < 0.05
    state = (torch.randn(b, hidden), torch.randn(b, hidden))
    gz = torch.randn(t_len, b, hidden)
    xs, start = torch.randn(b, f), torch.rand(b) < 0.1
    params = list(lstm.parameters())

    def fwd():
        run(lstm, x, state, starts)

    def fwd_bwd():
        grad.zero_()
        run(lstm, x, state, starts).backward(gz)

    def one_step():
        with torch.no_grad():
            step(lstm, xs, state, start)

    def step_upd():
        with torch.no_grad():
            params[1].mul_(1.0)  # in place: bumps the version, as an optimizer step does
            step(lstm, xs, state, start)

    return {"fwd": fwd, "fwd+bwd": fwd_bwd, "step": one_step, "step+upd": step_upd}


def _nn_step(lstm: nn.LSTM, x, state, start):
    keep = (~start).to(x.dtype)[:, None]
    _, (h, c) = lstm(x[None], ((state[0] * keep)[None], (state[1] * keep)[None]))
    return h[0], c[0]


def _context(tag: str):
    """The accel variant ``tag`` made active around a timed loop (nothing for the others)."""
    from strategies import accel
    from strategies.accel import _loader

    return accel.using(tag) if tag in _loader.VARIANTS else contextlib.nullcontext()


def _best(fns: dict, repeat: int, inner: int) -> dict:
    """Best wall and CPU microseconds per call of each function (keys (case, tag)), in
    interleaved rounds of ``inner`` calls, each loop run with its tag's variant active."""
    best = {k: [float("inf"), float("inf")] for k in fns}
    for k, fn in fns.items():
        with _context(k[1]):
            for _ in range(inner):
                fn()
    for _ in range(repeat):
        for k, fn in fns.items():
            with _context(k[1]):
                c0, w0 = time.process_time(), time.perf_counter()
                for _ in range(inner):
                    fn()
                w, c = time.perf_counter() - w0, time.process_time() - c0
            best[k] = [min(best[k][0], w / inner * 1e6), min(best[k][1], c / inner * 1e6)]
    return best


def _ref_loss(logits, values, actions, logp_old, adv, returns, clip_eps, c1, c2):
    log_probs = torch.log_softmax(logits, dim=-1)
    logp = log_probs.gather(-1, actions[..., None])[..., 0]
    entropy = -(log_probs.exp() * log_probs).sum(-1).mean()
    ratio = (logp - logp_old).exp()
    surrogate = torch.minimum(ratio * adv, ratio.clamp(1 - clip_eps, 1 + clip_eps) * adv)
    return -surrogate.mean() + c1 * (values - returns).square().mean() - c2 * entropy


def _direct_cases(lam: float) -> dict:
    """{(case, tag): fn}: one CartPole gradient step (see the module docstring)."""
    import torch.nn.functional as F

    from strategies import contractive as contractive_ref
    from strategies.accel import direct
    from strategies.accel import lstm as fused
    from strategies.accel.mlp_head import fused_head_params
    from strategies.networks import NetConfig, build_actor_critic, lstm_sequence

    torch.manual_seed(0)
    nets = build_actor_critic(NetConfig.cartpole(4), 2)
    params = [p for net in nets for p in net.parameters()]
    flat = torch.zeros(sum(p.numel() for p in params))
    for p, g in zip(params, flat.split([p.numel() for p in params]), strict=True):
        p.grad = g.view(p.shape)
    t_len, b = 32, 8
    x = torch.randn(t_len, b, 4)
    starts = (torch.rand(t_len, b) < 0.08).contiguous()
    states = [(torch.randn(b, 64) * 0.3, torch.randn(b, 64) * 0.3) for _ in nets]
    actions = torch.randint(0, 2, (t_len, b))
    logp = torch.full((t_len, b), -0.69) + 0.05 * torch.randn(t_len, b)
    adv, ret = torch.randn(t_len, b), torch.randn(t_len, b)
    args = (x, starts, *states, actions, logp, adv, ret, 0.2, 0.5, 0.01)
    step = direct.plan(*nets, x, lam, flat.numel())
    sizes = [sum(p.numel() for p in net.lstm.parameters()) - 4 * 64 for net in nets]
    outs = [torch.empty(n) for n in sizes]
    gz = torch.randn(t_len, b, 64)

    def lstms():
        for net, state, out in zip(nets, states, outs, strict=True):
            kept = fused.forward_kept(net.lstm, x, starts, *state)
            fused.backward_into(net.lstm, kept, gz, None, None, out)

    fn_norms = (getattr(contractive_ref, "contractive_norms_autograd", None)
                or contractive_ref.contractive_norms)
    act = {"relu": torch.relu, "tanh": torch.tanh, "silu": F.silu}

    def reference():
        flat.zero_()
        outs_ = []
        for net, state in zip(nets, states, strict=True):
            z = lstm_sequence(net.lstm, x, state, starts)
            w1, b1, w2, b2, a = fused_head_params(net)
            outs_.append((z, F.linear(act[a](F.linear(z, w1, b1)), w2, b2)))
        loss = _ref_loss(outs_[0][1], outs_[1][1][..., 0], actions, logp, adv, ret, 0.2, 0.5,
                         0.01)
        if lam > 0:
            loss = loss + lam * fn_norms(nets[0].lstm, x, outs_[0][0], states[0],
                                         starts).mean()
        loss.backward()

    cases = {("gradient step", "reference"): reference}
    from strategies.accel import _loader

    for v in _loader.runnable():
        cases[("gradient step", v)] = lambda: step(*args)
        cases[("both LSTMs fwd+bwd", v)] = lstms
    return cases


def _print_direct(args) -> None:
    for lam in (0.0, 0.3):
        cases = _direct_cases(lam)
        best = _best(cases, max(5, args.repeat // 2), max(2, args.inner // 2))
        base = best[("gradient step", "reference")][0]
        print(f"CartPole gradient step (T 32, B 8, actor + critic, lambda {lam}), us, best "
              f"wall / cpu, (reference wall / this):")
        for case in ("gradient step", "both LSTMs fwd+bwd"):
            cells = [f"{tag} {w:8.1f} / {c:8.1f}" + (f" ({base / w:5.2f}x)"
                                                    if case == "gradient step" else "")
                     for (k, tag), (w, c) in best.items() if k == case]
            print(f"  {case:18s} " + "   ".join(cells))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    # Short timed loops, many rounds: on a shared machine the best of many short windows
    # is the one least disturbed by other processes.
    ap.add_argument("--repeat", type=int, default=60)
    ap.add_argument("--inner", type=int, default=5)
    ap.add_argument("--variants", help="comma-separated subset of the runnable variants")
    ap.add_argument("--direct", action="store_true",
                    help="also one CartPole gradient step of strategies.accel.direct")
    args = ap.parse_args()
    variants = start_kernel_bench(args.variants)
    from strategies.accel import lstm as fused
    from strategies.networks import lstm_sequence

    impls = {"nn.LSTM": (lstm_sequence, _nn_step)}
    for v in variants:
        impls[v] = (fused.lstm_run, fused.lstm_step)
    for name, shape in (("cartpole", (32, 8, 4, 64)), ("trading", (32, 8, 3, 32))):
        fns = {}
        for tag, (run, step) in impls.items():
            for k, fn in _cases(run, step, *shape).items():
                fns[(k, tag)] = fn
        best = _best(fns, args.repeat, args.inner)
        t_len, b, f, hidden = shape
        print(f"{name} (T {t_len}, B {b}, F {f}, H {hidden}, float32), us per call, best "
              f"wall / cpu, (nn.LSTM wall / this):")
        for k in ("fwd", "fwd+bwd", "step", "step+upd"):
            base = best[(k, "nn.LSTM")][0]
            cells = [f"{tag} {best[(k, tag)][0]:7.1f} / {best[(k, tag)][1]:7.1f} "
                     f"({base / best[(k, tag)][0]:5.2f}x)" for tag in impls]
            print(f"  {k:9s} " + "   ".join(cells))
        if len(variants) > 1:
            top = variants[0]
            print(f"  {top} vs the others (their wall / {top}'s): " + ", ".join(
                f"{k} " + " ".join(f"{v} {best[(k, v)][0] / best[(k, top)][0]:.2f}"
                                   for v in variants[1:])
                for k in ("fwd", "fwd+bwd", "step", "step+upd")))
    if args.direct:
        _print_direct(args)


if __name__ == "__main__":
    main()
