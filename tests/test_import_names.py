"""`tradelab data import DIR_OR_FILES...` without --pair: pair and timeframe from the usual
file names (freqtrade, the Binance archive, CryptoDataDownload), freqtrade's JSON and
Feather files, folders of mixed series imported all or nothing, bad names refused."""

from __future__ import annotations

import gzip
import json
import zipfile

import numpy as np
import pandas as pd
import pytest

from data_pipeline.filenames import parse_candle_name, split_symbol
from data_pipeline.importer import import_paths, plan_import
from data_pipeline.store import CandleStore
from data_pipeline.validate import CandleError
from tests._cli import tree_hash
from tests.test_import import binance_rows, truth


@pytest.mark.parametrize("name, pair, timeframe, layout", [
    ("BTC_USDT-1h.csv.gz", "BTC/USDT", "1h", "freqtrade"),
    ("ETH_BTC-5m.json", "ETH/BTC", "5m", "freqtrade"),
    ("xrp_usdt-15m.json.gz", "XRP/USDT", "15m", "freqtrade"),
    ("ADA_USDT-1d.feather", "ADA/USDT", "1d", "freqtrade"),
    ("BTC_USDT_USDT-1h-futures.feather", "BTC/USDT", "1h", "freqtrade"),
    ("BTCUSDT-1m-2021-03.zip", "BTC/USDT", "1m", "binance archive"),
    ("BTCUSDT-1m-2021-03-01.zip", "BTC/USDT", "1m", "binance archive"),
    ("ETHBTC-1h-2020-01.csv", "ETH/BTC", "1h", "binance archive"),
    ("BTCFDUSD-1m-2024-01.zip", "BTC/FDUSD", "1m", "binance archive"),
    ("binance_BTCUSDT_1h.csv", "BTC/USDT", "1h", "exchange_symbol_tf"),
    ("Binance_ETHUSDT_d.csv", "ETH/USDT", "1d", "exchange_symbol_tf"),
    ("Binance_XRPUSDT_minute.csv", "XRP/USDT", "1m", "exchange_symbol_tf"),
    ("Binance_ADAUSDT_1H.csv", "ADA/USDT", "1h", "exchange_symbol_tf"),
])
def test_names_are_read(name, pair, timeframe, layout, tmp_path):
    got = parse_candle_name(tmp_path / name)
    assert (got.pair, got.timeframe, got.layout) == (pair, timeframe, layout)


@pytest.mark.parametrize("name, says", [
    ("candles.csv", "cannot tell the pair and timeframe from the name"),
    ("BTC_USDT-1h.xlsx", "not a candle file name"),
    ("XYZ-1m-2021-03.zip", "cannot tell base and quote apart in the symbol 'XYZ'"),
    ("BTCUSDT-1M-2021-03.zip", "timeframe '1M' in the name is not one the store takes"),
    ("BTC_USDT-7q.csv", "cannot tell the pair and timeframe"),
])
def test_bad_names_say_what_to_do(name, says, tmp_path):
    with pytest.raises(CandleError, match="--pair") as exc:
        parse_candle_name(tmp_path / name)
    assert says in str(exc.value) and name in str(exc.value)


def test_symbols_split_at_the_longest_quote():
    assert split_symbol("BTCUSDT") == "BTC/USDT"
    assert split_symbol("ETHFDUSD") == "ETH/FDUSD"
    assert split_symbol("BNBBTC") == "BNB/BTC"
    assert split_symbol("USDT") is None and split_symbol("FOOBAR") is None


def _hourly(df: pd.DataFrame) -> pd.DataFrame:
    """Hourly candles from truth() minutes (a consistent OHLCV series)."""
    g = df.set_index("timestamp").resample("1h")
    out = pd.DataFrame({"open": g["open"].first(), "high": g["high"].max(),
                        "low": g["low"].min(), "close": g["close"].last(),
                        "volume": g["volume"].sum()}).dropna().reset_index()
    return out


def _ms(df: pd.DataFrame) -> np.ndarray:
    return df["timestamp"].astype("int64").to_numpy() // 10**6


