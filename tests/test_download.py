"""`tradelab data download` with real ccxt against the fake Binance in tests/binance_server.py.

ccxt is pointed at the server through ExchangeConfig.api_url / --api-url, the switch users
use for mirrors; nothing in the download code knows it is being tested.
"""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

from data_pipeline.download import DownloadConfig, download, download_async
from data_pipeline.exchange import ExchangeConfig, make_exchange
from data_pipeline.store import CandleStore
from tests.binance_server import MINUTE_MS, FakeBinance, Fault, PairSpec, ms
from tradelab.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]
SINCE = "2020-12-30"
# BTC: listed 2021-01-01 with a 150-minute outage; ETH listed later, at 12:00 on Jan 1.
HOLE = (ms("2021-01-02 03:00"), ms("2021-01-02 05:30"))
NOW = ms("2021-01-03 12:00") + 30_500  # the 12:00 candle is still open


def make_server(**kw) -> FakeBinance:
    pairs = [PairSpec("BTC", "USDT", ms("2021-01-01"), holes=[HOLE]),
             PairSpec("ETH", "USDT", ms("2021-01-01 12:00")),
             PairSpec("XRP", "USDT", ms("2021-01-01"))]
    return FakeBinance(pairs, now_ms=kw.pop("now_ms", NOW), **kw)


@pytest.fixture
def server():
    with make_server() as srv:
        yield srv


def fast_exchange(srv: FakeBinance, **kw) -> ExchangeConfig:
    return ExchangeConfig(api_url=srv.url, rate_limit_ms=kw.pop("rate_limit_ms", 1),
                          timeout_ms=kw.pop("timeout_ms", 2000), **kw)


def fast_download(**kw) -> DownloadConfig:
    base = dict(pairs=("BTC/USDT", "ETH/USDT"), since=SINCE, until="now",
                backoff_base_s=0.01, backoff_max_s=0.05, max_retries=8)
    base.update(kw)
    return DownloadConfig(**base)


def assert_store_equals_truth(store: CandleStore, srv: FakeBinance, pair: str,
                              start: str = SINCE, end: str = "2030-01-01") -> None:
    got = store.read(pair, "1m")
    want = srv.truth(pair, start, end)
    assert len(want) > 0
    pd.testing.assert_frame_equal(got, want)


@pytest.mark.slow
def test_stored_data_equals_server_truth_after_faults(server, tmp_path):
    for fault in (
        Fault("/api/v3/klines", "status", status=429, times=2, headers={"Retry-After": "0.1"},
              body='{"code":-1003,"msg":"Too many requests"}'),
        Fault("/api/v3/klines", "status", status=503, times=2, body="<html>busy</html>"),
        Fault("/api/v3/klines", "status", status=500, times=1),
        Fault("/api/v3/klines", "truncate", times=2),
        Fault("/api/v3/klines", "slow", delay_s=2.0, times=1),
        Fault("/api/v3/klines", "drop", times=1),
    ):
        server.add_fault(fault)
    store = CandleStore(tmp_path)
    reports = download(fast_download(limit=500), fast_exchange(server, timeout_ms=800), store)
    assert all(f.hits == f.times for f in server.faults), "every fault was exercised"
    by_pair = {r.pair: r for r in reports}
    for pair in ("BTC/USDT", "ETH/USDT"):
        assert by_pair[pair].status == "ok", by_pair[pair].message
        assert_store_equals_truth(store, server, pair)
    assert sum(r.retries for r in reports) >= 8
    btc = by_pair["BTC/USDT"]
    assert btc.gaps == 1 and btc.missing_bars == 150
    assert btc.gap_list[0][0] == pd.Timestamp(HOLE[0], unit="ms", tz="UTC")
    assert by_pair["ETH/USDT"].gaps == 0
    # late listing: ETH starts at its listing, found by one probe, not by empty windows
    assert store.read("ETH/USDT", "1m")["timestamp"].iloc[0] == pd.Timestamp("2021-01-01 12:00",
                                                                              tz="UTC")
    eth_windows = [r for r in server.kline_requests() if r["params"]["symbol"] == "ETHUSDT"
                   and r["params"]["limit"] == "500"]
    assert all(int(r["params"]["startTime"]) >= ms("2021-01-01 12:00") for r in eth_windows)


def test_exchange_that_returns_fewer_candles_than_asked(tmp_path):
    with make_server(max_rows=350) as srv:
        store = CandleStore(tmp_path)
        (rep,) = download(fast_download(pairs=("BTC/USDT",)), fast_exchange(srv), store)
        assert rep.status == "ok" and rep.gaps == 1 and rep.missing_bars == 150
        assert_store_equals_truth(store, srv, "BTC/USDT")


