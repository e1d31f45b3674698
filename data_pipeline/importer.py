"""Read candle files (CSV or Parquet, many layouts) and import them into the store.

Accepted: Parquet and Feather with named columns, freqtrade's JSON, and CSV (plain or
compressed, one CSV per zip as in Binance's archive) with a header (columns found by name,
:data:`COLUMN_ALIASES`) or without (the first six columns are open time, OHLC, volume);
bar open times as epoch seconds, milliseconds, microseconds or nanoseconds (by magnitude)
or ISO 8601 text (naive means UTC). Errors name the file and the line (CSV, 1-based) or
row (Parquet, Feather, JSON: 0-based) of the first bad candle.

:func:`import_paths` (``tradelab data import DIR_OR_FILES...``) reads pair and timeframe
from each file's name (:mod:`data_pipeline.filenames`) unless given, and validates every
file of every series before anything is written. docs/store.md ("Import") is the
reference: every layout, the file names it reads, the summary it prints."""

from __future__ import annotations

import gzip
import json
import logging
import lzma
import zipfile
import zlib
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from data_pipeline.store import CandleStore
from data_pipeline.timeframes import timeframe_ms
from data_pipeline.validate import (
    CANDLE_COLUMNS,
    EARLIEST,
    TIMESTAMP_DTYPE,
    VALUE_COLUMNS,
    CandleError,
    _span,
    epoch_to_ns,
    validate_candles,
)

log = logging.getLogger(__name__)

# Header names (lower-cased, stripped) accepted for each column, most specific first.
COLUMN_ALIASES: dict[str, tuple[str, ...]] = {
    "timestamp": ("timestamp", "open_time", "open time", "opentime", "time", "datetime",
                  "date", "unix", "ts"),
    "open": ("open", "o"),
    "high": ("high", "h"),
    "low": ("low", "l"),
    "close": ("close", "c"),
    "volume": ("volume", "vol", "v", "base_volume", "volume_base"),
}
_PARQUET_SUFFIXES = {".parquet", ".pq"}
_FEATHER_SUFFIXES = {".feather"}
# What the decompressors raise for a truncated or damaged .gz/.zip/.bz2/.xz file (EOFError
# for a cut-off gzip stream, which click would otherwise report as "Aborted!").
_CORRUPT_ARCHIVE = (EOFError, zlib.error, zipfile.BadZipFile, lzma.LZMAError)
_CSV_ERRORS = (UnicodeDecodeError, pd.errors.ParserError, OSError, ValueError)


def _is_number(text: object) -> bool:
    try:
        float(str(text))
    except ValueError:
        return False
    return True


def _pick_columns(columns: Sequence[object], source: str) -> dict[str, object]:
    """Map each candle column to the file's column that holds it."""
    by_name = {str(c).strip().lower(): c for c in columns}
    chosen: dict[str, object] = {}
    for target, aliases in COLUMN_ALIASES.items():
        hit = next((by_name[a] for a in aliases if a in by_name), None)
        if hit is None and target == "volume":
            # e.g. 'Volume BTC' next to 'Volume USDT': the first is the base volume.
            hit = next((c for n, c in by_name.items() if n.startswith("volume")), None)
        if hit is None:
            raise CandleError(
                f"{source}: no {target!r} column among {', '.join(map(str, columns))}; "
                f"accepted names: {', '.join(aliases)} (or give a file without a header whose "
                "first six columns are open time, open, high, low, close, volume)"
            )
        chosen[target] = hit
    return chosen


