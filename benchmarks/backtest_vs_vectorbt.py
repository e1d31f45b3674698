"""Our numpy backtester vs vectorbt on the same positions, in the same run.

    python benchmarks/backtest_vs_vectorbt.py [--bars 40000] [--pairs 14] [--repeats 15]
        [--stages] [--threads 2]

vectorbt: ``Portfolio.from_orders(close, size, size_type='targetpercent', fees=c)`` +
``.value()`` (the compounded equity), timed warm: one untimed call first compiles its numba
kernels. Ours: :func:`backtests.engine.backtest`, plain numpy (and BLAS through
``np.matmul``), no JIT and nothing compiled at first use: each timed call materialises the
per-step Eq. 6 PnL, the cumulative PnL per pair (its last row: the totals), the compounded
equity and the returns, all (T, P) float64, from the same close prices as vectorbt (and,
for reference, from the returns instead). Both best of ``--repeats``, run in turn
(interleaved) so that load from other processes hits both alike; CPU time (of the whole
process: all threads) is printed too. The headline ratio is single-threaded: OpenBLAS is
held to one thread here (``OPENBLAS_NUM_THREADS=1`` unless set; the engine's products are
also small enough to stay on one). ``--threads N`` also times the engine's N-thread option
(pair groups on N threads), reported on its own line, not in the headline. The script
checks that the equity curves agree. Target: ours >= 20x faster.
``--stages`` also times each stage of ``backtest(positions, close=)`` on its own (warm,
interleaved with vectorbt so the allocator is in the same state) and counts page faults.
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")   # before numpy loads OpenBLAS

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from backtests import engine  # noqa: E402
from backtests.engine import backtest  # noqa: E402


def _interleaved(fns: dict, repeats: int) -> tuple[dict, dict, dict]:
    """Run the functions in turn ``repeats`` times; best wall time, best CPU time (of this
    process: robust to other load on a shared machine) and the last output of each."""
    wall = {k: np.inf for k in fns}
    cpu = dict(wall)
    out = {}
    for _ in range(repeats):
        for name, fn in fns.items():
            w0, c0 = time.perf_counter(), time.process_time()
            out[name] = fn()
            wall[name] = min(wall[name], time.perf_counter() - w0)
            cpu[name] = min(cpu[name], time.process_time() - c0)
    return wall, cpu, out


def _minflt() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


def _stages(positions: np.ndarray, close: np.ndarray, c: float, run_vbt, repeats: int) -> None:
    """Best CPU time of each stage of backtest(positions, close=) run on its own (on all
    pairs at once, where the engine goes a few pairs at a time), each from the previous
    stage's outputs, vectorbt run between rounds; plus two reference primitives: one
    elementwise pass into kept memory, and one into fresh memory."""
    t, p = positions.shape
    pos_pm = np.ascontiguousarray(positions.T)
    segs = engine._Segments(pos_pm)
    close_pm = engine._pair_major(close)
    p_entry = close_pm.reshape(-1).take(segs.first + segs.pair)
    p_end = segs.after(p_entry, close_pm[:, -1])
    coef = engine._run_coefficients(p_entry, p_end, c, segs)
    ret = engine._returns_pm(close_pm)
    pnl = engine._eq6(pos_pm, ret, c, segs)
    cum = np.empty_like(pnl)
    prices = close_pm.copy()
    a, b = np.ones((p, t)), np.ones((p, t))

    def returns():
        r = np.divide(close_pm[:, 1:], close_pm[:, :-1])
        r.min()
        r -= 1.0

    def equity():
        step = max(1, engine._REPEAT_BYTES // (16 * t))
        for g in range(0, p, step):
            engine._affine_rows(prices[:, 1:], coef, segs, g, min(p, g + step))

    stages = {
        "positions check + pair-major int8 copy": lambda: np.ascontiguousarray(
            engine._validate_positions(positions).T),
        "runs (segments) of the positions": lambda: engine._Segments(pos_pm),
        "close (T+1, P) -> pair-major, blocked": lambda: engine._pair_major(close),
        "run prices + (units, cash) per run": lambda: engine._run_coefficients(
            close_pm.reshape(-1).take(segs.first + segs.pair), p_end, c, segs),
        "returns C[t+1]/C[t] - 1, price check": returns,
        "Eq. 6 per-step PnL (sparse commission)": lambda: engine._eq6(pos_pm, ret, c, segs),
        "cumulative PnL (cumsum_pm: BLAS blocks)": lambda: engine.cumsum_pm(pnl, cum),
        "equity: repeat (units, cash), a + b C": equity,
        "whole backtest(positions, close=)": lambda: backtest(positions, close=close,
                                                              commission=c),
        "ref: one pass a+b into kept memory": lambda: np.add(a, b, out=a),
        "ref: one pass a+b into fresh memory": lambda: np.add(a, b),
    }
    cpu = {k: np.inf for k in stages}
    faults = {k: 0 for k in stages}
    for _ in range(repeats):
        run_vbt()
        for name, fn in stages.items():
            if name.startswith("equity"):
                np.copyto(prices, close_pm)           # untimed: the stage writes over it
            f0, c0 = _minflt(), time.process_time()
            fn()
            dt = time.process_time() - c0
            if dt < cpu[name]:
                cpu[name], faults[name] = dt, _minflt() - f0
    print(f"\nstages of backtest(positions, close=), best cpu ms of {repeats} (page faults "
          f"in that run):")
    for name in stages:
        print(f"  {name:40s} {cpu[name] * 1e3:7.3f}   ({faults[name]})")
    parts = [k for k in stages if not k.startswith(("whole", "ref"))]
    print(f"  {'sum of the stages':40s} {sum(cpu[k] for k in parts) * 1e3:7.3f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bars", type=int, default=40_000)
    ap.add_argument("--pairs", type=int, default=14)
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--commission", type=float, default=2e-5)
    ap.add_argument("--stages", action="store_true", help="also time each stage")
    ap.add_argument("--threads", type=int, default=0,
                    help="also time backtest(..., threads=N) (an option, not the headline)")
    args = ap.parse_args()
    t, p, c = args.bars, args.pairs, args.commission
    rng = np.random.default_rng(0)
    close = 100.0 * np.exp(np.cumsum(rng.normal(0, 0.01, (t + 1, p)), axis=0))
    returns = close[1:] / close[:-1] - 1.0
    # Random positions with runs (a trade on ~10 % of bars, like a jumpy agent).
    change = rng.random((t, p)) < 0.1
    draws = rng.integers(-1, 2, (t, p))
    idx = np.maximum.accumulate(np.where(change, np.arange(t)[:, None], 0), axis=0)
    positions = np.take_along_axis(draws, idx, axis=0).astype(np.int8)
    prev = np.vstack([np.zeros((1, p), np.int8), positions[:-1]])
    size = np.full((t + 1, p), np.nan)
    size[:t][positions != prev] = positions[positions != prev]

    import vectorbt as vbt

    def run_vbt():
        pf = vbt.Portfolio.from_orders(close, size, size_type="targetpercent", fees=c,
                                       init_cash=1.0, direction="both", freq="1h")
        return pf, pf.value().to_numpy()

    t0 = time.perf_counter()
    run_vbt()
    compile_s = time.perf_counter() - t0
    fns = {
        "vbt": run_vbt,
        "ours": lambda: backtest(positions, close=close, commission=c),
        "ours_ret": lambda: backtest(positions, returns, c),
    }
    if args.threads > 1:
        fns["ours_thr"] = lambda: backtest(positions, close=close, commission=c,
                                           threads=args.threads)
    wall, cpu, out = _interleaved(fns, args.repeats)
    pf, value = out["vbt"]
    res = out["ours"]
    mwall, mcpu, _ = _interleaved({"metrics": res.metrics}, args.repeats)
    rec = pf.orders.records
    fees = np.zeros((t + 1, p))
    np.add.at(fees, (rec["idx"], rec["col"]), rec["fees"])
    err = np.abs(res.equity - (value + fees)[1:]).max()
    err_ret = np.abs(out["ours_ret"].equity - (value + fees)[1:]).max()
    print(f"{p} pairs x {t:,} bars, {int((positions != prev).sum()):,} trades, "
          f"commission {c}")
    print(f"best of {args.repeats}, interleaved      wall ms    cpu ms")
    print(f"vectorbt {vbt.__version__} from_orders + value: {wall['vbt'] * 1e3:9.2f} "
          f"{cpu['vbt'] * 1e3:9.2f}   (warm; first call incl. JIT {compile_s:.1f} s)")
    print(f"ours backtest(positions, close=):   {wall['ours'] * 1e3:9.2f} "
          f"{cpu['ours'] * 1e3:9.2f}   (same input as vectorbt)")
    print(f"ours backtest(positions, returns):  {wall['ours_ret'] * 1e3:9.2f} "
          f"{cpu['ours_ret'] * 1e3:9.2f}   (price index compounded from returns)")
    if args.threads > 1:
        print(f"option: threads={args.threads} (close=):     {wall['ours_thr'] * 1e3:9.2f} "
              f"{cpu['ours_thr'] * 1e3:9.2f}   (not the headline: "
              f"{wall['vbt'] / wall['ours_thr']:.1f}x wall, "
              f"{cpu['vbt'] / cpu['ours_thr']:.1f}x cpu)")
        assert np.array_equal(out["ours_thr"].equity, res.equity)
    print(f"ours metrics (per pair + overall):  {mwall['metrics'] * 1e3:9.2f} "
          f"{mcpu['metrics'] * 1e3:9.2f}")
    print(f"speed-up vs vectorbt, close input: {wall['vbt'] / wall['ours']:.1f}x wall, "
          f"{cpu['vbt'] / cpu['ours']:.1f}x cpu; returns input: "
          f"{wall['vbt'] / wall['ours_ret']:.1f}x wall, {cpu['vbt'] / cpu['ours_ret']:.1f}x cpu")
    print(f"max |equity - vectorbt| = {err:.2e} (close input), {err_ret:.2e} (returns input)")
    if args.stages:
        _stages(positions, close, c, run_vbt, args.repeats)


if __name__ == "__main__":
    main()
