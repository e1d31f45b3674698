"""`tradelab data import` and `tradelab data info`: candle files into the store; its contents."""

from __future__ import annotations

from pathlib import Path

import typer

from tradelab.commands.checks import int_range
from tradelab.commands.checks import timeframe as timeframe_option

_STORE_HELP = "Candle store folder (default: $TRADELAB_DATA/store, i.e. ./data/store)."


def _store_dir(store: Path | None) -> Path:
    from tradelab.paths import check_folder_option, default_store

    return check_folder_option(store, "--store") if store is not None else default_store()


def _fmt_ts(ts) -> str:
    return "-" if ts is None or ts != ts else ts.strftime("%Y-%m-%d %H:%M")  # NaT -> -


def _console():
    """Stdout console; wide when piped so the table is not squeezed to 80 columns."""
    from rich.console import Console

    out = Console()
    return out if out.is_terminal else Console(width=200)


def _gap_text(info, top: int) -> str:
    """The ``top`` largest gaps, each labelled: an outage (the exchange answered it has no
    candles there), an outage an older tradelab claimed without asking (unverified), or a
    hole nobody has checked yet."""
    n_gaps = len(info.gaps)
    flags = list(info.confirmed) + [False] * (n_gaps - len(info.confirmed))
    old = list(getattr(info, "legacy", ())) + [False] * (n_gaps - len(getattr(info, "legacy",
                                                                              ())))
    labels = ["outage" if ok else "unverified outage record" if o else "not checked"
              for ok, o in zip(flags, old, strict=True)]
    largest = sorted(zip(info.gaps, labels, strict=True), key=lambda g: (-g[0][2], g[0][0]))
    return "\n".join(f"{_fmt_ts(a)} .. {_fmt_ts(b)} ({n:,} bars, {label})"
                     for (a, b, n), label in largest[:top])


def import_command(
    paths: list[Path] = typer.Argument(..., help="Candle files or folders of them (.csv, "
                                       ".csv.gz, .zip, .json, .json.gz, .parquet, "
                                       ".feather), with or without a header. Folders are "
                                       "searched recursively."),
    pair: str | None = typer.Option(None, "--pair", help="Trading pair of every file, e.g. "
                                    "BTC/USDT. Default: read from each file's name "
                                    "(BTC_USDT-1h.csv.gz, BTCUSDT-1m-2021-03.zip, "
                                    "binance_BTCUSDT_1h.csv)."),
    timeframe: str | None = typer.Option(None, "--timeframe", callback=timeframe_option,
                                         help="Bar size of every file: 1m, 5m, 1h, ... "
                                         "Default: from each file's name (1m with --pair "
                                         "when the name has none)."),
    store: Path | None = typer.Option(None, "--store", help=_STORE_HELP),
    overwrite: bool = typer.Option(False, "--overwrite",
                                   help="Replace stored candles that differ from the files."),
) -> None:
    """Import candle files into the store, one series per pair and timeframe (all or
    nothing: a bad file changes nothing)."""
    import time

    from rich.markup import escape
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn
    from rich.table import Table

    from data_pipeline.importer import import_paths, plan_import
    from data_pipeline.store import CandleStore
    from tradelab.logs import console

    t0 = time.perf_counter()
    candles = CandleStore(_store_dir(store))
    plan = plan_import(paths, pair, timeframe)
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TextColumn("{task.fields[file]}"), console=console, transient=True,
                  disable=plan.n_files < 2) as progress:
        task = progress.add_task("reading files", total=plan.n_files, file="")
        series = import_paths(candles, plan, overwrite=overwrite,
                              on_file=lambda path: progress.update(task, advance=1,
                                                                   file=escape(path.name)))
    table = Table(title=f"imported into {escape(str(candles.root))}")
    for name, justify in (("pair", "left"), ("tf", "left"), ("files", "right"),
                          ("named as", "left"), ("candles read", "right"),
                          ("new", "right"), ("series rows", "right"),
                          ("series range (UTC)", "left"), ("gaps", "right")):
        table.add_column(name, justify=justify)  # type: ignore[arg-type]  # left or right
    for s in series:
        info = candles.series_info(s.pair, s.timeframe)
        table.add_row(s.pair, s.timeframe, str(len(s.files)), s.layout, f"{s.rows:,}",
                      f"{s.added:,}", f"{info.rows:,}",
                      f"{_fmt_ts(info.first)} .. {_fmt_ts(info.last)}", f"{len(info.gaps):,}")
    out = _console()
    out.print(table)
    if plan.skipped:
        names = ", ".join(escape(p.name) for p, _ in plan.skipped[:8])
        more = f" and {len(plan.skipped) - 8} more" if len(plan.skipped) > 8 else ""
        out.print(f"skipped {len(plan.skipped)} file(s) in the folder(s) that are not candle "
                  f"files by name: {names}{more}")
    added = sum(s.added for s in series)
    took = f" in {time.perf_counter() - t0:.1f} s"
    if len(series) == 1:
        s = series[0]
        info = candles.series_info(s.pair, s.timeframe)
        out.print(f"imported [bold]{added:,}[/] new {s.timeframe} candles for {s.pair} from "
                  f"{plan.n_files} file(s) into {escape(str(candles.root))}{took}; the series "
                  f"now has {info.rows:,} rows, {_fmt_ts(info.first)} .. "
                  f"{_fmt_ts(info.last)} UTC, {len(info.gaps)} gap(s)")
    else:
        out.print(f"imported [bold]{added:,}[/] new candles into {len(series)} series from "
                  f"{plan.n_files} file(s){took}")


