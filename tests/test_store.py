"""The Parquet candle store: roundtrip, append, dedupe/conflict, crash safety, info and gaps."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import data_pipeline.store as store_mod
from data_pipeline.outages import evidence
from data_pipeline.store import CandleConflictError, CandleStore, SeriesNotFoundError
from data_pipeline.validate import CANDLE_COLUMNS, CandleError
from tests._cli import tree_hash


def make_candles(start: str, end: str, freq: str = "1min", seed: int = 0) -> pd.DataFrame:
    """Random-walk candles with bars opening in [start, end)."""
    ts = pd.date_range(start, end, freq=freq, tz="UTC", inclusive="left").as_unit("ns")
    rng = np.random.default_rng(seed)
    n = len(ts)
    close = 100 * np.exp(np.cumsum(rng.normal(0, 1e-3, n)))
    open_ = np.r_[100.0, close[:-1]]
    spread = np.abs(rng.normal(0, 1e-3, n)) * close
    return pd.DataFrame({
        "timestamp": ts, "open": open_, "high": np.maximum(open_, close) + spread,
        "low": np.minimum(open_, close) - spread, "close": close,
        "volume": rng.exponential(5.0, n),
    })


@pytest.fixture
def three_months():
    return make_candles("2018-01-20", "2018-03-10")


def test_roundtrip_layout_and_schema(tmp_path, three_months):
    store = CandleStore(tmp_path)
    assert store.write("BTC/USDT", "1m", three_months) == len(three_months)
    files = sorted(p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*.parquet"))
    assert files == ["1m/pair=BTC-USDT/2018-01.parquet", "1m/pair=BTC-USDT/2018-02.parquet",
                     "1m/pair=BTC-USDT/2018-03.parquet"]
    got = store.read("BTC/USDT", "1m")
    assert list(got.columns) == list(CANDLE_COLUMNS)
    assert str(got["timestamp"].dtype) == "datetime64[ns, UTC]"
    assert all(got[c].dtype == np.float64 for c in CANDLE_COLUMNS[1:])
    assert isinstance(got.index, pd.RangeIndex) and got.index[0] == 0
    pd.testing.assert_frame_equal(got, three_months)


def test_read_window_is_half_open(tmp_path, three_months):
    store = CandleStore(tmp_path)
    store.write("BTC/USDT", "1m", three_months)
    got = store.read("BTC/USDT", "1m", start="2018-01-31 23:58", end="2018-02-01 00:02")
    assert [t.strftime("%H:%M") for t in got["timestamp"]] == ["23:58", "23:59", "00:00", "00:01"]
    assert got.index.tolist() == [0, 1, 2, 3]
    assert len(store.read("BTC/USDT", "1m", start="2019-01-01")) == 0
    assert len(store.read("BTC/USDT", "1m", end=pd.Timestamp("2018-01-20", tz="UTC"))) == 0


def test_accepts_epoch_ms_and_any_datetime_unit(tmp_path):
    df = make_candles("2020-05-01", "2020-05-01 01:00")
    as_ms = df.assign(timestamp=df["timestamp"].astype("int64") // 10**6)
    store = CandleStore(tmp_path)
    assert store.write("ETH/USDT", "1m", as_ms) == 60
    as_us = df.assign(timestamp=df["timestamp"].dt.as_unit("us"))
    assert store.write("ETH/USDT", "1m", as_us) == 0  # identical rows, any unit
    pd.testing.assert_frame_equal(store.read("ETH/USDT", "1m"), df)


def test_append_rewrites_only_the_last_month(tmp_path, three_months):
    store = CandleStore(tmp_path)
    first, rest = three_months.iloc[:-100], three_months.iloc[-150:]  # 50 rows overlap
    store.write("BTC/USDT", "1m", first)
    before = tree_hash(tmp_path)
    assert store.write("BTC/USDT", "1m", rest) == 100
    after = tree_hash(tmp_path)
    changed = {k for k in after if before.get(k) != after[k]}
    assert changed == {"1m/pair=BTC-USDT/2018-03.parquet"}
    pd.testing.assert_frame_equal(store.read("BTC/USDT", "1m"), three_months)
    assert store.last_timestamp("BTC/USDT", "1m") == three_months["timestamp"].iloc[-1]


def test_identical_rewrite_is_a_no_op(tmp_path, three_months):
    store = CandleStore(tmp_path)
    store.write("BTC/USDT", "1m", three_months)
    before = tree_hash(tmp_path)
    assert store.write("BTC/USDT", "1m", three_months.iloc[1000:5000]) == 0
    assert tree_hash(tmp_path) == before


def test_conflict_fails_cleanly_unless_overwrite(tmp_path, three_months):
    store = CandleStore(tmp_path)
    store.write("BTC/USDT", "1m", three_months.iloc[:-10])
    before = tree_hash(tmp_path)
    update = three_months.iloc[-20:].copy()  # 10 stored + 10 new rows
    update.loc[update.index[3], "volume"] += 1.0
    with pytest.raises(CandleConflictError, match=r"already stored with different values "
                       r"\(volume .*overwrite=True"):
        store.write("BTC/USDT", "1m", update)
    assert tree_hash(tmp_path) == before
    assert store.write("BTC/USDT", "1m", update, overwrite=True) == 10
    got = store.read("BTC/USDT", "1m")
    assert len(got) == len(three_months)
    assert got["volume"].iloc[-17] == update["volume"].iloc[3]
    pd.testing.assert_frame_equal(got.iloc[:-17], three_months.iloc[:-17])


def test_invalid_write_leaves_store_untouched(tmp_path, three_months):
    store = CandleStore(tmp_path)
    store.write("BTC/USDT", "1m", three_months.iloc[:1000])
    before = tree_hash(tmp_path)
    bad = make_candles("2018-03-10", "2018-04-10")
    bad.loc[40_000, "close"] = np.nan
    with pytest.raises(CandleError, match=r"BTC/USDT 1m: row 40000 .*close is NaN"):
        store.write("BTC/USDT", "1m", bad)
    shifted = three_months.iloc[1000:1010].copy()
    shifted["timestamp"] += pd.Timedelta(seconds=1)
    with pytest.raises(CandleError, match="not on the 1m grid"):
        store.write("BTC/USDT", "1m", shifted)
    assert tree_hash(tmp_path) == before


def test_crash_mid_write_then_rerun_gives_exact_data(tmp_path, three_months, monkeypatch):
    store = CandleStore(tmp_path)
    store.write("BTC/USDT", "1m", three_months.iloc[:100])  # Jan already partly stored
    real_replace = os.replace
    calls = []

    def crash_after_first(src, dst):
        if calls:
            raise OSError("simulated crash")
        calls.append(dst)
        real_replace(src, dst)

    monkeypatch.setattr(store_mod.os, "replace", crash_after_first)
    with pytest.raises(OSError, match="simulated crash"):
        store.write("BTC/USDT", "1m", three_months)
    monkeypatch.setattr(store_mod.os, "replace", real_replace)
    assert [Path(p).name for p in calls] == ["2018-01.parquet"]  # oldest month first
    partial = store.read("BTC/USDT", "1m")  # valid: exactly January
    jan = three_months[three_months["timestamp"] < pd.Timestamp("2018-02-01", tz="UTC")]
    pd.testing.assert_frame_equal(partial, jan)
    assert not list(tmp_path.rglob("*.tmp"))
    assert store.write("BTC/USDT", "1m", three_months) == len(three_months) - len(jan)
    pd.testing.assert_frame_equal(store.read("BTC/USDT", "1m"), three_months)


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_leftover_tmp_is_ignored_and_only_stale_ones_are_cleaned(tmp_path, three_months):
    store = CandleStore(tmp_path)
    store.write("BTC/USDT", "1m", three_months.iloc[:10])
    folder = tmp_path / "1m" / "pair=BTC-USDT"
    dead = folder / f".2018-01.parquet.{_dead_pid()}.abcd0123.tmp"
    mine = folder / f"2018-01.parquet.{os.getpid()}.00112233.tmp"  # a killed earlier self
    live_writer = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        in_flight = folder / f"2018-01.parquet.{live_writer.pid}.deadbeef.tmp"
        for junk in (dead, mine, in_flight):
            junk.write_bytes(b"PAR1 half written")
        assert len(store.read("BTC/USDT", "1m")) == 10
        store.write("BTC/USDT", "1m", three_months.iloc[10:20])
        assert not dead.exists() and not mine.exists()
        # another live process's file may be in flight: never deleted
        assert in_flight.exists()
        assert len(store.read("BTC/USDT", "1m")) == 20
    finally:
        live_writer.kill()
        live_writer.wait()
    store.write("BTC/USDT", "1m", three_months.iloc[20:30])  # its process is gone now
    assert not in_flight.exists()


_WRITER_SCRIPT = textwrap.dedent("""
    import sys, time
    sys.path.insert(0, sys.argv[2])
    from pathlib import Path
    from tests.test_store import make_candles
    from data_pipeline.store import CandleStore
    truth = make_candles("2018-01-20", "2018-03-05")
    store, step = CandleStore(sys.argv[1]), int(sys.argv[3])
    go = Path(sys.argv[4])
    while not go.exists():
        time.sleep(0.005)
    # like a downloader: a growing contiguous prefix, written in chunks of its own size
    for k in range(0, len(truth), step):
        store.write("BTC/USDT", "1m", truth.iloc[k:k + step])
