"""The CLI's fixed-choice options as enums: typer turns them into click ``Choice``
parameters, so ``--help`` lists the choices, a wrong value is refused before anything runs
(exit 2, naming the choices) and the shell completion (``tradelab --install-completion``)
completes them. ``StrEnum``: a member is its text (``Engine.RAY == "ray"``)."""

from __future__ import annotations

from enum import StrEnum


class Engine(StrEnum):
    """Where the runs of an experiment execute."""

    LOCAL = "local"
    RAY = "ray"


class Device(StrEnum):
    """Where a grid's populations train (``tradelab.experiments.trading.grid.DEVICES``)."""

    CPU = "cpu"
    CUDA = "cuda"


class Returns(StrEnum):
    """The reading of Eq. 6's return p_{t+1} (``backtests.costs.RETURN_KINDS``)."""

    LOG = "log"
    SIMPLE = "simple"


class Costs(StrEnum):
    """The cost presets (``backtests.costs.PRESETS``; a test holds the two equal)."""

    PAPER = "paper"
    BINANCE_SPOT = "binance-spot"
    ZERO = "zero"


class Split(StrEnum):
    """A period of a panel."""

    TRAIN = "train"
    TEST = "test"
    ALL = "all"


class Source(StrEnum):
    """Where `data download` takes candles from."""

    API = "api"
    ARCHIVE = "archive"


class Preset(StrEnum):
    """The synthetic market's presets (``data_pipeline.synthetic.PRESETS``, repeated here so
    the CLI starts without importing scipy; a test holds the two equal)."""

    TINY = "tiny"
    SMALL = "small"
    DEMO = "demo"
    FULL = "full"


class DemoPreset(StrEnum):
    """The presets `tradelab demo` runs on."""

    TINY = "tiny"
    SMALL = "small"
    DEMO = "demo"