def info_command(
    store: Path | None = typer.Option(None, "--store", help=_STORE_HELP),
    top: int = typer.Option(3, "--gaps", callback=int_range(0, 10**9),
                            help="How many of the largest gaps to list."),
) -> None:
    """List the stored series: pair, timeframe, range (UTC), rows and gaps."""
    from rich.table import Table

    from data_pipeline.store import CandleStore

    candles = CandleStore(_store_dir(store))
    infos = candles.info()
    out = _console()
    if not infos:
        out.print(f"the store at {candles.root} is empty (tradelab data download / import)")
        return
    table = Table(title=f"candle store {candles.root}")
    for name, justify in (("pair", "left"), ("tf", "left"), ("first (UTC)", "left"),
                          ("last (UTC)", "left"), ("rows", "right"), ("gaps", "right"),
                          ("missing bars", "right"), ("not checked", "right"),
                          ("largest gaps", "left")):
        table.add_column(name, justify=justify)  # type: ignore[arg-type]  # left or right
    for s in infos:
        note = _gap_text(s, top)
        if s.errors:
            note = f"[red]{len(s.errors)} unreadable file(s), see below[/]" + (
                f"\n{note}" if note else "")
        table.add_row(s.pair, s.timeframe, _fmt_ts(s.first), _fmt_ts(s.last), f"{s.rows:,}",
                      f"{len(s.gaps):,}", f"{s.missing_bars:,}", f"{len(s.unchecked):,}",
                      note)
    out.print(table)
    if any(s.unchecked for s in infos):
        out.print("not checked: holes the exchange has not been asked about yet (or whose "
                  "outage record an older tradelab wrote without asking: 'unverified'); "
                  "`tradelab data download` over that range, or `tradelab data repair`, asks, "
                  "stores what the exchange has and records as outages only what its answers "
                  "prove")
    errors = [e for s in infos for e in s.errors]
    if errors:
        from rich.markup import escape

        from tradelab.logs import console

        for e in errors:
            console.print(f"[bold red]error:[/] {escape(e)}")
        raise typer.Exit(2)


def register(app: typer.Typer) -> None:
    """Add ``import`` and ``info`` to the ``data`` sub-app."""
    app.command("import")(import_command)
    app.command("info")(info_command)
