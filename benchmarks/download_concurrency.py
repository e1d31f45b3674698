"""Candles/s of `data_pipeline.download` against the local fake Binance with an artificial
round-trip latency: sequential (concurrency 1) versus concurrent windows, in the same run.

    python benchmarks/download_concurrency.py [--latency-ms 100] [--days 20]
        [--concurrency 1,4,16] [--rate-limit-ms 50]

The fake server runs in its own process (so its JSON work does not share our GIL). With
``--rate-limit-ms 50`` (ccxt's default for Binance: a klines request costs 0.4, i.e. one
request per 20 ms, 50 requests/s) the concurrent run should approach that ceiling while
the sequential one is bound by latency: about 1 request per latency.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def _serve(latency_s: float, now_ms: int, listed_ms: int, q) -> None:
    from tests.binance_server import FakeBinance, PairSpec

    srv = FakeBinance([PairSpec("BTC", "USDT", listed_ms)], now_ms=now_ms,
                      latency_s=latency_s).start()
    q.put(srv.url)
    while True:
        time.sleep(3600)


class _Marks:
    """A progress 'bar' that records when each window finished."""

    def __init__(self, marks: list[float]) -> None:
        self.marks = marks

    def update(self, n: int = 1) -> None:
        self.marks.append(time.perf_counter())

    def close(self) -> None:
        pass


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--latency-ms", type=float, default=100.0)
    ap.add_argument("--days", type=float, default=20.0, help="minutes of history to fetch")
    ap.add_argument("--concurrency", default="1,4,16")
    ap.add_argument("--rate-limit-ms", type=float, default=50.0,
                    help="ccxt ms per cost unit (Binance's own: 50)")
    args = ap.parse_args()

    import logging

    logging.basicConfig(level=logging.WARNING)
    from data_pipeline.download import DownloadConfig, download
    from data_pipeline.exchange import ExchangeConfig
    from data_pipeline.store import CandleStore
    from tests.binance_server import ms

    listed = ms("2021-01-01")
    now = listed + int(args.days * 86_400_000) + 30_000
    q = mp.get_context("spawn").Queue()
    proc = mp.get_context("spawn").Process(target=_serve, daemon=True,
                                           args=(args.latency_ms / 1000, now, listed, q))
    proc.start()
    try:
        url = q.get(timeout=60)
        ex = ExchangeConfig(api_url=url, rate_limit_ms=args.rate_limit_ms)
        # klines cost 0.4 in ccxt's binance: the throttler allows one per 0.4 * rateLimit ms
        ceiling = 1000.0 / (0.4 * args.rate_limit_ms) if args.rate_limit_ms else float("inf")
        print(f"latency {args.latency_ms:.0f} ms/request, {args.days:g} days of 1m candles, "
              f"rate ceiling {ceiling:.0f} requests/s ({ceiling * 1000:,.0f} candles/s)")
        results = {}
        for c in [int(x) for x in args.concurrency.split(",")]:
            with tempfile.TemporaryDirectory() as d:
                store = CandleStore(d)
                cfg = DownloadConfig(pairs=("BTC/USDT",), since="2021-01-01", until="now",
                                     concurrency=c)
                marks: list[float] = []
                t0 = time.perf_counter()
                (rep,) = download(cfg, ex, store, progress=lambda *a, m=marks: _Marks(m))
                dt = time.perf_counter() - t0
                assert rep.status == "ok", rep.message
                # steady state: from the first to the last finished window (no start-up,
                # market loading or probe)
                steady = (len(marks) - 1) / (marks[-1] - marks[0])
                results[c] = steady * cfg.limit
                print(f"concurrency {c:3d}: {rep.rows_added:,} candles, {rep.requests} "
                      f"requests, {dt:6.2f} s wall ({rep.rows_added / dt:8,.0f} candles/s); "
                      f"steady {steady:5.1f} windows/s = {results[c]:8,.0f} candles/s")
        base = results.get(1)
        if base:
            for c, v in results.items():
                if c != 1:
                    print(f"steady-state speed-up, concurrency {c} vs sequential: "
                          f"{v / base:.1f}x ({v / (ceiling * 1000):.0%} of the rate ceiling)")
    finally:
        proc.terminate()


if __name__ == "__main__":
    main()
