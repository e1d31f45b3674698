"""The contiguous-prefix candle writer shared by the API downloader
(:mod:`data_pipeline.download`) and the bulk-archive downloader (:mod:`data_pipeline.archive`).

Both fetch windows (or months) concurrently, so they finish out of order; the store must
only ever hold a gap-free prefix of the history, so that an interrupted run resumes from
the last stored candle. :class:`OrderedWriter` collects finished chunks and writes the
contiguous prefix only. Candles are ``[open_ms, o, h, l, c, v]`` rows, epoch milliseconds
(UTC).

See docs/download.md.
"""

from __future__ import annotations

import asyncio
from typing import Any

import numpy as np
import pandas as pd

from data_pipeline.timeframes import timeframe_ms


def utc_timestamp(ms_value: int) -> pd.Timestamp:
    """Epoch milliseconds -> a UTC :class:`pandas.Timestamp`."""
    return pd.Timestamp(int(ms_value), unit="ms", tz="UTC")


def candles_frame(rows: np.ndarray) -> pd.DataFrame:
    """(N, 6) float64 array [open_ms, o, h, l, c, v] -> a candle DataFrame."""
    df = pd.DataFrame(rows[:, 1:6], columns=["open", "high", "low", "close", "volume"])
    df.insert(0, "timestamp",
              pd.to_datetime(rows[:, 0].astype(np.int64), unit="ms", utc=True).as_unit("ns"))
    return df


class OrderedWriter:
    """Collects chunks that finish out of order and writes only the contiguous prefix.

    Chunk ``i`` covers grid slot ``i``; ``put(i, rows)`` stores it and writes, in slot
    order, every chunk whose predecessors are all done, once ``write_every_rows`` rows have
    accumulated (``flush()`` writes the rest of the prefix). ``put(i, None)`` says the
    source has no file for slot i: before any data (a later listing) that is an empty
    chunk; after data it closes the writer at ``closed_at = i`` (nothing from slot i on is
    written), so a missing piece never becomes a hole that a resume would skip. Holes
    found between consecutive candles are recorded in ``gaps``. Writes are serialised and
    run in a worker thread so the event loop keeps requests flowing.

    With ``reverse=True`` (a backfill) slot 0 is the newest window and "prefix" means the
    run of windows adjacent to the stored history, growing backwards in time.
    """

    def __init__(self, store: Any, pair: str, timeframe: str, write_every_rows: int,
                 prev_last_ms: int | None, reverse: bool = False) -> None:
        self.store, self.pair, self.timeframe = store, pair, timeframe
        self.bar = timeframe_ms(timeframe)
        self.every = write_every_rows
        self.done: dict[int, np.ndarray | None] = {}  # None: no file for the slot (put)
        self.next_slot = 0
        self.pending: list[np.ndarray] = []
        self.pending_rows = 0
        self.rows_added = 0
        # forward: the newest candle so far; reverse (backfill, slot 0 = newest window):
        # the oldest candle so far.
        self.prev_ms = prev_last_ms
        self.reverse = reverse
        self.first_ms: int | None = None
        self.gaps: list[tuple[pd.Timestamp, pd.Timestamp, int]] = []
        self.closed_at: int | None = None
        self._lock = asyncio.Lock()

    def _account(self, rows: np.ndarray) -> None:
        if not len(rows):
            return
        ts = rows[:, 0].astype(np.int64)
        self.first_ms = int(ts[0]) if self.first_ms is None else min(self.first_ms, int(ts[0]))
        if self.prev_ms is None:
            joined = ts
        elif self.reverse:
            joined = np.concatenate((ts, [self.prev_ms]))
        else:
            joined = np.concatenate(([self.prev_ms], ts))
        d = np.diff(joined)
        for i in np.flatnonzero(d > self.bar):  # holes only: a handful per history
            self.gaps.append((utc_timestamp(joined[i] + self.bar),
                              utc_timestamp(joined[i + 1]), int(d[i] // self.bar - 1)))
        self.prev_ms = int(ts[0] if self.reverse else ts[-1])

    async def put(self, slot: int, rows: np.ndarray | None) -> None:
        self.done[slot] = rows
        if not self._lock.locked():  # else the running drain picks it up after its write
            await self._drain(final=False)

    async def flush(self) -> None:
        await self._drain(final=True)

    async def _drain(self, final: bool) -> None:
        async with self._lock:
            while True:
                while self.closed_at is None and self.next_slot in self.done:
                    rows = self.done.pop(self.next_slot)
                    if rows is None:
                        if self.prev_ms is not None:
                            self.closed_at = self.next_slot
                            break
                        rows = np.empty((0, 6))
                    self.next_slot += 1
                    if len(rows):
                        self._account(rows)
                        self.pending.append(rows)
                        self.pending_rows += len(rows)
                if not self.pending or not (final or self.pending_rows >= self.every):
                    return
                chunks = self.pending[::-1] if self.reverse else self.pending
                df = candles_frame(np.concatenate(chunks))
                self.pending, self.pending_rows = [], 0
                self.rows_added += await asyncio.to_thread(
                    self.store.write, self.pair, self.timeframe, df)
                # chunks that finished during the write are collected on the next pass
