"""Logging set-up for the CLI. Library code only calls ``logging.getLogger(__name__)``.

See docs/architecture.md."""

from __future__ import annotations

import logging

from rich.console import Console
from rich.logging import RichHandler

# soft_wrap: error lines stay whole when output is piped or captured.
console = Console(stderr=True, soft_wrap=True)


def setup_logging(verbose: bool = False) -> None:
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(message)s",
        datefmt="[%X]",
        handlers=[RichHandler(console=console, show_path=False, rich_tracebacks=False)],
        force=True,
    )
    for noisy in ("asyncio", "urllib3", "ccxt", "matplotlib", "numba"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