""")


@pytest.mark.slow
@pytest.mark.parametrize("n_writers", [2, 4])
def test_concurrent_writer_processes_lose_nothing(tmp_path, n_writers):
    """Real processes appending the same history in different chunk sizes at once: every
    read-merge-replace holds the series lock, so none overwrites a month another one has
    just extended (without the lock this loses candles) and no temp file is removed under
    a live writer."""
    truth = make_candles("2018-01-20", "2018-03-05")
    root, go = tmp_path / "store", tmp_path / "go"
    repo = Path(__file__).resolve().parents[1]
    steps = [1700, 2300, 2900, 3700][:n_writers]
    procs = [subprocess.Popen([sys.executable, "-c", _WRITER_SCRIPT, str(root), str(repo),
                               str(step), str(go)], stderr=subprocess.PIPE, text=True)
             for step in steps]
    time.sleep(1.5)  # let every interpreter start and wait at the line
    go.touch()
    errs = [p.communicate(timeout=240)[1] for p in procs]
    assert [p.returncode for p in procs] == [0] * n_writers, errs
    store = CandleStore(root)
    pd.testing.assert_frame_equal(store.read("BTC/USDT", "1m"), truth)
    assert store.series_info("BTC/USDT", "1m").gaps == []
    assert not list(root.rglob("*.tmp"))


_HOLDER_SCRIPT = textwrap.dedent("""
    import sys, time
    sys.path.insert(0, sys.argv[2])
    from data_pipeline.store import CandleStore
    with CandleStore(sys.argv[1]).lock("BTC/USDT", "1m"):
        print("locked", flush=True)
        time.sleep(float(sys.argv[3]))
