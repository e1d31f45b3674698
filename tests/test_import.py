"""Import of every supported file layout, all-or-nothing imports, and the data CLI."""

from __future__ import annotations

import gzip
import zipfile
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from data_pipeline.importer import import_files, read_candle_file
from data_pipeline.store import CandleStore
from data_pipeline.validate import CandleError
from tests._cli import tree_hash


def truth(start: str = "2024-12-31 22:00", n: int = 240, freq: str = "1min") -> pd.DataFrame:
    ts = pd.date_range(start, periods=n, freq=freq, tz="UTC").as_unit("ns")
    rng = np.random.default_rng(7)
    close = np.round(100 * np.exp(np.cumsum(rng.normal(0, 1e-3, n))), 4)
    open_ = np.r_[100.0, close[:-1]]
    return pd.DataFrame({
        "timestamp": ts, "open": open_, "high": np.maximum(open_, close) + 0.25,
        "low": np.minimum(open_, close) - 0.25, "close": close,
        "volume": np.round(rng.exponential(3.0, n), 6),
    })


def binance_rows(df: pd.DataFrame, unit: str = "ms") -> pd.DataFrame:
    """The 12-column Binance kline archive layout."""
    div = {"ms": 10**6, "us": 10**3}[unit]
    t = df["timestamp"].astype("int64").to_numpy() // div
    bar = 60_000 * 10**6 // div
    n = len(df)
    return pd.DataFrame({
        "open_time": t, "open": df["open"], "high": df["high"], "low": df["low"],
        "close": df["close"], "volume": df["volume"], "close_time": t + bar - 1,
        "quote_volume": df["volume"] * df["close"], "trades": np.arange(n),
        "taker_base": df["volume"] / 2, "taker_quote": df["volume"], "ignore": np.zeros(n, int),
    })


@pytest.mark.parametrize("unit", ["ms", "us"])
def test_binance_archive_csv_without_header(tmp_path, unit):
    df = truth()
    path = tmp_path / f"BTCUSDT-1m-{unit}.csv"
    binance_rows(df, unit).to_csv(path, header=False, index=False)
    pd.testing.assert_frame_equal(read_candle_file(path, "1m"), df)


def test_binance_zip_and_gzip(tmp_path):
    df = truth()
    csv_text = binance_rows(df).to_csv(header=False, index=False)
    zpath = tmp_path / "BTCUSDT-1m-2024-12.zip"
    with zipfile.ZipFile(zpath, "w") as zf:
        zf.writestr("BTCUSDT-1m-2024-12.csv", csv_text)
    gpath = tmp_path / "candles.csv.gz"
    gpath.write_bytes(gzip.compress(csv_text.encode()))
    pd.testing.assert_frame_equal(read_candle_file(zpath, "1m"), df)
    pd.testing.assert_frame_equal(read_candle_file(gpath, "1m"), df)


def test_binance_csv_with_header(tmp_path):
    df = truth()
    path = tmp_path / "with_header.csv"
    binance_rows(df).to_csv(path, index=False)
    pd.testing.assert_frame_equal(read_candle_file(path, "1m"), df)


def test_headered_csv_iso_timestamps_any_order_newest_first(tmp_path):
    df = truth()
    out = pd.DataFrame({
        "Volume": df["volume"], "Date": df["timestamp"].dt.strftime("%Y-%m-%dT%H:%M:%SZ"),
        "Symbol": "BTCUSDT", "Close": df["close"], "Open": df["open"], "High": df["high"],
        "Low": df["low"],
    }).iloc[::-1]
    path = tmp_path / "iso.csv"
    out.to_csv(path, index=False)
    pd.testing.assert_frame_equal(read_candle_file(path, "1m"), df)