def _to_timestamps(col: pd.Series, source: str, row_label: str) -> pd.Series:
    """File timestamps (epoch numbers of any unit, ISO text, datetimes) -> ns UTC."""
    if isinstance(col.dtype, pd.DatetimeTZDtype):
        return col.dt.tz_convert("UTC").astype(TIMESTAMP_DTYPE)
    if pd.api.types.is_datetime64_dtype(col.dtype):
        return col.dt.tz_localize("UTC").astype(TIMESTAMP_DTYPE)
    missing = col.isna().to_numpy()
    if missing.any():
        i = int(np.argmax(missing))
        raise CandleError(f"{source}: {row_label} {col.index[i]}: timestamp is missing")
    numeric = pd.to_numeric(col, errors="coerce") if not pd.api.types.is_numeric_dtype(
        col.dtype) else col
    if not numeric.isna().any():
        raw = numeric.to_numpy()
        if not np.isfinite(raw.astype(np.float64)).all():
            i = int(np.argmax(~np.isfinite(raw.astype(np.float64))))
            raise CandleError(f"{source}: {row_label} {col.index[i]}: timestamp {raw[i]} "
                              "is not a finite number")
        ns = epoch_to_ns(raw)
        early = ns < EARLIEST.value
        if early.any():
            i = int(np.argmax(early))
            mag = abs(float(raw[i]))
            unit = ("seconds" if mag < 1e11 else "milliseconds" if mag < 1e14 else
                    "microseconds" if mag < 1e17 else "nanoseconds")
            raise CandleError(
                f"{source}: {row_label} {col.index[i]}: timestamp {raw[i]} reads as "
                f"{pd.Timestamp(int(ns[i]), unit='ns', tz='UTC')} (epoch {unit}, judged by "
                f"its size), before {EARLIEST:%Y} when no crypto exchange traded: the time "
                "column is probably in another unit or counts from another origin; give "
                "epoch seconds, milliseconds or microseconds since 1970-01-01 UTC, or ISO "
                f"dates ({int(early.sum())} such row(s))")
        return pd.Series(pd.to_datetime(ns, unit="ns", utc=True), index=col.index,
                         dtype=TIMESTAMP_DTYPE)
    if numeric.notna().mean() > 0.5:  # mostly epoch numbers: name the odd one out
        i = int(np.argmax(numeric.isna().to_numpy()))
        raise CandleError(f"{source}: {row_label} {col.index[i]}: timestamp {col.iloc[i]!r} "
                          "is not a number like the rest of the column")
    text = col.astype(str).str.strip()
    parsed = pd.to_datetime(text, utc=True, format="ISO8601", errors="coerce")
    bad = parsed.isna().to_numpy()
    if bad.any():
        i = int(np.argmax(bad))
        raise CandleError(
            f"{source}: {row_label} {col.index[i]}: cannot read timestamp {text.iloc[i]!r}; "
            "use epoch seconds/milliseconds/microseconds or ISO 8601 such as "
            "2018-02-08 00:00:00"
        )
    return parsed.astype(TIMESTAMP_DTYPE)


def _to_values(raw: pd.DataFrame, cols: dict[str, object], source: str,
               row_label: str) -> pd.DataFrame:
    out = pd.DataFrame(index=raw.index)
    out["timestamp"] = _to_timestamps(raw[cols["timestamp"]], source, row_label)
    for name in VALUE_COLUMNS:
        col = raw[cols[name]]
        num = pd.to_numeric(col, errors="coerce")
        bad = (num.isna() & col.notna()).to_numpy()
        if bad.any():
            i = int(np.argmax(bad))
            raise CandleError(f"{source}: {row_label} {col.index[i]}: {name} value "
                              f"{col.iloc[i]!r} is not a number")
        out[name] = num.astype(np.float64)
    return out


def _unreadable(source: str, exc: BaseException) -> CandleError:
    """One line for a file pandas cannot read: a damaged compressed file, or not a CSV."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    if isinstance(exc, _CORRUPT_ARCHIVE) or (isinstance(exc, OSError) and source.lower()
                                             .endswith((".gz", ".zip", ".bz2", ".xz"))):
        return CandleError(f"{source}: the compressed file is truncated or corrupt "
                           f"({type(exc).__name__}: {text}); download or copy it again")
    return CandleError(f"{source}: cannot read as CSV ({text})")


def _banner_lines(path: Path) -> int:
    """1 if the file's first line is a web address above the header (CryptoDataDownload's
    ``https://www.CryptoDataDownload.com``), else 0."""
    try:
        first = pd.read_csv(path, header=None, nrows=1, dtype=str, sep="\x01",
                            skip_blank_lines=False).iloc[0, 0]
    except Exception:  # unreadable or empty: the real read below reports it
        return 0
    text = str(first).strip().lower()
    return int(text.startswith(("http://", "https://", "www.")) and "," not in text)


