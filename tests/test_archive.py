"""`--source archive`: Binance bulk archive months (checksum-verified), then a ccxt top-up,
against the fake server's data.binance.vision layout."""

from __future__ import annotations

import hashlib
import io
import zipfile

import numpy as np
import pandas as pd
import pytest

from data_pipeline.archive import (
    ArchiveChecksumError,
    month_url,
    parse_kline_zip,
    verify_checksum,
)
from data_pipeline.download import DownloadConfig, download
from data_pipeline.exchange import ExchangeConfig
from data_pipeline.store import CandleStore
from tests.binance_server import MINUTE_MS, FakeBinance, PairSpec, ms

LISTED = ms("2024-12-30 12:00")
NOW = ms("2025-02-01 02:00") + 10_000  # January is published; February is not


@pytest.fixture
def server():
    with FakeBinance([PairSpec("BTC", "USDT", LISTED)], now_ms=NOW) as srv:
        yield srv


@pytest.fixture
def server5m():
    """5-minute bars: the same archive logic with a fifth of the rows (faster tests)."""
    with FakeBinance([PairSpec("BTC", "USDT", LISTED)], now_ms=NOW, interval="5m",
                     bar_ms=5 * MINUTE_MS) as srv:
        yield srv


def run(srv: FakeBinance, store: CandleStore, **kw):
    cfg = DownloadConfig(pairs=("BTC/USDT",), since=kw.pop("since", "2024-11-15"), until="now",
                         source="archive", archive_url=srv.url, backoff_base_s=0.01,
                         backoff_max_s=0.05, timeframe=srv.interval, **kw)
    (report,) = download(cfg, ExchangeConfig(api_url=srv.url, rate_limit_ms=1), store)
    return report


def archive_requests(srv: FakeBinance) -> list[str]:
    return [r["path"] for r in srv.requests if r["path"].startswith("/data/")]


@pytest.mark.slow
def test_archive_months_then_api_top_up_equals_truth(server, tmp_path):
    store = CandleStore(tmp_path)
    report = run(server, store)
    assert report.status == "ok", report.message
    truth = server.truth("BTC/USDT", "2024-11-15", "2030-01-01")
    pd.testing.assert_frame_equal(store.read("BTC/USDT", server.interval), truth)
    # December (ms timestamps) and January (microsecond timestamps) came from the archive,
    # the two hours of February from the API
    assert report.archive_rows == int((truth["timestamp"] < "2025-02-01").sum()) > 44_640
    assert report.rows_added == len(truth)
    klines = [r for r in server.kline_requests() if r["params"]["limit"] != "1"]
    assert klines and all(int(r["params"]["startTime"]) >= ms("2025-02-01") for r in klines)
    paths = archive_requests(server)
    assert any(p.endswith("BTCUSDT-1m-2025-01.zip.CHECKSUM") for p in paths)
    assert any(p.endswith("BTCUSDT-1m-2024-11.zip") for p in paths)  # 404: before listing


@pytest.mark.slow
def test_archive_resume_fetches_only_new_months(server5m, tmp_path):
    server = server5m
    store = CandleStore(tmp_path)
    run(server, store)
    n = len(server.requests)
    server.now_ms = ms("2025-03-01 00:30") + 5_000
    report = run(server, store)
    assert report.status == "ok"
    new = [r["path"] for r in server.requests[n:] if r["path"].startswith("/data/")]
    # February is re-read from the archive (it only had 2 API hours), nothing older
    assert new and all("2025-02" in p or "2025-03" in p for p in new)
    pd.testing.assert_frame_equal(store.read("BTC/USDT", server.interval),
                                  server.truth("BTC/USDT", "2024-11-15", "2030-01-01"))


@pytest.mark.slow
def test_a_month_missing_from_the_archive_comes_from_the_api(server5m, tmp_path):
    server = server5m
    server.missing_archives.add("BTCUSDT-5m-2025-01.zip")
    server.now_ms = ms("2025-03-01 01:00") + 5_000  # February is published: writing it
    store = CandleStore(tmp_path)                   # after a missing January = a hole
    report = run(server, store, archive_concurrency=3)
    assert report.status == "ok", report.message
    dec = server.truth("BTC/USDT", "2024-12-01", "2025-01-01")
    assert report.archive_rows == len(dec)
    pd.testing.assert_frame_equal(store.read("BTC/USDT", server.interval),
                                  server.truth("BTC/USDT", "2024-11-15", "2030-01-01"))
    windows = [r for r in server.kline_requests() if r["params"]["limit"] == "1000"]
    assert min(int(r["params"]["startTime"]) for r in windows) == ms("2025-01-01")