""")


@pytest.mark.slow
def test_a_second_writer_waits_for_the_lock_and_other_series_do_not(tmp_path, three_months,
                                                                    caplog):
    store = CandleStore(tmp_path)
    repo = Path(__file__).resolve().parents[1]
    holder = subprocess.Popen([sys.executable, "-c", _HOLDER_SCRIPT, str(tmp_path), str(repo),
                               "1.5"], stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "locked"
    t0 = time.perf_counter()
    store.write("ETH/USDT", "1m", three_months.iloc[:100])  # another series: no wait
    assert time.perf_counter() - t0 < 1.0
    with caplog.at_level("INFO", logger="data_pipeline.locks"):
        store.write("BTC/USDT", "1m", three_months.iloc[:100])
    waited = time.perf_counter() - t0
    holder.wait(timeout=30)
    assert waited > 1.0, waited
    assert "another process is writing it; waiting" in caplog.text
    assert len(store.read("BTC/USDT", "1m")) == 100
    with store.lock("BTC/USDT", "1m"), pytest.raises(RuntimeError, match="already holds"):
        store.write("BTC/USDT", "1m", three_months.iloc[100:200])  # would deadlock itself


def test_a_killed_lock_holder_releases_the_lock(tmp_path, three_months):
    repo = Path(__file__).resolve().parents[1]
    holder = subprocess.Popen([sys.executable, "-c", _HOLDER_SCRIPT, str(tmp_path), str(repo),
                               "60"], stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "locked"
    holder.send_signal(signal.SIGKILL)
    holder.wait()
    t0 = time.perf_counter()
    assert CandleStore(tmp_path).write("BTC/USDT", "1m", three_months.iloc[:10]) == 10
    assert time.perf_counter() - t0 < 5


_KILL_SCRIPT = textwrap.dedent("""
    import sys
    import numpy as np, pandas as pd
    sys.path.insert(0, sys.argv[2])
    from tests.test_store import make_candles
    from data_pipeline.store import CandleStore
    truth = make_candles("2018-01-25", "2018-03-05")
    store = CandleStore(sys.argv[1])
    print("ready", flush=True)
    for k in range(0, len(truth), 2000):  # like a downloader: many small appends
        store.write("BTC/USDT", "1m", truth.iloc[k:k + 2500])
        print("wrote", k + 2500, flush=True)
    print("done", flush=True)
