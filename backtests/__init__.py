"""PnL (paper Eq. 6) and metrics from positions and returns; shift sweeps; seed tables.

See docs/env-and-backtest.md."""
