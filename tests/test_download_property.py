"""Model-based property test of `tradelab data download`: whatever happens to the downloads
before, one final full download leaves the store equal to the exchange, candle for candle,
with every real outage recorded and not one false one.

Each sequence, from its own seed: the exchange (tests/binance_server.py, real ccxt against
it) lists one pair of a few thousand 1m candles with 0-3 real outages at random places;
then 1-3 steps run, each one download or a set of 2-4 concurrent downloads (real
processes) with random overlapping windows, request sizes, write sizes and retry budgets,
while the server injects random faults (429 with Retry-After, 5xx, truncated JSON, dropped
connections, empty pages, short pages, slow answers) and a random part of the processes is
killed with SIGKILL at a random moment. Then the faults stop and one download of the whole
history runs. The model is the server's own source: its candles and its holes.

A failure prints the sequence's seed; ``TRADELAB_PROPERTY_SEED=<seed>`` reruns that one
(the kill moments and the order the requests arrive in follow the clock, so a rerun
replays the same schedule, not always the same interleaving).
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import random
import signal
import time
from dataclasses import dataclass
from pathlib import Path

import pandas as pd
import pytest

from data_pipeline.download import DownloadConfig, download
from data_pipeline.exchange import ExchangeConfig
from data_pipeline.outages import read_outages
from data_pipeline.store import CandleStore
from tests._download_worker import EXIT_BASE, download_once, no_linger_on_close
from tests.binance_server import Chaos, FakeBinance, PairSpec, ms

PAIR = "BTC/USDT"
LISTED = ms("2021-03-01")
BARS = 2_000  # candles in the source (minus its outages)
NOW = LISTED + BARS * 60_000 + 20_000  # the last candle is still open
SINCE = pd.Timestamp(LISTED - 120 * 60_000, unit="ms", tz="UTC")  # before the listing


@pytest.fixture(scope="module")
def server():
    with FakeBinance([PairSpec("BTC", "USDT", LISTED)], now_ms=NOW) as srv:
        yield srv


@pytest.fixture(scope="module")
def forks():
    """Children forked from a server process that imported ccxt and the downloader once
    (a fresh interpreter per download would cost a second or more of imports)."""
    ctx = mp.get_context("forkserver")
    # pytest too: a child started under the `pytest` script re-runs that script first
    ctx.set_forkserver_preload(["pytest", "tests._download_worker"])
    return ctx


@dataclass
class Run:
    since: str
    until: str
    limit: int
    concurrency: int
    write_every_rows: int
    max_retries: int
    kill_after_s: float | None


def _minute(i: int) -> str:
    return pd.Timestamp(LISTED + i * 60_000, unit="ms", tz="UTC").strftime("%Y-%m-%dT%H:%M")


def random_run(rng: random.Random) -> Run:
    a = rng.randint(-150, BARS)
    b = rng.randint(a + 1, BARS + 150)
    return Run(_minute(a), "now" if b > BARS + 100 else _minute(b),
               rng.choice([60, 150, 400, 1000]), rng.choice([1, 2, 4]),
               rng.choice([50, 300, 5_000]), rng.choice([0, 1, 3, 6]),
               rng.uniform(0.0, 0.5) if rng.random() < 0.35 else None)


def random_holes(rng: random.Random) -> list[tuple[int, int]]:
    holes: list[tuple[int, int]] = []
    for _ in range(rng.randint(0, 3)):
        a = rng.randint(5, BARS - 250)
        b = a + rng.choice([1, 2, rng.randint(3, 240)])
        if all(b + 1 < x or y + 1 < a for x, y in holes):  # apart: one hole each
            holes.append((a, b))
    return sorted((LISTED + a * 60_000, LISTED + b * 60_000) for a, b in holes)


def run_step(ctx, runs: list[Run], store: Path, url: str) -> None:
    """Run the downloads of one step at once: each in its own process (a single one that
    is not to be killed runs in this process: same code, no fork)."""
    if len(runs) == 1 and runs[0].kill_after_s is None:
        r = runs[0]
        try:
            download_once(str(store), url, PAIR, r.since, r.until, r.limit, r.concurrency,
                          r.write_every_rows, r.max_retries)
        except SystemExit as exc:
            assert exc.code in (EXIT_BASE, EXIT_BASE + 1), exc.code
        finally:
            logging.disable(logging.NOTSET)
        return
    procs = [ctx.Process(target=download_once,
                         args=(str(store), url, PAIR, r.since, r.until, r.limit,
                               r.concurrency, r.write_every_rows, r.max_retries))
             for r in runs]
    t0 = time.monotonic()
    for p in procs:
        p.start()
    pending = {i for i, r in enumerate(runs) if r.kill_after_s is not None}
    while any(p.is_alive() for p in procs):
        for i in sorted(pending):
            if time.monotonic() - t0 >= runs[i].kill_after_s:
                if procs[i].is_alive():
                    try:
                        os.kill(procs[i].pid, signal.SIGKILL)
                    except ProcessLookupError:  # it ended between the check and the kill
                        pass
                pending.discard(i)
        if time.monotonic() - t0 > 60:
            for p in procs:
                p.kill()
            raise AssertionError("a download ran for more than 60 s")
        time.sleep(0.005)
    for p in procs:
        p.join()
        # complete, gave up after its retries (partial data kept), or killed
        assert p.exitcode in (EXIT_BASE, EXIT_BASE + 1, -signal.SIGKILL), p.exitcode


def check_sequence(seed: int, server: FakeBinance, ctx, root: Path) -> None:
    rng = random.Random(seed)
    holes = random_holes(rng)
    server.pairs["BTCUSDT"].holes = holes
    store = root / f"seq-{seed}"
    steps = []
    for _ in range(rng.randint(1, 3)):
        n = 1 if rng.random() < 0.6 else rng.randint(2, 4)
        steps.append([random_run(rng) for _ in range(n)])
    rate = rng.choice([0.0, 0.05, 0.15, 0.3])
    no_linger_on_close()
    try:
        for i, step in enumerate(steps):
            server.chaos = Chaos(rate, seed * 100 + i) if rate else None
            run_step(ctx, step, store, server.url)
    finally:
        server.chaos = None
    # The final full download: the faults are over.
    (rep,) = download(DownloadConfig(pairs=(PAIR,), since=str(SINCE), until="now",
                                     backoff_base_s=0.01, backoff_max_s=0.05),
                      ExchangeConfig(api_url=server.url, rate_limit_ms=1, timeout_ms=3000),
                      CandleStore(store))
    assert rep.status in ("ok", "up-to-date"), rep.message
    candles = CandleStore(store)
    want = server.truth(PAIR, int(SINCE.value // 1_000_000), NOW)
    got = candles.read(PAIR, "1m")
    lost = len(set(want["timestamp"]) - set(got["timestamp"]))
    assert lost == 0, f"{lost} candles lost"
    pd.testing.assert_frame_equal(got, want)
    info = candles.series_info(PAIR, "1m")
    real = [(pd.Timestamp(a, unit="ms", tz="UTC"), pd.Timestamp(b, unit="ms", tz="UTC"))
            for a, b in holes]
    assert [(a, b) for a, b, _ in info.gaps] == real
    assert all(info.confirmed), f"unverified holes: {info.unchecked}"
    assert candles.outages(PAIR, "1m") == real
    entries = read_outages(candles.series_dir(PAIR, "1m"))
    recorded = [(pd.Timestamp(e["start"]), pd.Timestamp(e["end"])) for e in entries]
    false = [r for r in recorded if r not in real]
    assert not false, f"{len(false)} false outage(s): {false}"


def run_sequences(n: int, first_seed: int, server, forks, tmp_path) -> None:
    one = os.environ.get("TRADELAB_PROPERTY_SEED")
    seeds = [int(one)] if one else range(first_seed, first_seed + n)
    for seed in seeds:
        try:
            check_sequence(seed, server, forks, tmp_path)
        except BaseException as exc:
            raise AssertionError(f"sequence seed {seed} failed (rerun it with "
                                 f"TRADELAB_PROPERTY_SEED={seed}): {exc}") from exc


@pytest.mark.slow
def test_downloads_with_faults_and_kills_end_equal_to_the_exchange(server, forks, tmp_path):
    run_sequences(10, 1, server, forks, tmp_path)


@pytest.mark.slow
@pytest.mark.parametrize("block", range(4))
def test_200_sequences_end_equal_to_the_exchange(server, forks, tmp_path, block):
    """200 sequences in 4 blocks of 50 (seeds 1000-1199), each block a test of its own."""
    run_sequences(50, 1_000 + 50 * block, server, forks, tmp_path)
