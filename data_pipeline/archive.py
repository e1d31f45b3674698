"""Candle history from Binance's public bulk archive (data.binance.vision).

Layout (``base_url`` defaults to https://data.binance.vision)::

    <base>/data/spot/monthly/klines/<SYMBOL>/<tf>/<SYMBOL>-<tf>-<YYYY>-<MM>.zip
    <base>/data/spot/monthly/klines/<SYMBOL>/<tf>/<SYMBOL>-<tf>-<YYYY>-<MM>.zip.CHECKSUM

Each zip holds one headerless CSV (some files have a header row) with columns
open_time, open, high, low, close, volume, close_time, quote_volume, trades,
taker_buy_base, taker_buy_quote, ignore; times are epoch milliseconds, microseconds in
files from 2025 on. The CHECKSUM file is ``<sha256 hex>  <zip name>``.

Every zip is verified against its checksum before anything from it is parsed: a mismatch
raises :class:`ArchiveChecksumError` and nothing of that month (or later) is stored.
Months are fetched a few at a time and written in time order through the same ordered
writer as the API path, so an interrupted run leaves a gap-free prefix. A month not (yet)
published (404) before any data is taken as "not listed yet"; after data it ends the
archive part and the API path tops up the rest.

See docs/download.md.
"""

from __future__ import annotations

import asyncio
import hashlib
import io
import logging
import zipfile
from typing import Any

import numpy as np
import pandas as pd

from data_pipeline.errors import DataError
from data_pipeline.exchange import ExchangeConfig
from data_pipeline.ordered_writer import OrderedWriter, candles_frame
from data_pipeline.pairs import market_id
from data_pipeline.timeframes import timeframe_ms

log = logging.getLogger(__name__)


class ArchiveError(DataError):
    """An archive file could not be fetched or parsed."""


class ArchiveChecksumError(ArchiveError):
    """A zip's SHA-256 differs from its published CHECKSUM."""


def month_url(base_url: str, pair: str, timeframe: str, year: int, month: int) -> str:
    """URL of the monthly kline zip of ``pair`` (e.g. 'BTC/USDT') at ``timeframe``."""
    sym = market_id(pair)
    return (f"{base_url.rstrip('/')}/data/spot/monthly/klines/{sym}/{timeframe}/"
            f"{sym}-{timeframe}-{year:04d}-{month:02d}.zip")


def verify_checksum(blob: bytes, checksum_text: str, name: str) -> None:
    """Raise :class:`ArchiveChecksumError` unless sha256(blob) matches the CHECKSUM text."""
    parts = checksum_text.split()
    if not parts or len(parts[0]) != 64:
        raise ArchiveChecksumError(f"{name}.CHECKSUM is not '<sha256>  <file>': "
                                   f"{checksum_text[:80]!r}")
    want, got = parts[0].lower(), hashlib.sha256(blob).hexdigest()
    if len(parts) > 1 and parts[1].lstrip("*") != name:
        raise ArchiveChecksumError(f"{name}.CHECKSUM names another file: {parts[1]!r}")
    if want != got:
        raise ArchiveChecksumError(
            f"{name}: SHA-256 {got} does not match the published checksum {want}; the "
            "download is corrupt or was tampered with. Nothing from it was stored; rerun to "
            "fetch it again."
        )


