"""CLI commands, one module per stage; each exposes ``register(app)``.

Heavy imports (torch, ccxt, plotly) happen inside the command functions so that
``tradelab --help`` stays fast.

See docs/architecture.md.
"""
