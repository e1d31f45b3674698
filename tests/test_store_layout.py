"""The store as a hive-partitioned dataset (root/<tf>/pair=<KEY>/<YYYY-MM>.parquet): read by
pyarrow.dataset and polars with the pair as a column, temp files and the outage record
invisible to them; old stores (root/<tf>/<KEY>/, outages.json) read as they are and moved,
also by several processes at once, or read in place when they cannot be changed."""

from __future__ import annotations

import hashlib
import multiprocessing as mp
import os
from pathlib import Path

import pandas as pd
import pyarrow.dataset as ds
import pytest

from data_pipeline.outages import evidence
from data_pipeline.store import CandleError, CandleStore
from tests.test_store import make_candles

PAIRS = {"BTC/USDT": ("2018-01-20", "2018-03-10"), "ETH/USDT": ("2018-02-20", "2018-03-05")}


def _fill(root: Path) -> dict[str, pd.DataFrame]:
    store = CandleStore(root)
    truth = {}
    for i, (pair, (a, b)) in enumerate(PAIRS.items()):
        df = make_candles(a, b)
        df[["open", "high", "low", "close"]] += i  # pairs differ
        store.write(pair, "1m", df)
        truth[pair] = store.read(pair, "1m")
    a, b = pd.Timestamp("2018-02-01", tz="UTC"), pd.Timestamp("2018-02-01 01:00", tz="UTC")
    store.record_outages("BTC/USDT", "1m", [(a, b, 60)], "binance",
                         [evidence(a.value, b.value, b.value)])
    return truth


def _month_hashes(root: Path) -> dict[str, str]:
    return {p.name + "@" + p.parent.name.removeprefix("pair="):
            hashlib.sha256(p.read_bytes()).hexdigest() for p in root.rglob("*.parquet")}


def _to_legacy(root: Path) -> None:
    """Rewind a store to tradelab 0.1's layout (folders without pair=, outages.json)."""
    for d in (root / "1m").iterdir():
        key = d.name.removeprefix("pair=")
        if (d / "_outages.json").exists():
            (d / "_outages.json").rename(d / "outages.json")
        d.rename(d.parent / key)


def test_pyarrow_and_polars_read_the_store_with_the_pair_column(tmp_path):
    pl = pytest.importorskip("polars")
    truth = _fill(tmp_path)
    # A writer's temp file in flight and the outage record sit among the month files.
    folder = tmp_path / "1m" / "pair=BTC-USDT"
    (folder / f".2018-02.parquet.{os.getpid()}.0badc0de.tmp").write_bytes(b"PAR1 partial")
    assert (folder / "_outages.json").exists()
    table = ds.dataset(tmp_path / "1m", format="parquet", partitioning="hive").to_table()
    assert table.schema.field("pair").type == "string"
    assert str(table.schema.field("timestamp").type) == "timestamp[ms, tz=UTC]"
    df = table.to_pandas()
    for pair, want in truth.items():
        got = (df[df["pair"] == pair.replace("/", "-")].drop(columns="pair")
               .sort_values("timestamp").reset_index(drop=True))
        got["timestamp"] = got["timestamp"].astype(want["timestamp"].dtype)
        pd.testing.assert_frame_equal(got, want)
    lazy = pl.scan_parquet(str(tmp_path / "1m" / "**" / "*.parquet"), hive_partitioning=True)
    counts = dict(lazy.group_by("pair").len().collect().iter_rows())
    assert counts == {p.replace("/", "-"): len(t) for p, t in truth.items()}
    eth = lazy.filter(pl.col("pair") == "ETH-USDT").select("close").collect()
    assert eth["close"].to_list() == truth["ETH/USDT"]["close"].tolist()
    # The store's own dataset: the same rows, filterable by pair.
    mine = CandleStore(tmp_path).dataset("1m")
    assert mine.count_rows() == sum(len(t) for t in truth.values())
    assert mine.to_table(filter=ds.field("pair") == "BTC-USDT").num_rows == len(
        truth["BTC/USDT"])


