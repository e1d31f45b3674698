"""All 31 shifted hourly series: one pass (`resample_all_shifts`) vs 31 pandas resamples.

Part 1, on one pair of 2.4 million synthetic minutes (BTC/USDT of the full preset, with
outage holes): times 31 calls of pandas ``resample('1h', offset=k min)`` (first/max/min/last/
sum plus a count to drop incomplete bars), 31 calls of our single-shift ``resample``, and one
``resample_all_shifts``; checks all three give identical bars (prices exactly, volume to
1e-12 relative) and prints the times and ratios.

Part 2: ``resample_all_shifts`` on all 14 pairs of the full synthetic history (target: under
2 s in total, at least 10x faster than pandas).

    python benchmarks/resample_shifts.py            # both parts
    python benchmarks/resample_shifts.py --quick    # 200k minutes, 4 pairs (a smoke run)
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import pandas as pd

from data_pipeline.resample import resample, resample_all_shifts
from data_pipeline.synthetic import generate_minutes, iter_minutes, preset_config

SHIFTS = range(-15, 16)


def pandas_shift(df: pd.DataFrame, k: int) -> pd.DataFrame:
    s = df.set_index("timestamp")
    out = s.resample("1h", offset=f"{k}min", label="left", closed="left").agg(
        open=("open", "first"), high=("high", "max"), low=("low", "min"),
        close=("close", "last"), volume=("volume", "sum"), n=("close", "count"))
    return out[out["n"] == 60].drop(columns="n").reset_index()


def best_of(repeat: int, fn):
    """(result, best wall time) of ``repeat`` calls: first calls in a process pay for fresh
    memory pages, which says more about the machine than about the method."""
    best, out = float("inf"), None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t)
    return out, best


def same(a: pd.DataFrame, b: pd.DataFrame) -> bool:
    if len(a) != len(b):
        return False
    prices = all(np.array_equal(a[c].to_numpy(), b[c].to_numpy())
                 for c in ("timestamp", "open", "high", "low", "close"))
    return prices and np.allclose(a["volume"], b["volume"], rtol=1e-12, atol=0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small data (smoke run)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=3, help="best of N timings (default 3)")
    args = ap.parse_args()

    cfg = preset_config("full")
    if args.quick:
        cfg = preset_config("full", end="2017-12-05 00:00",
                            pairs=("BTC/USDT", "ETH/USDT", "NEO/USDT"))
    btc = generate_minutes(preset_config(cfg.name, end=cfg.end, pairs=("BTC/USDT",)),
                           args.seed)["BTC/USDT"]
    print(f"part 1: BTC/USDT, {len(btc):,} synthetic minutes, 31 shifts -15..+15 "
          f"(best of {args.repeat})")

    ref, t_pandas = best_of(args.repeat, lambda: {k: pandas_shift(btc, k) for k in SHIFTS})
    single, t_single = best_of(args.repeat, lambda: {k: resample(btc, "1h", k, "1m")
                                                     for k in SHIFTS})
    ours, t_all = best_of(args.repeat, lambda: resample_all_shifts(btc, "1h", SHIFTS, "1m"))
    ok = all(same(ours[k], ref[k]) and same(single[k], ref[k]) for k in SHIFTS)
    print(f"  pandas resample(offset=k) x31 : {t_pandas:8.3f} s")
    print(f"  resample(k) x31 (reduceat)    : {t_single:8.3f} s   {t_pandas / t_single:6.1f}x")
    print(f"  resample_all_shifts (1 pass)  : {t_all:8.3f} s   {t_pandas / t_all:6.1f}x "
          "faster than pandas")
    print(f"  identical bars: {ok} ({sum(len(b) for b in ours.values()):,} bars)")
    n_btc = len(btc)
    ref = single = ours = btc = None  # free the memory before part 2

    print(f"part 2: resample_all_shifts on {len(cfg.pairs)} pairs of the '{cfg.name}' "
          f"synthetic history ({cfg.start} .. {cfg.end}), best of {args.repeat} per pair")
    total, minutes, bars = 0.0, 0, 0
    for _pair, df in iter_minutes(cfg, args.seed):  # generation is not timed
        out, dt = best_of(args.repeat, lambda df=df: resample_all_shifts(df, "1h", SHIFTS, "1m"))
        total += dt
        minutes += len(df)
        bars += sum(len(b) for b in out.values())
    est = t_pandas / n_btc * minutes  # pandas scales linearly in the minutes
    print(f"  {minutes:,} minutes -> {bars:,} bars (31 series per pair): {total:.3f} s "
          f"(target < 2 s); pandas at part 1's rate would take ~{est:.0f} s "
          f"({est / total:.0f}x)")
    if not ok:
        raise SystemExit("MISMATCH between resample_all_shifts and pandas")


if __name__ == "__main__":
    main()
