"""Property test: malformed candle files never reach the store.

Seeded numpy generates many broken versions of one valid file of new candles (random
truncation and byte flips of compressed files and Parquet, swapped columns, NaN, inf,
duplicated and unsorted rows, timestamps in the wrong unit). Every one must give exit code
2 with one red line naming the file, and leave the store byte-identical. The valid file
itself imports (so a check that accepted everything would fail here).
"""

from __future__ import annotations

import gzip
import hashlib
import io
import zipfile
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from data_pipeline.store import CandleStore
from tests.test_store import make_candles

SEED = 20240612
CASES_PER_KIND = 12


def store_hash(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def valid_rows() -> pd.DataFrame:
    """200 new minutes after the stored day, epoch ms timestamps (Binance's layout)."""
    df = make_candles("2021-01-02", "2021-01-02 03:20", seed=3)
    df["timestamp"] = df["timestamp"].astype("int64") // 10**6
    return df


def csv_text(df: pd.DataFrame) -> str:
    return df.to_csv(index=False, header=False)


def gz(text: str) -> bytes:
    return gzip.compress(text.encode(), mtime=0)


def zipped(text: str) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr(zipfile.ZipInfo("BTCUSDT-1m-2021-01.csv", (2000, 1, 1, 0, 0, 0)), text)
    return buf.getvalue()


def parquet(df: pd.DataFrame) -> bytes:
    buf = io.BytesIO()
    out = df.copy()
    out["timestamp"] = pd.to_datetime(out["timestamp"], unit="ms", utc=True)
    out.to_parquet(buf, index=False)
    return buf.getvalue()


def zip_data_region(blob: bytes) -> tuple[int, int]:
    """[start, end) of the one member's compressed bytes in a zip."""
    with zipfile.ZipFile(io.BytesIO(blob)) as zf:
        info = zf.infolist()[0]
    name_len = int.from_bytes(blob[info.header_offset + 26:info.header_offset + 28], "little")
    extra_len = int.from_bytes(blob[info.header_offset + 28:info.header_offset + 30], "little")
    start = info.header_offset + 30 + name_len + extra_len
    return start, start + info.compress_size


def flip(blob: bytes, lo: int, hi: int, rng: np.random.Generator) -> bytes:
    b = bytearray(blob)
    i = int(rng.integers(lo, hi))
    b[i] ^= int(rng.integers(1, 256))
    return bytes(b)


# Column swaps that always break a candle file: a price or volume as the open time (a 1970
# date), high <-> low, and the small volume in place of open, high or close (a price below
# the bar's low). open <-> close or low <-> volume would still be valid candles.
_SWAPS = [("timestamp", "open"), ("timestamp", "volume"), ("timestamp", "close"),
          ("high", "low"), ("open", "volume"), ("close", "volume"), ("high", "volume")]


def malformed(rng: np.random.Generator) -> list[tuple[str, str, bytes]]:
    """(kind, file name, bytes) of every generated case."""
    df = valid_rows()
    text = csv_text(df)
    n = len(df)
    cases = []
    for k in range(CASES_PER_KIND):
        blob = gz(text)
        cases.append(("truncated gz", f"t{k}.csv.gz", blob[:int(rng.integers(1, len(blob)))]))
        blob = zipped(text)
        cases.append(("truncated zip", f"t{k}.zip", blob[:int(rng.integers(1, len(blob)))]))
        blob = parquet(df)
        cases.append(("truncated parquet", f"t{k}.parquet",
                      blob[:int(rng.integers(1, len(blob)))]))
        blob = gz(text)
        cases.append(("byte flip gz", f"f{k}.csv.gz", flip(blob, 10, len(blob), rng)))
        blob = zipped(text)
        cases.append(("byte flip zip", f"f{k}.zip", flip(blob, *zip_data_region(blob), rng)))

        a, b = _SWAPS[k % len(_SWAPS)]
        swapped = df.copy()
        swapped[[a, b]] = df[[b, a]].to_numpy()
        cases.append(("swapped columns", f"s{k}.csv", csv_text(swapped).encode()))

        for kind, tokens in (("NaN", ("nan", "", "NaN")), ("inf", ("inf", "-inf", "Infinity"))):
            cells = [ln.split(",") for ln in text.splitlines()]
            r, c = int(rng.integers(0, n)), int(rng.integers(0, 6))
            cells[r][c] = tokens[k % len(tokens)]
            cases.append((kind, f"{kind}{k}.csv",
                          ("\n".join(",".join(x) for x in cells) + "\n").encode()))

        lines = text.splitlines()
        i = int(rng.integers(0, n))
        j = int(rng.integers(i + 1, n + 1))
        dup = lines[:j] + [lines[i]] + lines[j:]
        cases.append(("duplicate row", f"d{k}.csv", ("\n".join(dup) + "\n").encode()))
        i, j = sorted(rng.choice(n, 2, replace=False))
        shuffled = list(lines)
        shuffled[i], shuffled[j] = shuffled[j], shuffled[i]
        cases.append(("unsorted rows", f"u{k}.csv", ("\n".join(shuffled) + "\n").encode()))

        unit = ["minutes", "hours", "seconds from the start", "ms from the start"][k % 4]
        wrong = df.copy()
        ms = df["timestamp"].to_numpy()
        wrong["timestamp"] = {"minutes": ms // 60_000, "hours": ms // 3_600_000,
                              "seconds from the start": (ms - ms[0]) // 1000,
                              "ms from the start": ms - ms[0]}[unit]
        cases.append((f"wrong unit ({unit})", f"w{k}.csv", csv_text(wrong).encode()))
    return cases


@pytest.fixture(scope="module")
def cases():
    return malformed(np.random.default_rng(SEED))


def test_the_valid_file_imports(cli, tmp_path):
    store = CandleStore(tmp_path / "s")
    store.write("BTC/USDT", "1m", make_candles("2021-01-01", "2021-01-02"))
    for name, blob in (("ok.csv", csv_text(valid_rows()).encode()),
                       ("ok.csv.gz", gz(csv_text(valid_rows()))),
                       ("ok.zip", zipped(csv_text(valid_rows()))),
                       ("ok.parquet", parquet(valid_rows()))):
        (tmp_path / name).write_bytes(blob)
        res = cli("data", "import", tmp_path / name, "--pair", "BTC/USDT", "--store",
                  tmp_path / "s")
        assert res.exit_code == 0, (name, res.stderr)
    assert len(store.read("BTC/USDT", "1m")) == 1440 + 200


@pytest.mark.slow
def test_every_malformed_file_is_refused_and_the_store_is_unchanged(cli, tmp_path, cases):
    root = tmp_path / "s"
    CandleStore(root).write("BTC/USDT", "1m", make_candles("2021-01-01", "2021-01-02"))
    before = store_hash(root)
    kinds: dict[str, int] = {}
    for kind, name, blob in cases:
        path = tmp_path / name
        path.write_bytes(blob)
        res = cli("data", "import", path, "--pair", "BTC/USDT", "--store", root)
        where = f"{kind} ({name}): exit {res.exit_code}\n{res.stdout}{res.stderr}"
        assert res.exit_code == 2, where
        assert "Traceback" not in res.stderr + res.stdout, where
        errors = [ln for ln in res.stderr.splitlines() if ln.startswith("error:")]
        assert len(errors) == 1 and str(path) in errors[0], where
        assert store_hash(root) == before, where
        kinds[kind] = kinds.get(kind, 0) + 1
    assert len(kinds) == 14 and sum(kinds.values()) == len(cases) == 11 * CASES_PER_KIND