def _folder(tmp_path):
    """One folder with every layout: returns it and {(pair, tf): expected candles}."""
    src = tmp_path / "downloads"
    (src / "spot" / "BTCUSDT").mkdir(parents=True)
    minutes = truth(start="2024-12-31 22:00", n=3 * 1440)
    want = {}
    # freqtrade-named CSV with a header, epoch ms, gzipped
    h = _hourly(truth(start="2024-12-01 00:00", n=20 * 1440))
    want["BTC/USDT", "1h"] = h
    out = h.assign(timestamp=_ms(h))
    (src / "BTC_USDT-1h.csv.gz").write_bytes(gzip.compress(out.to_csv(index=False).encode()))
    # freqtrade JSON ([[ms, o, h, l, c, v], ...]) and gzipped JSON
    e = _hourly(truth(start="2024-11-01 00:00", n=10 * 1440)).assign(close=lambda d: d.close)
    want["ETH/USDT", "1h"] = e
    rows = np.column_stack([_ms(e), e[["open", "high", "low", "close", "volume"]]]).tolist()
    rows = [[int(r[0]), *r[1:]] for r in rows]
    (src / "ETH_USDT-1h.json").write_text(json.dumps(rows))
    (src / "ETH_USDT-1h.json.gz").write_bytes(gzip.compress(json.dumps(rows[:50]).encode()))
    # freqtrade Feather (a 'date' column of UTC datetimes)
    x = _hourly(truth(start="2024-12-10 00:00", n=5 * 1440))
    want["XRP/USDT", "1h"] = x
    x.rename(columns={"timestamp": "date"}).to_feather(src / "XRP_USDT-1h.feather")
    # the Binance archive: a monthly and a daily zip of one series, in its folder tree
    dec, jan = minutes.iloc[:120], minutes.iloc[120:120 + 1440]
    want["BTC/USDT", "1m"] = minutes.iloc[:120 + 1440].reset_index(drop=True)
    for name, part in (("BTCUSDT-1m-2024-12.zip", dec), ("BTCUSDT-1m-2025-01-01.zip", jan)):
        with zipfile.ZipFile(src / "spot" / "BTCUSDT" / name, "w") as zf:
            zf.writestr(name.replace(".zip", ".csv"),
                        binance_rows(part).to_csv(header=False, index=False))
    (src / "spot" / "BTCUSDT" / "BTCUSDT-1m-2024-12.zip.CHECKSUM").write_text("abc  x.zip\n")
    # CryptoDataDownload: URL banner, newest first, two volume columns
    a = _hourly(truth(start="2024-12-20 00:00", n=4 * 1440))
    want["ADA/USDT", "1h"] = a
    cdd = pd.DataFrame({"Unix": _ms(a), "Date": a["timestamp"].dt.strftime("%Y-%m-%d %H:%M:%S"),
                        "Symbol": "ADAUSDT", "Open": a["open"], "High": a["high"],
                        "Low": a["low"], "Close": a["close"], "Volume ADA": a["volume"],
                        "Volume USDT": a["volume"] * a["close"], "tradecount": 7}).iloc[::-1]
    (src / "binance_ADAUSDT_1h.csv").write_text("https://www.CryptoDataDownload.com\n"
                                                + cdd.to_csv(index=False))
    (src / "README.md").write_text("my downloads\n")
    (src / "INDEX.csv").write_text("pair,timeframe\nBTC/USDT,1h\n")
    return src, want


def test_folder_of_every_layout_imports_each_series(tmp_path):
    src, want = _folder(tmp_path)
    plan = plan_import([src])
    assert {(s.pair, s.timeframe) for s in plan.series} == set(want)
    assert sorted(p.name for p, _ in plan.skipped) == [
        "BTCUSDT-1m-2024-12.zip.CHECKSUM", "INDEX.csv", "README.md"]
    store = CandleStore(tmp_path / "store")
    seen = []
    done = import_paths(store, plan, on_file=seen.append)
    assert len(seen) == plan.n_files == 7
    for s in done:
        got = store.read(s.pair, s.timeframe)
        exp = want[s.pair, s.timeframe].reset_index(drop=True)
        pd.testing.assert_frame_equal(got, exp, check_dtype=False)
        assert s.added == s.rows == len(exp)
    again = import_paths(store, plan_import([src]))  # a rerun adds nothing
    assert sum(s.added for s in again) == 0


def test_folder_with_timeframe_skips_unreadable_names(tmp_path):
    # --timeframe without --pair: a file whose name gives no pair is skipped, as without it
    (tmp_path / "BTC_USDT-1h.json").write_text(json.dumps([[1735689600000, 1, 2, 0.5, 1.5, 9]]))
    (tmp_path / "notes.csv").write_text("pair,timeframe\n")
    plan = plan_import([tmp_path], timeframe="1h")
    assert [(s.pair, s.timeframe) for s in plan.series] == [("BTC/USDT", "1h")]
    assert [p.name for p, _ in plan.skipped] == ["notes.csv"]