@pytest.mark.slow
def test_retry_after_pauses_all_requests(tmp_path):
    with make_server(latency_s=0.05) as srv:  # answers take 50 ms; the 429 comes at once
        fault = srv.add_fault(Fault("/api/v3/klines", "status", status=429, times=1,
                                    headers={"Retry-After": "0.5"}, match={"limit": "200"}))
        store = CandleStore(tmp_path)
        download(fast_download(pairs=("XRP/USDT",), limit=200, concurrency=6),
                 fast_exchange(srv), store)
        (sent,) = fault.sent_at
        reqs = srv.kline_requests()
        # Each other worker may have one request already on its way (sent before the 429
        # was read); nothing else is sent until Retry-After has passed. Without the pause,
        # 6 workers would send about 17 requests in that time.
        during = [r for r in reqs if sent < r["t"] < sent + 0.45]
        assert len(during) <= 5
        assert len([r for r in reqs if r["t"] >= sent + 0.45]) >= 10
        assert_store_equals_truth(store, srv, "XRP/USDT")


def test_open_candle_never_stored(server, tmp_path):
    store = CandleStore(tmp_path)
    download(fast_download(pairs=("BTC/USDT",)), fast_exchange(server), store)
    last = store.last_timestamp("BTC/USDT", "1m")
    # 12:00 opened at NOW - 30.5 s and is still open; 11:59 is the newest closed candle
    assert last == pd.Timestamp("2021-01-03 11:59", tz="UTC")
    served = [r for r in server.kline_requests()]
    assert served, "the server was asked"
    assert_store_equals_truth(store, server, "BTC/USDT")


