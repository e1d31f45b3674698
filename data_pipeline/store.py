"""The Parquet candle store: one series per (timeframe, pair), partitioned by month.

    root/<timeframe>/pair=<PAIR-KEY>/<YYYY-MM>.parquet  e.g. store/1m/pair=BTC-USDT/2018-02.parquet
    root/<timeframe>/pair=<PAIR-KEY>/_outages.json      outages, each with the exchange's answer
    root/.locks/<timeframe>-<PAIR-KEY>.lock             the series' write lock (empty file)

A hive-partitioned dataset per timeframe, so pyarrow and polars read every pair with the
pair as a column. Each file holds the candles whose bar opens in that UTC month, in the
schema of :mod:`data_pipeline.validate`, sorted and unique by timestamp. Every write holds
the series' write lock (:mod:`data_pipeline.locks`) and replaces files atomically, oldest
month first, so a killed writer leaves each file old or new and the store a valid prefix.
Older stores (``root/<timeframe>/<PAIR-KEY>/``) are moved to this layout when a series is
first opened. :meth:`CandleStore.read` returns ``timestamp`` as ``datetime64[ns, UTC]``.

docs/store.md is the reference: layout, schema, concurrency, crash safety."""

from __future__ import annotations

import logging
import os
import re
import uuid
from collections.abc import Sequence
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from data_pipeline.locks import (
    exclusive_lock,
    exclusive_lock_async,
    lock_path,
    pid_alive,
    shared_locks_or_busy,
)
from data_pipeline.marker import forget_series, marker_key, read_marker
from data_pipeline.outages import (
    LEGACY_OUTAGES_FILE,
    OUTAGES_FILE,
    covered,
    entry,
    intervals,
    merge_entries,
    read_outages,
    verified,
    write_outages,
)
from data_pipeline.pairs import check_pair, key_to_pair, pair_to_key
from data_pipeline.timeframes import timeframe_ms
from data_pipeline.validate import (
    CANDLE_COLUMNS,
    TIMESTAMP_DTYPE,
    VALUE_COLUMNS,
    CandleError,
    TimestampLike,
    normalize_candles,
    validate_candles,
)

if TYPE_CHECKING:
    from pandas.api.typing import NaTType

log = logging.getLogger(__name__)

_MONTH_FILE = re.compile(r"^(\d{4})-(\d{2})\.parquet$")
# Temp files: hidden (leading dot) since the hive layout; tradelab 0.1 wrote them without.
_TMP_FILE = re.compile(r"^\.?\d{4}-\d{2}\.parquet\.(\d+)\.[0-9a-f]+\.tmp$")
PAIR_PARTITION = "pair"  # the hive partition key of a series folder: pair=BTC-USDT
_SCHEMA = pa.schema(
    [pa.field("timestamp", pa.timestamp("ms", tz="UTC"), nullable=False)]
    + [pa.field(c, pa.float64(), nullable=False) for c in VALUE_COLUMNS]
)
_NS_PER_MS = 1_000_000


class SeriesNotFoundError(CandleError):
    """The store has no data for the requested pair and timeframe."""


class SeriesBusyError(CandleError):
    """A series is being written by a download right now (``tradelab data build`` refuses
    to read it half-written)."""


class CandleConflictError(CandleError):
    """New candles disagree with stored ones at the same timestamp."""


