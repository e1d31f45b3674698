"""Results out to the quant ecosystem: round trips (by hand and against vectorbt's trade
records), to_vectorbt() against our compounded equity, per-bar returns that quantstats and
empyrical take, MarketPanel.to_frame(), trades.parquet in every result folder, every
timestamp UTC-aware, read back with pyarrow and polars."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from backtests.costs import CostModel
from backtests.engine import backtest, backtest_panel
from backtests.results import write_result
from backtests.trades import TRADE_COLUMNS
from dashboards.result_files import read_result
from tests._panels import random_panel

C = 1e-3


@pytest.fixture(scope="module")
def panel():
    # Pair 1 lists at bar 150, pair 2 has an outage at bars 60..69.
    return random_panel(n_bars=400, n_pairs=3, seed=5, listing=(0, 150, 0), outage=(2, 60, 69))


def _sticky_positions(shape, seed):
    rng = np.random.default_rng(seed)
    t, p = shape
    pos = np.zeros(shape, np.int8)
    cur = np.zeros(p, np.int8)
    for i in range(t):
        move = rng.random(p) < 0.25
        cur = np.where(move, rng.integers(-1, 2, p), cur).astype(np.int8)
        pos[i] = cur
    return pos


def test_round_trips_by_hand():
    close = np.array([100, 101, 103, 102, 99, 100, 98, 99], np.float64)
    pos = np.array([0, 1, 1, -1, -1, 0, 1], np.int8)
    idx = np.datetime64("2021-03-15T00:00", "ns") + np.arange(7) * np.timedelta64(1, "h")
    res = backtest(pos, close=close, cost_model=CostModel(C), index=idx, pairs=["X/USDT"])
    trades = res.trades()
    assert list(trades.columns) == list(TRADE_COLUMNS)
    r = np.log1p(close[1:] / close[:-1] - 1)     # Eq. 6 pays log returns by default
    want = pd.DataFrame({
        "side": ["long", "short", "long"],
        "entry_bar": [1, 3, 6], "exit_bar": [3, 5, 7],
        "entry_price": [101.0, 102.0, 98.0], "exit_price": [102.0, 100.0, 99.0],
        "bars_held": [2, 2, 1],
        "gross_pnl": [r[1] + r[2], -(r[3] + r[4]), r[6]],
        "cost": [2 * C, 2 * C, C],             # entry + exit legs; the open trip only entry
        "return": [102 / 101 - 1, -(100 / 102 - 1), 99 / 98 - 1],
        "is_open": [False, False, True]})
    for col in want:
        got = trades[col].tolist()
        if want[col].dtype.kind == "f":
            np.testing.assert_allclose(got, want[col], rtol=0, atol=1e-15, err_msg=col)
        else:
            assert got == want[col].tolist(), col
    np.testing.assert_allclose(trades["pnl"], want["gross_pnl"] - want["cost"], atol=1e-15)
    assert trades["pnl"].sum() == pytest.approx(res.total, abs=1e-15)
    assert (trades["pair"] == "X/USDT").all()
    hours = ["01:00", "03:00", "06:00"], ["03:00", "05:00", "07:00"]   # 07:00: after the end
    for col, hh in zip(("entry_time", "exit_time"), hours, strict=True):
        assert str(trades[col].dt.tz) == "UTC"
        assert trades[col].dt.strftime("%H:%M").tolist() == hh


def test_round_trips_of_many_pairs_sum_to_the_backtest_and_match_vectorbt(panel):
    pytest.importorskip("vectorbt")
    part = panel.split("train")
    res = backtest_panel(panel, _sticky_positions(part.returns.shape, 1), "train",
                         CostModel(C))
    trades = res.trades()
    per_pair = trades.groupby("pair", sort=False)["pnl"].sum()
    np.testing.assert_allclose(per_pair[list(res.pair_names)], res.total_per_pair,
                               rtol=0, atol=1e-12)
    assert (trades["bars_held"] == trades["exit_bar"] - trades["entry_bar"]).all()
    # A trip holds one position from entry to exit, through any outage it spans
    # (gaps="carry": an outage stops trading, it does not close the position).
    for row in trades.itertuples():
        j = res.pair_names.index(row.pair)
        held = res.positions[row.entry_bar:row.exit_bar, j]
        assert (held == (1 if row.side == "long" else -1)).all()
    # vectorbt's own trade records of the same portfolio: same trips, times and prices.
    # (vectorbt lists them by column, then by entry, as we do.)
    rec = res.to_vectorbt().trades.records_readable
    assert len(rec) == len(trades) > 50
    assert rec["Column"].tolist() == trades["pair"].tolist()
    assert rec["Direction"].str.lower().tolist() == trades["side"].tolist()
    assert (rec["Entry Timestamp"].to_numpy() == trades["entry_time"].to_numpy()).all()
    assert (rec["Exit Timestamp"].to_numpy() == trades["exit_time"].to_numpy()).all()
    np.testing.assert_allclose(rec["Avg Entry Price"], trades["entry_price"], rtol=1e-12)
    np.testing.assert_allclose(rec["Avg Exit Price"], trades["exit_price"], rtol=1e-12)
    assert ((rec["Status"] == "Open").to_numpy() == trades["is_open"].to_numpy()).all()


def test_to_vectorbt_equals_our_compounded_equity(panel):
    pytest.importorskip("vectorbt")
    from backtests.vectorbt_export import equity_from_portfolio

    for split, fee, seed in (("train", 2e-5, 2), ("test", 1e-3, 3)):
        part = panel.split(split)
        res = backtest_panel(panel, _sticky_positions(part.returns.shape, seed), split,
                             CostModel(fee))
        pf = res.to_vectorbt()
        np.testing.assert_allclose(equity_from_portfolio(pf), res.equity, rtol=0, atol=1e-9)
        np.testing.assert_allclose(pf.final_value().to_numpy(), res.equity[-1], rtol=0,
                                   atol=1e-9)
        assert str(pf.wrapper.index.tz) == "UTC" and len(pf.wrapper.index) == part.n_bars + 1
        assert list(pf.wrapper.columns) == list(panel.pairs)
        # Without the close prices (a result from returns alone): the same equity.
        bare = backtest(res.positions, res.returns, CostModel(fee), available=res.available)
        np.testing.assert_allclose(equity_from_portfolio(bare.to_vectorbt()), res.equity,
                                   rtol=0, atol=1e-9)


def test_strategy_returns_for_quantstats_and_empyrical(panel):
    qs = pytest.importorskip("quantstats")
    ep = pytest.importorskip("empyrical")
    part = panel.split("train")
    res = backtest_panel(panel, _sticky_positions(part.returns.shape, 4), "train",
                         CostModel(C))
    r = res.strategy_returns()
    assert isinstance(r, pd.Series) and str(r.index.tz) == "UTC" and len(r) == res.n_bars
    # Labelled by the bar the return is earned in: one bar after the position's bar.
    assert r.index[0] == pd.Timestamp(part.timestamps[1], tz="UTC")
    np.testing.assert_allclose(np.cumprod(1 + r.to_numpy()), res.portfolio_equity,
                               rtol=1e-12)
    per_pair = res.strategy_returns(per_pair=True)
    assert list(per_pair.columns) == list(panel.pairs)
    np.testing.assert_allclose((1 + per_pair).cumprod().to_numpy(), res.equity, rtol=1e-12)
    pnl = res.strategy_returns(kind="pnl", per_pair=True)
    np.testing.assert_array_equal(pnl.to_numpy(), res.pnl)
    assert res.strategy_returns(kind="pnl").sum() == pytest.approx(res.total / 3)
    with pytest.raises(ValueError, match="kind"):
        res.strategy_returns(kind="log")
    # Both libraries take the series as it is and agree with each other and by hand.
    mine = r.mean() / r.std(ddof=1) * np.sqrt(8760)
    assert qs.stats.sharpe(r, periods=8760) == pytest.approx(mine, rel=1e-9)
    assert ep.sharpe_ratio(r, annualization=8760) == pytest.approx(mine, rel=1e-9)
    wealth = np.cumprod(1 + r.to_numpy())
    dd = (wealth / np.maximum.accumulate(np.maximum(wealth, 1.0)) - 1).min()
    assert qs.stats.max_drawdown(r) == pytest.approx(dd, rel=1e-9)
    assert ep.max_drawdown(r) == pytest.approx(dd, rel=1e-9)
    report = qs.reports.metrics(r, mode="basic", display=False, periods_per_year=8760)
    assert isinstance(report, pd.DataFrame) and "Sharpe" in report.index
    # Daily returns (what quantstats' plots and empyrical's defaults assume): compounded
    # per UTC day, labelled by the day; compounding them ends at the same equity.
    daily = res.strategy_returns(freq="1D")
    assert str(daily.index.tz) == "UTC" and (daily.index == daily.index.normalize()).all()
    assert len(daily) == len(np.unique(r.index.normalize()))
    assert np.prod(1 + daily.to_numpy()) == pytest.approx(res.portfolio_equity[-1], rel=1e-12)
    assert res.strategy_returns("pnl", freq="1D").sum() == pytest.approx(res.total / 3)
    assert ep.annual_return(daily, annualization=365) == pytest.approx(
        res.portfolio_equity[-1] ** (365 / len(daily)) - 1, rel=1e-9)


def test_market_panel_to_frame(panel):
    df = panel.to_frame()
    assert df.index.names == ["timestamp", "pair"] and len(df) == panel.n_bars * panel.n_pairs
    assert str(df.index.levels[0].tz) == "UTC"
    close = df["close"].unstack("pair")
    assert list(close.columns) == list(panel.pairs)
    np.testing.assert_array_equal(close.to_numpy(), panel.close)
    np.testing.assert_array_equal(df["return"].unstack("pair").to_numpy(), panel.returns)
    np.testing.assert_array_equal(df["available"].unstack("pair").to_numpy(),
                                  panel.available)
    np.testing.assert_array_equal(df["close_pct"].unstack("pair").to_numpy(),
                                  panel.features[:, :, 2])
    assert df["train"].unstack("pair").iloc[:, 0].tolist() == panel.train_mask.tolist()


def test_result_folder_has_trades_and_utc_timestamps_read_by_pyarrow_and_polars(
        panel, tmp_path):
    import pyarrow.parquet as pq

    pl = pytest.importorskip("polars")
    part = panel.split("test")
    res = backtest_panel(panel, _sticky_positions(part.returns.shape, 6), "test")
    out = write_result(res, tmp_path / "bt", meta={"strategy": "sticky"})
    for name, cols in (("curves", ["timestamp"]), ("portfolio", ["timestamp"]),
                       ("trades", ["entry_time", "exit_time"])):
        schema = pq.read_schema(out / f"{name}.parquet")
        for col in cols:
            assert str(schema.field(col).type) == "timestamp[ns, tz=UTC]", (name, col)
    trades = pl.read_parquet(out / "trades.parquet")
    assert trades.columns == list(TRADE_COLUMNS) and trades.height == len(res.trades())
    assert trades["pnl"].sum() == pytest.approx(res.total)
    assert str(trades.schema["entry_time"]) == "Datetime(time_unit='ns', time_zone='UTC')"
    back = read_result(out)
    assert str(back.curves["timestamp"].dt.tz) == "UTC"
    assert back.trades is not None and len(back.trades) == trades.height
    assert back.meta["start"].endswith("+00:00")
    assert pd.Timestamp(back.meta["start"]) == pd.Timestamp(part.timestamps[0], tz="UTC")


def test_reader_takes_old_folders_with_naive_timestamps_and_no_trades(panel, tmp_path):
    part = panel.split("test")
    out = write_result(backtest_panel(panel, _sticky_positions(part.returns.shape, 7),
                                      "test"), tmp_path / "old")
    for name in ("curves", "portfolio"):
        df = pd.read_parquet(out / f"{name}.parquet")
        df["timestamp"] = df["timestamp"].dt.tz_localize(None)   # as version 1 wrote them
        df.to_parquet(out / f"{name}.parquet", index=False)
    (out / "trades.parquet").unlink()
    back = read_result(out)
    assert str(back.curves["timestamp"].dt.tz) == "UTC" and back.trades is None
    assert back.curves["timestamp"].iloc[0] == pd.Timestamp(part.timestamps[0], tz="UTC")
