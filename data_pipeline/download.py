"""Download candle history through ccxt's async API into the :class:`CandleStore`.

For each pair (one after the other, sharing one exchange object and its rate limiter): check
that the exchange lists it; fetch ``[since, until)`` by bar open time, after the newest
stored candle and before the still-open one (resumable, incremental, backfilling older
history newest window first), as a precomputed grid of ``limit``-bar windows fetched by
``concurrency`` workers under ccxt's throttler, transient errors retried with bounded
back-off; write only the contiguous completed prefix, so an interrupted run leaves a
gap-free store; ask the exchange once more about every hole (:mod:`data_pipeline.holes`)
and record only the outages its answer proves (:mod:`data_pipeline.outages`). Each pair's
download holds the series' download lock, so two downloads of one series never interleave.

Times are epoch milliseconds (UTC) internally; candles are ``[open_ms, o, h, l, c, v]``.
docs/download.md ("How it works") is the reference."""

from __future__ import annotations

import asyncio
import difflib
import logging
import random
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import pandas as pd

from data_pipeline.errors import (
    ConfigError,
    DataError,
    check_at_least,
    check_field_types,
    reject_unknown_keys,
)
from data_pipeline.exchange import ExchangeConfig, make_exchange
from data_pipeline.ordered_writer import OrderedWriter, utc_timestamp
from data_pipeline.pairs import PAPER_PAIRS, check_pairs
from data_pipeline.timeframes import timeframe_ms

log = logging.getLogger(__name__)

PAPER_SINCE = "2017-08-17"
PAPER_UNTIL = "2022-02-12"


class Progress(Protocol):
    """What a progress bar must offer (tqdm does)."""

    def update(self, n: int = 1) -> Any: ...

    def close(self) -> Any: ...


# (pair, unit, total) -> a progress bar; None = no progress display.
ProgressFactory = Callable[[str, str, int], Progress]


class DownloadError(DataError):
    """A request kept failing after all retries, or the exchange answered nonsense."""


@dataclass
class DownloadConfig:
    """What to download and how hard to push.

    Attributes:
        pairs: unified symbols such as 'BTC/USDT'.
        since: first bar open time (inclusive), a date/time string (UTC).
        until: end (exclusive) as a date/time string, or 'now' (all closed candles).
        timeframe: bar size, e.g. '1m'.
        source: 'api' (ccxt only) or 'archive' (bulk archive, then topped up by ccxt).
        limit: candles per request (Binance's maximum is 1000).
        concurrency: requests of one pair in flight at once (ccxt still rate-limits them).
        max_retries: retries per request before the pair is given up (partial data kept).
        backoff_base_s, backoff_max_s: back-off delay is
            ``min(backoff_max_s, backoff_base_s * 2**attempt)`` times a jitter in [0.5, 1].
        write_every_rows: rows buffered before a store write (bounds what a kill loses).
        archive_url: base URL of the Binance bulk archive (``--source archive``).
        archive_concurrency: monthly files downloaded at once.
    """

    pairs: tuple[str, ...] = PAPER_PAIRS
    since: str = PAPER_SINCE
    until: str = PAPER_UNTIL
    timeframe: str = "1m"
    source: str = "api"
    limit: int = 1000
    concurrency: int = 16
    max_retries: int = 6
    backoff_base_s: float = 0.5
    backoff_max_s: float = 30.0
    write_every_rows: int = 50_000
    archive_url: str = "https://data.binance.vision"
    archive_concurrency: int = 4

    def __post_init__(self) -> None:
        import datetime as dt

        for name in ("since", "until"):  # TOML date literals (since = 2017-08-17)
            if isinstance(getattr(self, name), dt.date):
                setattr(self, name, getattr(self, name).isoformat())
        if isinstance(self.pairs, str):
            self.pairs = tuple(p.strip() for p in self.pairs.split(",") if p.strip())
        check_field_types(self, "download")  # wrong types and NaN/inf name the key
        self.pairs = tuple(self.pairs)
        if not self.pairs:
            raise ConfigError("no pairs to download: give --pairs BTC/USDT,ETH/USDT")
        timeframe_ms(self.timeframe)
        if self.source not in ("api", "archive"):
            raise ConfigError(f"source must be 'api' or 'archive', got {self.source!r}")
        check_at_least(self, "download", 1, "limit", "concurrency", "write_every_rows",
                       "archive_concurrency")
        check_at_least(self, "download", 0, "max_retries", "backoff_base_s", "backoff_max_s")
        # 'BTCUSDT', 'BTC-USDT', nan in a TOML list -> a clear error naming the key; 'btc/usdt'
        # is BTC/USDT (what the exchange lists), and a pair given twice is refused.
        self.pairs = check_pairs(self.pairs, "download.pairs")
        # parse now: a bad date fails before any request
        if str(self.until).strip().lower() != "now" and self.until_ms(0) <= self.since_ms:
            raise ConfigError(f"--until {self.until} is not after --since {self.since}")

    @property
    def since_ms(self) -> int:
        return parse_time_ms(self.since, "since")

    def until_ms(self, now_ms: int) -> int:
        if str(self.until).strip().lower() == "now":
            return now_ms
        return parse_time_ms(self.until, "until")

    @classmethod
    def from_mapping(cls, table: dict[str, Any], where: str = "[download]") -> DownloadConfig:
        reject_unknown_keys(cls, table, where)
        return cls(**table)