@dataclass(frozen=True)
class SeriesInfo:
    """Summary of one stored series.

    ``gaps`` lists holes as ``(start, end, missing_bars)``: ``start`` is the open time of the
    first missing bar, ``end`` the open time of the first bar after the hole (half-open, like
    :meth:`CandleStore.read`), ``missing_bars = (end - start) / bar``.
    ``confirmed[i]`` is True when gap i lies inside a verified outage: the exchange answered
    a request covering it with no candle in it (``_outages.json`` with its evidence,
    :mod:`data_pipeline.outages`); False: not checked yet.
    ``legacy[i]`` is True when gap i is not confirmed but overlaps an entry an older tradelab
    recorded without evidence (an outage claimed, never proven: checked again by the next
    download of the series and by ``tradelab data repair``).
    ``errors``: one message per month file that could not be read (only from
    :meth:`CandleStore.info`, which reports a corrupt file instead of failing; rows, range
    and gaps then describe the readable files).
    """

    pair: str
    timeframe: str
    first: pd.Timestamp | NaTType  # NaT: no readable candle
    last: pd.Timestamp | NaTType
    rows: int
    gaps: list[tuple[pd.Timestamp, pd.Timestamp, int]] = field(default_factory=list)
    confirmed: tuple[bool, ...] = ()
    errors: tuple[str, ...] = ()
    legacy: tuple[bool, ...] = ()

    @property
    def missing_bars(self) -> int:
        return sum(g[2] for g in self.gaps)

    @property
    def outages(self) -> list[tuple[pd.Timestamp, pd.Timestamp, int]]:
        """The gaps the exchange confirmed as outages."""
        return [g for g, c in zip(self.gaps, self.confirmed, strict=False) if c]

    @property
    def unchecked(self) -> list[tuple[pd.Timestamp, pd.Timestamp, int]]:
        """The gaps not (yet) checked against the exchange."""
        flags = list(self.confirmed) + [False] * (len(self.gaps) - len(self.confirmed))
        return [g for g, c in zip(self.gaps, flags, strict=True) if not c]


def empty_candles() -> pd.DataFrame:
    """A zero-row frame in the candle schema."""
    return pd.DataFrame(
        {"timestamp": pd.Series([], dtype=TIMESTAMP_DTYPE),
         **{c: pd.Series([], dtype=np.float64) for c in VALUE_COLUMNS}}
    )


def _month_index(ts_ns: np.ndarray) -> np.ndarray:
    """int64 epoch ns -> months since 1970-01 (int64), vectorised."""
    return ts_ns.astype("datetime64[ns]").astype("datetime64[M]").astype(np.int64)


def _month_name(month: int) -> str:
    """Months since 1970-01 -> 'YYYY-MM'."""
    return str(np.datetime64(int(month), "M"))


def _month_bounds_ns(name: str) -> tuple[int, int]:
    """'YYYY-MM' -> [first ns of the month, first ns of the next month)."""
    m = np.datetime64(name, "M")
    return (int(m.astype("datetime64[ns]").astype(np.int64)),
            int((m + 1).astype("datetime64[ns]").astype(np.int64)))


def _to_ns(ts: TimestampLike) -> int:
    """A timestamp-like (str, datetime, pd.Timestamp; naive = UTC) -> epoch ns."""
    t = pd.Timestamp(ts)
    t = t.tz_localize("UTC") if t.tzinfo is None else t.tz_convert("UTC")
    return int(t.as_unit("ns").value)


