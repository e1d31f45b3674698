"""The ``tradelab`` command line: subcommands grouped by stage.

See docs/architecture.md."""

from __future__ import annotations

import sys

import typer

from tradelab.commands import (
    backtest,
    bakeoff,
    cartpole,
    compare,
    data,
    download,
    experiment,
    market,
    repair,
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
    if not {"--help", "-h"} & set(sys.argv[1:]):
        from tradelab.paths import data_root

        data_root()  # a TRADELAB_DATA that is no folder is an error for every command


download.register(data_app)
data.register(data_app)
market.register(data_app)
repair.register(data_app)
backtest.register(app)
train.register(app)
cartpole.register(app)
experiment.register(app)
robust.register(app)
bakeoff.register(app)
compare.register(app)


def _fail(message: str) -> None:
    from rich.markup import escape

    from tradelab.logs import console

    # escape: messages name TOML tables such as [download], which are not markup
    console.print(f"[bold red]error:[/] {escape(' '.join(message.split()))}")
    sys.exit(2)


def _removed_flag_hint(args: list[str]) -> None:
    """After a usage error: a flag of ``args`` that the command does not have but had
    before it became a ``--set`` key gets one line saying what to write instead."""
    from tradelab.commands._common import REMOVED_FLAGS

    cmd = typer.main.get_command(app)
    words = [a for a in args if not a.startswith("-")]
    while words and hasattr(cmd, "commands") and words[0] in cmd.commands:
        cmd = cmd.commands[words.pop(0)]
    known = {o for p in cmd.params for o in (*p.opts, *p.secondary_opts)}
    for arg in args:
        flag = arg.split("=", 1)[0]
        if flag in REMOVED_FLAGS and flag not in known:
            typer.echo(f"{flag} was removed: use {REMOVED_FLAGS[flag]}", err=True)
            return


def main() -> None:
    """Entry point: known error types become one red line and a non-zero exit.

    Operating-system errors (read-only folder, full disk, a file where a folder should
    be, permission denied) become one line naming the path, the option that chose it
    and the fix (:func:`tradelab.errors.os_error_line`), exit 2; an OSError our code
    raised with its own message (no errno) prints that message."""
    from tradelab.errors import ERROR_TYPES, os_error_line

    try:
        app()
    except SystemExit as exc:
        if exc.code == 2:
            _removed_flag_hint(sys.argv[1:])
        raise
    except ERROR_TYPES as exc:
        _fail(str(exc))
    except OSError as exc:
        line = os_error_line(exc)
        if line is None and exc.errno is None and exc.args:
            line = str(exc)  # e.g. FileExistsError("result folder ... pick another --out")
        if line is None:
            raise
        _fail(line)


if __name__ == "__main__":
    main()
