"""Outages are facts from the exchange, never inferences: a hole in the store is recorded as
an outage only when the exchange answered a request covering it with no candle in it (and
the candle after it), never because of where a download's window began or ended.

Real ccxt, the real CLI (in-process), against the local Binance-speaking server.
"""

from __future__ import annotations

import pandas as pd

from data_pipeline.store import CandleStore
from tests.binance_server import FakeBinance, PairSpec, ms

# One pair listed long before the windows below, with one real outage of 90 minutes.
REAL_HOLE = (ms("2021-04-20 10:00"), ms("2021-04-20 11:30"))
NOW = ms("2021-06-01")


def server() -> FakeBinance:
    return FakeBinance([PairSpec("BTC", "USDT", ms("2021-01-01"), holes=[REAL_HOLE])],
                       now_ms=NOW)


def dl(cli, srv, store, since, until):
    return cli("data", "download", "--pairs", "BTC/USDT", "--since", since, "--until", until,
               "--store", store, "--api-url", srv.url, "--rate-limit-ms", "1",
               "--no-progress")


def test_three_downloads_one_after_another_lose_nothing(cli, tmp_path):
    """Issue 20's reproduction: 05-01..05-14, then 04-02..04-10, then 04-02..05-14. The
    third must fetch the range between the first two windows, not call it an outage."""
    store = tmp_path / "store"
    with server() as srv:
        for since, until in (("2021-05-01", "2021-05-14"), ("2021-04-02", "2021-04-10"),
                             ("2021-04-02", "2021-05-14")):
            r = dl(cli, srv, store, since, until)
            assert r.exit_code == 0, r.stdout + r.stderr
        candles = CandleStore(store)
        pd.testing.assert_frame_equal(candles.read("BTC/USDT", "1m"),
                                      srv.truth("BTC/USDT", "2021-04-02", "2021-05-14"))
        info = candles.series_info("BTC/USDT", "1m")
        # the only hole is the real outage, and it is recorded as one
        assert [(g[0], g[1]) for g in info.gaps] == [
            (pd.Timestamp(REAL_HOLE[0], unit="ms", tz="UTC"),
             pd.Timestamp(REAL_HOLE[1], unit="ms", tz="UTC"))]
        assert info.confirmed == (True,)
        assert candles.outages("BTC/USDT", "1m") == [(info.gaps[0][0], info.gaps[0][1])]
        shown = cli("data", "info", "--store", store)
        assert "2021-04-10 00:00 .. 2021-05-01" not in shown.stdout
