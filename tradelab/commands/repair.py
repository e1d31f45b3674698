"""`tradelab data repair`: ask the exchange again about every hole of the stored series.

Stores written before outages carried the exchange's answer as evidence can hold false
outage records (candles never fetched, recorded as missing at the exchange). This command
checks every hole of every exchange series (:mod:`data_pipeline.repair`), stores what the
exchange has, records as outages only what its answers prove, and prints one line.

Exit codes: 0 every hole answered; 1 some holes stay unanswered (a failed request or an
empty answer: rerun); 2 bad options, or the exchange cannot be reached.
"""

from __future__ import annotations

from pathlib import Path

import typer

from tradelab.commands.checks import int_range
from tradelab.commands.checks import timeframe as timeframe_option
from tradelab.commands.download import (
    api_url_option,
    exchange_config,
    proxy_option,
    rate_limit_option,
    timeout_ms_option,
)

_STORE_HELP = "Candle store folder (default: $TRADELAB_DATA/store, i.e. ./data/store)."


def repair_command(
    store: Path | None = typer.Option(None, "--store", help=_STORE_HELP),
    pairs: list[str] | None = typer.Option(
        None, "--pairs", "-p", help="Only these pairs, comma-separated or repeated "
        "(default: every stored pair)."),
    timeframe: str | None = typer.Option(None, "--timeframe", callback=timeframe_option,
                                         help="Only this bar size (default: all stored)."),
    exchange: str | None = typer.Option(None, "--exchange",
                                        help="ccxt exchange id (default binance)."),
    config: Path | None = typer.Option(
        None, "--config", help="TOML file with an 'exchange' table; options given here "
        "override it."),
    api_url: str | None = api_url_option(),
    timeout_ms: int | None = timeout_ms_option(),
    proxy: str | None = proxy_option(),
    rate_limit_ms: float | None = rate_limit_option(),
    concurrency: int = typer.Option(16, "--concurrency", callback=int_range(1, 1024),
                                    help="Requests in flight at once."),
    max_retries: int = typer.Option(6, "--max-retries", callback=int_range(0, 1000),
                                    help="Retries per request."),
) -> None:
    """Re-check every hole and outage record of the store against the exchange."""
    import asyncio

    from data_pipeline.exchange import load_toml
    from data_pipeline.repair import repair_async, summary
    from data_pipeline.store import CandleStore
    from data_pipeline.timeframes import timeframe_ms
    from tradelab.commands.download import _split_pairs
    from tradelab.logs import console
    from tradelab.paths import default_store

    table = load_toml(config) if config is not None else {}
    ex_cfg = exchange_config(table, config, name=exchange, api_url=api_url,
                             timeout_ms=timeout_ms, proxy=proxy, rate_limit_ms=rate_limit_ms)
    if timeframe is not None:
        timeframe_ms(timeframe)
    candles = CandleStore(store if store is not None else default_store())
    if not candles.info():
        console.print(f"the store at {candles.root} is empty: nothing to repair")
        return
    wanted = _split_pairs(pairs)
    missing = [p for p in wanted or () if p not in candles.pairs(timeframe)]
    if missing:
        from tradelab.errors import DataError

        have = ", ".join(candles.pairs(timeframe)) or "nothing"
        raise DataError(f"--pairs {','.join(missing)}: not in the store at {candles.root}"
                        f"{f' at --timeframe {timeframe}' if timeframe else ''} (it has: "
                        f"{have}); nothing was asked")
    reports = asyncio.run(repair_async(ex_cfg, candles, wanted, timeframe, concurrency,
                                       max_retries))
    for r in reports:
        if r.error:
            console.print(f"[red]{r.pair} {r.timeframe}:[/] {r.error}")
    typer.echo(summary(reports, ex_cfg.name))
    if any(r.error or r.unanswered for r in reports):
        raise typer.Exit(1)


def register(app: typer.Typer) -> None:
    """Add ``repair`` to the ``data`` sub-app."""
    app.command("repair")(repair_command)
