"""Metrics a trader expects, per pair and overall, from a :class:`BacktestResult`.

Units: PnL figures are Eq. 6 PnL, i.e. additive sums of per-bar returns on one unit of
notional per pair (0.10 = 10 % of one unit), never compounded unless the name says
``compounded``. "Overall" treats the P pairs as one book holding one unit per pair: its
per-bar PnL is the sum over pairs (so its total is the paper's headline figure), its
position statistics pool the bars of all pairs.

Per pair, statistics use the pair's available bars only (a pair not yet listed neither
dilutes exposure nor adds zero-PnL bars to its Sharpe ratio); overall uses every bar.

All vectorised over pairs (axis 0 = bars); no loops over bars.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from backtests.engine import BacktestResult

# name -> description (units, arithmetic/geometric); also the column order of tables.
METRICS: dict[str, str] = {
    "total_pnl": "Eq. 6 PnL summed over bars (additive, arithmetic)",
    "gross_pnl": "PnL before commission (additive)",
    "cost_drag": "PnL lost to commission, sum of |delta change| * c (additive)",
    "annual_return": "mean per-bar PnL * periods per year (arithmetic, not compounded)",
    "sharpe": "annualised Sharpe: mean / std (ddof 1) of per-bar PnL * sqrt(periods/yr), rf 0",
    "sortino": "annualised Sortino: mean / sqrt(mean(min(pnl, 0)^2)) * sqrt(periods/yr)",
    "max_drawdown": "largest fall of the additive cumulative PnL from its running peak "
                    "(peak starts at 0), in PnL units",
    "calmar": "annual_return / max_drawdown",
    "compounded_return": "final compounded equity - 1 (geometric, reinvested, fees on "
                         "traded value)",
    "compounded_max_drawdown": "largest fall of compounded equity from its peak, as a "
                               "fraction of the peak (geometric)",
    "n_trades": "bars at which the position changes (a long <-> short flip is one trade)",
    "n_reversals": "direct long <-> short flips",
    "turnover": "sum of |delta_t - delta_{t-1}| (units of notional traded)",
    "flip_rate": "fraction of bars at which the position changes (n_trades / bars): how "
                 "often the agent's decision changes",
    "exposure": "fraction of bars in the market (delta != 0)",
    "long_exposure": "fraction of bars long",
    "short_exposure": "fraction of bars short",
    "hit_rate": "fraction of in-market bars with positive gross PnL",
    "avg_holding_bars": "mean length in bars of a run of one non-flat position",
    "n_bars": "bars counted",
}


def _safe_div(a, b):
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    out = np.full(np.broadcast(a, b).shape, np.nan)
    np.divide(a, b, out=out, where=b != 0)
    return out


def _max_drawdown_additive(cum: np.ndarray) -> np.ndarray:
    peak = np.maximum.accumulate(np.maximum(cum, 0.0), axis=0)
    return (peak - cum).max(axis=0, initial=0.0)


def _max_drawdown_relative(equity: np.ndarray) -> np.ndarray:
    peak = np.maximum.accumulate(np.maximum(equity, 1.0), axis=0)
    return (1.0 - equity / peak).max(axis=0, initial=0.0)


def _return_stats(pnl: np.ndarray, mask: np.ndarray, ppy: float) -> dict[str, np.ndarray]:
    """Return statistics of (T, K) per-bar PnL over bars where mask (T, K)."""
    n = mask.sum(axis=0)
    x = np.where(mask, pnl, 0.0)
    total = x.sum(axis=0)
    mean = _safe_div(total, n)
    dev = np.where(mask, x - mean, 0.0)
    std = np.sqrt(_safe_div((dev ** 2).sum(axis=0), n - 1))
    downside = np.sqrt(_safe_div((np.minimum(x, 0.0) ** 2).sum(axis=0), n))
    cum = np.cumsum(x, axis=0)
    mdd = _max_drawdown_additive(cum)
    annual = mean * ppy
    return {
        "total_pnl": total,
        "annual_return": annual,
        "sharpe": _safe_div(mean, std) * np.sqrt(ppy),
        "sortino": _safe_div(mean, downside) * np.sqrt(ppy),
        "max_drawdown": mdd,
        "calmar": _safe_div(annual, mdd),
        "n_bars": n,
    }


def _position_counts(pos: np.ndarray, gross: np.ndarray, mask: np.ndarray) -> dict:
    """Counts (summable over pairs) from (T, K) positions."""
    prev = np.zeros_like(pos)
    prev[1:] = pos[:-1]
    change = pos != prev
    in_mkt = (pos != 0) & mask
    return {
        "n_trades": change.sum(axis=0),
        "n_reversals": (change & (pos * prev < 0)).sum(axis=0),
        "turnover": np.abs(pos.astype(np.int16) - prev).sum(axis=0),
        "in_market": in_mkt.sum(axis=0),
        "long": ((pos > 0) & mask).sum(axis=0),
        "short": ((pos < 0) & mask).sum(axis=0),
        "hits": (in_mkt & (gross > 0)).sum(axis=0),
        "runs": (change & (pos != 0)).sum(axis=0),
        "bars": mask.sum(axis=0),
    }


def _position_stats(c: dict) -> dict[str, np.ndarray]:
    return {
        "n_trades": c["n_trades"],
        "n_reversals": c["n_reversals"],
        "turnover": c["turnover"].astype(np.float64),
        "flip_rate": _safe_div(c["n_trades"], c["bars"]),
        "exposure": _safe_div(c["in_market"], c["bars"]),
        "long_exposure": _safe_div(c["long"], c["bars"]),
        "short_exposure": _safe_div(c["short"], c["bars"]),
        "hit_rate": _safe_div(c["hits"], c["in_market"]),
        "avg_holding_bars": _safe_div(c["in_market"], c["runs"]),
    }


def _py(v):
    """numpy scalar -> JSON-friendly Python (NaN -> None)."""
    v = v.item() if hasattr(v, "item") else v
    if isinstance(v, float) and not np.isfinite(v):
        return None
    return v


def compute_metrics(res: BacktestResult) -> dict:
    """``{"overall": {metric: value}, "per_pair": {pair: {metric: value}}}`` with the
    metrics of :data:`METRICS` (undefined ratios, e.g. Sharpe of a flat book, are None)."""
    ppy = res.periods_per_year
    mask = res.available
    # Per pair.
    per = _return_stats(res.pnl, mask, ppy)
    per.update(_position_stats(_position_counts(res.positions, res.gross, mask)))
    per["gross_pnl"] = np.where(mask, res.gross, 0.0).sum(axis=0)
    per["cost_drag"] = res.costs.sum(axis=0)
    per["compounded_return"] = res.equity[-1] - 1.0 if res.n_bars else np.zeros(res.n_pairs)
    per["compounded_max_drawdown"] = _max_drawdown_relative(res.equity)
    # Overall: one book, per-bar PnL summed over pairs; counts pooled.
    book = res.portfolio_pnl[:, None]
    ov = _return_stats(book, np.ones_like(book, bool), ppy)
    counts = {k: v.sum() for k, v in _position_counts(res.positions, res.gross, mask).items()}
    ov.update(_position_stats(counts))
    ov["n_bars"] = np.asarray(res.n_bars)
    ov["gross_pnl"] = res.gross.sum()
    ov["cost_drag"] = res.costs.sum()
    eq = res.portfolio_equity[:, None]
    ov["compounded_return"] = eq[-1] - 1.0 if res.n_bars else np.zeros(1)
    ov["compounded_max_drawdown"] = _max_drawdown_relative(eq)
    overall = {k: _py(np.ravel(ov[k])[0]) for k in METRICS}
    per_pair = {name: {k: _py(per[k][i]) for k in METRICS}
                for i, name in enumerate(res.pair_names)}
    return {"overall": overall, "per_pair": per_pair}


def metrics_table(metrics: dict):
    """A DataFrame, one row per pair plus 'ALL', one column per metric."""
    import pandas as pd

    rows = dict(metrics["per_pair"])
    rows["ALL"] = metrics["overall"]
    return pd.DataFrame.from_dict(rows, orient="index")[list(METRICS)]
