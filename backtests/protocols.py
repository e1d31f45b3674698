"""What the exporters (:mod:`backtests.series`, :mod:`backtests.vectorbt_export`) read from
a backtest: the part of :class:`backtests.engine.BacktestResult` they use, as a Protocol,
so they need not import the engine (which imports them).

See docs/env-and-backtest.md."""

from __future__ import annotations

from typing import Protocol

import numpy as np

from backtests.costs import CostModel


class BacktestLike(Protocol):
    """A :class:`~backtests.engine.BacktestResult` as the exporters see it ((T, P) arrays).
    Every member is read-only (properties), so the frozen dataclass fits."""

    @property
    def positions(self) -> np.ndarray: ...

    @property
    def returns(self) -> np.ndarray: ...

    @property
    def pnl(self) -> np.ndarray: ...

    @property
    def equity(self) -> np.ndarray: ...

    @property
    def cost_model(self) -> CostModel: ...

    @property
    def periods_per_year(self) -> float: ...

    @property
    def index(self) -> np.ndarray | None: ...

    @property
    def n_bars(self) -> int: ...

    @property
    def n_pairs(self) -> int: ...

    @property
    def pair_names(self) -> tuple[str, ...]: ...

    @property
    def portfolio_equity(self) -> np.ndarray: ...

    def price_path(self) -> np.ndarray: ...