def parse_time_ms(value: str, what: str) -> int:
    """'2017-08-17' or '2021-01-01T12:00' (UTC unless an offset is given) -> epoch ms."""
    try:
        ts = pd.Timestamp(value)
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"--{what} {value!r} is not a date such as 2017-08-17 or "
                          f"2021-03-15T12:00") from exc
    if ts is pd.NaT:
        raise ConfigError(f"--{what} {value!r} is not a date such as 2017-08-17")
    ts = ts.tz_localize("UTC") if ts.tzinfo is None else ts.tz_convert("UTC")
    return int(ts.value // 1_000_000)


@dataclass
class PairReport:
    """Outcome for one pair.

    status: 'ok' (new rows stored), 'up-to-date' (nothing new), 'skipped' (not listed),
    'failed' (gave up; what was stored is a valid prefix, rerun to resume).
    gaps / missing_bars: holes in the newly covered range (including the join with what
    was stored before): number of holes and bars missing in them.
    first / last: first new candle, newest stored candle (open times, UTC).
    holes_checked / holes_filled: holes asked about at the exchange (:mod:`data_pipeline.holes`),
    and the candles stored into them (rows the store lacked although the exchange has them).
    outages_found: holes (or parts) the exchange's answers proved outages.
    holes_unanswered: holes still unchecked (an empty answer or a failed request).
    """

    pair: str
    status: str = "ok"
    rows_added: int = 0
    archive_rows: int = 0
    requests: int = 0
    retries: int = 0
    gaps: int = 0
    missing_bars: int = 0
    first: pd.Timestamp | None = None
    last: pd.Timestamp | None = None
    message: str = ""
    gap_list: list[tuple[pd.Timestamp, pd.Timestamp, int]] = field(default_factory=list)
    holes_checked: int = 0
    holes_filled: int = 0
    outages_found: int = 0
    holes_unanswered: int = 0


@dataclass
class _Ctx:
    exchange: Any
    cfg: DownloadConfig
    report: PairReport
    stop: bool = False


# ccxt's OperationFailed = "not your fault, try again": NetworkError (RequestTimeout,
# RateLimitExceeded, DDoSProtection, ExchangeNotAvailable, OnMaintenance) and BadResponse
# (e.g. truncated JSON). ExchangeError (bad symbol, bad parameters) is not retried.
RETRYABLE_NAMES = ("OperationFailed",)


def _retryable(ccxt_mod: Any) -> tuple[type[BaseException], ...]:
    if not hasattr(ccxt_mod, "OperationFailed"):  # older ccxt 4.x
        return (ccxt_mod.NetworkError, ccxt_mod.BadResponse)
    return tuple(getattr(ccxt_mod, n) for n in RETRYABLE_NAMES)


async def _pause_for_retry_after(exchange: Any) -> None:
    wait = getattr(exchange, "retry_after_until", 0.0) - time.time()
    if wait > 0:
        await asyncio.sleep(wait)


async def fetch_window(ctx: _Ctx, pair: str, since_ms: int, end_ms: int | None,
                       limit: int) -> np.ndarray:
    """Candles of ``pair`` with ``since_ms <= open < end_ms`` (at most ``limit``), retried.

    ``end_ms=None`` asks for the first ``limit`` candles from ``since_ms`` on, however late.

    Returns an (N, 6) float64 array sorted by open time. Raises :class:`DownloadError` when
    the retries are exhausted or the answer is malformed.
    """
    import ccxt.async_support as ccxt_async

    retryable = _retryable(ccxt_async)
    cfg = ctx.cfg
    for attempt in range(cfg.max_retries + 1):
        await _pause_for_retry_after(ctx.exchange)
        ctx.report.requests += 1
        try:
            params = {} if end_ms is None else {"until": end_ms - 1}  # Binance: inclusive
            raw = await ctx.exchange.fetch_ohlcv(pair, cfg.timeframe, since=since_ms,
                                                 limit=limit, params=params)
            return _check_rows(raw, pair, since_ms, end_ms, ctx.exchange.id)
        except retryable as exc:
            if attempt == cfg.max_retries:
                # No pair in the text: the report and the log line name it already.
                raise DownloadError(
                    f"the request for candles from {utc_timestamp(since_ms)} failed after "
                    f"{cfg.max_retries + 1} attempt(s), last error {type(exc).__name__}: "
                    f"{_one_line(exc)[:200]}. What was stored is kept; rerun to resume."
                ) from exc
            ctx.report.retries += 1
            delay = min(cfg.backoff_max_s, cfg.backoff_base_s * 2**attempt)
            delay *= random.uniform(0.5, 1.0)
            delay = max(delay, getattr(ctx.exchange, "retry_after_until", 0.0) - time.time())
            log.debug("%s: %s (%s), retry %d in %.2f s", pair, type(exc).__name__,
                      str(exc)[:120], attempt + 1, delay)
            await asyncio.sleep(delay)
    raise AssertionError("unreachable")  # pragma: no cover


async def fetch_full_window(ctx: _Ctx, pair: str, w_start: int, w_end: int) -> np.ndarray:
    """All candles in ``[w_start, w_end)``, even from an exchange that returns fewer per
    request than asked for (many cap below Binance's 1000): while the answer stops short of
    the window's end, ask again from after its last candle. An empty follow-up means a real
    hole (or the end of the history), so a hole costs at most one extra request."""
    bar = timeframe_ms(ctx.cfg.timeframe)
    rows = await fetch_window(ctx, pair, w_start, w_end, ctx.cfg.limit)
    parts = [rows]
    while len(rows) and rows[-1, 0] + bar < w_end:
        rows = await fetch_window(ctx, pair, int(rows[-1, 0]) + bar, w_end, ctx.cfg.limit)
        parts.append(rows)
    return np.concatenate(parts) if len(parts) > 1 else parts[0]


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())


