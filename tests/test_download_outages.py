"""Outages are facts from the exchange, never inferences: a hole in the store is recorded as
an outage only when the exchange answered a request covering it with no candle in it (and
the candle after it), never because of where a download's window began or ended.

Real ccxt, the real CLI (in-process), against the local Binance-speaking server.
"""

from __future__ import annotations

import json

import pandas as pd
import pytest

import data_pipeline.store as store_mod
from data_pipeline.download import download
from data_pipeline.holes import ROUNDS
from data_pipeline.store import CandleStore
from tests.binance_server import FakeBinance, Fault, PairSpec, ms
from tests.test_download import (
    HOLE,
    SINCE,
    assert_store_equals_truth,
    fast_download,
    fast_exchange,
    make_server,
)

# One pair listed long before the windows below, with one real outage of 90 minutes.
REAL_HOLE = (ms("2021-04-20 10:00"), ms("2021-04-20 11:30"))
NOW = ms("2021-06-01")


def server() -> FakeBinance:
    return FakeBinance([PairSpec("BTC", "USDT", ms("2021-01-01"), holes=[REAL_HOLE])],
                       now_ms=NOW)


def dl(cli, srv, store, since, until):
    return cli("data", "download", "--pairs", "BTC/USDT", "--since", since, "--until", until,
               "--store", store, "--set", f"exchange.api_url={srv.url}", "--set",
               "exchange.rate_limit_ms=1", "--no-progress")


@pytest.mark.slow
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


# ---------------------------------------------------------------- old records, empty pages
LOST = (pd.Timestamp("2021-01-02 06:00", tz="UTC"), pd.Timestamp("2021-01-02 22:40", tz="UTC"))


def old_store_with_a_false_outage(tmp_path, srv) -> CandleStore:
    """A store as tradelab 0.2 left it: 1,000 candles missing inside the stored range and
    an outage record (no version, no evidence) that claims them as an outage, next to the
    real outage."""
    store = CandleStore(tmp_path)
    download(fast_download(pairs=("BTC/USDT",), limit=200), fast_exchange(srv), store)
    folder = store.series_dir("BTC/USDT", "1m")
    df = store.read("BTC/USDT", "1m")
    lost = (df["timestamp"] >= LOST[0]) & (df["timestamp"] < LOST[1])
    assert lost.sum() == 1000
    store_mod._atomic_write_parquet(df.loc[~lost].reset_index(drop=True),
                                    folder / "2021-01.parquet")
    (folder / "_outages.json").unlink()
    iso = "%Y-%m-%dT%H:%M:%SZ"
    (folder / "outages.json").write_text(json.dumps({"outages": [
        {"start": pd.Timestamp(HOLE[0], unit="ms", tz="UTC").strftime(iso),
         "end": pd.Timestamp(HOLE[1], unit="ms", tz="UTC").strftime(iso), "bars": 150,
         "source": "binance"},
        {"start": LOST[0].strftime(iso), "end": LOST[1].strftime(iso), "bars": 1000,
         "source": "binance"}]}))
    return store


def assert_repaired(store: CandleStore, srv) -> None:
    pd.testing.assert_frame_equal(store.read("BTC/USDT", "1m"),
                                  srv.truth("BTC/USDT", SINCE, "2030-01-01"))
    doc = json.loads((store.series_dir("BTC/USDT", "1m") / "_outages.json").read_text())
    assert doc["version"] == 2
    (only,) = doc["outages"]  # the real outage, now with the answer that proves it
    assert (only["start"], only["end"]) == ("2021-01-02T03:00:00Z", "2021-01-02T05:30:00Z")
    assert only["evidence"] == {"since": only["start"], "until": "2021-01-02T05:30:00Z",
                                "first": only["end"]}
    assert all(store.series_info("BTC/USDT", "1m").confirmed)


