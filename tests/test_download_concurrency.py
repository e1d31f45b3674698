"""Downloads that meet each other, and holes inside the stored range: real `tradelab data
download` processes (real ccxt) against the local Binance-speaking server.

Two or four identical downloads into one store must end with exactly the store of one clean
run (the series' download lock makes the later ones wait, every write holds the write lock);
a hole inside the stored range that the exchange does have is found and filled, once; holes
the exchange confirms are recorded and never asked about again.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pandas as pd
import pytest

import data_pipeline.store as store_mod
from data_pipeline.download import download
from data_pipeline.store import CandleStore
from tests.binance_server import FakeBinance, PairSpec, ms
from tests.test_download import HOLE, NOW, SINCE, fast_download, fast_exchange

ROOT = Path(__file__).resolve().parents[1]
PAIRS = ("BTC/USDT", "ETH/USDT", "XRP/USDT")


def make_server(latency_s: float = 0.0) -> FakeBinance:
    return FakeBinance([PairSpec("BTC", "USDT", ms("2021-01-01"), holes=[HOLE]),
                        PairSpec("ETH", "USDT", ms("2021-01-01 12:00"),
                                 holes=[(ms("2021-01-02 20:00"), ms("2021-01-02 20:07"))]),
                        PairSpec("XRP", "USDT", ms("2021-01-01"))],
                       now_ms=NOW, latency_s=latency_s)


def config_file(path: Path, srv: FakeBinance) -> Path:
    path.write_text(f'[exchange]\napi_url = "{srv.url}"\nrate_limit_ms = 1\ntimeout_ms = 5000\n'
                    "[download]\nbackoff_base_s = 0.01\nbackoff_max_s = 0.05\nlimit = 200\n"
                    "concurrency = 4\nwrite_every_rows = 300\n")
    return path


def command(store: Path, cfg: Path) -> list[str]:
    return [sys.executable, "-m", "tradelab.cli", "data", "download", "--pairs", ",".join(PAIRS),
            "--since", SINCE, "--until", "now", "--store", str(store), "--config", str(cfg),
            "--no-progress"]


def run_processes(cmds: list[list[str]]) -> list[tuple[int, str]]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    procs = [subprocess.Popen(c, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, env=env) for c in cmds]
    out = []
    for p in procs:
        stdout, stderr = p.communicate(timeout=240)
        out.append((p.returncode, stdout + stderr))
    return out


def data_files(root: Path) -> dict[str, str]:
    """Every file of the store except the (empty) lock files, by content hash."""
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and ".locks" not in p.parts}


@pytest.fixture(scope="module")
def clean(tmp_path_factory):
    """One uninterrupted download, alone: the store every other run must equal."""
    tmp = tmp_path_factory.mktemp("clean")
    with make_server() as srv:
        ((code, out),) = run_processes([command(tmp / "store", config_file(tmp / "c.toml", srv))])
        assert code == 0, out
        truth = {p: srv.truth(p, SINCE, "2030-01-01") for p in PAIRS}
    return tmp / "store", truth


@pytest.mark.slow
@pytest.mark.parametrize("n", [2, 4])
def test_simultaneous_downloads_equal_one_clean_run(tmp_path, clean, n):
    clean_root, truth = clean
    with make_server(latency_s=0.01) as srv:
        cfg = config_file(tmp_path / "c.toml", srv)
        results = run_processes([command(tmp_path / "store", cfg)] * n)
        assert [code for code, _ in results] == [0] * n, results
    store = CandleStore(tmp_path / "store")
    for pair in PAIRS:
        pd.testing.assert_frame_equal(store.read(pair, "1m"), truth[pair])
    # byte for byte the clean run's store: candles, and the same recorded outages
    assert data_files(tmp_path / "store") == data_files(clean_root)
    assert not list((tmp_path / "store").rglob("*.tmp"))
    info = {i.pair: i for i in store.info()}
    assert info["BTC/USDT"].gaps and all(info["BTC/USDT"].confirmed)
    assert all(not i.unchecked for i in info.values())


_HOLD_DOWNLOAD_LOCK = """
import sys
sys.path.insert(0, sys.argv[1])
from data_pipeline.locks import exclusive_lock, lock_path
with exclusive_lock(lock_path(sys.argv[2], "1m-XRP-USDT.download.lock"), "XRP"):
    print("locked", flush=True)
    sys.stdin.readline()          # held until the test says so (or closes stdin)