def _root_cause(exc: BaseException) -> str:
    """What a network error comes down to, in words ('connection refused', ...)."""
    import socket

    chain: list[BaseException] = []
    seen: BaseException | None = exc
    while seen is not None and len(chain) < 20:
        chain.append(seen)
        inner = getattr(seen, "os_error", None)  # aiohttp's ClientConnectorError
        if isinstance(inner, BaseException):
            chain.append(inner)
        seen = seen.__cause__ or seen.__context__
    for kind, words in ((ConnectionRefusedError, "connection refused"),
                        (socket.gaierror, "host name not found"),
                        (TimeoutError, "no answer before the timeout")):
        if any(isinstance(e, kind) for e in chain):
            return words
    for e in chain:
        if isinstance(e, OSError) and e.strerror:
            return e.strerror.lower()
    return _one_line(exc)[:160] or type(exc).__name__


def _check_rows(raw: Any, pair: str, since_ms: int, end_ms: int | None,
                exchange_id: str) -> np.ndarray:
    if not isinstance(raw, list):
        raise DownloadError(f"{exchange_id} answered fetch_ohlcv for {pair} with "
                            f"{type(raw).__name__}, expected a list of candles")
    if not raw:
        return np.empty((0, 6))
    try:
        rows = np.asarray([r[:6] for r in raw], dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise DownloadError(f"{exchange_id} sent malformed candles for {pair}: {exc}") from exc
    if rows.ndim != 2 or rows.shape[1] != 6:
        raise DownloadError(f"{exchange_id} sent candles of shape {rows.shape} for {pair}")
    ts = rows[:, 0]
    rows = rows[(ts >= since_ms) & (ts < (end_ms if end_ms is not None else np.inf))]
    if len(rows) > 1 and not np.all(np.diff(rows[:, 0]) > 0):
        rows = rows[np.argsort(rows[:, 0], kind="stable")]
        rows = rows[np.concatenate(([True], np.diff(rows[:, 0]) > 0))]
    return rows


async def server_time_ms(exchange: Any) -> int:
    """The exchange's clock (ms), falling back to the local clock if it cannot say."""
    try:
        if exchange.has.get("fetchTime"):
            return int(await exchange.fetch_time())
    except Exception as exc:  # noqa: BLE001 - any failure: use our own clock
        log.warning("could not read %s server time (%s); using the local clock",
                    exchange.id, exc)
    return int(time.time() * 1000)


def unlisted_message(pair: str, exchange: Any) -> str:
    close = difflib.get_close_matches(pair, list(exchange.markets), n=3, cutoff=0.6)
    hint = f"; similar: {', '.join(close)}" if close else ""
    return (f"{pair} is not listed on {exchange.id} ({len(exchange.markets)} markets loaded)"
            f"{hint}. Skipped.")


async def download_pair_api(exchange: Any, store: Any, pair: str, cfg: DownloadConfig,
                            now_ms: int, report: PairReport,
                            progress: ProgressFactory | None = None) -> PairReport:
    """Fetch what is missing of ``pair`` through ccxt and store it (see module docstring).

    Two segments at most: a backfill ``[since, first stored)`` when ``since`` is earlier
    than the stored history (fetched and written newest window first, so an interruption
    leaves the store contiguous and the next run continues backwards), then the forward
    part ``[last stored + bar, end)``.
    """
    bar = timeframe_ms(cfg.timeframe)
    end = min(-(-cfg.until_ms(now_ms) // bar) * bar, (now_ms // bar) * bar)  # closed bars
    start = -(-cfg.since_ms // bar) * bar
    ctx = _Ctx(exchange, cfg, report)
    last = store.last_timestamp(pair, cfg.timeframe)
    if last is None:
        await _fetch_segment(ctx, store, pair, start, end, None, False, progress)
    else:
        last_ms = int(last.value // 1_000_000)
        first_ms = int(store.series_info(pair, cfg.timeframe).first.value // 1_000_000)
        if start < first_ms:
            # The stored candle is the segment's neighbour only when the segment reaches it.
            await _fetch_segment(ctx, store, pair, start, min(first_ms, end),
                                 first_ms if end >= first_ms else None, True, progress)
        if report.status != "failed":
            seg = max(start, last_ms + bar)
            await _fetch_segment(ctx, store, pair, seg, end,
                                 last_ms if seg == last_ms + bar else None, False, progress)
    if report.status != "failed" and store.last_timestamp(pair, cfg.timeframe) is not None:
        await _check_holes(ctx, store, pair, start, end)
    return _finish(report, store, pair, cfg)


async def _check_holes(ctx: _Ctx, store: Any, pair: str, start: int, end: int) -> None:
    """Ask the exchange about the unchecked holes of the stored series that overlap
    ``[start, end)`` and the unverified old records (:mod:`data_pipeline.holes`)."""
    from data_pipeline.holes import check_holes, holes_to_check

    cfg, report = ctx.cfg, ctx.report
    bar = timeframe_ms(cfg.timeframe)
    info = await asyncio.to_thread(store.series_info, pair, cfg.timeframe)
    check = await check_holes(
        store, pair, cfg.timeframe, holes_to_check(info, start, end),
        lambda a, b: fetch_window(ctx, pair, a, b + bar, 1),
        lambda a, b: fetch_full_window(ctx, pair, a, b), cfg.concurrency, cfg.limit,
        ctx.exchange.id)
    report.holes_checked += check.holes
    report.holes_filled += check.rows_added
    report.rows_added += check.rows_added
    report.outages_found += len(check.outages)
    report.holes_unanswered += check.unanswered
    if check.error is not None:
        exc = check.error
        report.status = "failed"
        report.message = str(exc) if isinstance(exc, DownloadError) else \
            f"{type(exc).__name__}: {_one_line(exc)[:300]}"


async def _fetch_segment(ctx: _Ctx, store: Any, pair: str, start: int, end: int,
                         boundary_ms: int | None, reverse: bool,
                         progress: ProgressFactory | None) -> None:
    """Fetch and store ``[start, end)``; ``boundary_ms`` is the stored candle next to it
    (the last one before a forward segment, the first one after a backfill)."""
    cfg, report = ctx.cfg, ctx.report
    bar = timeframe_ms(cfg.timeframe)
    if start >= end:
        return
    # Probe: the first candle at/after start, so a late listing costs one request, not
    # thousands of empty windows.
    probe = await fetch_window(ctx, pair, start, None, 1)
    if not len(probe) or probe[0, 0] >= end:
        return
    start = int(probe[0, 0])
    grid = np.arange(start, end, cfg.limit * bar, dtype=np.int64)
    if reverse:
        grid = grid[::-1]  # newest window first: the backfill stays contiguous
    writer = OrderedWriter(store, pair, cfg.timeframe, cfg.write_every_rows, boundary_ms,
                           reverse=reverse)
    label = f"{pair} (backfill)" if reverse else pair
    bar_ui = progress(label, "req", len(grid)) if progress else None
    slots = iter(range(len(grid)))
    failure: list[BaseException] = []

    async def worker() -> None:
        for i in slots:  # shared iterator: windows start in grid order
            if ctx.stop:
                return
            w_start = int(grid[i])
            w_end = min(w_start + cfg.limit * bar, end)
            try:
                rows = await fetch_full_window(ctx, pair, w_start, w_end)
                await writer.put(i, rows)
            except Exception as exc:  # noqa: BLE001 - stop all workers, report, keep prefix
                # (gather would leave the sibling workers running if this propagated)
                failure.append(exc)
                ctx.stop = True
                return
            if bar_ui is not None:
                bar_ui.update(1)

    try:
        await asyncio.gather(*(worker() for _ in range(min(cfg.concurrency, len(grid)))))
        await writer.flush()  # after a failure this writes the contiguous prefix only
    finally:
        if bar_ui is not None:
            bar_ui.close()
    # Holes between fetched candles are only reported here: whether they are outages is
    # asked afterwards, one request each (_check_holes); a window edge proves nothing.
    report.rows_added += writer.rows_added
    report.gap_list += writer.gaps
    if writer.first_ms is not None:
        first = utc_timestamp(writer.first_ms)
        report.first = first if report.first is None else min(report.first, first)
    if failure:
        exc = failure[0]
        report.status = "failed"
        report.message = str(exc) if isinstance(exc, DownloadError) else \
            f"{type(exc).__name__}: {_one_line(exc)[:300]}"


def _finish(report: PairReport, store: Any, pair: str, cfg: DownloadConfig) -> PairReport:
    report.gap_list.sort(key=lambda g: g[0])
    report.gaps = len(report.gap_list)
    report.missing_bars = sum(g[2] for g in report.gap_list)
    if report.status == "ok" and report.rows_added == 0:
        report.status = "up-to-date"
    last = store.last_timestamp(pair, cfg.timeframe)
    report.last = last
    return report


async def download_async(cfg: DownloadConfig, exchange_cfg: ExchangeConfig, store: Any,
                         progress: ProgressFactory | None = None) -> list[PairReport]:
    """Download every pair of ``cfg`` into ``store``; one :class:`PairReport` per pair.

    Raises :class:`DownloadError` only for problems that affect every pair (markets cannot
    be loaded, the timeframe is unknown); per-pair problems land in the reports.
    """
    import ccxt.async_support as ccxt_async

    if cfg.source == "archive" and exchange_cfg.name != "binance":
        raise ConfigError(f"--source archive is Binance's bulk archive; it cannot fill data "
                          f"for exchange {exchange_cfg.name!r} (use --source api)")
    _refuse_synthetic_series(store, cfg)
    exchange = make_exchange(exchange_cfg)
    reports: list[PairReport] = []
    try:
        try:
            await exchange.load_markets()
        except ccxt_async.BaseError as exc:
            url = exchange.urls["api"]
            url = url.get("public", url) if isinstance(url, dict) else url
            if isinstance(exc, ccxt_async.NetworkError):
                raise DownloadError(
                    f"cannot load the market list of {exchange.id}: {url} gave "
                    f"{_root_cause(exc)} ({type(exc).__name__}); check --api-url (api_url "
                    "in [exchange]), --proxy and that this machine can reach the exchange"
                ) from None
            raise DownloadError(
                f"cannot load the market list of {exchange.id} from {url}: "
                f"{type(exc).__name__}: {_one_line(exc)[:200]}"
            ) from None
        if exchange.timeframes and cfg.timeframe not in exchange.timeframes:
            raise ConfigError(f"{exchange.id} has no {cfg.timeframe!r} candles; it offers "
                              f"{', '.join(exchange.timeframes)}")
        now_ms = await server_time_ms(exchange)
        for pair in cfg.pairs:
            report = PairReport(pair)
            reports.append(report)
            if pair not in exchange.markets:
                report.status, report.message = "skipped", unlisted_message(pair, exchange)
                log.warning("%s", report.message)
                continue
            if exchange.markets[pair].get("active") is False:
                log.info("%s is delisted/inactive on %s; fetching its history anyway",
                         pair, exchange.id)
            try:
                # One download per series at a time: a second process waits here, then
                # continues from what the first one stored.
                async with store.download_lock(pair, cfg.timeframe):
                    if cfg.source == "archive":
                        from data_pipeline.archive import download_pair_archive

                        await download_pair_archive(exchange_cfg, store, pair, cfg, now_ms,
                                                    report, progress)
                        if report.status == "failed":
                            log.error("%s: %s", pair, report.message)
                            continue  # a top-up after a failed month would leave a hole
                    await download_pair_api(exchange, store, pair, cfg, now_ms, report,
                                            progress)
            except (DownloadError, ValueError, ccxt_async.BaseError) as exc:
                # ValueError covers CandleError from the store: nothing was written then.
                report.status = "failed"
                report.message = (_one_line(exc) if isinstance(exc, (DownloadError, ValueError))
                                  else f"{type(exc).__name__}: {_one_line(exc)}")
                _finish(report, store, pair, cfg)
            if report.status == "failed":
                log.error("%s: %s", pair, report.message)
    finally:
        await exchange.close()
    return reports


def _refuse_synthetic_series(store: Any, cfg: DownloadConfig) -> None:
    """Exchange candles never go into a series of the synthetic market (checked for every
    pair before any request; the store checks it again on every write)."""
    from data_pipeline.marker import marker_key, read_marker

    marker = read_marker(store.root)["series"]
    synthetic = [p for p in cfg.pairs if marker_key(p, cfg.timeframe) in marker
                 and store.timeframes(p).count(cfg.timeframe)]
    if synthetic:
        raise DataError(f"the store at {store.root} holds SYNTHETIC {cfg.timeframe} candles "
                        f"for {', '.join(synthetic)}; exchange candles cannot be mixed into "
                        "them: download into another --store")


def download(cfg: DownloadConfig, exchange_cfg: ExchangeConfig | None, store: Any,
             progress: ProgressFactory | None = None) -> list[PairReport]:
    """Synchronous wrapper of :func:`download_async`."""
    return asyncio.run(download_async(cfg, exchange_cfg or ExchangeConfig(), store, progress))


def exit_code(reports: Iterable[PairReport]) -> int:
    """0: every listed pair is complete (skipped unlisted pairs are warnings);
    1: some pair failed (partial data kept; rerun to resume);
    2: none of the requested pairs is listed on the exchange (a user error, like bad
    options)."""
    reports = list(reports)
    if any(r.status == "failed" for r in reports):
        return 1
    if reports and all(r.status == "skipped" for r in reports):
        return 2
    return 0