def _read_csv(path: Path) -> tuple[pd.DataFrame, dict[str, object]]:
    source = str(path)
    skip = _banner_lines(path)
    try:
        peek = pd.read_csv(path, header=None, nrows=1, dtype=str, skiprows=skip)
    except pd.errors.EmptyDataError:
        raise CandleError(f"{source}: the file is empty") from None
    except _CSV_ERRORS + _CORRUPT_ARCHIVE as exc:
        raise _unreadable(source, exc) from None
    if peek.shape[1] < 6:
        raise CandleError(
            f"{source}: found {peek.shape[1]} comma-separated column(s) in the first line; "
            "candle files need at least open time, open, high, low, close, volume"
        )
    has_header = not _is_number(peek.iloc[0, 1])
    if has_header:
        cols = _pick_columns(list(peek.iloc[0]), source)
        usecols = list(dict.fromkeys(cols.values()))
    else:
        usecols = list(range(6))
    try:
        # Only the needed columns, types inferred (numbers parse fast; a stray text cell
        # turns its column to strings, which _to_values reports by line). Blank lines are
        # kept (as all-NaN rows) so that index + offset is the file line.
        raw = pd.read_csv(path, header=0 if has_header else None, usecols=usecols,
                          skip_blank_lines=False, skiprows=skip)
    except _CSV_ERRORS + _CORRUPT_ARCHIVE as exc:
        raise _unreadable(source, exc) from None
    raw.index = raw.index + (2 if has_header else 1) + skip
    raw = raw.dropna(how="all")
    if not has_header:
        cols = dict(zip(CANDLE_COLUMNS, raw.columns[:6], strict=True))
    return raw, cols


def _read_json(path: Path) -> tuple[pd.DataFrame, dict[str, object]]:
    """freqtrade's JSON candles: ``[[epoch_ms, o, h, l, c, v], ...]`` (its ``orient=
    "values"``), plain or gzipped; a list of objects with named keys works too."""
    source = str(path)
    try:
        opener = gzip.open if path.name.lower().endswith(".gz") else open
        with opener(path, "rt") as fh:
            doc = json.load(fh)
    except _CORRUPT_ARCHIVE + (OSError,) as exc:
        raise _unreadable(source, exc) from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CandleError(f"{source}: not valid JSON ({exc})") from None
    if not isinstance(doc, list):
        raise CandleError(f"{source}: expected a JSON list of candles (freqtrade's "
                          f"[[epoch_ms, open, high, low, close, volume], ...]), got a "
                          f"{type(doc).__name__}")
    if doc and all(isinstance(r, dict) for r in doc):
        raw = pd.DataFrame(doc)
        return raw, _pick_columns(list(raw.columns), source)
    short = next((i for i, r in enumerate(doc) if not isinstance(r, list) or len(r) < 6),
                 None)
    if short is not None:
        raise CandleError(f"{source}: row {short}: a candle must be a list of at least six "
                          "values [epoch_ms, open, high, low, close, volume], got "
                          f"{json.dumps(doc[short])[:80]}")
    raw = pd.DataFrame([r[:6] for r in doc], columns=list(CANDLE_COLUMNS))
    return raw, {c: c for c in CANDLE_COLUMNS}


