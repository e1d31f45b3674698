"""Small hand-built market panels for the env/backtest tests (random-walk closes)."""

from __future__ import annotations

import numpy as np

from data_pipeline.panel import MarketPanel


def random_panel(n_bars: int = 400, n_pairs: int = 3, seed: int = 0,
                 listing: tuple[int, ...] | None = None, outage: tuple[int, int, int] | None = None,
                 train_frac: float = 0.6, vol: float = 0.01,
                 shift_minutes: int = 0) -> MarketPanel:
    """Random-walk closes -> MarketPanel with simple z-scored pct-change features.

    listing: first bar with a close, per pair (None: all from bar 0).
    outage: (pair, first_bar, last_bar) with no bars.
    """
    rng = np.random.default_rng(seed)
    close = 100.0 * np.exp(np.cumsum(rng.normal(0, vol, (n_bars, n_pairs)), axis=0))
    if listing is not None:
        for p, first in enumerate(listing):
            close[:first, p] = np.nan
    if outage is not None:
        p, a, b = outage
        close[a:b + 1, p] = np.nan
    available, returns = availability_and_returns(close)
    pct = np.zeros_like(close)
    with np.errstate(invalid="ignore"):
        pct[1:] = close[1:] / close[:-1] - 1.0
    pct = np.nan_to_num(pct)
    z = np.clip(pct / vol, -5, 5).astype(np.float32)
    features = np.stack([z * 1.1, z * 0.9, z], axis=-1).astype(np.float32)
    features[~available] = 0.0
    ts = np.datetime64("2021-01-01T00:00", "ns") + np.arange(n_bars) * np.timedelta64(1, "h")
    train_end = ts[int(n_bars * train_frac)]
    return MarketPanel(timestamps=ts, pairs=tuple(f"P{i}/USDT" for i in range(n_pairs)),
                       close=close, features=features, returns=returns, available=available,
                       train_end=train_end, timeframe="1h", synthetic=True,
                       shift_minutes=shift_minutes)


def availability_and_returns(close: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(T, N) closes (NaN: no bar) -> availability (a bar is tradable where it and the next
    bar have a close) and simple returns C_{t+1}/C_t - 1 (0 where unavailable)."""
    exists = np.isfinite(close)
    available = np.zeros_like(exists)
    available[:-1] = exists[:-1] & exists[1:]
    with np.errstate(invalid="ignore"):
        ret = np.zeros_like(close)
        ret[:-1] = close[1:] / close[:-1] - 1.0
    return available, np.where(available, ret, 0.0)
