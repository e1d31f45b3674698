"""Eq. 6 of the paper (*Integrating Contractive Loss in Proximal Policy Optimization for
Robust Decision-Making*), written to be read: the PnL of held positions, bar by bar, with
plain loops (docs/env-and-backtest.md, its first section and "The cost model"). The fast
paths compute the same numbers and are tested against it on random inputs
(tests/test_eq6_reference.py): the backtester's numpy paths (``backtests.engine._eq6``,
:func:`backtests.costed.eq6_pnl`), its C kernel (``backtests/_fused.c``) and the trading
env's reward (:mod:`tradelab.envs.trading`).
"""

from __future__ import annotations

import numpy as np


def eq6_pnl(positions, returns, trade_cost, short_rate: float = 0.0,
            long_rate: float = 0.0) -> np.ndarray:
    """Eq. 6 PnL per bar and pair, on one unit of notional per pair:

        pnl_t = delta_t * g_t - |delta_t - delta_{t-1}| * u_t - h(delta_t),  delta_{-1} = 0

    Args:
        positions: (T, P) delta_t in {-1, 0, 1}, the position held from the close of bar t
            to the close of bar t + 1 (what a policy chose after bar t closed).
        returns: (T, P) g_t, the return that position earns: log(C_{t+1}/C_t) or
            C_{t+1}/C_t - 1, whichever reading Eq. 6 pays (``CostModel.eq6_returns``).
        trade_cost: u_t, the cost per unit of notional traded (the paper's c = 2e-5): one
            number, or (T, P) per bar (``CostModel.trade_rates``). A flip trades 2 units.
        short_rate, long_rate: h(delta), the cost per bar of holding a short or a long
            position, a fraction of the notional (0: the paper's Eq. 6).

    Returns (T, P) float64 PnL, in the units of ``returns``.
    """
    delta = np.asarray(positions)
    g = np.asarray(returns, np.float64)
    u = np.broadcast_to(np.asarray(trade_cost, np.float64), delta.shape)
    pnl = np.zeros(delta.shape)
    for p in range(delta.shape[1]):
        before = 0  # flat before the first bar
        for t in range(delta.shape[0]):
            d = int(delta[t, p])
            holding = short_rate if d < 0 else long_rate if d > 0 else 0.0
            pnl[t, p] = d * g[t, p] - abs(d - before) * u[t, p] - holding
            before = d
    return pnl
