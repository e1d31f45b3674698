"""One `tradelab data download` of one pair, run in a child process by the property test
(tests/test_download_property.py): forked from a fork server that imported ccxt and the
downloader once, so a child starts in milliseconds and can be killed (kill -9) at any
moment like a real process."""

from __future__ import annotations

import logging

# Imported here, once, by the fork server (every child starts with them loaded).
import ccxt.async_support as ccxt_async
import ccxt.async_support.binance  # noqa: F401 - the exchange class itself

import data_pipeline.download  # noqa: F401
import data_pipeline.exchange  # noqa: F401
import data_pipeline.holes  # noqa: F401
import data_pipeline.store  # noqa: F401

EXIT_BASE = 40


def no_linger_on_close() -> None:
    """ccxt sleeps 250 ms in ``close()`` (for aiohttp's SSL shutdown, ccxt PR 23470); with
    hundreds of downloads against a local plain-HTTP server that is most of the test's
    time, so the test's processes skip it."""
    ccxt_async.Exchange.timeout_on_exit = 0


def download_once(store: str, url: str, pair: str, since: str, until: str, limit: int,
                  concurrency: int, write_every_rows: int, max_retries: int) -> None:
    """Download ``pair`` [since, until) from the test server at ``url`` into ``store``;
    the exit code is ``EXIT_BASE`` + the CLI's (0 ok, 1 a pair failed), so that a crash of
    the child (exit 1) is never taken for a download that gave up."""
    import sys

    from data_pipeline.download import DownloadConfig, download, exit_code
    from data_pipeline.exchange import ExchangeConfig
    from data_pipeline.store import CandleStore

    logging.disable(logging.WARNING)  # the parent reads exit codes, not logs
    no_linger_on_close()
    reports = download(
        DownloadConfig(pairs=(pair,), since=since, until=until, limit=limit,
                       concurrency=concurrency, write_every_rows=write_every_rows,
                       max_retries=max_retries, backoff_base_s=0.01, backoff_max_s=0.05),
        ExchangeConfig(api_url=url, rate_limit_ms=1, timeout_ms=3000), CandleStore(store))
    sys.stdout.flush()
    raise SystemExit(EXIT_BASE + exit_code(reports))
