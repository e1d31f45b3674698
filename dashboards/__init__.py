"""Plotly figures and self-contained HTML pages built from result files.

See docs/experiments.md."""
