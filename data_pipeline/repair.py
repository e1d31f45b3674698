"""``tradelab data repair``: ask the exchange again about every hole of every stored series.

A store written by tradelab before outages carried evidence may hold false outage records
(issue 20: the range between two download windows recorded as an outage, its candles never
fetched). :func:`repair_async` checks every hole of every exchange series of the store, old
verdict or none, the way a download checks holes (:mod:`data_pipeline.holes`): the candles
the exchange has are stored, the outages its answers prove are recorded with their
evidence, and the old record of each hole asked about is replaced. Series of the synthetic
market are left alone (their holes are the generator's facts).

Each series is repaired under its download lock, so a repair and a download of one series
never run at once.

See docs/download.md.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any

from data_pipeline.download import (
    DownloadConfig,
    DownloadError,
    PairReport,
    _Ctx,
    _one_line,
    fetch_full_window,
    fetch_window,
)
from data_pipeline.exchange import ExchangeConfig, make_exchange
from data_pipeline.timeframes import timeframe_ms

log = logging.getLogger(__name__)


@dataclass
class SeriesRepair:
    """What the repair did to one series.

    holes: holes asked about. outages: holes (or parts) the exchange proved outages.
    rows_added: candles stored into holes the exchange does have. unanswered: holes still
    unchecked (an empty answer or a failed request). skipped: why the series was not
    checked ('' when it was). error: the failure that stopped it ('' when none).
    """

    pair: str
    timeframe: str
    holes: int = 0
    outages: int = 0
    rows_added: int = 0
    unanswered: int = 0
    requests: int = 0
    skipped: str = ""
    error: str = ""


async def repair_async(exchange_cfg: ExchangeConfig, store: Any,
                       pairs: tuple[str, ...] | None = None, timeframe: str | None = None,
                       concurrency: int = 16, max_retries: int = 6, limit: int = 1000
                       ) -> list[SeriesRepair]:
    """Re-check every hole of the store's exchange series (those of ``pairs`` /
    ``timeframe`` when given) against the exchange; one :class:`SeriesRepair` each.

    Raises :class:`DownloadError` when the exchange's market list cannot be loaded.
    """
    import ccxt.async_support as ccxt_async

    from data_pipeline.holes import check_holes, holes_to_check
    from data_pipeline.marker import marker_key, read_marker

    synthetic = read_marker(store.root)["series"]
    infos = [i for i in store.info()
             if (pairs is None or i.pair in pairs) and (timeframe is None
                                                       or i.timeframe == timeframe)]
    out: list[SeriesRepair] = []
    if not infos:
        return out
    exchange = make_exchange(exchange_cfg)
    try:
        try:
            await exchange.load_markets()
        except ccxt_async.BaseError as exc:
            raise DownloadError(f"cannot load the market list of {exchange.id}: "
                                f"{type(exc).__name__}: {_one_line(exc)[:200]}; check "
                                "--api-url, --proxy and that this machine can reach the "
                                "exchange") from None
        for info in infos:
            rep = SeriesRepair(info.pair, info.timeframe)
            out.append(rep)
            if marker_key(info.pair, info.timeframe) in synthetic:
                rep.skipped = "synthetic market"
                continue
            if info.errors:
                rep.skipped = "unreadable month file(s): see tradelab data info"
                continue
            if info.pair not in exchange.markets:
                rep.skipped = f"not listed on {exchange.id}"
                continue
            if exchange.timeframes and info.timeframe not in exchange.timeframes:
                rep.skipped = f"{exchange.id} has no {info.timeframe} candles"
                continue
            cfg = DownloadConfig(pairs=(info.pair,), timeframe=info.timeframe, limit=limit,
                                 concurrency=concurrency, max_retries=max_retries)
            ctx = _Ctx(exchange, cfg, PairReport(info.pair))
            bar = timeframe_ms(info.timeframe)
            try:
                async with store.download_lock(info.pair, info.timeframe):
                    # read again under the lock: a download may have just filled holes
                    now = store.series_info(info.pair, info.timeframe)
                    check = await check_holes(
                        store, info.pair, info.timeframe, holes_to_check(now, everything=True),
                        lambda a, b, c=ctx, p=info.pair, w=bar: fetch_window(c, p, a, b + w, 1),  # type: ignore[misc]  # mypy types no lambda with defaults (they bind this pass's ctx, pair)
                        lambda a, b, c=ctx, p=info.pair: fetch_full_window(c, p, a, b),  # type: ignore[misc]  # as the line above
                        concurrency, limit, exchange.id)
            except (DownloadError, ValueError, ccxt_async.BaseError) as exc:
                rep.error = _one_line(exc)[:300]
                continue
            rep.holes, rep.outages = check.holes, len(check.outages)
            rep.rows_added, rep.unanswered = check.rows_added, check.unanswered
            rep.requests = ctx.report.requests
            if check.error is not None:
                rep.error = _one_line(check.error)[:300]
    finally:
        await exchange.close()
    return out


def summary(reports: list[SeriesRepair], exchange_id: str) -> str:
    """The one-line account of a repair."""
    checked = [r for r in reports if not r.skipped]
    holes = sum(r.holes for r in checked)
    filled = sum(1 for r in checked if r.rows_added)
    line = (f"repair: asked {exchange_id} about {holes:,} hole(s) in {len(checked)} series: "
            f"{sum(r.outages for r in checked):,} outage(s) confirmed, "
            f"{sum(r.rows_added for r in checked):,} candles stored in {filled} series "
            f"that had them missing, {sum(r.unanswered for r in checked):,} unanswered")
    skipped = [r for r in reports if r.skipped]
    if skipped:
        line += f"; {len(skipped)} series skipped (" + ", ".join(
            f"{r.pair} {r.timeframe}: {r.skipped}" for r in skipped[:4]) + (
            ", ..." if len(skipped) > 4 else "") + ")"
    failed = [r for r in checked if r.error or r.unanswered]
    if failed:
        line += "; rerun to ask again about the unanswered ones"
    return line