class CandleStore:
    """Candles on disk, per timeframe and pair; see the module docstring for the layout."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    # ----------------------------------------------------------------------------- paths
    def series_dir(self, pair: str, timeframe: str) -> Path:
        """The series' folder, ``root/<timeframe>/pair=<PAIR-KEY>``. A series still in the
        old layout is moved there first (:meth:`migrate_series`), or, where the store cannot
        be changed, its old folder is returned."""
        timeframe_ms(timeframe)  # reject bad timeframes early, with the helpful message
        key = pair_to_key(pair)
        legacy = self.root / timeframe / key
        if legacy.is_dir():
            return self.migrate_series(pair, timeframe)
        return self.root / timeframe / f"{PAIR_PARTITION}={key}"

    def migrate_series(self, pair: str, timeframe: str) -> Path:
        """Move a series from the old layout (``root/<tf>/<PAIR-KEY>/``) to the hive one
        (``root/<tf>/pair=<PAIR-KEY>/``): one rename of its folder and of its outage record,
        under the series' write lock; returns the folder to use (the old one, with a warning,
        when the store cannot be changed). Both layouts holding the series is a
        :class:`CandleError` (nothing is moved)."""
        key = pair_to_key(pair)
        legacy = self.root / timeframe / key
        new = self.root / timeframe / f"{PAIR_PARTITION}={key}"
        try:
            with ExitStack() as stack:
                try:
                    stack.enter_context(self.lock(pair, timeframe))
                except RuntimeError:
                    pass  # this thread holds the series' lock already (a write under way)
                if not legacy.is_dir():
                    return new  # another process moved it meanwhile
                if new.exists():
                    raise CandleError(
                        f"{pair} {timeframe} is in the store twice: {legacy} (old layout) and "
                        f"{new}; keep one (move the month files of the other into it, then "
                        "delete it)")
                os.rename(legacy, new)
                old_record = new / LEGACY_OUTAGES_FILE
                if old_record.exists() and not (new / OUTAGES_FILE).exists():
                    os.rename(old_record, new / OUTAGES_FILE)
        except OSError as exc:
            log.warning("cannot move %s to the hive layout (%s): reading it where it is",
                        legacy, exc)
            return legacy
        log.info("store: moved %s to %s (hive layout)", legacy, new)
        return new

    def migrate(self) -> list[Path]:
        """Move every series still in the old layout to the hive one
        (:meth:`migrate_series`); returns the folders moved."""
        moved = []
        for s in self._series_list():
            legacy = self.root / s.timeframe / pair_to_key(s.pair)
            if legacy.is_dir():
                moved.append(self.migrate_series(s.pair, s.timeframe))
        return moved

    def dataset(self, timeframe: str):
        """Every stored pair at ``timeframe`` as one ``pyarrow.dataset.Dataset`` (hive
        partitioning: the ``pair`` column, e.g. ``BTC-USDT``), built from the month files
        only. Filter with ``ds.field("pair") == "BTC-USDT"``; ``.to_table()`` reads it."""
        import pyarrow.dataset as ds

        self.migrate()
        folder = self.root / timeframe
        files = sorted(str(f) for d in (folder.iterdir() if folder.is_dir() else [])
                       if d.is_dir() and d.name.startswith(f"{PAIR_PARTITION}=")
                       for f in d.iterdir() if _MONTH_FILE.match(f.name))
        part = ds.partitioning(pa.schema([(PAIR_PARTITION, pa.string())]), flavor="hive")
        return ds.dataset(files, schema=_SCHEMA.append(pa.field(PAIR_PARTITION, pa.string())),
                          format="parquet", partitioning=part, partition_base_dir=str(folder))

    def lock(self, pair: str, timeframe: str):
        """Context manager holding the series' write lock (waits while another process
        holds it). :meth:`write` and :meth:`record_outages` take it themselves; hold it
        around any other change of the series' folder (e.g. swapping it whole). Not
        reentrant."""
        key = f"{timeframe}-{pair_to_key(pair)}.lock"
        return exclusive_lock(lock_path(self.root, key), f"{pair} {timeframe} in {self.root}")

    def download_lock(self, pair: str, timeframe: str):
        """Async context manager held by a downloader for a whole pair: a second download
        of the series waits until the first is done (:mod:`data_pipeline.locks`)."""
        key = f"{timeframe}-{pair_to_key(pair)}.download.lock"
        return exclusive_lock_async(lock_path(self.root, key),
                                    f"{pair} {timeframe} in {self.root}")

    def reading(self, series: list[tuple[str, str]]):
        """Context manager for reading whole series ``[(pair, timeframe), ...]`` while no
        download writes them: their download locks are taken shared for the block (a
        download that starts meanwhile waits until it ends). Raises
        :class:`SeriesBusyError` naming the series a download is writing right now,
        before anything is read (:func:`data_pipeline.locks.shared_locks_or_busy`)."""
        from contextlib import contextmanager

        paths = {f"{p} {tf}": lock_path(self.root, f"{tf}-{pair_to_key(p)}.download.lock")
                 for p, tf in series}

        @contextmanager
        def hold():
            with shared_locks_or_busy(paths) as busy:
                if busy:
                    raise SeriesBusyError(
                        f"{', '.join(busy)} in the store at {self.root} "
                        f"{'is' if len(busy) == 1 else 'are'} being downloaded by another "
                        "tradelab process right now; a panel built now would hold a "
                        "half-written series: run it again when the download has finished")
                yield

        return hold()

    def _month_files(self, pair: str, timeframe: str, folder: Path | None = None
                     ) -> list[Path]:
        folder = folder if folder is not None else self.series_dir(pair, timeframe)
        if not folder.is_dir():
            return []
        return sorted(p for p in folder.iterdir() if _MONTH_FILE.match(p.name))

    # ------------------------------------------------------------------------- reading
    def _read_file(self, path: Path, columns: list[str] | None = None) -> pd.DataFrame:
        try:
            table = pq.read_table(path, columns=columns)
        except (OSError, pa.ArrowException) as exc:
            raise CandleError(
                f"{path}: cannot read this Parquet file ({exc}); it is corrupt or not a "
                "candle file: delete it and download or import that month again"
            ) from None
        want = list(columns or CANDLE_COLUMNS)
        missing = [c for c in want if c not in table.column_names]
        if missing:
            raise CandleError(f"{path}: missing column(s) {', '.join(missing)}")
        table = table.select(want)
        if table.num_rows and any(table.column(c).null_count for c in want):
            raise CandleError(f"{path}: contains null values")
        df = table.to_pandas()
        if "timestamp" in df:
            ts = df["timestamp"]
            if not isinstance(ts.dtype, pd.DatetimeTZDtype):
                raise CandleError(f"{path}: column 'timestamp' has type {ts.dtype}, expected "
                                  "a UTC timestamp")
            df["timestamp"] = ts.astype(TIMESTAMP_DTYPE)
        for c in want:
            if c != "timestamp":
                df[c] = df[c].astype(np.float64)
        return df

    def _read_month(self, path: Path, timeframe: str) -> pd.DataFrame:
        """Read and validate one month file; its rows must open in that month."""
        df = self._read_file(path)
        validate_candles(df, timeframe, source=str(path))
        if len(df):
            lo, hi = _month_bounds_ns(path.stem)
            ts = df["timestamp"].to_numpy(dtype="datetime64[ns]").view(np.int64)
            stray = np.flatnonzero((ts < lo) | (ts >= hi))
            if len(stray):
                i = int(stray[0])
                raise CandleError(f"{path}: row {i} (timestamp {df['timestamp'].iloc[i]}) does "
                                  f"not open in {path.stem}; the file was not written by "
                                  "this store")
        return df

    def _require_series(self, pair: str, timeframe: str) -> list[Path]:
        files = self._month_files(pair, timeframe)
        if files:
            return files
        have = [f"{s.pair} {s.timeframe}" for s in self._series_list()]
        listing = ", ".join(have) if have else "nothing yet"
        raise SeriesNotFoundError(
            f"the store at {self.root} has no {timeframe} candles for {pair}; it has: {listing}"
            " (download or import them first: tradelab data download / tradelab data import)"
        )

    def read(
        self,
        pair: str,
        timeframe: str,
        start: TimestampLike | None = None,
        end: TimestampLike | None = None,
    ) -> pd.DataFrame:
        """Candles of ``pair`` at ``timeframe`` with ``start <= timestamp < end``.

        ``start``/``end``: anything ``pd.Timestamp`` accepts (naive means UTC), or None for
        unbounded. Returns columns :data:`CANDLE_COLUMNS`, ``timestamp`` as
        ``datetime64[ns, UTC]``, values float64, a default RangeIndex; validated.
        Raises :class:`SeriesNotFoundError` (listing what the store has) for an unknown
        series, :class:`CandleError` naming the file for a corrupt or invalid file.
        """
        files = self._require_series(pair, timeframe)
        lo = None if start is None else _to_ns(start)
        hi = None if end is None else _to_ns(end)
        if lo is not None:
            first_month = str(np.datetime64(lo, "ns").astype("datetime64[M]"))
            files = [f for f in files if f.stem >= first_month]
        if hi is not None:
            last_month = str(np.datetime64(hi - 1, "ns").astype("datetime64[M]"))
            files = [f for f in files if f.stem <= last_month]
        parts = [self._read_month(f, timeframe) for f in files]
        if not parts:
            return empty_candles()
        df = pd.concat(parts, ignore_index=True) if len(parts) > 1 else parts[0]
        if lo is not None or hi is not None:
            t = df["timestamp"].to_numpy(dtype="datetime64[ns]").view(np.int64)
            keep = np.ones(len(df), dtype=bool)
            if lo is not None:
                keep &= t >= lo
            if hi is not None:
                keep &= t < hi
            df = df.loc[keep]
        # Each month file is valid and holds only its month, so the whole is sorted+unique.
        return df.reset_index(drop=True)

    def _timestamps(self, path: Path) -> np.ndarray:
        df = self._read_file(path, columns=["timestamp"])
        return df["timestamp"].to_numpy(dtype="datetime64[ns]").view(np.int64)

    def last_timestamp(self, pair: str, timeframe: str) -> pd.Timestamp | None:
        """Open time of the newest stored bar (UTC), or None if the series is empty."""
        for path in reversed(self._month_files(pair, timeframe)):
            ts = self._timestamps(path)
            if len(ts):
                return pd.Timestamp(int(ts.max()), unit="ns", tz="UTC")
        return None

    def _series_list(self) -> list[_Series]:
        out: list[_Series] = []
        if not self.root.is_dir():
            return out
        for tf_dir in self.root.iterdir():
            if not tf_dir.is_dir():
                continue  # e.g. a marker file such as SYNTHETIC.json
            try:
                timeframe_ms(tf_dir.name)
            except ValueError:
                continue
            for pair_dir in tf_dir.iterdir():
                # pair=BTC-USDT (hive layout) or BTC-USDT (the old layout, not moved yet)
                key = pair_dir.name.removeprefix(f"{PAIR_PARTITION}=")
                # ("pair=A=B-USDT", written before names were checked, reaches the warning
                # below: skipped silently, its candles would vanish without a word)
                if not pair_dir.is_dir() or "-" not in key:
                    continue
                if any(_MONTH_FILE.match(p.name) for p in pair_dir.iterdir()):
                    try:
                        pair = check_pair(key_to_pair(key))
                    except ValueError:  # written before pair names were checked
                        log.warning("%s: not a pair folder (names are BASE-QUOTE of letters "
                                    "and digits); skipped: rename or remove it", pair_dir)
                        continue
                    out.append(_Series(pair, tf_dir.name))
        return sorted(set(out), key=lambda s: (s.pair, timeframe_ms(s.timeframe)))

    def pairs(self, timeframe: str | None = None) -> list[str]:
        """Sorted pairs with stored candles (at ``timeframe``, or at any timeframe)."""
        return sorted({s.pair for s in self._series_list()
                       if timeframe is None or s.timeframe == timeframe})

    def timeframes(self, pair: str) -> list[str]:
        """Timeframes stored for ``pair``, shortest bar first."""
        pair = key_to_pair(pair_to_key(pair))
        return [s.timeframe for s in self._series_list() if s.pair == pair]

    def series_info(self, pair: str, timeframe: str, *, tolerate_errors: bool = False
                    ) -> SeriesInfo:
        """Range, row count and holes of one series (reads only the timestamp column).

        A month file that cannot be read raises :class:`CandleError` naming it, unless
        ``tolerate_errors``: then it is skipped and named in ``SeriesInfo.errors``.
        """
        files = self._require_series(pair, timeframe)
        errors: list[str] = []
        parts = []
        unreadable: list[tuple[int, int]] = []  # month bounds (ns) of files skipped
        for f in files:
            try:
                parts.append(self._timestamps(f))
            except CandleError as exc:
                if not tolerate_errors:
                    raise
                errors.append(str(exc))
                unreadable.append(_month_bounds_ns(f.stem))
        ts = np.concatenate(parts) if parts else np.empty(0, np.int64)
        bar = timeframe_ms(timeframe) * _NS_PER_MS
        pair = key_to_pair(pair_to_key(pair))
        if not len(ts):
            nat = pd.Timestamp("NaT")
            return SeriesInfo(pair, timeframe, nat, nat, 0, [], (), tuple(errors))
        d = np.diff(ts)
        holes = np.flatnonzero(d > bar)
        # A month that could not be read is not a hole: it is reported in errors instead.
        holes = np.array([i for i in holes if not any(
            lo < ts[i + 1] and ts[i] + bar < hi for lo, hi in unreadable)], dtype=np.int64)
        gaps = [
            (pd.Timestamp(int(ts[i] + bar), unit="ns", tz="UTC"),
             pd.Timestamp(int(ts[i + 1]), unit="ns", tz="UTC"),
             int(d[i] // bar - 1))
            for i in holes
        ]
        try:
            entries = read_outages(self.series_dir(pair, timeframe))
        except ValueError as exc:
            if not tolerate_errors:
                raise
            errors.append(str(exc))
            entries = []
        known = intervals(e for e in entries if verified(e))
        claimed = intervals(e for e in entries if not verified(e))
        confirmed = tuple(covered(int(ts[i] + bar), int(ts[i + 1]), known) for i in holes)
        legacy = tuple(not c and any(a < int(ts[i + 1]) and int(ts[i] + bar) < b
                                     for a, b in claimed)
                       for i, c in zip(holes, confirmed, strict=True))
        return SeriesInfo(
            pair=pair,
            timeframe=timeframe,
            first=pd.Timestamp(int(ts[0]), unit="ns", tz="UTC"),
            last=pd.Timestamp(int(ts[-1]), unit="ns", tz="UTC"),
            rows=len(ts),
            gaps=gaps,
            confirmed=confirmed,
            errors=tuple(errors),
            legacy=legacy,
        )

    def info(self) -> list[SeriesInfo]:
        """One :class:`SeriesInfo` per stored series, sorted by pair then bar size. A
        corrupt month file does not stop it: the series' ``errors`` name the file."""
        return [self.series_info(s.pair, s.timeframe, tolerate_errors=True)
                for s in self._series_list()]

    # ------------------------------------------------------------------------- outages
    def outages(self, pair: str, timeframe: str) -> list[tuple[pd.Timestamp, pd.Timestamp]]:
        """The verified outages of the series (holes the exchange answered it has no candles
        for, :mod:`data_pipeline.outages`), merged, as half-open (start, end) UTC
        timestamps. Unverified entries of older tradelab versions are left out."""
        entries = read_outages(self.series_dir(pair, timeframe))
        spans = intervals(e for e in entries if verified(e))
        return [(pd.Timestamp(a, unit="ns", tz="UTC"), pd.Timestamp(b, unit="ns", tz="UTC"))
                for a, b in spans]

    def record_outages(self, pair: str, timeframe: str,
                       gaps: Sequence[tuple[TimestampLike, TimestampLike, int]], source: str,
                       proofs: list[dict | None] | None = None,
                       rechecked: Sequence[tuple[TimestampLike, TimestampLike]] = ()) -> None:
        """Record holes ``(start, end, missing bars)`` as outages of ``source`` (an exchange
        id, or 'synthetic'), under the write lock.

        ``proofs[i]``: the evidence of gap i (:func:`data_pipeline.outages.evidence`), the
        exchange's answer that covers it; without it the entry is unverified (only the
        synthetic market records holes without a proof). ``rechecked``: (start, end) spans
        just asked about again: the entries overlapping them (all but synthetic ones) are
        replaced by ``gaps``. Nothing is written when the record would not change."""
        if not gaps and not rechecked:
            return
        folder = self.series_dir(pair, timeframe)
        bar = timeframe_ms(timeframe) * _NS_PER_MS
        proofs = list(proofs) if proofs is not None else [None] * len(gaps)
        new = [entry(_to_ns(a), _to_ns(b), bar, source, p)
               for (a, b, _), p in zip(gaps, proofs, strict=True)]
        drop = [(_to_ns(a), _to_ns(b)) for a, b in rechecked]
        with self.lock(pair, timeframe):
            old = read_outages(folder)
            merged = merge_entries(old, new, drop)
            if merged != old:
                folder.mkdir(parents=True, exist_ok=True)
                write_outages(folder, merged)

    # ------------------------------------------------------------------------- writing
    def write(
        self,
        pair: str,
        timeframe: str,
        candles: pd.DataFrame,
        *,
        overwrite: bool = False,
        synthetic: bool = False,
    ) -> int:
        """Validate ``candles`` and merge them into the series; return the number of new rows.

        ``candles``: columns :data:`CANDLE_COLUMNS` (extra ones dropped); ``timestamp`` as
        UTC datetimes, naive datetimes (taken as UTC) or epoch numbers (unit by magnitude).
        Rows must be sorted and unique; they may overlap stored rows or leave holes.
        A timestamp that is already stored must carry identical values, else
        :class:`CandleConflictError` unless ``overwrite=True`` (then the new values win).
        ``synthetic``: the candles come from the synthetic market (`tradelab data synth`
        records the series in ``SYNTHETIC.json`` first); exchange candles
        (``synthetic=False``) are refused for a series recorded as synthetic.
        Everything is checked before any file changes, so a failed write leaves the store
        untouched; months are then written oldest first, each atomically. The whole
        read-merge-replace holds the series' write lock (:meth:`lock`).
        """
        source = f"{pair} {timeframe}"
        folder = self.series_dir(pair, timeframe)
        new = normalize_candles(candles, source=source)
        validate_candles(new, timeframe, source=source)
        if new.empty:
            return 0
        new = new.reset_index(drop=True)
        with self.lock(pair, timeframe):
            if not synthetic:
                self._refuse_synthetic(pair, timeframe, folder)
            return self._merge_and_replace(pair, timeframe, folder, new, overwrite, source)

    def _refuse_synthetic(self, pair: str, timeframe: str, folder: Path) -> None:
        """Exchange candles must not go into a series of the synthetic market."""
        key = marker_key(key_to_pair(pair_to_key(pair)), timeframe)
        recipe = read_marker(self.root)["series"].get(key)
        if recipe is not None and not self._month_files(pair, timeframe, folder):
            # A label without candles: a synth run that failed (full disk) or was killed
            # before writing this series. Left in place it would label these exchange
            # candles, and every panel built from them, SYNTHETIC.
            if forget_series(self.root, key):
                log.warning("%s %s in the store at %s was recorded as synthetic but holds no "
                            "candles (a `tradelab data synth` that did not finish): dropped "
                            "that record; these candles are exchange data", pair, timeframe,
                            self.root)
            return
        if recipe is not None:
            what = ", ".join(f"{k} {recipe[k]}" for k in ("preset", "seed") if k in recipe)
            raise CandleError(
                f"{pair} {timeframe} in the store at {self.root} holds SYNTHETIC candles"
                f"{f' ({what})' if what else ''}; exchange candles cannot be mixed into it: "
                "use another --store for real data (or delete "
                f"{folder} and its entry in SYNTHETIC.json)")

    def _merge_and_replace(self, pair: str, timeframe: str, folder: Path, new: pd.DataFrame,
                           overwrite: bool, source: str) -> int:
        new_ts = new["timestamp"].to_numpy(dtype="datetime64[ns]").view(np.int64)
        months = _month_index(new_ts)
        # new is sorted, so each month is one contiguous slice.
        cuts = np.flatnonzero(np.diff(months)) + 1
        starts, stops = np.r_[0, cuts], np.r_[cuts, len(months)]
        existing = {p.stem: p for p in self._month_files(pair, timeframe, folder)}

        # Phase 1: build every merged month in memory; nothing is written yet.
        plan: list[tuple[Path, pd.DataFrame]] = []
        added = 0
        for a, b in zip(starts, stops, strict=True):
            month = _month_name(months[a])
            part = new.iloc[a:b]
            path = folder / f"{month}.parquet"
            if month in existing:
                old = self._read_month(existing[month], timeframe)
                merged, n_new, changed = _merge(old, part, overwrite, source)
                if n_new == 0 and not changed:
                    continue  # identical rows already stored: leave the file alone
            else:
                merged, n_new = part.reset_index(drop=True), len(part)
            validate_candles(merged, timeframe, source=f"{path} (after merge)")
            plan.append((path, merged))
            added += n_new

        # Phase 2: write, oldest month first, each file atomically.
        if not plan:
            return 0
        folder.mkdir(parents=True, exist_ok=True)
        _remove_stale_temp_files(folder)
        for path, merged in plan:
            _atomic_write_parquet(merged, path)
        log.debug("%s: wrote %d new rows in %d month file(s)", source, added, len(plan))
        return added


