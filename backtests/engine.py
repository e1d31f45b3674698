"""Vectorised backtester: the paper's Eq. 6 PnL and a compounded equity curve from
positions and returns shaped (bars, pairs). No Python loop over bars or pairs.

Timing: ``returns[t]`` is the return earned by holding ``positions[t]`` (p_{t+1} =
C_{t+1}/C_t - 1 in DESIGN.md's convention; the caller aligns once, the engine never
shifts). The position before the first bar is flat.

Eq. 6 (additive, arithmetic, one unit of notional per pair, no reinvestment):

    pnl[t, p]  = positions[t, p] * returns[t, p] - |positions[t, p] - positions[t-1, p]| * c
    cum_pnl    = cumsum over bars;  total = sum over bars and pairs (the paper's headline)

Compounded equity (geometric, reinvested, one sub-account per pair starting at 1): the
position delta_t is traded at the close C_t of bar t into a fraction delta_t of the account's
value and then *held* (not rebalanced) until the position changes; each trade pays
``commission`` times its traded value. A long entry is sized so that notional + fee equals
the cash at hand (no leverage, so it is (value - fee) rather than value that ends up
invested); a short entry sells delta * value worth of the asset. This is exactly vectorbt's
``Portfolio.from_orders(size_type='targetpercent', fees=c)`` with an order only where the
position changes; ``equity[t]`` is the account value at the close of bar t+1, before any
trade there (the same point in time as ``cum_pnl[t]``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import pandas as pd

    from data_pipeline.panel import MarketPanel

log = logging.getLogger(__name__)

HOURLY_PERIODS_PER_YEAR = 8760.0


@dataclass(frozen=True)
class BacktestResult:
    """Per-bar arrays of a backtest, all (T, P) float64 unless stated.

    Attributes:
        positions: (T, P) int8 delta_t in {-1, 0, 1} actually held (0 where not available).
        returns: the returns earned (0 where not available).
        gross: positions * returns (additive PnL before costs).
        costs: |delta_t - delta_{t-1}| * commission (PnL lost to commission).
        pnl: gross - costs, Eq. 6 per step.
        cum_pnl: cumulative sum of ``pnl`` over bars (additive).
        equity: compounded account value per pair (start 1), see the module docstring.
        available: (T, P) bool, bars that count for per-pair statistics.
        commission, periods_per_year: the settings used.
        index: optional (T,) bar timestamps; pairs: optional pair names.
    """

    positions: np.ndarray
    returns: np.ndarray
    gross: np.ndarray
    costs: np.ndarray
    pnl: np.ndarray
    cum_pnl: np.ndarray
    equity: np.ndarray
    available: np.ndarray
    commission: float
    periods_per_year: float
    index: np.ndarray | None = None
    pairs: tuple[str, ...] | None = None
    meta: dict = field(default_factory=dict)

    @property
    def n_bars(self) -> int:
        return self.pnl.shape[0]

    @property
    def n_pairs(self) -> int:
        return self.pnl.shape[1]

    @property
    def pair_names(self) -> tuple[str, ...]:
        return self.pairs if self.pairs is not None else tuple(
            f"pair{i}" for i in range(self.n_pairs))

    @property
    def total_per_pair(self) -> np.ndarray:
        """(P,) Eq. 6 total PnL of each pair (additive)."""
        return self.pnl.sum(axis=0)

    @property
    def total(self) -> float:
        """Eq. 6 PnL summed over bars and pairs: the paper's headline figure."""
        return float(self.pnl.sum())

    @property
    def portfolio_pnl(self) -> np.ndarray:
        """(T,) per-step PnL summed over pairs (one unit of notional per pair)."""
        return self.pnl.sum(axis=1)

    @property
    def portfolio_cum_pnl(self) -> np.ndarray:
        """(T,) cumulative summed PnL (additive)."""
        return np.cumsum(self.portfolio_pnl)

    @property
    def portfolio_equity(self) -> np.ndarray:
        """(T,) compounded value of the equal-weight set of sub-accounts (start 1, each pair
        gets 1/P of the capital and compounds on its own, no cross-pair rebalancing)."""
        return self.equity.mean(axis=1)

    def metrics(self) -> dict:
        """Metrics per pair and overall, see :func:`backtests.metrics.compute_metrics`."""
        from backtests.metrics import compute_metrics

        return compute_metrics(self)

    def frames(self) -> dict[str, pd.DataFrame]:
        """The curves as DataFrames indexed by timestamp with one column per pair:
        keys positions, pnl, cum_pnl, equity, costs."""
        import pandas as pd

        idx = pd.DatetimeIndex(self.index, name="timestamp") if self.index is not None \
            else pd.RangeIndex(self.n_bars, name="bar")
        cols = pd.Index(self.pair_names, name="pair")
        return {name: pd.DataFrame(getattr(self, name), index=idx, columns=cols)
                for name in ("positions", "pnl", "cum_pnl", "equity", "costs")}