"""

WAITING = "another tradelab process is downloading it; waiting until it is done"


@pytest.mark.slow
def test_a_second_download_waits_for_the_first_and_says_so(tmp_path):
    """Another process holds XRP's download lock: the download says that it waits, and
    finishes once the lock is released. The holder lets go only after the download has
    said so, so a slow start of the second process (a loaded machine) cannot let it find
    the lock free."""
    with make_server() as srv:
        holder = subprocess.Popen([sys.executable, "-c", _HOLD_DOWNLOAD_LOCK, str(ROOT),
                                   str(tmp_path / "store")], stdin=subprocess.PIPE,
                                  stdout=subprocess.PIPE, text=True)
        assert holder.stdout.readline().strip() == "locked"
        cmd = command(tmp_path / "store", config_file(tmp_path / "c.toml", srv))
        download = subprocess.Popen([*cmd[:6], "XRP/USDT", *cmd[7:]], cwd=ROOT, text=True,
                                    stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                    env={**os.environ, "PYTHONPATH": str(ROOT)})
        said: list[str] = []
        reader = threading.Thread(target=lambda: said.extend(download.stdout), daemon=True)
        reader.start()
        deadline = time.monotonic() + 240
        while WAITING not in " ".join("".join(said).split()) and time.monotonic() < deadline \
                and download.poll() is None:
            time.sleep(0.1)
        waited = WAITING in " ".join("".join(said).split())
        holder.communicate("release\n", timeout=30)
        assert download.wait(timeout=240) == 0, "".join(said)
        reader.join(timeout=30)
        text = " ".join("".join(said).split())
        assert waited and "XRP/USDT 1m in" in text, text
        pd.testing.assert_frame_equal(CandleStore(tmp_path / "store").read("XRP/USDT", "1m"),
                                      srv.truth("XRP/USDT", SINCE, "2030-01-01"))


@pytest.mark.slow
def test_a_hole_the_exchange_has_is_refetched_once_and_outages_remembered(tmp_path, cli):
    with make_server() as srv:
        store = CandleStore(tmp_path)
        cfg, ex = fast_download(pairs=("BTC/USDT",), limit=200), fast_exchange(srv)
        download(cfg, ex, store)
        truth = srv.truth("BTC/USDT", SINCE, "2030-01-01")
        record = tmp_path / "1m" / "pair=BTC-USDT" / "_outages.json"
        clean_record = record.read_bytes()
        # Lose candles inside the stored range, as two unlocked writers did: 1,000 minutes
        # of 2021-01-02 vanish from the month file.
        month = tmp_path / "1m" / "pair=BTC-USDT" / "2021-01.parquet"
        df = store.read("BTC/USDT", "1m")
        lost = df["timestamp"].between(pd.Timestamp("2021-01-02 06:00", tz="UTC"),
                                       pd.Timestamp("2021-01-02 22:39", tz="UTC"))
        assert lost.sum() == 1000
        store_mod._atomic_write_parquet(df.loc[~lost].reset_index(drop=True), month)

        res = cli("data", "info", "--store", tmp_path, "--gaps", "5")
        out = " ".join(res.stdout.split())
        assert "2021-01-02 06:00 .. 2021-01-02 22:40 (1,000 bars, not checked)" in out
        assert "2021-01-02 03:00 .. 2021-01-02 05:30 (150 bars, outage)" in out

        n0 = len(srv.kline_requests())
        (rep,) = download(cfg, ex, store)
        assert rep.status == "ok" and rep.holes_checked == 1 and rep.holes_filled == 1000
        assert rep.rows_added == 1000
        pd.testing.assert_frame_equal(store.read("BTC/USDT", "1m"), truth)
        assert record.read_bytes() == clean_record  # the real outage only
        hole_reqs = [r for r in srv.kline_requests()[n0:] if r["params"]["limit"] == "200"]
        assert len(hole_reqs) == 5  # 1,000 bars in windows of 200
        # ... after one request asked for the hole's first candle up to the stored one after
        # it (the real outage, already proven, is not asked about again)
        asked = [(int(r["params"]["startTime"]), int(r["params"]["endTime"]))
                 for r in srv.kline_requests()[n0:]
                 if r["params"]["limit"] == "1" and "endTime" in r["params"]]
        assert asked == [(ms("2021-01-02 06:00"), ms("2021-01-02 22:40") + 59_999)]
        # nothing left to check: a rerun sends only its probe for older candles
        n1 = len(srv.kline_requests())
        (rep,) = download(cfg, ex, store)
        assert rep.status == "up-to-date" and rep.holes_checked == 0
        assert [r["params"]["limit"] for r in srv.kline_requests()[n1:]] == ["1"]

        # A store from before outages were recorded: its real outage is asked about once
        # (one request, whose first candle is the one after the hole), then recorded with
        # that answer as evidence; no candle is added.
        record.unlink()
        n2 = len(srv.kline_requests())
        (rep,) = download(cfg, ex, store)
        assert rep.status == "up-to-date" and rep.holes_checked == 1 and rep.holes_filled == 0
        assert rep.outages_found == 1
        asked = [r["params"] for r in srv.kline_requests()[n2:]
                 if r["params"]["startTime"] == str(HOLE[0])]
        assert asked == [{"symbol": "BTCUSDT", "interval": "1m", "startTime": str(HOLE[0]),
                          "endTime": str(HOLE[1] + 59_999), "limit": "1"}]
        assert record.read_bytes() == clean_record
        res = cli("data", "info", "--store", tmp_path)
        assert "(150 bars, outage)" in " ".join(res.stdout.split()) and res.exit_code == 0


def test_download_into_a_synthetic_series_is_refused(tmp_path, cli):
    res = cli("data", "synth", "--preset", "tiny", "--store", tmp_path / "s")
    assert res.exit_code == 0, res.stderr
    before = data_files(tmp_path / "s")
    with make_server() as srv:
        res = cli("data", "download", "--pairs", "ETH/USDT,BTC/USDT", "--since", SINCE,
                  "--until", "now", "--store", tmp_path / "s", "--config",
                  config_file(tmp_path / "c.toml", srv), "--no-progress")
        assert srv.requests == []  # refused before asking the exchange anything
    assert res.exit_code == 2
    assert "holds SYNTHETIC 1m candles for ETH/USDT, BTC/USDT; exchange candles cannot be " \
        "mixed" in " ".join(res.stderr.split())
    assert data_files(tmp_path / "s") == before


def test_failure_messages_name_the_pair_once_and_say_what_to_check(tmp_path, cli):
    with make_server() as srv:
        from tests.binance_server import Fault

        srv.add_fault(Fault("/api/v3/klines", "status", status=502, times=10**6,
                            match={"symbol": "ETHUSDT"}))
        cfg = config_file(tmp_path / "c.toml", srv)
        res = cli("data", "download", "--pairs", "ETH/USDT", "--since", SINCE, "--until",
                  "2021-01-02", "--store", tmp_path / "s", "--config", cfg, "--set",
                  "download.max_retries=1", "--no-progress")
    assert res.exit_code == 1
    text = " ".join(res.stderr.split())
    assert "ETH/USDT: the request for candles from 2020-12-30 00:00:00+00:00 failed after 2 " \
        "attempt(s)" in text
    assert "ETH/USDT: ETH/USDT" not in text + res.stdout
    res = cli("data", "download", "--pairs", "BTC/USDT", "--set", "exchange.api_url=http://127.0.0.1:9",
              "--store", tmp_path / "d", "--no-progress", "--set", "exchange.timeout_ms=2000")
    assert res.exit_code == 2
    line = [ln for ln in res.stderr.splitlines() if ln.startswith("error:")]
    assert len(line) == 1 and "Traceback" not in res.stderr
    assert "connection refused" in line[0] and "--set exchange.api_url=" in line[0] \
        and "--set exchange.proxy=" in line[0]


@pytest.mark.slow
def test_build_refuses_a_series_a_download_is_writing(tmp_path, cli):
    """`data build` while a real `data download` process is writing BTC: one line naming
    the series, exit 2, no panel; after the download, the same build works. While a build
    reads, a download of its series waits (the build holds the download locks shared)."""
    store, out = tmp_path / "store", tmp_path / "features"
    build = ("data", "build", "--store", store, "--out", out, "--timeframe", "1h",
             "--split-date", "2021-01-02 12:00")
    with make_server(latency_s=0.1) as srv:
        cfg = config_file(tmp_path / "c.toml", srv)
        download(fast_download(pairs=("ETH/USDT",)), fast_exchange(srv), CandleStore(store))
        r = cli(*build, "--pair", "ETH/USDT")  # (also loads the build's modules: it is quick
        assert r.exit_code == 0, r.stderr      # enough below to meet the download)
        shutil.rmtree(out)
        cmd = command(store, cfg)
        cmd[6] = "BTC/USDT"
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        proc = subprocess.Popen([*cmd, "--set", "download.concurrency=1"], cwd=ROOT, env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            folder = store / "1m" / "pair=BTC-USDT"
            deadline = time.monotonic() + 120
            while not list(folder.glob("*.parquet")) and time.monotonic() < deadline:
                time.sleep(0.05)  # until the download has written its first candles
            assert proc.poll() is None, "the download ended before the build could run"
            r = cli(*build)
            assert proc.poll() is None, "the download ended before the build could run"
            assert r.exit_code == 2
            (line,) = [ln for ln in r.stderr.splitlines() if ln.strip()]
            assert "BTC/USDT 1m in the store at" in " ".join(r.stderr.split())
            assert "being downloaded by another tradelab process right now" in \
                " ".join(r.stderr.split())
            assert not out.exists()
        finally:
            stdout, stderr = proc.communicate(timeout=240)
        assert proc.returncode == 0, stdout + stderr
        r = cli(*build)
        assert r.exit_code == 0, r.stdout + r.stderr
        assert sorted(p.name for p in out.glob("*.npz")) == ["1h_shift+0.npz"]
        # a download of a series the build reads waits for the reading to end
        with CandleStore(store).reading([("XRP/USDT", "1m")]):
            cmd[6] = "XRP/USDT"
            proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE,
                                    stderr=subprocess.PIPE, text=True)
            said = ""
            while "`tradelab data build` has read it" not in " ".join(said.split()):
                line = proc.stderr.readline()  # its log: it says that it waits, and why
                assert line, f"the download ended without waiting: {said}"
                said += line
            time.sleep(0.5)
            assert proc.poll() is None and not (store / "1m" / "pair=XRP-USDT").exists()
        stdout, stderr = proc.communicate(timeout=240)
        assert proc.returncode == 0, stdout + stderr
        pd.testing.assert_frame_equal(CandleStore(store).read("XRP/USDT", "1m"),
                                      srv.truth("XRP/USDT", SINCE, "2030-01-01"))
