"""Market data: download (ccxt, archive), import, the Parquet store, resampling, features,
and the synthetic market. Needs no torch and never imports ``tradelab``.

See docs/market-data.md, docs/store.md and docs/download.md."""