def test_an_old_store_is_read_then_moved_to_the_hive_layout(tmp_path, cli):
    truth = _fill(tmp_path)
    hashes = _month_hashes(tmp_path)
    _to_legacy(tmp_path)
    assert (tmp_path / "1m" / "BTC-USDT" / "outages.json").exists()
    store = CandleStore(tmp_path)
    assert store.pairs("1m") == ["BTC/USDT", "ETH/USDT"]          # listing moves nothing
    assert (tmp_path / "1m" / "BTC-USDT").is_dir()
    # `data info` reads it, and so moves it.
    r = cli("data", "info", "--store", tmp_path)
    assert r.exit_code == 0, r.stderr
    assert "BTC/USDT" in r.stdout and "ETH/USDT" in r.stdout and "70,560" in r.stdout
    assert sorted(p.name for p in (tmp_path / "1m").iterdir()) == ["pair=BTC-USDT",
                                                                  "pair=ETH-USDT"]
    assert store.migrate() == []                                   # nothing left to move
    assert len(store.outages("BTC/USDT", "1m")) == 1
    pd.testing.assert_frame_equal(store.read("ETH/USDT", "1m"), truth["ETH/USDT"])
    assert (tmp_path / "1m" / "pair=BTC-USDT" / "_outages.json").exists()
    assert not list(tmp_path.rglob("outages.json"))
    assert _month_hashes(tmp_path) == hashes            # moved, not rewritten
    # And written to afterwards like any store.
    more = make_candles("2018-03-10", "2018-03-12")
    assert store.write("BTC/USDT", "1m", more) == len(more)
    assert len(store.read("BTC/USDT", "1m")) == len(truth["BTC/USDT"]) + len(more)


def _open_and_read(root: str, pair: str, barrier, out) -> None:
    barrier.wait()
    out.put((pair, len(CandleStore(root).read(pair, "1m"))))


@pytest.mark.slow
def test_processes_opening_an_old_store_at_once_all_read_it(tmp_path):
    truth = _fill(tmp_path)
    _to_legacy(tmp_path)
    ctx = mp.get_context("spawn")
    n = 4
    barrier, out = ctx.Barrier(n), ctx.Queue()
    procs = [ctx.Process(target=_open_and_read, args=(str(tmp_path), pair, barrier, out))
             for pair in ["BTC/USDT", "BTC/USDT", "ETH/USDT", "ETH/USDT"]]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
    assert [p.exitcode for p in procs] == [0] * n
    got = sorted(out.get(timeout=5) for _ in range(n))
    assert got == sorted([(p, len(truth[p])) for p in truth] * 2)
    assert sorted(p.name for p in (tmp_path / "1m").iterdir()) == ["pair=BTC-USDT",
                                                                  "pair=ETH-USDT"]


def test_migrate_moves_every_series(tmp_path):
    _fill(tmp_path)
    _to_legacy(tmp_path)
    moved = CandleStore(tmp_path).migrate()
    assert sorted(p.name for p in moved) == ["pair=BTC-USDT", "pair=ETH-USDT"]
    assert all(p.is_dir() for p in moved) and not (tmp_path / "1m" / "ETH-USDT").exists()


def test_an_old_store_that_cannot_be_changed_is_read_in_place(tmp_path, monkeypatch,
                                                               caplog):
    truth = _fill(tmp_path)
    _to_legacy(tmp_path)

    def refuse(src, dst):
        raise PermissionError(13, "Read-only file system", str(src))

    monkeypatch.setattr("data_pipeline.store.os.rename", refuse)
    store = CandleStore(tmp_path)
    pd.testing.assert_frame_equal(store.read("BTC/USDT", "1m"), truth["BTC/USDT"])
    assert store.series_info("BTC/USDT", "1m").rows == len(truth["BTC/USDT"])
    assert "reading it where it is" in caplog.text
    assert (tmp_path / "1m" / "BTC-USDT").is_dir()        # untouched


def test_a_series_in_both_layouts_is_refused_naming_both(tmp_path):
    _fill(tmp_path)
    (tmp_path / "1m" / "BTC-USDT").mkdir()
    (tmp_path / "1m" / "pair=BTC-USDT" / "2018-01.parquet").rename(
        tmp_path / "1m" / "BTC-USDT" / "2018-01.parquet")
    with pytest.raises(CandleError, match="twice.*BTC-USDT.*pair=BTC-USDT"):
        CandleStore(tmp_path).read("BTC/USDT", "1m")