@pytest.mark.slow
def test_data_repair_rechecks_every_old_record(cli, tmp_path):
    with make_server() as srv:
        store = old_store_with_a_false_outage(tmp_path, srv)
        shown = " ".join(cli("data", "info", "--store", tmp_path, "--gaps", "5").stdout.split())
        assert "2021-01-02 06:00 .. 2021-01-02 22:40 (1,000 bars, unverified outage " \
            "record)" in shown
        assert "2021-01-02 03:00 .. 2021-01-02 05:30 (150 bars, unverified outage " \
            "record)" in shown
        r = cli("data", "repair", "--store", tmp_path, "--set", f"exchange.api_url={srv.url}",
                "--set", "exchange.rate_limit_ms=1")
        assert r.exit_code == 0, r.stdout + r.stderr
        assert r.stdout.strip() == (
            "repair: asked binance about 2 hole(s) in 1 series: 1 outage(s) confirmed, "
            "1,000 candles stored in 1 series that had them missing, 0 unanswered")
        assert_repaired(store, srv)
        shown = " ".join(cli("data", "info", "--store", tmp_path, "--gaps", "5").stdout.split())
        assert "(150 bars, outage)" in shown and "unverified" not in shown
        # a second repair asks again (one request per hole) and changes nothing
        n = len(srv.kline_requests())
        r = cli("data", "repair", "--store", tmp_path, "--set", f"exchange.api_url={srv.url}",
                "--set", "exchange.rate_limit_ms=1")
        assert r.exit_code == 0 and "1 outage(s) confirmed, 0 candles stored" in r.stdout
        assert len(srv.kline_requests()) == n + 1
        assert_repaired(store, srv)


def test_the_next_download_rechecks_old_records_outside_its_window(tmp_path):
    with make_server() as srv:
        store = old_store_with_a_false_outage(tmp_path, srv)
        # a window far from both holes: the old records are asked about all the same
        (rep,) = download(fast_download(pairs=("BTC/USDT",), since="2021-01-03 10:00"),
                          fast_exchange(srv), store)
        assert rep.status == "ok", rep.message
        assert rep.holes_checked == 2 and rep.holes_filled == 1000 and rep.outages_found == 1
        assert_repaired(store, srv)


def test_an_empty_page_is_no_outage(tmp_path):
    """The answer about a hole comes back empty (a fault: the candle after the hole
    exists): nothing is recorded; asked again in each of the ROUNDS rounds and empty every
    time, the hole stays unchecked, and the next download asks."""
    with make_server() as srv:
        store = CandleStore(tmp_path)
        srv.add_fault(Fault("/api/v3/klines", "empty", times=ROUNDS,
                            match={"startTime": str(HOLE[0]), "limit": "1"}))
        (rep,) = download(fast_download(pairs=("BTC/USDT",)), fast_exchange(srv), store)
        assert rep.status == "ok" and rep.holes_checked == 1 and rep.holes_unanswered == 1
        info = store.series_info("BTC/USDT", "1m")
        assert info.confirmed == (False,) and store.outages("BTC/USDT", "1m") == []
        (rep,) = download(fast_download(pairs=("BTC/USDT",)), fast_exchange(srv), store)
        assert rep.holes_checked == 1 and rep.outages_found == 1 and rep.holes_unanswered == 0
        assert store.series_info("BTC/USDT", "1m").confirmed == (True,)
        assert_store_equals_truth(store, srv, "BTC/USDT")


def test_an_empty_page_inside_the_history_is_fetched_again(tmp_path):
    """A window answered with an empty page leaves a hole of 200 candles the exchange has:
    the hole check asks about it and stores them; no outage is recorded for it."""
    with make_server() as srv:
        store = CandleStore(tmp_path)
        start = ms("2021-01-02 13:20")  # a window of the grid 00:00 + k * 200 minutes
        srv.add_fault(Fault("/api/v3/klines", "empty", times=1,
                            match={"startTime": str(start), "limit": "200"}))
        (rep,) = download(fast_download(pairs=("BTC/USDT",), since="2021-01-02",
                                        limit=200), fast_exchange(srv), store)
        assert srv.faults[0].hits == 1
        assert rep.status == "ok" and rep.holes_filled == 200
        assert_store_equals_truth(store, srv, "BTC/USDT", "2021-01-02")
        assert store.series_info("BTC/USDT", "1m").confirmed == (True,)  # the real one


def test_data_repair_refuses_a_pair_the_store_does_not_hold(cli, tmp_path):
    with make_server() as srv:
        download(fast_download(pairs=("ETH/USDT",)), fast_exchange(srv), CandleStore(tmp_path))
        n = len(srv.requests)
        r = cli("data", "repair", "--store", tmp_path, "--pairs", "BTC/USDT", "--set",
                f"exchange.api_url={srv.url}")
        assert r.exit_code == 2 and len(srv.requests) == n
        assert "--pairs BTC/USDT: not in the store at" in " ".join(r.stderr.split())
        assert "(it has: ETH/USDT); nothing was asked" in " ".join(r.stderr.split())
