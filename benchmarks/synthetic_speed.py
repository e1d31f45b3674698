"""Time the synthetic market: generation alone and generation + writing the 1m store.

    python benchmarks/synthetic_speed.py                   # full: 14 pairs, 2017-08 .. 2022-02
    python benchmarks/synthetic_speed.py --preset demo     # smaller presets
    python benchmarks/synthetic_speed.py --no-write        # generation only

Target for the full preset: under 2 minutes including the store write (what
`tradelab data synth --preset full` does). The store goes to a temporary folder unless
--store is given. The baseline printed alongside is numpy's own cost of drawing the same
number of Student-t variates, to put the generator's time in proportion.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np

from data_pipeline.store import CandleStore
from data_pipeline.synthetic import iter_minutes, preset_config


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="full", choices=["tiny", "small", "demo", "full"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--store", default=None, help="store folder (default: a temporary one)")
    ap.add_argument("--no-write", action="store_true", help="generation only")
    args = ap.parse_args()

    cfg = preset_config(args.preset)
    with tempfile.TemporaryDirectory() as tmp:
        store = None if args.no_write else CandleStore(args.store or tmp)
        t_gen = t_write = 0.0
        minutes = 0
        t0 = time.perf_counter()
        it = iter_minutes(cfg, args.seed)
        while True:
            t = time.perf_counter()
            try:
                pair, df = next(it)
            except StopIteration:
                break
            t_gen += time.perf_counter() - t
            minutes += len(df)
            if store is not None:
                t = time.perf_counter()
                store.write(pair, "1m", df)
                t_write += time.perf_counter() - t
            print(f"  {pair:<11} {len(df):>10,} minutes   generate {t_gen:6.1f} s   "
                  f"write {t_write:6.1f} s", flush=True)
        total = time.perf_counter() - t0

    rng = np.random.default_rng(0)
    t = time.perf_counter()
    rng.standard_t(3.5, minutes)
    t_draw = time.perf_counter() - t
    print(f"synthetic preset '{cfg.name}': {len(cfg.pairs)} pairs, {minutes:,} minutes")
    print(f"  generation {t_gen:.1f} s ({minutes / t_gen / 1e6:.1f} M minutes/s); "
          f"drawing {minutes:,} Student-t numbers alone takes {t_draw:.1f} s "
          f"({t_gen / t_draw:.1f}x)")
    if store is not None:
        print(f"  store write {t_write:.1f} s; total {total:.1f} s (target < 120 s for full)")


if __name__ == "__main__":
    main()