def _as_2d(name: str, arr, dtype=None) -> np.ndarray:
    a = np.asarray(arr, dtype=dtype)
    if a.ndim == 1:
        a = a[:, None]
    if a.ndim != 2:
        raise ValueError(f"{name} must be (bars, pairs) or (bars,), got shape {a.shape}")
    return a


def backtest(positions, returns, commission: float = 2e-5,
             periods_per_year: float = HOURLY_PERIODS_PER_YEAR, available=None, *,
             index=None, pairs=None) -> BacktestResult:
    """Backtest positions (T, P) in {-1, 0, 1} against returns (T, P) (1-D: one pair).

    ``returns[t]`` is earned by ``positions[t]`` (the engine never shifts); the position
    before bar 0 is flat. ``available`` (T, P) bool: where False the position is forced flat
    (closing a held position pays commission) and the return counts as 0; per-pair
    statistics use available bars only. ``periods_per_year``: 8760 for hourly 24/7 bars
    (:func:`data_pipeline.timeframes.periods_per_year`). Returns a :class:`BacktestResult`.
    """
    pos = _as_2d("positions", positions)
    ret = _as_2d("returns", returns, np.float64)
    if pos.shape != ret.shape:
        raise ValueError(f"positions {pos.shape} and returns {ret.shape} differ in shape")
    if not np.isfinite(commission) or commission < 0:
        raise ValueError(f"commission must be a finite number >= 0, got {commission}")
    if not periods_per_year > 0:
        raise ValueError(f"periods_per_year must be > 0, got {periods_per_year}")
    if pos.dtype.kind == "f" and not np.isfinite(pos).all():
        raise ValueError("positions contain NaN/inf: use 0 for flat")
    if pos.size and not np.isin(pos, (-1, 0, 1)).all():
        bad = np.unique(pos[~np.isin(pos, (-1, 0, 1))])[:5]
        raise ValueError(f"positions must be -1 (short), 0 (flat) or 1 (long); found {bad}")
    if available is None:
        avail = np.isfinite(ret)
    else:
        avail = _as_2d("available", available, bool)
        if avail.shape != ret.shape:
            raise ValueError(f"available {avail.shape} and returns {ret.shape} differ in shape")
        avail = avail & np.isfinite(ret)
    pos = np.where(avail, pos, 0).astype(np.int8)
    ret = np.where(avail, ret, 0.0)

    prev = np.zeros_like(pos)
    prev[1:] = pos[:-1]
    posf = pos.astype(np.float64)
    gross = posf * ret
    costs = np.abs(posf - prev) * commission
    pnl = gross - costs
    equity = compounded_equity(pos, ret, commission)
    return BacktestResult(
        positions=pos, returns=ret, gross=gross, costs=costs, pnl=pnl,
        cum_pnl=np.cumsum(pnl, axis=0), equity=equity, available=avail,
        commission=float(commission), periods_per_year=float(periods_per_year),
        index=None if index is None else np.asarray(index),
        pairs=None if pairs is None else tuple(str(p) for p in pairs),
    )