""")


@pytest.mark.slow
def test_kill_9_leaves_valid_store_and_rerun_completes(tmp_path):
    truth = make_candles("2018-01-25", "2018-03-05")
    root = tmp_path / "store"
    repo = Path(__file__).resolve().parents[1]
    proc = subprocess.Popen([sys.executable, "-c", _KILL_SCRIPT, str(root), str(repo)],
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "ready"
    for _ in range(5):  # let five appends finish, then kill during the following ones
        assert proc.stdout.readline().startswith("wrote")
    time.sleep(np.random.default_rng().uniform(0, 0.05))
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL
    store = CandleStore(root)
    got = store.read("BTC/USDT", "1m")  # valid, and a prefix of the truth
    assert len(got) >= 4 * 2000 + 2500
    pd.testing.assert_frame_equal(got, truth.iloc[:len(got)])
    store.write("BTC/USDT", "1m", truth)
    pd.testing.assert_frame_equal(store.read("BTC/USDT", "1m"), truth)
    assert not list(root.rglob("*.tmp"))


def test_corrupt_file_is_named(tmp_path, three_months):
    store = CandleStore(tmp_path)
    store.write("BTC/USDT", "1m", three_months)
    victim = tmp_path / "1m" / "pair=BTC-USDT" / "2018-02.parquet"
    data = victim.read_bytes()
    victim.write_bytes(data[: len(data) // 2])
    with pytest.raises(CandleError, match=r"2018-02\.parquet: cannot read this Parquet file"):
        store.read("BTC/USDT", "1m")
    # Months that do not touch the corrupt file still read.
    assert len(store.read("BTC/USDT", "1m", start="2018-03-01")) == 9 * 1440
    with pytest.raises(CandleError, match=r"2018-02\.parquet"):
        store.write("BTC/USDT", "1m", three_months.iloc[20_000:20_010])


def test_invalid_stored_file_is_rejected_on_read(tmp_path, three_months):
    store = CandleStore(tmp_path)
    store.write("BTC/USDT", "1m", three_months.iloc[:50])
    path = tmp_path / "1m" / "pair=BTC-USDT" / "2018-01.parquet"
    bad = three_months.iloc[:50].copy()
    bad.loc[20, "high"] = 1.0
    store_mod._atomic_write_parquet(bad, path)  # bypass validation, as a foreign tool might
    with pytest.raises(CandleError, match=r"2018-01\.parquet: row 20 .*high 1 is below"):
        store.read("BTC/USDT", "1m")
    path.unlink()
    store_mod._atomic_write_parquet(three_months.iloc[:50], path.with_name("2018-05.parquet"))
    with pytest.raises(CandleError, match=r"2018-05\.parquet: row 0 .*does not open in 2018-05"):
        store.read("BTC/USDT", "1m")


def test_unknown_series_lists_what_the_store_has(tmp_path, three_months):
    store = CandleStore(tmp_path)
    with pytest.raises(SeriesNotFoundError, match="has: nothing yet"):
        store.read("BTC/USDT", "1m")
    store.write("BTC/USDT", "1m", three_months.iloc[:10])
    store.write("ETH/USDT", "1h", make_candles("2018-01-01", "2018-01-02", freq="1h"))
    with pytest.raises(SeriesNotFoundError, match=r"no 5m candles for BTC/USDT; it has: "
                       r"BTC/USDT 1m, ETH/USDT 1h"):
        store.read("BTC/USDT", "5m")
    with pytest.raises(ValueError, match="BASE/QUOTE"):
        store.read("BTCUSDT", "1m")


def test_info_reports_outage_gaps_and_listing_dates(tmp_path):
    store = CandleStore(tmp_path)
    btc = make_candles("2018-02-01", "2018-02-15")
    # Binance's 2018-02-08/09 outage: a hole from 08 00:00 to 09 10:00.
    hole = (btc["timestamp"] >= pd.Timestamp("2018-02-08", tz="UTC")) & (
        btc["timestamp"] < pd.Timestamp("2018-02-09 10:00", tz="UTC"))
    btc = btc.loc[~hole].drop(index=[100, 101, 102]).reset_index(drop=True)
    store.write("BTC/USDT", "1m", btc)
    store.write("ADA/USDT", "1m", make_candles("2018-02-10", "2018-02-15", seed=1))  # listed late
    store.write("BTC/USDT", "1h", make_candles("2018-02-01", "2018-03-01", freq="1h"))
    assert store.pairs() == ["ADA/USDT", "BTC/USDT"]
    assert store.pairs("1h") == ["BTC/USDT"]
    assert store.timeframes("BTC/USDT") == ["1m", "1h"]
    infos = {(i.pair, i.timeframe): i for i in store.info()}
    assert set(infos) == {("ADA/USDT", "1m"), ("BTC/USDT", "1m"), ("BTC/USDT", "1h")}
    b = infos["BTC/USDT", "1m"]
    assert b.rows == len(btc)
    assert b.first == pd.Timestamp("2018-02-01", tz="UTC")
    assert b.last == pd.Timestamp("2018-02-14 23:59", tz="UTC")
    utc = lambda s: pd.Timestamp(s, tz="UTC")  # noqa: E731
    assert b.gaps == [
        (utc("2018-02-01 01:40"), utc("2018-02-01 01:43"), 3),
        (utc("2018-02-08"), utc("2018-02-09 10:00"), 34 * 60),
    ]
    assert b.missing_bars == 3 + 34 * 60
    a = infos["ADA/USDT", "1m"]
    assert a.first == utc("2018-02-10") and a.gaps == [] and a.rows == 5 * 1440
    # A hole's [start, end) reads back empty; the bars around it exist.
    assert store.read("BTC/USDT", "1m", b.gaps[1][0], b.gaps[1][1]).empty


def test_foreign_files_in_the_store_are_ignored(tmp_path, three_months):
    store = CandleStore(tmp_path)
    store.write("BTC/USDT", "1m", three_months.iloc[:10])
    (tmp_path / "SYNTHETIC.json").write_text("{}")  # marker files next to the series
    (tmp_path / "1m" / "README").write_text("x")
    (tmp_path / "1m" / "pair=BTC-USDT" / "notes.txt").write_text("x")
    assert store.pairs() == ["BTC/USDT"] and len(store.info()) == 1
    assert len(store.read("BTC/USDT", "1m")) == 10


def test_last_timestamp_of_missing_series_is_none(tmp_path):
    assert CandleStore(tmp_path).last_timestamp("BTC/USDT", "1m") is None
    assert CandleStore(tmp_path / "nope").info() == []


def test_outage_record_labels_gaps_and_is_idempotent(tmp_path):
    store = CandleStore(tmp_path)
    btc = make_candles("2018-02-01", "2018-02-03")
    utc = lambda s: pd.Timestamp(s, tz="UTC")  # noqa: E731
    keep = ~btc["timestamp"].between(utc("2018-02-01 10:00"), utc("2018-02-01 11:59")) & \
        ~btc["timestamp"].between(utc("2018-02-02 05:00"), utc("2018-02-02 05:04"))
    store.write("BTC/USDT", "1m", btc.loc[keep])
    info = store.series_info("BTC/USDT", "1m")
    assert [g[2] for g in info.gaps] == [120, 5] and info.confirmed == (False, False)
    assert info.unchecked == info.gaps and info.outages == []
    a, b, _ = info.gaps[0]
    # an entry without the exchange's answer (what older tradelab versions wrote) is a claim,
    # not a fact: shown as unverified, not as an outage
    store.record_outages("BTC/USDT", "1m", [info.gaps[0]], "binance")
    info = store.series_info("BTC/USDT", "1m")
    assert info.confirmed == (False, False) and info.legacy == (True, False)
    assert store.outages("BTC/USDT", "1m") == []
    # with the evidence (a request from a to b answered with b first) it is one; the old
    # verdict of the rechecked hole is replaced
    proof = evidence(a.value, b.value, b.value)
    store.record_outages("BTC/USDT", "1m", [info.gaps[0]], "binance", [proof], [(a, b)])
    record = tmp_path / "1m" / "pair=BTC-USDT" / "_outages.json"
    first = record.read_bytes()
    assert json.loads(first)["version"] == 2 and len(json.loads(first)["outages"]) == 1
    info = store.series_info("BTC/USDT", "1m")
    assert info.confirmed == (True, False) and info.outages == [info.gaps[0]]
    assert info.legacy == (False, False)
    assert store.outages("BTC/USDT", "1m") == [(utc("2018-02-01 10:00"), utc("2018-02-01 12:00"))]
    store.record_outages("BTC/USDT", "1m", [info.gaps[0]], "binance", [proof])  # known
    assert record.read_bytes() == first
    # evidence that does not cover the entry (the answer's first candle inside it) is none
    store.record_outages("BTC/USDT", "1m", [(utc("2018-02-02 05:00"), utc("2018-02-02 05:05"),
                                             5)], "binance",
                         [evidence(utc("2018-02-02 05:00").value, utc("2018-02-02 05:05").value,
                                   utc("2018-02-02 05:03").value)])
    assert store.series_info("BTC/USDT", "1m").confirmed == (True, False)
    # a hole only partly inside a verified outage is still unchecked
    store.record_outages("BTC/USDT", "1m", [(utc("2018-02-02 05:00"), utc("2018-02-02 05:03"),
                                             3)], "binance",
                         [evidence(utc("2018-02-02 05:00").value, utc("2018-02-02 05:05").value,
                                   utc("2018-02-02 05:03").value)])
    assert store.series_info("BTC/USDT", "1m").confirmed == (True, False)
    record.write_text("{not json")
    with pytest.raises(ValueError, match=r"outages\.json is not a valid outage record"):
        store.series_info("BTC/USDT", "1m")


def test_info_reports_a_corrupt_month_and_still_lists_the_rest(tmp_path, three_months):
    store = CandleStore(tmp_path)
    store.write("BTC/USDT", "1m", three_months)
    store.write("ETH/USDT", "1m", three_months)
    victim = tmp_path / "1m" / "pair=ETH-USDT" / "2018-02.parquet"
    victim.write_bytes(victim.read_bytes()[:500])
    infos = {i.pair: i for i in store.info()}
    assert infos["BTC/USDT"].errors == () and infos["BTC/USDT"].rows == len(three_months)
    eth = infos["ETH/USDT"]
    assert len(eth.errors) == 1 and "2018-02.parquet: cannot read this Parquet file" in \
        eth.errors[0]
    feb = three_months["timestamp"].dt.month == 2
    assert eth.rows == int((~feb).sum()) and eth.gaps == []  # the month is not a "hole"
    with pytest.raises(CandleError, match="2018-02.parquet"):
        store.series_info("ETH/USDT", "1m")  # the strict form still refuses


def test_exchange_candles_never_go_into_a_synthetic_series(tmp_path, three_months):
    from data_pipeline.marker import write_marker

    store = CandleStore(tmp_path)
    write_marker(tmp_path, {"BTC/USDT 1m": {"preset": "tiny", "seed": 0}})
    assert store.write("BTC/USDT", "1m", three_months.iloc[:100], synthetic=True) == 100
    before = tree_hash(tmp_path)
    with pytest.raises(CandleError, match=r"BTC/USDT 1m .* holds SYNTHETIC candles \(preset "
                       r"tiny, seed 0\); exchange candles cannot be mixed"):
        store.write("BTC/USDT", "1m", three_months.iloc[100:200])
    assert tree_hash(tmp_path) == before
    # a marker entry without stored candles (a synth run killed before writing) is no data
    write_marker(tmp_path, {"ETH/USDT 1m": {"preset": "tiny", "seed": 0}})
    assert store.write("ETH/USDT", "1m", three_months.iloc[:10]) == 10