def _read_parquet(path: Path) -> tuple[pd.DataFrame, dict[str, object]]:
    source = str(path)
    feather = path.suffix.lower() in _FEATHER_SUFFIXES
    try:
        raw = pd.read_feather(path) if feather else pd.read_parquet(path)
    except Exception as exc:  # pyarrow raises several unrelated types for bad files
        kind = "Feather" if feather else "Parquet"
        raise CandleError(f"{source}: cannot read as {kind} ({exc})") from None
    names = {str(c).strip().lower() for c in raw.columns}
    if not names & set(COLUMN_ALIASES["timestamp"]) and isinstance(raw.index, pd.DatetimeIndex):
        raw = raw.rename_axis("timestamp").reset_index()
    raw = raw.reset_index(drop=True)
    return raw, _pick_columns(list(raw.columns), source)


def read_candle_file(path: str | Path, timeframe: str,
                     timeframe_from: str = "--timeframe") -> pd.DataFrame:
    """Read one candle file into the candle schema and validate it.

    The file's bar size is inferred from its timestamps (:func:`infer_interval`): a file
    of two bar sizes, or of another bar size than ``timeframe``, is refused
    (``timeframe_from`` says where the timeframe came from, for the message).

    Returns columns :data:`CANDLE_COLUMNS` (``timestamp`` as ``datetime64[ns, UTC]``, values
    float64) with a RangeIndex, sorted by timestamp. Raises :class:`CandleError` naming the
    file and line/row, ``FileNotFoundError`` for a missing file.
    """
    path = Path(path)
    if path.is_dir():
        raise CandleError(f"{path} is a folder; pass the candle files in it, e.g. {path}/*.csv")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    timeframe_ms(timeframe)
    suffix = path.suffix.lower()
    is_json = path.name.lower().endswith((".json", ".json.gz"))
    is_table = suffix in _PARQUET_SUFFIXES | _FEATHER_SUFFIXES
    raw, cols = (_read_json(path) if is_json else _read_parquet(path) if is_table
                 else _read_csv(path))
    row_label = "row" if is_table or is_json else "line"
    if raw.empty:
        raise CandleError(f"{path}: no candles in the file")
    df = _to_values(raw, cols, str(path), row_label)
    ts = df["timestamp"].to_numpy(dtype="datetime64[ns]").view(np.int64)
    if len(ts) > 1 and (np.diff(ts) < 0).all():
        log.info("%s: newest-first file, reversing it", path)
        df = df.iloc[::-1]
    _check_interval(df, timeframe, str(path), row_label, timeframe_from)
    validate_candles(df, timeframe, source=str(path), row_label=row_label)
    return df.reset_index(drop=True)


# A run of this many equal spacings is a bar size of the file (a "regime"); shorter runs of
# a wider spacing are holes (outages, bars without trades), never a second bar size.
REGIME_BARS = 10


def infer_interval(ts: np.ndarray) -> tuple[int, list[tuple[int, int, int]]]:
    """The bar size of strictly increasing open times ``ts`` (int64 ns) and its regimes.

    Regimes: the runs of at least :data:`REGIME_BARS` equal spacings, as (first spacing
    index, run length, spacing ns). The bar size is the spacing of the longest regime, or
    the smallest spacing when there is none (a short or irregular file). A file of one bar
    size has regimes of one spacing and no spacing below its bar size.
    """
    d = np.diff(ts)
    change = np.flatnonzero(d[1:] != d[:-1]) + 1
    starts = np.r_[0, change]
    lengths = np.diff(np.r_[starts, len(d)])
    regimes = [(int(a), int(n), int(d[a])) for a, n in zip(starts, lengths, strict=True)
               if n >= REGIME_BARS]
    if regimes:
        return max(regimes, key=lambda r: (r[1], -r[0]))[2], regimes
    return int(d.min()), regimes


