"""Market data: download (ccxt, archive), import, the Parquet store, resampling, features,
and the synthetic market. Needs no torch and never imports ``tradelab``."""
