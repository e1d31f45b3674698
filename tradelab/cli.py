"""The ``tradelab`` command line: subcommands grouped by stage."""

from __future__ import annotations

import sys

import typer

from tradelab.commands import (
    backtest,
    cartpole,
    data,
    download,
    experiment,
    market,
    robust,
    train,
)
from tradelab.logs import setup_logging

app = typer.Typer(
    help="tradelab: crypto market data, recurrent PPO with a contractive loss, backtests "
    "and dashboards.",
    no_args_is_help=True,
    add_completion=True,  # --install-completion / --show-completion (choices complete)
    pretty_exceptions_enable=False,
)
data_app = typer.Typer(help="Market data: download, import, inspect, synthesise, build features.",
                       no_args_is_help=True)
app.add_typer(data_app, name="data")


def version_text() -> str:
    """``tradelab X.Y.Z``: ``tradelab.__version__``, the one place of the version (the
    package metadata reads it at build time, pyproject.toml's dynamic version)."""
    from tradelab import __version__

    return f"tradelab {__version__}"


def _version(value: bool) -> None:
    if value:
        typer.echo(version_text())
        raise typer.Exit()


@app.callback()
def _root(verbose: bool = typer.Option(False, "--verbose", "-v", help="Debug logging."),
          version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                       help="Print the version and exit.")) -> None:
    setup_logging(verbose)


download.register(data_app)
data.register(data_app)
market.register(data_app)
backtest.register(app)
train.register(app)
cartpole.register(app)
experiment.register(app)
robust.register(app)


def main() -> None:
    """Entry point: known error types become one red line and a non-zero exit."""
    from tradelab.errors import ERROR_TYPES

    try:
        app()
    except ERROR_TYPES as exc:
        from rich.markup import escape

        from tradelab.logs import console

        # escape: messages name TOML tables such as [download], which are not markup
        console.print(f"[bold red]error:[/] {escape(' '.join(str(exc).split()))}")
        sys.exit(2)


if __name__ == "__main__":
    main()