@pytest.mark.slow
def test_incremental_second_call_fetches_only_new_candles(server, tmp_path):
    store = CandleStore(tmp_path)
    cfg, ex = fast_download(), fast_exchange(server)
    first = {r.pair: r for r in download(cfg, ex, store)}
    n_first = len(server.kline_requests())
    last_before = store.last_timestamp("BTC/USDT", "1m")
    server.now_ms += 90 * MINUTE_MS
    second = {r.pair: r for r in download(cfg, ex, store)}
    new_reqs = server.kline_requests()[n_first:]
    assert first["BTC/USDT"].rows_added > 3000
    assert second["BTC/USDT"].rows_added == 90 and second["ETH/USDT"].rows_added == 90
    # per pair: one 1-candle probe at `since` (is there anything older than the stored
    # history? no: the answer is the first stored candle), one probe and one window after
    # what was stored
    backfill_probes = [r for r in new_reqs if r["params"]["startTime"] == str(ms(SINCE))]
    assert len(backfill_probes) == 2 and all(r["params"]["limit"] == "1"
                                              for r in backfill_probes)
    forward = [r for r in new_reqs if r not in backfill_probes]
    assert len(forward) == 4
    start_after = int(last_before.value // 1_000_000) + MINUTE_MS
    assert all(int(r["params"]["startTime"]) >= start_after for r in forward)
    for pair in ("BTC/USDT", "ETH/USDT"):
        assert_store_equals_truth(store, server, pair)
    n_second = len(server.kline_requests())
    third = download(cfg, ex, store)  # nothing new: only the two 1-candle probes
    assert [r.status for r in third] == ["up-to-date", "up-to-date"]
    assert [r["params"]["limit"] for r in server.kline_requests()[n_second:]] == ["1", "1"]


def test_a_window_that_keeps_failing_leaves_a_gap_free_prefix(server, tmp_path):
    """Later windows complete while an earlier one fails: none of them may be written,
    or the resume (which starts after the newest stored candle) would skip the hole."""
    store = CandleStore(tmp_path)
    start = ms("2021-01-01")
    bad_start = start + 3 * 200 * MINUTE_MS
    server.add_fault(Fault("/api/v3/klines", "status", status=503, times=10**6,
                           match={"startTime": str(bad_start), "symbol": "XRPUSDT"}))
    cfg = fast_download(pairs=("XRP/USDT",), limit=200, concurrency=6, max_retries=2,
                        write_every_rows=200)
    (report,) = download(cfg, fast_exchange(server), store)
    assert report.status == "failed" and "rerun to resume" in report.message
    got = store.read("XRP/USDT", "1m")
    assert len(got) == 600  # exactly the three windows before the failing one
    pd.testing.assert_frame_equal(got, server.truth("XRP/USDT", SINCE, bad_start))
    later = [r for r in server.kline_requests() if int(r["params"]["startTime"]) > bad_start]
    assert later, "later windows were fetched concurrently (and not stored)"
    server.faults.clear()
    (again,) = download(cfg, fast_exchange(server), store)
    assert again.status == "ok"
    assert_store_equals_truth(store, server, "XRP/USDT")


def test_errors_retrying_cannot_fix_fail_the_pair_at_once(server, tmp_path):
    server.add_fault(Fault("/api/v3/klines", "status", status=400, times=10**6,
                           body='{"code":-1121,"msg":"Invalid symbol."}',
                           match={"symbol": "ETHUSDT", "limit": "1000"}))
    store = CandleStore(tmp_path)
    reports = {r.pair: r for r in download(fast_download(), fast_exchange(server), store)}
    eth = reports["ETH/USDT"]
    assert eth.status == "failed" and eth.retries == 0 and "Invalid symbol" in eth.message
    assert reports["BTC/USDT"].status == "ok"
    assert_store_equals_truth(store, server, "BTC/USDT")
    assert store.pairs() == ["BTC/USDT"]


@pytest.mark.slow
def test_earlier_since_backfills_and_stays_gap_free_when_cut_off(server, tmp_path):
    store = CandleStore(tmp_path)
    ex = fast_exchange(server)
    download(fast_download(pairs=("BTC/USDT",), since="2021-01-02 06:00"), ex, store)
    n = len(server.kline_requests())
    # the oldest backfill window keeps failing: the newer ones are stored, adjacent to the
    # stored history (no hole), and the failure is reported
    listed = ms("2021-01-01")
    server.add_fault(Fault("/api/v3/klines", "status", status=503, times=10**6,
                           match={"startTime": str(listed), "limit": "300"}))
    cfg = fast_download(pairs=("BTC/USDT",), limit=300, concurrency=3, max_retries=1,
                        write_every_rows=300)
    (rep,) = download(cfg, ex, store)
    assert rep.status == "failed"
    pd.testing.assert_frame_equal(store.read("BTC/USDT", "1m"),
                                  server.truth("BTC/USDT", listed + 300 * MINUTE_MS, "2030"))
    backfill = [r for r in server.kline_requests()[n:] if r["params"]["limit"] == "300"]
    assert backfill and all(int(r["params"]["endTime"]) < ms("2021-01-02 06:00")
                            for r in backfill)
    server.faults.clear()
    (rep,) = download(cfg, ex, store)
    assert rep.status == "ok" and rep.rows_added == 300
    assert_store_equals_truth(store, server, "BTC/USDT")
    # the 150-minute outage was found by the backfill
    (rep2,) = download(fast_download(pairs=("BTC/USDT",)), ex, CandleStore(tmp_path / "b"))
    assert rep2.gaps == 1 and rep2.missing_bars == 150


@pytest.mark.slow
def test_in_process_cancellation_then_resume_equals_uninterrupted(tmp_path):
    with make_server(latency_s=0.01) as srv:
        cfg = fast_download(pairs=("XRP/USDT",), limit=100, concurrency=3,
                            write_every_rows=100)
        store = CandleStore(tmp_path / "a")

        async def run_and_cancel():
            task = asyncio.create_task(download_async(cfg, fast_exchange(srv), store))
            while len(srv.kline_requests()) < 12:
                await asyncio.sleep(0.005)
            task.cancel()
            with pytest.raises(asyncio.CancelledError):
                await task

        asyncio.run(run_and_cancel())
        partial = store.read("XRP/USDT", "1m")
        full_truth = srv.truth("XRP/USDT", SINCE, "2030-01-01")
        assert 0 < len(partial) < len(full_truth)
        pd.testing.assert_frame_equal(partial, full_truth.iloc[: len(partial)])
        download(cfg, fast_exchange(srv), store)
        clean = CandleStore(tmp_path / "b")
        download(cfg, fast_exchange(srv), clean)
        pd.testing.assert_frame_equal(store.read("XRP/USDT", "1m"), clean.read("XRP/USDT", "1m"))
        assert_store_equals_truth(store, srv, "XRP/USDT")


def _write_config(path: Path, srv: FakeBinance, **download) -> Path:
    lines = ["[exchange]", f'api_url = "{srv.url}"', "rate_limit_ms = 1", "timeout_ms = 2000",
             "", "[download]", "backoff_base_s = 0.01", "backoff_max_s = 0.05"]
    lines += [f"{k} = {v!r}" if not isinstance(v, str) else f'{k} = "{v}"'
              for k, v in download.items()]
    path.write_text("\n".join(lines) + "\n")
    return path


def _start_and_interrupt(cmd, srv: FakeBinance, after_requests: int, sig: int):
    n0 = len(srv.kline_requests())
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    deadline = time.time() + 30
    while time.time() < deadline and proc.poll() is None and \
            len(srv.kline_requests()) < n0 + after_requests:
        time.sleep(0.01)
    assert proc.poll() is None, f"finished before the signal: {proc.stderr.read()!r}"
    os.kill(proc.pid, sig)
    _, err = proc.communicate(timeout=20)
    return proc.returncode, err


@pytest.mark.slow
def test_kill9_and_ctrl_c_midway_then_rerun_equals_uninterrupted(tmp_path, cli):
    with make_server(latency_s=0.02) as srv:
        cfg = _write_config(tmp_path / "tradelab.toml", srv, limit=100, concurrency=2,
                            write_every_rows=100)
        killed = tmp_path / "killed"
        cmd = [sys.executable, "-m", "tradelab.cli", "data", "download", "--pairs",
               "XRP/USDT,BTC/USDT", "--since", SINCE, "--until", "now", "--store", str(killed),
               "--config", str(cfg), "--no-progress"]
        store = CandleStore(killed)
        truth = srv.truth("XRP/USDT", SINCE, "2030-01-01")
        code, _ = _start_and_interrupt(cmd, srv, 20, signal.SIGKILL)
        assert code == -signal.SIGKILL
        partial = store.read("XRP/USDT", "1m")  # the store is valid (reads validate)
        assert 0 < len(partial) < len(truth)
        pd.testing.assert_frame_equal(partial, truth.iloc[: len(partial)])
        assert store.pairs() == ["XRP/USDT"]  # BTC not started yet
        # second interruption, Ctrl-C this time: a clean message and exit code 130
        code, err = _start_and_interrupt(cmd, srv, 10, signal.SIGINT)
        assert code == 130 and "interrupted" in err, err
        more = store.read("XRP/USDT", "1m")
        assert len(partial) < len(more) <= len(truth)
        pd.testing.assert_frame_equal(more, truth.iloc[: len(more)])
        # the same command again (in-process, to save a start-up) finishes the job
        srv.latency_s = 0.0
        res = cli(*cmd[3:])
        assert res.exit_code == 0, res.stderr
        clean = CandleStore(tmp_path / "clean")
        download(DownloadConfig(pairs=("XRP/USDT", "BTC/USDT"), since=SINCE, until="now"),
                 fast_exchange(srv), clean)
        for pair in ("XRP/USDT", "BTC/USDT"):
            pd.testing.assert_frame_equal(store.read(pair, "1m"), clean.read(pair, "1m"))
            assert_store_equals_truth(store, srv, pair)


def test_cli_unknown_pair_is_skipped_and_others_go_on(server, tmp_path, cli):
    cfg = _write_config(tmp_path / "c.toml", server)
    res = cli("data", "download", "--pairs", "BTC/USDT,DOGE/USDT", "--since", SINCE,
              "--until", "2021-01-03", "--store", tmp_path / "s", "--config", cfg,
              "--no-progress")
    assert res.exit_code == 0, res.stderr
    out = " ".join((res.stdout + res.stderr).split())
    assert "DOGE/USDT is not listed on binance" in out and "skipped" in out
    assert "BTC/USDT" in res.stdout and "ok" in res.stdout
    assert "largest gap 2021-01-02 03:00 .. 2021-01-02 05:30 (150 bars)" in out
    store = CandleStore(tmp_path / "s")
    assert store.pairs() == ["BTC/USDT"]
    assert store.last_timestamp("BTC/USDT", "1m") == pd.Timestamp("2021-01-02 23:59", tz="UTC")


@pytest.mark.slow
def test_cli_exit_codes(server, tmp_path, cli):
    cfg = _write_config(tmp_path / "c.toml", server, max_retries=1)
    common = ["--since", SINCE, "--until", "2021-01-02", "--config", cfg, "--no-progress"]
    # none of the pairs listed: a user error, exit 2
    res = cli("data", "download", "--pairs", "NOPE/USDT", "--store", tmp_path / "a", *common)
    assert res.exit_code == 2
    # a pair that keeps failing: exit 1, the other pair is complete
    server.add_fault(Fault("/api/v3/klines", "status", status=502, times=10**6,
                           match={"symbol": "ETHUSDT"}))
    res = cli("data", "download", "--pairs", "ETH/USDT,BTC/USDT", "--store", tmp_path / "b",
              *common)
    assert res.exit_code == 1
    assert "failed" in res.stdout
    assert CandleStore(tmp_path / "b").pairs() == ["BTC/USDT"]
    # bad option: one red line, exit 2, no traceback
    res = cli("data", "download", "--since", "yesterday-ish", "--store", tmp_path / "c",
              "--config", cfg)
    assert res.exit_code == 2 and "--since" in res.stderr and "Traceback" not in res.stderr
    res = cli("data", "download", "--source", "ftp", "--config", cfg, "--store", tmp_path / "c")
    assert res.exit_code == 2 and "source" in res.stderr
    # unreachable exchange: clear error naming the URL
    res = cli("data", "download", "--pairs", "BTC/USDT", "--set", "exchange.api_url=http://127.0.0.1:9",
              "--store", tmp_path / "d", *common)
    assert res.exit_code == 2 and "cannot load the market list" in res.stderr


def test_config_file_and_cli_override(server, tmp_path):
    cfg = tmp_path / "t.toml"
    cfg.write_text(f'[exchange]\napi_url = "{server.url}"\ntimeout_ms = 1234\nsandbox = false\n'
                   '[train]\nsteps = 5\n')
    ex = ExchangeConfig.from_toml(cfg)
    assert ex.api_url == server.url and ex.timeout_ms == 1234 and ex.name == "binance"
    cfg.write_text('[exchange]\napi_urll = "http://x"\n')
    with pytest.raises(ConfigError, match="api_urll"):
        ExchangeConfig.from_toml(cfg)
    with pytest.raises(ConfigError, match="proxy"):
        ExchangeConfig(proxy="not a url")
    with pytest.raises(ConfigError, match="unknown exchange"):
        asyncio.run(_make_and_close(ExchangeConfig(name="nosuchexchange")))


async def _make_and_close(cfg: ExchangeConfig):
    ex = make_exchange(cfg)
    try:
        return {k: v for k, v in ex.urls["api"].items()}, ex
    finally:
        await ex.close()


def test_api_url_sandbox_timeout_and_proxy_reach_ccxt():
    urls, ex = asyncio.run(_make_and_close(ExchangeConfig(api_url="http://10.0.0.1:81/m")))
    assert urls["public"] == "http://10.0.0.1:81/m/api/v3"
    assert all(u.startswith("http://10.0.0.1:81/m/") for u in urls.values())
    urls, ex = asyncio.run(_make_and_close(ExchangeConfig(sandbox=True, timeout_ms=777,
                                                          rate_limit_ms=3)))
    assert urls["public"] == "https://testnet.binance.vision/api/v3"
    assert ex.timeout == 777 and ex.rateLimit == 3 and ex.enableRateLimit
    _, ex = asyncio.run(_make_and_close(ExchangeConfig(proxy="http://127.0.0.1:3128")))
    assert ex.httpsProxy == "http://127.0.0.1:3128"


def test_requests_go_through_the_proxy(server, tmp_path):
    """The fake server also answers proxy-style requests: with api_url naming a host that
    does not exist, data can only arrive through the proxy."""
    store = CandleStore(tmp_path)
    ex = ExchangeConfig(api_url="http://binance.tradelab-test.invalid", proxy=server.url,
                        rate_limit_ms=1, timeout_ms=2000)
    (report,) = download(fast_download(pairs=("BTC/USDT",), until="2021-01-01 06:00"), ex,
                         store)
    assert report.status == "ok"
    assert all(r["proxied"] for r in server.requests)
    assert_store_equals_truth(store, server, "BTC/USDT", end="2021-01-01 06:00")


@pytest.mark.slow
def test_concurrent_requests_overlap(tmp_path):
    """With latency, concurrency > 1 keeps several requests in flight at once (and 1 keeps
    one); the result is the same."""
    for concurrency, expect_overlap in ((1, False), (4, True)):
        with make_server(latency_s=0.05) as srv:
            store = CandleStore(tmp_path / str(concurrency))
            download(fast_download(pairs=("XRP/USDT",), limit=200, concurrency=concurrency),
                     fast_exchange(srv), store)
            assert (srv.max_in_flight > 1) == expect_overlap, srv.max_in_flight
            assert_store_equals_truth(store, srv, "XRP/USDT")


def test_api_keys_only_from_the_environment(monkeypatch, caplog):
    monkeypatch.setenv("TRADELAB_API_KEY", "k-123")
    monkeypatch.setenv("TRADELAB_API_SECRET", "s-456")
    with caplog.at_level("DEBUG"):
        _, ex = asyncio.run(_make_and_close(ExchangeConfig()))
    assert ex.apiKey == "k-123" and ex.secret == "s-456"
    assert "k-123" not in caplog.text and "s-456" not in caplog.text
    monkeypatch.delenv("TRADELAB_API_KEY")
    _, ex = asyncio.run(_make_and_close(ExchangeConfig()))
    assert not ex.apiKey