def test_plain_ohlcv_csv_seconds_and_iso_with_offset(tmp_path):
    df = truth()
    secs = df.assign(timestamp=df["timestamp"].astype("int64") // 10**9)
    p1 = tmp_path / "secs.csv"
    secs.to_csv(p1, header=False, index=False)
    pd.testing.assert_frame_equal(read_candle_file(p1, "1m"), df)
    local = df.assign(timestamp=df["timestamp"].dt.tz_convert("Europe/Berlin").astype(str))
    p2 = tmp_path / "offset.csv"
    local.to_csv(p2, index=False)  # '2024-12-31 23:00:00+01:00'
    pd.testing.assert_frame_equal(read_candle_file(p2, "1m"), df)


def test_parquet_columns_and_datetime_index(tmp_path):
    df = truth(freq="1h", n=50)
    p1 = tmp_path / "cols.parquet"
    df.assign(timestamp=df["timestamp"].astype("int64") // 10**6).to_parquet(p1)
    pd.testing.assert_frame_equal(read_candle_file(p1, "1h"), df)
    p2 = tmp_path / "indexed.parquet"
    df.set_index("timestamp").to_parquet(p2)
    pd.testing.assert_frame_equal(read_candle_file(p2, "1h"), df)


def _csv_with(tmp_path, edit, header=True) -> Path:
    df = truth(n=20).astype({"open": object, "close": object})
    df["timestamp"] = df["timestamp"].astype("int64") // 10**6
    edit(df)
    path = tmp_path / "bad.csv"
    df.to_csv(path, header=header, index=False)
    return path


@pytest.mark.parametrize(
    "edit, header, needle",
    [
        (lambda d: d.__setitem__("close", d["close"].where(d.index != 5, "abc")), True,
         "line 7: close value 'abc' is not a number"),
        (lambda d: d.__setitem__("open", d["open"].where(d.index != 5, None)), False,
         r"line 6 \(timestamp 2024-12-31 22:05:00\+00:00\): open is NaN"),
        (lambda d: d.loc.__setitem__((9, "high"), 1.0), True,
         r"line 11 \(timestamp 2024-12-31 22:09:00\+00:00\): high 1 is below"),
        (lambda d: d.loc.__setitem__((9, "timestamp"), d.loc[8, "timestamp"]), False,
         r"line 10 .*the same as the previous row"),
    ],
)
def test_bad_rows_name_file_and_line(tmp_path, edit, header, needle):
    path = _csv_with(tmp_path, edit, header)
    with pytest.raises(CandleError, match=rf"^{path}: .*{needle}"):
        read_candle_file(path, "1m")


def test_bad_files(tmp_path):
    empty = tmp_path / "empty.csv"
    empty.write_text("")
    with pytest.raises(CandleError, match="empty.csv: the file is empty"):
        read_candle_file(empty, "1m")
    only_header = tmp_path / "header.csv"
    only_header.write_text("timestamp,open,high,low,close,volume\n")
    with pytest.raises(CandleError, match="no candles"):
        read_candle_file(only_header, "1m")
    no_vol = tmp_path / "novol.csv"
    truth().drop(columns="volume").assign(x=1).to_csv(no_vol, index=False)
    with pytest.raises(CandleError, match="no 'volume' column among timestamp, open"):
        read_candle_file(no_vol, "1m")
    text_ts = tmp_path / "textts.csv"
    truth().assign(timestamp="yesterday").to_csv(text_ts, index=False)
    with pytest.raises(CandleError, match="line 2: cannot read timestamp 'yesterday'"):
        read_candle_file(text_ts, "1m")
    junk = tmp_path / "junk.parquet"
    junk.write_bytes(b"not parquet at all")
    with pytest.raises(CandleError, match="junk.parquet: cannot read as Parquet"):
        read_candle_file(junk, "1m")
    with pytest.raises(CandleError, match="is a folder; pass the candle files in it"):
        read_candle_file(tmp_path, "1m")
    with pytest.raises(FileNotFoundError, match="missing.csv"):
        read_candle_file(tmp_path / "missing.csv", "1m")


def test_hourly_file_as_minutes_is_refused(tmp_path):
    path = tmp_path / "hourly.csv"
    truth(freq="1h", n=10).to_csv(path, index=False)
    with pytest.raises(CandleError, match=r"never less than 1h apart.*--timeframe 1h"):
        read_candle_file(path, "1m")


def test_import_many_files_with_overlap(tmp_path):
    df = truth(n=300)
    paths = []
    for k, (a, b) in enumerate([(0, 120), (100, 220), (220, 300)]):  # 20 rows overlap
        p = tmp_path / f"part{k}.csv"
        binance_rows(df.iloc[a:b]).to_csv(p, header=False, index=False)
        paths.append(p)
    store = CandleStore(tmp_path / "store")
    seen = []
    assert import_files(store, paths, "BTC/USDT", "1m", on_file=seen.append) == 300
    assert seen == paths
    pd.testing.assert_frame_equal(store.read("BTC/USDT", "1m"), df)
    assert import_files(store, paths[:1], "BTC/USDT", "1m") == 0  # re-import: nothing new


def test_failed_import_leaves_store_byte_identical(tmp_path):
    df = truth(n=300)
    store = CandleStore(tmp_path / "store")
    good = tmp_path / "good.csv"
    binance_rows(df.iloc[:100]).to_csv(good, header=False, index=False)
    import_files(store, [good], "BTC/USDT", "1m")
    before = tree_hash(store.root)
    more = tmp_path / "more.csv"
    binance_rows(df.iloc[100:200]).to_csv(more, header=False, index=False)
    bad = df.iloc[200:].copy()
    bad.loc[250, "low"] = bad.loc[250, "close"] + 5
    bad_path = tmp_path / "bad.csv"
    binance_rows(bad).to_csv(bad_path, header=False, index=False)
    with pytest.raises(CandleError, match=r"bad.csv: line 51 .*low"):
        import_files(store, [more, bad_path], "BTC/USDT", "1m")
    assert tree_hash(store.root) == before
    # Two files that disagree about a candle: named, nothing written.
    clash = df.iloc[150:160].copy()
    clash["volume"] += 1
    clash_path = tmp_path / "clash.csv"
    binance_rows(clash).to_csv(clash_path, header=False, index=False)
    with pytest.raises(CandleError, match="more.csv and .*clash.csv disagree"):
        import_files(store, [more, clash_path], "BTC/USDT", "1m")
    # A file that disagrees with the store.
    stored_clash = df.iloc[50:60].copy()
    stored_clash["close"] += 0.01
    sc_path = tmp_path / "stored_clash.csv"
    stored_clash.to_csv(sc_path, index=False)
    with pytest.raises(CandleError, match="already stored with different values"):
        import_files(store, [sc_path], "BTC/USDT", "1m")
    assert tree_hash(store.root) == before


def test_cli_import_and_info(cli, tmp_path):
    df = truth(start="2018-02-07 23:00", n=2 * 1440)
    gap = (df["timestamp"] >= pd.Timestamp("2018-02-08 01:00", tz="UTC")) & (
        df["timestamp"] < pd.Timestamp("2018-02-08 09:30", tz="UTC"))
    df = df.loc[~gap].drop(index=[2000]).reset_index(drop=True)
    path = tmp_path / "btc.csv"
    binance_rows(df).to_csv(path, header=False, index=False)
    store = tmp_path / "store"
    res = cli("data", "import", path, "--pair", "BTC/USDT", "--store", store)
    assert res.exit_code == 0, res.stdout + res.stderr
    assert f"imported {len(df):,} new 1m candles for BTC/USDT" in res.stdout
    res = cli("data", "info", "--store", store)
    assert res.exit_code == 0
    row = next(line for line in res.stdout.splitlines() if "BTC/USDT" in line)
    assert "2018-02-07 23:00" in row and f"{len(df):,}" in row
    # imported holes: nobody has asked an exchange about them yet
    assert "2018-02-08 01:00 .. 2018-02-08 09:30 (510 bars, not checked)" in res.stdout
    assert "(1 bars, not checked)" in res.stdout


def test_cli_bad_input_exits_2_and_keeps_store(cli, tmp_path):
    def has(res, text: str) -> bool:  # the CLI's console wraps long lines: ignore spacing
        return "".join(text.split()) in "".join(res.stderr.split())

    store = tmp_path / "store"
    good = tmp_path / "good.csv"
    binance_rows(truth(n=60)).to_csv(good, header=False, index=False)
    assert cli("data", "import", good, "--pair", "BTC/USDT", "--store", store).exit_code == 0
    before = tree_hash(store)
    bad = _csv_with(tmp_path, lambda d: d.loc.__setitem__((3, "volume"), -2.0))
    res = cli("data", "import", good, bad, "--pair", "BTC/USDT", "--store", store)
    assert res.exit_code == 2
    assert has(res, "bad.csv: line 5 (timestamp 2024-12-31 22:03:00+00:00): negative volume")
    assert "Traceback" not in res.stderr
    res = cli("data", "import", tmp_path / "nope.csv", "--pair", "BTC/USDT", "--store", store)
    assert res.exit_code == 2 and has(res, "nope.csv: no such file")
    res = cli("data", "import", good, "--pair", "BTCUSDT", "--store", store)
    assert res.exit_code == 2 and has(res, "BASE/QUOTE")
    res = cli("data", "import", good, "--pair", "BTC/USDT", "--timeframe", "1x",
              "--store", store)
    assert res.exit_code == 2 and has(res, "--timeframe '1x' is not a bar size")
    assert tree_hash(store) == before


def test_cli_info_empty_store(cli, tmp_path):
    res = cli("data", "info", "--store", tmp_path / "none")
    assert res.exit_code == 0 and "is empty" in res.stdout
