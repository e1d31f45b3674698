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

from tradelab.commands._common import (
    console,
    exchange_config,
    set_option,
    split_pairs,
    with_sets,
)
from tradelab.commands.checks import timeframe as timeframe_option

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
        None, "--config", help="TOML file with an 'exchange' table (and 'download' "
        "concurrency, max_retries); options and --set given here override it."),
    sets: list[str] | None = set_option(
        "Set a key of the config's [exchange] table, or download.concurrency / "
        "download.max_retries (requests in flight, retries per request), TABLE.KEY=VALUE "
        "(repeatable), e.g. --set exchange.timeout_ms=60000; over --config."),
) -> None:
    """Re-check every hole and outage record of the store against the exchange."""
    import asyncio

    from data_pipeline.download import DownloadConfig
    from data_pipeline.exchange import load_toml
    from data_pipeline.repair import repair_async, summary
    from data_pipeline.store import CandleStore
    from data_pipeline.timeframes import timeframe_ms
    from tradelab.paths import default_store

    table = with_sets(load_toml(config) if config is not None else {}, sets)
    ex_cfg = exchange_config(table, config, name=exchange)
    dl = {k: v for k, v in table.get("download", {}).items()
          if k in ("concurrency", "max_retries")}  # the two keys a repair reads
    dl_cfg = DownloadConfig.from_mapping(dl, f"{config} [download]" if config
                                         else "[download]")
    if timeframe is not None:
        timeframe_ms(timeframe)
    candles = CandleStore(store if store is not None else default_store())
    if not candles.info():
        console.print(f"the store at {candles.root} is empty: nothing to repair")
        return
    wanted = split_pairs(pairs)
    missing = [p for p in wanted or () if p not in candles.pairs(timeframe)]
    if missing:
        from tradelab.errors import DataError

        have = ", ".join(candles.pairs(timeframe)) or "nothing"
        raise DataError(f"--pairs {','.join(missing)}: not in the store at {candles.root}"
                        f"{f' at --timeframe {timeframe}' if timeframe else ''} (it has: "
                        f"{have}); nothing was asked")
    reports = asyncio.run(repair_async(ex_cfg, candles, wanted, timeframe,
                                       dl_cfg.concurrency, dl_cfg.max_retries))
    for r in reports:
        if r.error:
            console.print(f"[red]{r.pair} {r.timeframe}:[/] {r.error}")
    typer.echo(summary(reports, ex_cfg.name))
    if any(r.error or r.unanswered for r in reports):
        raise typer.Exit(1)


def register(app: typer.Typer) -> None:
    """Add ``repair`` to the ``data`` sub-app."""
    app.command("repair")(repair_command)
