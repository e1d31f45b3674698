"""One `tradelab data download` of one pair, run in a child process by the property test
(tests/test_download_property.py): forked from a fork server that imported ccxt and the
downloader once, so a child starts in milliseconds and can be killed (kill -9) at any
moment like a real process."""

from __future__ import annotations

import logging


def download_once(store: str, url: str, pair: str, since: str, until: str, limit: int,
                  concurrency: int, write_every_rows: int, max_retries: int) -> None:
    """Download ``pair`` [since, until) from the test server at ``url`` into ``store``;
    the exit code is the CLI's (0 ok, 1 a pair failed)."""
    import sys

    from data_pipeline.download import DownloadConfig, download, exit_code
    from data_pipeline.exchange import ExchangeConfig
    from data_pipeline.store import CandleStore

    logging.disable(logging.WARNING)  # the parent reads exit codes, not logs
    reports = download(
        DownloadConfig(pairs=(pair,), since=since, until=until, limit=limit,
                       concurrency=concurrency, write_every_rows=write_every_rows,
                       max_retries=max_retries, backoff_base_s=0.01, backoff_max_s=0.05),
        ExchangeConfig(api_url=url, rate_limit_ms=1, timeout_ms=3000), CandleStore(store))
    sys.stdout.flush()
    raise SystemExit(exit_code(reports))
