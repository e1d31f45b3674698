"""Placeholder: commands are added by their issue."""

import typer


def register(app: typer.Typer) -> None:
    """Add this module's commands to ``app``."""