def compounded_equity(positions: np.ndarray, returns: np.ndarray,
                      commission: float) -> np.ndarray:
    """(T, P) compounded account value (start 1) at the close of bar t+1, before trading
    there; positions int (T, P) in {-1, 0, 1}, already masked. See the module docstring.

    State per bar: x = the asset's share of the account value before the trade. Flat and
    full-long accounts keep x = 0 / 1 exactly; a short's share drifts with the price, from
    its entry share y_e: x = y_e * rho / (1 - y_e + y_e * rho), rho = price now / at entry.
    A short can only be entered from flat (x = 0) or long (x = 1), so y_e = -1 / (1 - c (1 +
    x)) is known in closed form and the whole curve is one vectorised pass.
    """
    pos = positions.astype(np.int8)
    t, p = pos.shape
    f = float(commission)
    prev = np.zeros_like(pos)
    prev[1:] = pos[:-1]
    trade = pos != prev
    # Relative price P_t with P_0 = 1: P_{t+1} = P_t * (1 + r_t).
    price = np.ones((t + 1, p))
    np.cumprod(1.0 + returns, axis=0, out=price[1:])
    # Asset share right after an entry at a trade bar.
    y_entry = np.where(pos == -1, -1.0 / (1.0 - f * (1.0 + (prev == 1))), pos.astype(float))
    # Entry bar of the segment each bar belongs to (-1: flat since the start).
    rows = np.arange(t)[:, None]
    entry = np.maximum.accumulate(np.where(trade, rows, -1), axis=0)
    cols = np.broadcast_to(np.arange(p), (t, p))
    safe = np.maximum(entry, 0)
    y_e = np.where(entry >= 0, y_entry[safe, cols], 0.0)
    p_e = price[safe, cols]

    def drift(rho: np.ndarray) -> np.ndarray:
        return y_e * rho / (1.0 - y_e + y_e * rho)

    # Post-trade (or drifted) share held through bar t.
    held = np.where(trade, y_entry, drift(price[:-1] / p_e))
    # Pre-trade share at bar t: the previous bar's segment drifted to P_t.
    prev_entry_y = np.zeros((t, p))
    prev_entry_y[1:] = y_e[:-1]
    prev_p_e = np.ones((t, p))
    prev_p_e[1:] = p_e[:-1]
    rho_prev = price[:-1] / prev_p_e
    x_pre = prev_entry_y * rho_prev / (1.0 - prev_entry_y + prev_entry_y * rho_prev)
    # Fee as a share of the pre-trade value: long entries spend all cash (1 - x) on
    # notional + fee; others trade |target - x| of the value.
    fee = np.where(pos == 1, (1.0 - x_pre) * f / (1.0 + f), f * np.abs(pos - x_pre))
    fee = np.where(trade, fee, 0.0)
    growth = (1.0 - fee) * (1.0 + held * returns)
    return np.cumprod(growth, axis=0)


def backtest_frame(positions: pd.DataFrame, returns: pd.DataFrame, commission: float = 2e-5,
                   periods_per_year: float | None = None,
                   available: pd.DataFrame | None = None) -> BacktestResult:
    """Pandas front end: DataFrames indexed by timestamp with one column per pair (returns'
    index and columns decide; positions are aligned to them, missing -> flat).
    ``periods_per_year`` defaults to the index's bar size (8760 for hourly)."""
    import pandas as pd

    pos = positions.reindex(index=returns.index, columns=returns.columns).fillna(0)
    av = None if available is None else available.reindex(
        index=returns.index, columns=returns.columns).fillna(False).to_numpy(bool)
    if periods_per_year is None:
        periods_per_year = HOURLY_PERIODS_PER_YEAR
        if isinstance(returns.index, pd.DatetimeIndex) and len(returns.index) > 1:
            step = pd.Series(returns.index).diff().median()
            periods_per_year = pd.Timedelta(days=365) / step
    idx = returns.index.to_numpy() if isinstance(returns.index, pd.DatetimeIndex) else None
    return backtest(pos.to_numpy(), returns.to_numpy(np.float64), commission,
                    float(periods_per_year), av, index=idx,
                    pairs=[str(c) for c in returns.columns])


def backtest_panel(panel: MarketPanel, positions, split: str = "all",
                   commission: float = 2e-5) -> BacktestResult:
    """Backtest (T_split, P) positions on ``panel.split(split)`` with its returns,
    availability, timestamps, pair names and bar size."""
    from data_pipeline.timeframes import periods_per_year

    part = panel.split(split)
    pos = np.asarray(positions)
    if pos.shape != part.returns.shape:
        raise ValueError(f"positions have shape {pos.shape}; the {split!r} split of the "
                         f"panel has (bars, pairs) = {part.returns.shape}")
    res = backtest(pos, part.returns, commission, periods_per_year(panel.timeframe),
                   part.available, index=part.timestamps, pairs=part.pairs)
    res.meta.update(split=split, timeframe=panel.timeframe, shift_minutes=panel.shift_minutes,
                    synthetic=panel.synthetic, panel_fingerprint=panel.fingerprint())
    return res
