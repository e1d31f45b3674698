"""A backtest's per-bar strategy returns as pandas objects that quantstats, empyrical,
pyfolio and ffn take as they are (simple returns, a UTC-aware DatetimeIndex).

Labels: the return of the position chosen after bar t is earned from the close of bar t
to the close of bar t+1, i.e. over bar t+1; it is labelled with bar t+1's open time (the
bar convention everywhere: a bar is named by its open time, UTC). So the first return is
labelled one bar after the first position's bar, and the labels are those of
:func:`backtests.vectorbt_export.to_vectorbt`'s ``pf.returns()``.

Two kinds (``kind=``):
    ``"equity"`` (default): the simple returns of the compounded equity (start 1 per pair,
        reinvested, fees charged on the traded value: ``res.equity``); per pair, or for the
        equal-weight book of the pairs (``res.portfolio_equity``). Compounding these gives
        the equity back exactly, as quantstats assumes.
    ``"pnl"``: the paper's additive Eq. 6 PnL per bar (one unit of notional per pair, no
        reinvestment); the book's is the mean over the pairs (the return on P units of
        capital). Summing, not compounding, gives the Eq. 6 totals.

``freq="1D"`` (any pandas offset): the returns of each calendar period (UTC), labelled by
its start: compounded for "equity", summed for "pnl". quantstats and empyrical assume
daily returns in their plots and defaults (252 or 365 periods a year), so hourly bars
are best handed over as daily ones (``periods_per_year=365`` for 24/7 markets).

See docs/env-and-backtest.md.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from backtests.protocols import BacktestLike

if TYPE_CHECKING:
    import pandas as pd

KINDS = ("equity", "pnl")


def return_labels(res: BacktestLike) -> pd.DatetimeIndex:
    """(T,) UTC labels of the bars the returns are earned in: bar t+1's open time for the
    position of bar t (the last one is one bar after the data's last bar). Without
    timestamps: hourly bars from 1970-01-01 (the engine's bar numbers)."""
    import pandas as pd

    from data_pipeline.utc import utc_index

    if res.index is None:
        base = pd.date_range("1970-01-01", periods=res.n_bars + 1, freq="h", tz="UTC")
        return pd.DatetimeIndex(base[1:], name="timestamp")
    idx = utc_index(res.index)
    step = idx[-1] - idx[-2] if len(idx) > 1 else pd.Timedelta(hours=1)
    if len(idx) == 0:
        return idx
    return pd.DatetimeIndex(idx[1:].append(pd.DatetimeIndex([idx[-1] + step])),
                            name="timestamp")


def _equity_returns(equity: np.ndarray) -> np.ndarray:
    """Simple returns of (T, ...) equity curves that start at 1 before bar 0; 0 after an
    account is wiped out (0 / 0)."""
    prev = np.concatenate([np.ones_like(equity[:1]), equity[:-1]], axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = equity / prev - 1.0
    return np.where(prev > 0, out, 0.0)


def strategy_returns(res: BacktestLike, kind: str = "equity",
                     per_pair: bool = False, freq: str | None = None
                     ) -> pd.Series | pd.DataFrame:
    """The strategy's per-bar returns (see the module docstring).

    Args:
        res: a :class:`~backtests.engine.BacktestResult`.
        kind: "equity" (compounded, default) or "pnl" (Eq. 6, additive).
        per_pair: False: one Series for the book of all pairs; True: a (T, P) DataFrame,
            one column per pair.
        freq: None (per bar) or a pandas offset such as "1D": one return per period.

    Returns:
        float64 Series named "returns" (or DataFrame with the pair names as columns),
        indexed by :func:`return_labels` (UTC), or by the periods' starts with ``freq``.
    """
    import pandas as pd

    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    labels = return_labels(res)
    if kind == "equity":
        values = _equity_returns(res.equity if per_pair else res.portfolio_equity)
    else:
        values = res.pnl if per_pair else res.pnl.mean(axis=1) if res.n_pairs else \
            np.zeros(res.n_bars)
    out: pd.DataFrame | pd.Series
    if per_pair:
        out = pd.DataFrame(values, index=labels, columns=pd.Index(res.pair_names, name="pair"))
    else:
        out = pd.Series(values, index=labels, name="returns")
    if freq is None:
        return out
    groups = out.resample(freq)
    return groups.sum() if kind == "pnl" else (1.0 + out).resample(freq).prod() - 1.0
