"""A random-walk MarketPanel for the benchmarks (14 pairs x 40,000 hourly bars by default)."""

from __future__ import annotations

import numpy as np

from data_pipeline.panel import MarketPanel


def random_market(n_bars: int = 40_000, n_pairs: int = 14, seed: int = 0) -> MarketPanel:
    rng = np.random.default_rng(seed)
    close = 100.0 * np.exp(np.cumsum(rng.normal(0, 0.01, (n_bars, n_pairs)), axis=0))
    # Later listings, as in the paper's data: pair p lists at bar 500 * p.
    for p in range(n_pairs):
        close[: 500 * p, p] = np.nan
    exists = np.isfinite(close)
    available = np.zeros_like(exists)
    available[:-1] = exists[:-1] & exists[1:]
    returns = np.zeros_like(close)
    with np.errstate(invalid="ignore"):
        returns[:-1] = np.where(available[:-1], close[1:] / close[:-1] - 1.0, 0.0)
    z = np.clip(np.nan_to_num(np.vstack([np.zeros((1, n_pairs)), returns[:-1]])) / 0.01, -5, 5)
    features = np.stack([z, z, z], axis=-1).astype(np.float32)
    features[~available] = 0
    ts = np.datetime64("2017-08-17T05:00", "ns") + np.arange(n_bars) * np.timedelta64(1, "h")
    return MarketPanel(timestamps=ts, pairs=tuple(f"PAIR{i}/USDT" for i in range(n_pairs)),
                       close=close, features=features, returns=returns, available=available,
                       train_end=ts[int(n_bars * 0.8)], synthetic=True)