@pytest.mark.slow
def test_checksum_mismatch_is_rejected_and_nothing_stored(server, tmp_path, cli):
    server.corrupt_checksums.add("BTCUSDT-1m-2024-12.zip")
    store = CandleStore(tmp_path / "s")
    report = run(server, store)
    assert report.status == "failed"
    assert "BTCUSDT-1m-2024-12.zip" in report.message and "SHA-256" in report.message
    assert store.pairs() == []
    assert server.kline_requests() == [], "no API top-up past an unverified month"
    res = cli("data", "download", "--pairs", "BTC/USDT", "--since", "2024-12-01",
              "--until", "now", "--source", "archive", "--set",
              f"download.archive_url={server.url}", "--set", f"exchange.api_url={server.url}",
              "--set", "exchange.rate_limit_ms=1", "--store", tmp_path / "s",
              "--no-progress")
    assert res.exit_code == 1
    assert "checksum" in " ".join(res.stdout.split()).lower()
    assert CandleStore(tmp_path / "s").pairs() == []


@pytest.mark.slow
def test_mismatch_in_a_later_month_keeps_the_verified_prefix(server5m, tmp_path):
    server = server5m
    server.corrupt_checksums.add("BTCUSDT-5m-2025-01.zip")
    store = CandleStore(tmp_path)
    report = run(server, store, archive_concurrency=3)
    assert report.status == "failed"
    pd.testing.assert_frame_equal(store.read("BTC/USDT", server.interval),
                                  server.truth("BTC/USDT", "2024-12-01", "2025-01-01"))
    server.corrupt_checksums.clear()
    again = run(server, store)
    assert again.status == "ok"
    pd.testing.assert_frame_equal(store.read("BTC/USDT", server.interval),
                                  server.truth("BTC/USDT", "2024-11-15", "2030-01-01"))


def _zip(name: str, text: str) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr(name, text)
    return buf.getvalue()


def test_parse_kline_zip_header_and_microseconds():
    t_ms = ms("2025-01-01")
    rows = [f"{(t_ms + i * MINUTE_MS) * 1000},1.0,2.0,0.5,1.5,10,0,0,1,0,0,0" for i in range(3)]
    header = "open_time,open,high,low,close,volume,close_time,quote_volume,count," \
             "taker_buy_volume,taker_buy_quote_volume,ignore"
    for text in ("\n".join(rows), header + "\n" + "\n".join(rows)):
        got = parse_kline_zip(_zip("X-1m-2025-01.csv", text + "\n"), "X-1m-2025-01.zip")
        np.testing.assert_array_equal(got[:, 0], t_ms + np.arange(3) * MINUTE_MS)
        np.testing.assert_array_equal(got[0, 1:], [1.0, 2.0, 0.5, 1.5, 10.0])


def test_verify_checksum():
    blob = b"some zip bytes"
    good = f"{hashlib.sha256(blob).hexdigest()}  A-1m-2021-01.zip\n"
    verify_checksum(blob, good, "A-1m-2021-01.zip")
    with pytest.raises(ArchiveChecksumError, match="does not match"):
        verify_checksum(blob + b"!", good, "A-1m-2021-01.zip")
    with pytest.raises(ArchiveChecksumError, match="another file"):
        verify_checksum(blob, good, "B-1m-2021-01.zip")
    with pytest.raises(ArchiveChecksumError, match="CHECKSUM is not"):
        verify_checksum(blob, "<html>", "A-1m-2021-01.zip")


def test_month_url_layout():
    assert month_url("https://data.binance.vision/", "BTC/USDT", "1m", 2021, 3) == (
        "https://data.binance.vision/data/spot/monthly/klines/BTCUSDT/1m/"
        "BTCUSDT-1m-2021-03.zip")