def _remove_stale_temp_files(folder: Path) -> None:
    """Delete the temp files a killed writer left: those of this process id (a previous
    process that had it) and of processes that no longer exist. Another live process's
    file is left alone (it may be writing it right now)."""
    me = os.getpid()
    for tmp in folder.glob("*.tmp"):
        m = _TMP_FILE.match(tmp.name)
        if m is None:
            continue  # not ours
        pid = int(m.group(1))
        if pid == me or not pid_alive(pid):
            tmp.unlink(missing_ok=True)
            log.debug("removed leftover temp file %s", tmp)


@dataclass(frozen=True)
class _Series:
    pair: str
    timeframe: str


def _merge(
    old: pd.DataFrame, new: pd.DataFrame, overwrite: bool, source: str
) -> tuple[pd.DataFrame, int, bool]:
    """Merge sorted-unique ``new`` into sorted-unique ``old``.

    Returns (merged frame, rows whose timestamp was not stored, whether stored values change).
    """
    if old.empty:
        return new.reset_index(drop=True), len(new), False
    old_ts = old["timestamp"].to_numpy(dtype="datetime64[ns]").view(np.int64)
    new_ts = new["timestamp"].to_numpy(dtype="datetime64[ns]").view(np.int64)
    pos = np.searchsorted(old_ts, new_ts)
    pos_c = np.minimum(pos, len(old_ts) - 1)
    dup = (pos < len(old_ts)) & (old_ts[pos_c] == new_ts)
    old_vals = old[list(VALUE_COLUMNS)].to_numpy()[pos_c[dup]]
    new_vals = new[list(VALUE_COLUMNS)].to_numpy()[dup]
    differs = (old_vals != new_vals).any(axis=1)
    if differs.any() and not overwrite:
        k = int(np.argmax(differs))
        idx = np.flatnonzero(dup)[k]
        ts = pd.Timestamp(int(new_ts[idx]), unit="ns", tz="UTC")
        diffs = ", ".join(
            f"{c} {old_vals[k, j]:g} -> {new_vals[k, j]:g}"
            for j, c in enumerate(VALUE_COLUMNS) if old_vals[k, j] != new_vals[k, j]
        )
        raise CandleConflictError(
            f"{source}: candle at {ts} is already stored with different values ({diffs}); "
            f"{int(differs.sum())} conflicting row(s). Nothing was written. Pass overwrite=True "
            "(CLI: --overwrite) to replace stored candles."
        )
    n_new = int((~dup).sum())
    if n_new == 0 and not differs.any():
        return old, 0, False
    if differs.any():
        drop = np.zeros(len(old_ts), dtype=bool)
        drop[pos_c[dup]] = True
        keep_old = old.loc[~drop]
        merged = pd.concat([keep_old, new], ignore_index=True)
    else:
        merged = pd.concat([old, new.loc[~dup]], ignore_index=True)
    merged = merged.sort_values("timestamp", kind="stable", ignore_index=True)
    return merged, n_new, bool(differs.any())


def _atomic_write_parquet(df: pd.DataFrame, path: Path) -> None:
    """Write ``df`` to ``path`` via a flushed temp file and ``os.replace``."""
    ts_ms = df["timestamp"].to_numpy(dtype="datetime64[ns]").view(np.int64) // _NS_PER_MS
    table = pa.Table.from_arrays(
        [pa.array(ts_ms, type=pa.int64()).cast(pa.timestamp("ms", tz="UTC"))]
        + [pa.array(df[c].to_numpy(dtype=np.float64)) for c in VALUE_COLUMNS],
        schema=_SCHEMA,
    )
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        with open(tmp, "wb") as fh:
            pq.write_table(table, fh, compression="zstd")
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