def test_one_bad_file_anywhere_changes_nothing(tmp_path):
    src, _ = _folder(tmp_path)
    store = CandleStore(tmp_path / "store")
    import_paths(store, plan_import([src / "BTC_USDT-1h.csv.gz"]))
    before = tree_hash(store.root)
    # a bad candle in the LAST series read: no earlier series may be written either
    cdd = src / "binance_ADAUSDT_1h.csv"
    lines = cdd.read_text().splitlines()
    cols = lines[5].split(",")
    cols[4] = str(float(cols[6]) - 1)   # high below the close
    lines[5] = ",".join(cols)
    cdd.write_text("\n".join(lines) + "\n")
    with pytest.raises(CandleError, match="binance_ADAUSDT_1h.csv: line 6"):
        import_paths(store, plan_import([src]))
    assert tree_hash(store.root) == before
    # a file that disagrees with a stored candle of one series: nothing at all written
    cdd.unlink()
    h = pd.read_csv(gzip.open(src / "BTC_USDT-1h.csv.gz"))
    h.loc[3, "volume"] += 1
    (src / "BTC_USDT-1h.csv.gz").write_bytes(gzip.compress(h.to_csv(index=False).encode()))
    with pytest.raises(CandleError, match="BTC/USDT 1h: the candle at .* already stored with "
                       "different values"):
        import_paths(store, plan_import([src]))
    assert tree_hash(store.root) == before


@pytest.mark.slow
def test_cli_folder_import_table_and_refusals(cli, tmp_path):
    def text(res) -> str:
        return " ".join((res.stdout + res.stderr).split())

    src, want = _folder(tmp_path)
    store = tmp_path / "store"
    res = cli("data", "import", src, "--store", store)
    assert res.exit_code == 0, res.stdout + res.stderr
    for pair, tf in want:
        row = next(line for line in res.stdout.splitlines()
                   if f" {pair} " in line and f" {tf} " in line)
        assert f"{len(want[pair, tf]):,}" in row
    assert "into 5 series from 7 file(s)" in text(res)
    assert "skipped 3 file(s)" in text(res) and "INDEX.csv" in text(res)
    before = tree_hash(store)
    # a file whose name cannot be read, named explicitly, without --pair
    plain = tmp_path / "candles.csv"
    binance_rows(truth(n=60)).to_csv(plain, header=False, index=False)
    res = cli("data", "import", plain, "--store", store)
    assert res.exit_code == 2 and "candles.csv: cannot tell the pair and timeframe" in text(
        res) and "--pair" in text(res)
    # --pair contradicting a file's name
    res = cli("data", "import", src / "XRP_USDT-1h.feather", "--pair", "ETH/USDT",
              "--store", store)
    assert res.exit_code == 2 and "the name says XRP/USDT but --pair is ETH/USDT" in text(res)
    res = cli("data", "import", src / "XRP_USDT-1h.feather", "--timeframe", "5m",
              "--store", store)
    assert res.exit_code == 2 and "the name says 1h candles but --timeframe is 5m" in text(res)
    res = cli("data", "import", tmp_path / "missing", "--store", store)
    assert res.exit_code == 2 and "no such file or folder" in text(res)
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "notes.txt").write_text("x")
    res = cli("data", "import", empty, "--store", store)
    assert res.exit_code == 2 and "no candle files found" in text(res)
    assert tree_hash(store) == before
    # --pair with an unreadable name still works (the old way), 1m by default
    res = cli("data", "import", plain, "--pair", "SOL/USDT", "--store", store)
    assert res.exit_code == 0 and "new 1m candles for SOL/USDT" in text(res)


def test_bad_json_is_one_clear_error(tmp_path):
    from data_pipeline.importer import read_candle_file

    p = tmp_path / "BTC_USDT-1h.json"
    p.write_text('{"not": "a list"}')
    with pytest.raises(CandleError, match="expected a JSON list of candles"):
        read_candle_file(p, "1h")
    p.write_text("[[1735689600000, 1, 2, 0.5]]")
    with pytest.raises(CandleError, match="row 0: a candle must be a list of at least six"):
        read_candle_file(p, "1h")
    p.write_text("[[1735689600000, 1, 2, 0.5, 1.5, 3]")
    with pytest.raises(CandleError, match="not valid JSON"):
        read_candle_file(p, "1h")
    g = tmp_path / "BTC_USDT-1h.json.gz"
    g.write_bytes(gzip.compress(b"[[1735689600000, 1, 2, 0.5, 1.5, 3]]")[:-6])
    with pytest.raises(CandleError, match="truncated or corrupt"):
        read_candle_file(g, "1h")