def _check_interval(df: pd.DataFrame, timeframe: str, source: str, row_label: str,
                    timeframe_from: str) -> None:
    """The file's own bar size (:func:`infer_interval`) must be one, and the timeframe's:
    a file mixing 1m and 5m candles, or hourly bars imported as 1m, is refused naming the
    bar sizes seen and the first line of the other one. Files with unsorted or missing
    timestamps are left to :func:`validate_candles`, which names those rows."""
    if len(df) < 3 or df["timestamp"].isna().any():
        return
    ts = df["timestamp"].to_numpy(dtype="datetime64[ns]").view(np.int64)
    d = np.diff(ts)
    if (d <= 0).any():
        return
    interval, regimes = infer_interval(ts)
    labels = df.index
    fix = ("a file holds candles of one bar size: split it and import each part with its "
           "own --timeframe")
    other = next((r for r in regimes if r[2] != interval), None)
    if other is not None:
        first = next(r for r in regimes if r[2] == interval)
        a, b = sorted((first, other))
        raise CandleError(
            f"{source}: candles of two bar sizes: from {row_label} {labels[a[0]]} they are "
            f"{_span(a[2])} apart, from {row_label} {labels[b[0] + 1]} {_span(b[2])} apart "
            f"({b[1]} in a row); {fix}")
    closer = np.flatnonzero(d < interval)
    if closer.size:
        i = int(closer[0])
        raise CandleError(
            f"{source}: candles of two bar sizes: mostly {_span(interval)} apart, but "
            f"{row_label} {labels[i + 1]} is {_span(d[i])} after the previous one "
            f"({closer.size} such spacing(s)); {fix}")
    bar = timeframe_ms(timeframe) * 1_000_000
    if interval < bar:
        raise CandleError(
            f"{source}: the candles are {_span(interval)} apart, but the timeframe is "
            f"{timeframe} ({timeframe_from}); give the file's real bar size (e.g. "
            f"--timeframe {_timeframe_name(interval)})")
    if interval > bar:
        step = _span(interval)
        raise CandleError(
            f"{source}: consecutive bars are never less than {step} apart, but the timeframe "
            f"is {timeframe} ({timeframe_from}); give the file's real bar size (e.g. "
            f"--timeframe {_timeframe_name(interval)})")


def _timeframe_name(ns: int) -> str:
    minutes = ns // 60_000_000_000
    for unit, size in (("w", 10080), ("d", 1440), ("h", 60)):
        if minutes % size == 0:
            return f"{minutes // size}{unit}"
    return f"{minutes}m"


def import_files(
    store: CandleStore,
    paths: Iterable[str | Path],
    pair: str,
    timeframe: str = "1m",
    *,
    overwrite: bool = False,
    on_file: Callable[[Path], None] | None = None,
) -> int:
    """Import candle files into ``store`` as one all-or-nothing write; return new rows.

    Every file is read and validated first, then the files are combined (overlaps must
    agree; identical rows are kept once) and checked against each other and against the
    stored candles. Only then is the store written, so any bad file leaves it unchanged.
    ``on_file(path)`` is called after each file is read (for a progress bar).
    """
    paths = [Path(p) for p in paths]
    if not paths:
        raise ValueError("no files to import")
    store.series_dir(pair, timeframe)  # bad pair / timeframe fails before any reading
    combined = _combine(paths, timeframe, on_file)
    return store.write(pair, timeframe, combined, overwrite=overwrite)


def _combine(paths: list[Path], timeframe: str,
             on_file: Callable[[Path], None] | None = None,
             timeframe_from: str = "--timeframe") -> pd.DataFrame:
    """Read and validate ``paths`` (one series) and combine them: overlaps must agree,
    identical rows are kept once; the result is validated as a whole."""
    frames = []
    for path in paths:
        df = read_candle_file(path, timeframe, timeframe_from)
        df["_file"] = str(path)
        frames.append(df)
        if on_file is not None:
            on_file(path)
        log.debug("%s: %d candles, %s .. %s", path, len(df), df["timestamp"].iloc[0],
                 df["timestamp"].iloc[-1])
    combined = pd.concat(frames, ignore_index=True).sort_values("timestamp", kind="stable",
                                                                ignore_index=True)
    ts = combined["timestamp"].to_numpy(dtype="datetime64[ns]").view(np.int64)
    same_as_prev = np.r_[False, ts[1:] == ts[:-1]]
    if same_as_prev.any():
        vals = combined[list(VALUE_COLUMNS)].to_numpy()
        differs = same_as_prev & np.r_[False, (vals[1:] != vals[:-1]).any(axis=1)]
        if differs.any():
            i = int(np.argmax(differs))
            raise CandleError(
                f"{combined['_file'].iloc[i - 1]} and {combined['_file'].iloc[i]} disagree "
                f"about the candle at {combined['timestamp'].iloc[i]}; nothing was imported"
            )
        combined = combined.loc[~same_as_prev].reset_index(drop=True)
    combined = combined.drop(columns="_file")
    validate_candles(combined, timeframe, source=f"{len(paths)} file(s) combined")
    return combined


