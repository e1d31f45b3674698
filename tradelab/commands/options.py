"""Options that several commands take, declared once: the same flag has the same name,
default, check and help text wherever it appears (``--features``, ``--epochs``,
``--engine``, ``--address``, ``--workers``, ``--yes``, ``--no-population``, ``--device``)."""

from __future__ import annotations

from pathlib import Path

import typer

from tradelab.commands.checks import MAX_EPOCHS, MAX_WORKERS, int_range
from tradelab.commands.choices import Device, Engine

FEATURES_HELP = "Folder of built panels (default: $TRADELAB_DATA/features)."
YES_HELP = "Run a grid of more than 1,000 runs (a guard against a typo such as 0-100000)."


def features_option(help: str = FEATURES_HELP) -> Path | None:
    """``--features DIR``: the folder of panels ``tradelab data build`` wrote."""
    return typer.Option(None, "--features", help=help)


def epochs_option(help: str) -> int | None:
    """``--epochs N``: epochs per run, 1..10**7; None keeps the config's."""
    return typer.Option(None, "--epochs", callback=int_range(1, MAX_EPOCHS), help=help)


def engine_option() -> Engine:
    """``--engine local|ray``: where a grid's runs train."""
    return typer.Option(Engine.LOCAL, "--engine", help="local (process pool) or ray.")


def address_option() -> str | None:
    """``--address``: the Ray cluster of ``--engine ray``."""
    return typer.Option(None, "--address",
                        help="Ray cluster address (default: a local Ray instance).")


def workers_option(default: int | None = None,
                   help: str = "Local processes (default: all cores).") -> int | None:
    """``--workers N``: processes at once, 1..4096 (None: one per core)."""
    return typer.Option(default, "--workers", callback=int_range(1, MAX_WORKERS), help=help)


def yes_option(help: str = YES_HELP) -> bool:
    """``--yes``: the guard against grids of more than 1,000 runs is lifted."""
    return typer.Option(False, "--yes", help=help)


POPULATION_HELP = ("Train the runs that can batch (same network shape and panel) as "
                   "populations, one process per population, split evenly over --workers "
                   "(default); --no-population: one process per run, as before "
                   "(docs/population.md).")


def population_option(help: str = POPULATION_HELP) -> bool:
    """``--population/--no-population``: a grid's runs train as populations (default) or
    one process per run (``help``: what batches in this command's grid)."""
    return typer.Option(True, "--population/--no-population", help=help)


def device_option() -> Device:
    """``--device cpu|cuda``: where a grid's populations train."""
    return typer.Option(Device.CPU, "--device",
                        help="Where the populations train: cpu (default) or cuda (the "
                        "batched reference update on the GPU; refused where torch sees no "
                        "GPU).")
