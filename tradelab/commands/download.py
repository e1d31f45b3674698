"""`tradelab data download`: candle history from an exchange (ccxt) or Binance's archive.

Exit codes: 0 every listed pair complete (unlisted pairs are skipped with a warning);
1 some pair failed after retries (what was stored is a valid prefix: rerun to resume);
2 bad options/config, or none of the requested pairs is listed.
"""

from __future__ import annotations

import sys
from pathlib import Path

import typer

from tradelab.commands._common import (
    console,
    exchange_config,
    result_console,
    set_option,
    split_pairs,
    with_sets,
)
from tradelab.commands.checks import timeframe as timeframe_option
from tradelab.commands.choices import Source

_STORE_HELP = "Candle store folder (default: $TRADELAB_DATA/store, i.e. ./data/store)."


def download_command(
    pairs: list[str] | None = typer.Option(
        None, "--pairs", "-p",
        help="Pairs, comma-separated or repeated (default: the paper's 14 USDT pairs)."),
    since: str | None = typer.Option(None, "--since",
                                     help="First bar open time, UTC (default 2017-08-17)."),
    until: str | None = typer.Option(
        None, "--until", help="End (exclusive), UTC date/time or 'now' (default 2022-02-12)."),
    timeframe: str | None = typer.Option(None, "--timeframe", callback=timeframe_option,
                                         help="Bar size (default 1m)."),
    exchange: str | None = typer.Option(None, "--exchange",
                                        help="ccxt exchange id (default binance)."),
    store: Path | None = typer.Option(None, "--store", help=_STORE_HELP),
    config: Path | None = typer.Option(
        None, "--config", help="TOML file with 'exchange' and 'download' tables; options "
        "and --set given here override it."),
    source: Source | None = typer.Option(
        None, "--source", help="api (ccxt) or archive (Binance bulk archive + ccxt top-up)."),
    sets: list[str] | None = set_option(
        "Set a key of the config's [exchange] or [download] table, TABLE.KEY=VALUE "
        "(repeatable), e.g. --set exchange.timeout_ms=60000 --set download.concurrency=4; "
        "over --config."),
    progress: bool = typer.Option(True, "--progress/--no-progress",
                                  help="Progress bar per pair."),
) -> None:
    """Download candles into the store; resumes from the last stored candle."""
    from data_pipeline.download import DownloadConfig, download_async, exit_code
    from data_pipeline.exchange import load_toml
    from data_pipeline.store import CandleStore
    from tradelab.paths import default_store

    # Other tables ([train], [env], ...) may share the file: only these two are read here.
    table = with_sets(load_toml(config) if config is not None else {}, sets)
    dl_table = dict(table.get("download", {}))
    store_dir = store or (Path(dl_table.pop("store")) if "store" in dl_table else None)
    dl_table.pop("store", None)
    for key, value in (("pairs", split_pairs(pairs)), ("since", since), ("until", until),
                       ("timeframe", timeframe),
                       ("source", None if source is None else str(source))):
        if value is not None:
            dl_table[key] = value
    if isinstance(dl_table.get("pairs"), str):
        dl_table["pairs"] = split_pairs([dl_table["pairs"]],
                                         f"{config} [download] pairs")
    where = f"{config} " if config else ""
    ex_cfg = exchange_config(table, config, name=exchange)
    dl_cfg = DownloadConfig.from_mapping(dl_table, f"{where}[download]")
    candles = CandleStore(store_dir or default_store())

    import asyncio

    from tqdm import tqdm

    def bar(pair: str, unit: str, total: int):
        return tqdm(total=total, desc=pair, unit=unit, file=sys.stderr, leave=True,
                    dynamic_ncols=True, disable=not progress)

    try:
        reports = asyncio.run(_interruptible(download_async(dl_cfg, ex_cfg, candles, bar)))
    except KeyboardInterrupt:
        console.print("[yellow]interrupted:[/] the store holds a gap-free prefix of what was "
                      "fetched; run the same command again to resume.")
        raise typer.Exit(130) from None
    _print_summary(reports, dl_cfg, candles.root)
    code = exit_code(reports)
    if code:
        raise typer.Exit(code)


def _print_summary(reports, cfg, root: Path) -> None:
    from rich.table import Table

    out = result_console()
    table = Table(title=f"download {cfg.timeframe} ({cfg.source}) into {root}")
    for col in ("pair", "status", "rows added", "from archive", "requests", "retries",
                "gaps", "missing bars", "last candle", "note"):
        table.add_column(col, justify="right" if col in (
            "rows added", "from archive", "requests", "retries", "gaps", "missing bars")
            else "left")
    colours = {"ok": "green", "up-to-date": "cyan", "skipped": "yellow", "failed": "red"}
    for r in reports:
        note = r.message
        if not note and r.gap_list:
            a, b, n = max(r.gap_list, key=lambda g: g[2])
            note = (f"largest gap {a:%Y-%m-%d %H:%M} .. {b:%Y-%m-%d %H:%M} ({n:,} bars); "
                    "tradelab data info lists all")
        if r.holes_filled:
            note = (f"filled {r.holes_filled:,} candles into {r.holes_checked:,} hole(s) of "
                    "the stored range that the exchange does have" + (f"; {note}" if note
                                                                      else ""))
        if r.holes_unanswered:
            note = (f"{r.holes_unanswered:,} hole(s) not answered (empty page or failed "
                    "request): still 'not checked', rerun to ask again" + (f"; {note}" if note
                                                                            else ""))
        table.add_row(
            r.pair, f"[{colours.get(r.status, 'white')}]{r.status}[/]", f"{r.rows_added:,}",
            f"{r.archive_rows:,}", f"{r.requests:,}", f"{r.retries:,}", f"{r.gaps:,}",
            f"{r.missing_bars:,}", "" if r.last is None else r.last.strftime("%Y-%m-%d %H:%M"),
            note)
    out.print(table)


async def _interruptible(coro):
    """Await ``coro``; Ctrl-C cancels it and always ends in KeyboardInterrupt.

    asyncio.run raises KeyboardInterrupt only if the cancelled task lets its CancelledError
    out. Once in CI a cancelled download ran on and exited 0: somewhere below (most likely
    an HTTP request whose cancellation came back as a retryable network error; not pinned
    down) the cancellation was absorbed. With this handler Ctrl-C is never lost.
    """
    import asyncio
    import signal

    loop = asyncio.get_running_loop()
    task = asyncio.ensure_future(coro)
    hit = False

    def on_sigint() -> None:
        nonlocal hit
        hit = True
        task.cancel()

    try:
        loop.add_signal_handler(signal.SIGINT, on_sigint)
    except (NotImplementedError, RuntimeError, ValueError):  # no signal support here
        return await task
    try:
        result = await task
    except asyncio.CancelledError:
        if hit:
            raise KeyboardInterrupt from None
        raise
    finally:
        loop.remove_signal_handler(signal.SIGINT)
    if hit:
        raise KeyboardInterrupt
    return result


def register(app: typer.Typer) -> None:
    """Add ``download`` to the ``data`` sub-app."""
    app.command("download")(download_command)