@dataclass
class SeriesImport:
    """One series of a multi-file import.

    Attributes:
        pair, timeframe: the series. files: its files, in the order given.
        rows: candles read (after combining overlaps). added: new rows written (0 until
            written). first, last: the range read (UTC). layout: how the names were read
            ('--pair' when given on the command line). timeframe_from: where the
            timeframe came from ('--timeframe', the file's name, the default), for errors.
    """

    pair: str
    timeframe: str
    files: list[Path] = field(default_factory=list)
    layout: str = ""
    timeframe_from: str = "--timeframe"
    rows: int = 0
    added: int = 0
    first: pd.Timestamp | None = None
    last: pd.Timestamp | None = None


@dataclass
class ImportPlan:
    """What :func:`plan_import` found: the series with their files, in order of first
    appearance, and the files it skipped inside folders (with why)."""

    series: list[SeriesImport]
    skipped: list[tuple[Path, str]]

    @property
    def n_files(self) -> int:
        return sum(len(s.files) for s in self.series)


def _expand(paths: Iterable[str | Path]) -> tuple[list[tuple[Path, bool]], list[Path]]:
    """Files to import, each with whether it was named explicitly; folders are walked
    (recursively, sorted: the Binance archive's tree works as it is) for files with a
    candle extension. Also the other files found in folders."""
    from data_pipeline.filenames import strip_extension

    out: list[tuple[Path, bool]] = []
    other: list[Path] = []
    for raw in paths:
        path = Path(raw)
        if path.is_dir():
            for f in sorted(p for p in path.rglob("*") if p.is_file()):
                if f.name.startswith("."):
                    continue
                (out.append((f, False)) if strip_extension(f.name) else other.append(f))
        elif path.exists():
            out.append((path, True))
        else:
            raise FileNotFoundError(f"{path}: no such file or folder")
    return out, other


def plan_import(paths: Iterable[str | Path], pair: str | None = None,
                timeframe: str | None = None) -> ImportPlan:
    """Group ``paths`` (files and folders) into series by pair and timeframe.

    ``pair`` / ``timeframe`` given: they hold for every file (a name that says otherwise is
    an error); not given: read from each file's name (:mod:`data_pipeline.filenames`),
    ``timeframe`` defaulting to 1m for a file whose name has none when ``pair`` is given.
    A file named explicitly whose name cannot be read is an error naming it; one found in
    a folder is skipped (listed in ``skipped``: READMEs, index files, checksums).
    """
    from data_pipeline.filenames import parse_candle_name
    from data_pipeline.pairs import check_pair

    if timeframe is not None:
        timeframe_ms(timeframe)
    if pair is not None:
        pair = check_pair(pair, "--pair")  # BASE/QUOTE of letters and digits, before a read
    files, other = _expand(paths)
    skipped = [(f, "not a candle file extension") for f in other]
    groups: dict[tuple[str, str], SeriesImport] = {}
    for path, explicit in files:
        try:
            name = parse_candle_name(path)
        except CandleError:
            if pair is None:  # no pair from the name nor from --pair
                if explicit:
                    raise
                skipped.append((path, "name not recognised"))
                continue
            name = None
        if name is not None and pair is None:
            check_pair(name.pair, f"{path}: the pair in the file's name")
        if name is not None and pair is not None and name.pair != pair:
            raise CandleError(f"{path}: the name says {name.pair} but --pair is {pair}; "
                              "import it separately (or drop --pair to take each file's "
                              "pair from its name)")
        if name is not None and timeframe is not None and name.timeframe != timeframe:
            raise CandleError(f"{path}: the name says {name.timeframe} candles but "
                              f"--timeframe is {timeframe}; give the file's real bar size")
        if name is None:  # an unreadable name is kept (above) only under --pair
            assert pair is not None
            key, layout = (pair, timeframe or "1m"), "--pair"
        else:
            key = (pair or name.pair, timeframe or name.timeframe)
            layout = "--pair" if pair is not None else name.layout
        where = ("--timeframe" if timeframe is not None else "from the file's name"
                 if name is not None else "the default with --pair; pass --timeframe")
        series = groups.setdefault(key, SeriesImport(*key, layout=layout,
                                                     timeframe_from=where))
        series.files.append(path)
    if not groups:
        where = ", ".join(str(p) for p in paths)
        raise CandleError(f"no candle files found in {where}"
                          + (f" ({len(skipped)} other file(s) skipped)" if skipped else ""))
    return ImportPlan(list(groups.values()), skipped)