def parse_kline_zip(blob: bytes, name: str) -> np.ndarray:
    """A verified monthly zip -> (N, 6) float64 [open_ms, o, h, l, c, v], sorted.

    Accepts a header row or none, millisecond or microsecond open times.
    """
    try:
        with zipfile.ZipFile(io.BytesIO(blob)) as zf:
            members = [m for m in zf.namelist() if m.lower().endswith(".csv")]
            if len(members) != 1:
                raise ArchiveError(f"{name}: expected one CSV inside, found {zf.namelist()}")
            raw = zf.read(members[0])
    except zipfile.BadZipFile as exc:
        raise ArchiveError(f"{name}: not a valid zip file ({exc})") from exc
    if not raw.strip():
        return np.empty((0, 6))
    first = raw.split(b"\n", 1)[0].split(b",", 1)[0].strip()
    header = 0 if not first.lstrip(b"-").isdigit() else None
    try:
        df = pd.read_csv(io.BytesIO(raw), header=header, usecols=range(6))
    except (ValueError, pd.errors.ParserError) as exc:
        raise ArchiveError(f"{name}: cannot parse the CSV ({exc})") from exc
    try:
        rows = df.to_numpy(dtype=np.float64)
    except ValueError as exc:
        raise ArchiveError(f"{name}: non-numeric values in the CSV ({exc})") from exc
    ts = df.iloc[:, 0].to_numpy(dtype=np.int64)
    ts = np.where(ts >= 10**14, ts // 1000, ts)  # microseconds (2025+ files) -> ms
    rows[:, 0] = ts
    return rows


async def _get(session: Any, url: str, proxy: str | None, retries: int = 3) -> bytes | None:
    """GET ``url``: bytes, or None for 404. Transient errors are retried a few times."""
    import aiohttp

    for attempt in range(retries + 1):
        try:
            async with session.get(url, proxy=proxy) as resp:
                if resp.status == 404:
                    return None
                if resp.status >= 500 or resp.status == 429:
                    raise aiohttp.ClientResponseError(resp.request_info, (), status=resp.status,
                                                      message=resp.reason or "")
                if resp.status != 200:
                    raise ArchiveError(f"GET {url} answered HTTP {resp.status}")
                return await resp.read()
        except (TimeoutError, aiohttp.ClientError) as exc:
            if attempt == retries:
                raise ArchiveError(f"GET {url} failed {retries + 1} times: "
                                   f"{type(exc).__name__}: {exc}") from exc
            await asyncio.sleep(min(10.0, 0.5 * 2**attempt))
    return None  # pragma: no cover


def _months(start_ms: int, end_ms: int) -> list[tuple[int, int, int, int]]:
    """(year, month, month_start_ms, month_end_ms) of every month overlapping [start, end)."""
    t = pd.Timestamp(start_ms, unit="ms", tz="UTC")
    m = pd.Timestamp(year=t.year, month=t.month, day=1, tz="UTC")
    out = []
    while int(m.value // 1_000_000) < end_ms:
        nxt = m + pd.offsets.MonthBegin(1)
        out.append((m.year, m.month, int(m.value // 1_000_000), int(nxt.value // 1_000_000)))
        m = nxt
    return out


async def download_pair_archive(exchange_cfg: ExchangeConfig, store: Any, pair: str, cfg: Any,
                                now_ms: int, report: Any, progress: Any = None) -> Any:
    """Store the archived months of ``pair`` in ``[since, until)`` not stored yet.

    ``cfg`` is a :class:`~data_pipeline.download.DownloadConfig`; updates ``report``
    (archive_rows, rows_added, gap_list; status 'failed' with a message on a checksum
    mismatch or a broken file, after storing the months before it).
    """
    import aiohttp

    from data_pipeline.validate import validate_candles

    bar = timeframe_ms(cfg.timeframe)
    end = min(-(-cfg.until_ms(now_ms) // bar) * bar, (now_ms // bar) * bar)
    start = -(-cfg.since_ms // bar) * bar
    last = store.last_timestamp(pair, cfg.timeframe)
    prev_last = None if last is None else int(last.value // 1_000_000)
    if prev_last is not None:
        start = max(start, prev_last + bar)
    if start >= end:
        return report
    months = _months(start, end)
    writer = OrderedWriter(store, pair, cfg.timeframe, cfg.write_every_rows, prev_last)
    timeout = aiohttp.ClientTimeout(total=max(60.0, exchange_cfg.timeout_ms / 1000 * 10),
                                    sock_read=exchange_cfg.timeout_ms / 1000)
    bar_ui = progress(pair, "month", len(months)) if progress else None
    failure: list[tuple[int, BaseException]] = []
    state = {"stop": False}
    slots = iter(range(len(months)))

    async with aiohttp.ClientSession(timeout=timeout) as session:
        async def fetch_month(i: int) -> np.ndarray | None:
            year, month, m_start, m_end = months[i]
            url = month_url(cfg.archive_url, pair, cfg.timeframe, year, month)
            name = url.rsplit("/", 1)[-1]
            blob = await _get(session, url, exchange_cfg.proxy)
            report.requests += 1
            if blob is None:
                return None
            checksum = await _get(session, url + ".CHECKSUM", exchange_cfg.proxy)
            report.requests += 1
            if checksum is None:
                raise ArchiveChecksumError(f"{name}: no CHECKSUM file published at "
                                           f"{url}.CHECKSUM; refusing an unverified file")
            verify_checksum(blob, checksum.decode("ascii", "replace"), name)
            rows = await asyncio.to_thread(parse_kline_zip, blob, name)
            ts = rows[:, 0]
            rows = rows[(ts >= max(start, m_start)) & (ts < min(end, m_end))]
            # Same validation as the store, but naming the archive file.
            validate_candles(candles_frame(rows), cfg.timeframe, source=url)
            return rows

        async def worker() -> None:
            for i in slots:  # in month order
                if state["stop"] or writer.closed_at is not None:
                    return
                try:
                    rows = await fetch_month(i)
                    await writer.put(i, rows)
                except Exception as exc:  # noqa: BLE001 - stop all workers, keep the prefix
                    failure.append((i, exc))
                    state["stop"] = True
                    return
                if bar_ui is not None:
                    bar_ui.update(1)

        try:
            await asyncio.gather(*(worker() for _ in range(min(cfg.archive_concurrency,
                                                               len(months)))))
            await writer.flush()
        finally:
            if bar_ui is not None:
                bar_ui.close()
    if writer.closed_at is not None:
        y, m = months[writer.closed_at][:2]
        log.info("%s: the archive has no %04d-%02d; from there on the API tops up", pair, y, m)
    if report.first is None and writer.first_ms is not None:
        report.first = pd.Timestamp(writer.first_ms, unit="ms", tz="UTC")
    report.archive_rows += writer.rows_added
    report.rows_added += writer.rows_added
    report.gap_list += writer.gaps
    # A broken month after the archive already ended (a missing month) does not matter.
    failure = [(i, e) for i, e in failure if writer.closed_at is None or i < writer.closed_at]
    if failure:
        exc = min(failure, key=lambda f: f[0])[1]
        report.status = "failed"
        report.message = f"{type(exc).__name__}: {exc}"
    return report


