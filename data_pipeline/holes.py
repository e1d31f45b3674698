"""Holes of a stored series, asked about at the exchange: filled, or proven outages.

A hole ``[a, b)`` lies between two stored candles: ``a`` is the open time of the first
missing bar, ``b`` the stored candle after it. Whether the exchange has candles there is
a fact only the exchange can give, so :func:`check_holes` asks it, one request per hole:
the first candle with ``a <= open <= b``. The answer decides:

- its first candle is ``b``: the exchange has nothing in ``[a, b)``; that is an outage,
  recorded with this answer as its evidence (:mod:`data_pipeline.outages`);
- its first candle ``f`` lies inside the hole: ``[a, f)`` is an outage (same evidence) and
  ``[f, b)`` is fetched and stored; the holes left inside it (the exchange's own gaps, or
  pages a fault cut short) are asked about the same way in the next round;
- it is empty: no proof of anything (candle ``b`` exists, so an empty page is a fault), the
  hole stays unchecked and is asked about again later; nothing is recorded.

A download's window edges, another process's window or a resumed download therefore never
become outages: only answers do. Old verdicts of a hole asked about again (entries of older
tradelab versions without evidence, or a verified one that ``tradelab data repair`` checks
again) are replaced by the new answer.

Times are epoch milliseconds (UTC) at this module's interface, like the downloader's;
candles are ``[open_ms, o, h, l, c, v]`` rows.

See docs/download.md.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from data_pipeline.ordered_writer import candles_frame
from data_pipeline.outages import evidence, missing_runs
from data_pipeline.timeframes import timeframe_ms

log = logging.getLogger(__name__)

_NS_PER_MS = 1_000_000
ROUNDS = 4  # asking about the holes left inside a filled hole: at most this many rounds

# (w_start_ms, w_end_ms) -> (N, 6) candles of that window (all of them, retried)
Fetch = Callable[[int, int], Awaitable[np.ndarray]]
# (a_ms, b_ms) -> the first candle with a <= open <= b, as a (0 or 1, 6) array
FirstCandle = Callable[[int, int], Awaitable[np.ndarray]]


@dataclass
class HoleCheck:
    """What :func:`check_holes` did.

    holes: holes asked about. rows_added: candles stored into them. outages: the holes (or
    parts) the exchange answered it has no candles for, now recorded, as (start, end,
    missing bars). unanswered: holes (or parts) still unchecked after the rounds (an empty
    answer or a failed request): rerun to ask again. error: the first failure.
    """

    holes: int = 0
    rows_added: int = 0
    outages: list[tuple[pd.Timestamp, pd.Timestamp, int]] = field(default_factory=list)
    unanswered: int = 0
    error: BaseException | None = None


def holes_to_check(info: Any, start_ms: int | None = None, end_ms: int | None = None,
                   everything: bool = False) -> list[tuple[int, int]]:
    """The holes ``(a_ms, b_ms)`` of a :class:`~data_pipeline.store.SeriesInfo` to ask
    about: unconfirmed ones overlapping ``[start_ms, end_ms)`` (whole, not clipped: a hole
    is checked from stored candle to stored candle), and those an older tradelab recorded as
    outages without evidence, wherever they are. ``everything``: every hole, verified or
    not (``tradelab data repair``)."""
    out = []
    n = len(info.gaps)
    confirmed = list(info.confirmed) + [False] * (n - len(info.confirmed))
    legacy = list(info.legacy) + [False] * (n - len(info.legacy))
    for (a, b, _), ok, old in zip(info.gaps, confirmed, legacy, strict=True):
        a_ms, b_ms = int(a.value // _NS_PER_MS), int(b.value // _NS_PER_MS)
        inside = (start_ms is None or b_ms > start_ms) and (end_ms is None or a_ms < end_ms)
        if everything or old or (not ok and inside):
            out.append((a_ms, b_ms))
    return out


async def check_holes(store: Any, pair: str, timeframe: str, holes: list[tuple[int, int]],
                      first_candle: FirstCandle, fetch: Fetch, concurrency: int, limit: int,
                      source: str) -> HoleCheck:
    """Ask the exchange about every hole ``(a_ms, b_ms)`` (see the module docstring): store
    the candles it has, record the outages its answers prove.

    Args:
        store: a :class:`~data_pipeline.store.CandleStore`.
        first_candle: coroutine giving the first candle with ``a <= open <= b`` (one
            request, retried by the caller).
        fetch: coroutine giving all candles of a window ``[a, b)`` (retried by the caller).
        concurrency: requests in flight at once. limit: bars per window.
        source: the exchange id recorded with the outages.
    """
    bar = timeframe_ms(timeframe)
    result = HoleCheck(holes=len(holes))
    if not holes:
        return result
    log.info("%s: asking %s about %d hole(s) (%d bars)", pair, source, len(holes),
             sum((b - a) // bar for a, b in holes))
    sem = asyncio.Semaphore(max(1, concurrency))

    async def limited(coro_fn: Fetch, *args: int) -> np.ndarray:
        async with sem:
            return await coro_fn(*args)

    todo = list(holes)
    rechecked = [(_ts(a), _ts(b)) for a, b in holes]  # their old verdicts are replaced
    for _ in range(ROUNDS):
        if not todo:
            break
        answers = await asyncio.gather(*(limited(first_candle, a, b) for a, b in todo),
                                       return_exceptions=True)
        proven: list[tuple[pd.Timestamp, pd.Timestamp, int]] = []
        proofs: list[dict] = []
        fill: list[tuple[int, int]] = []
        again: list[tuple[int, int]] = []
        for (a, b), ans in zip(todo, answers, strict=True):
            if isinstance(ans, BaseException):
                result.error = result.error or ans
                result.unanswered += 1
                continue
            if not len(ans):  # candle b exists: an empty answer is a fault, proves nothing
                again.append((a, b))
                continue
            first = int(ans[0, 0])
            if first > a:  # "nothing from a up to first" is this answer's fact
                proven.append((_ts(a), _ts(min(first, b)), (min(first, b) - a) // bar))
                proofs.append(evidence(a * _NS_PER_MS, b * _NS_PER_MS, first * _NS_PER_MS))
            if first < b:
                fill.append((first, b))
        # Recorded at once: a kill later in this check loses no verdict.
        await asyncio.to_thread(store.record_outages, pair, timeframe, proven, source,
                                proofs, rechecked)
        rechecked = []
        result.outages += proven
        todo = again
        if not fill:
            continue
        windows = [(w, min(w + limit * bar, b)) for a, b in fill
                   for w in range(a, b, limit * bar)]
        got = await asyncio.gather(*(limited(fetch, w0, w1) for w0, w1 in windows),
                                   return_exceptions=True)
        failed = [w for w, ans in zip(windows, got, strict=True)
                  if isinstance(ans, BaseException)]
        for ans in got:
            if isinstance(ans, BaseException):
                result.error = result.error or ans
        chunks = [ans for ans in got if not isinstance(ans, BaseException) and len(ans)]
        if chunks:
            rows = np.concatenate(chunks)
            rows = rows[np.argsort(rows[:, 0], kind="stable")]
            result.rows_added += await asyncio.to_thread(store.write, pair, timeframe,
                                                         candles_frame(rows))
            present = rows[:, 0].astype(np.int64) * _NS_PER_MS
        else:
            present = np.empty(0, np.int64)
        # What is still missing inside the filled parts is asked about next round; the
        # runs are bounded by a candle just stored or by b, so each has its candle after.
        for a, b in fill:
            for x, y in missing_runs(a * _NS_PER_MS, b * _NS_PER_MS, bar * _NS_PER_MS,
                                     present):
                x_ms, y_ms = x // _NS_PER_MS, y // _NS_PER_MS
                if any(w0 < y_ms and x_ms < w1 for w0, w1 in failed):
                    result.unanswered += 1  # its window failed: leave it for a rerun
                else:
                    todo.append((x_ms, y_ms))
    result.unanswered += len(todo)
    if result.rows_added:
        log.warning("%s: stored %d candles into holes that %s does have", pair,
                    result.rows_added, source)
    if todo:
        log.warning("%s: %s gave no usable answer about %d hole(s); they stay unchecked "
                    "(rerun to ask again)", pair, source, len(todo))
    return result


def _ts(ms_value: int) -> pd.Timestamp:
    return pd.Timestamp(int(ms_value), unit="ms", tz="UTC")