def _check_against_store(store: CandleStore, s: SeriesImport, candles: pd.DataFrame,
                         overwrite: bool) -> None:
    """Refuse (before anything is written) candles that disagree with stored ones, or
    exchange candles for a synthetic series: what the store's own write would refuse,
    checked for every series of an import up front."""
    from data_pipeline.store import CandleConflictError
    from data_pipeline.synthetic import marker_key, read_marker

    if s.timeframe not in store.timeframes(s.pair):
        return
    if marker_key(s.pair, s.timeframe) in read_marker(store.root)["series"]:
        raise CandleError(f"{s.pair} {s.timeframe} in the store at {store.root} holds "
                          "SYNTHETIC candles; exchange candles cannot be mixed into it: use "
                          "another --store for real data. Nothing was imported")
    if overwrite:
        return
    ts = candles["timestamp"]
    old = store.read(s.pair, s.timeframe, ts.iloc[0], ts.iloc[-1] + pd.Timedelta(1, "ns"))
    if old.empty:
        return
    both = old.merge(candles, on="timestamp", suffixes=("_old", ""))
    cols = list(VALUE_COLUMNS)
    differs = (both[[f"{c}_old" for c in cols]].to_numpy() != both[cols].to_numpy()).any(
        axis=1)
    if differs.any():
        i = int(np.argmax(differs))
        raise CandleConflictError(
            f"{s.pair} {s.timeframe}: the candle at {both['timestamp'].iloc[i]} is already "
            f"stored with different values ({int(differs.sum())} conflicting row(s)); "
            "nothing was imported. Pass --overwrite to replace stored candles")


def import_paths(store: CandleStore, plan: ImportPlan, *, overwrite: bool = False,
                 on_file: Callable[[Path], None] | None = None) -> list[SeriesImport]:
    """Import every series of ``plan`` (:func:`plan_import`) all or nothing: every file is
    read and validated, each series' files combined and checked against the store, and
    only then are the series written (one store write each). ``on_file(path)`` after each
    file is read. Returns the plan's series with ``rows``, ``added``, ``first``, ``last``.
    """
    ready = []
    for s in plan.series:
        store.series_dir(s.pair, s.timeframe)  # bad pair / timeframe before any reading
    for s in plan.series:
        combined = _combine(s.files, s.timeframe, on_file, s.timeframe_from)
        _check_against_store(store, s, combined, overwrite)
        s.rows = len(combined)
        s.first, s.last = combined["timestamp"].iloc[0], combined["timestamp"].iloc[-1]
        ready.append((s, combined))
    for s, combined in ready:
        s.added = store.write(s.pair, s.timeframe, combined, overwrite=overwrite)
    return plan.series
