"""The temporal-shift sweep: shifted panels, the stacked batch, flat and buy-and-hold at
every shift against bars resampled independently with pandas, a sub-period, and the sweep
of a trained agent (its shift-0 column equals its own backtest)."""

from __future__ import annotations

import json
from dataclasses import asdict

import numpy as np
import pandas as pd
import pytest

from backtests.costs import CostModel
from backtests.shift import stack_shifts, sweep
from strategies.baselines import buy_and_hold, flat
from tradelab.experiments.trading.data import DataSpec, load_panel, shifted_panels
from tradelab.experiments.trading.grid import ExperimentSpec, run_experiment
from tradelab.experiments.trading.shift_sweep import parse_period, parse_range, run_shift_sweep

TINY = asdict(DataSpec(kind="synthetic", preset="tiny"))
SHIFTS = [-15, -7, 0, 5, 15]


@pytest.fixture(scope="module")
def panels():
    return shifted_panels(TINY, SHIFTS)


def _pandas_hold_pnl(shift: int, split: str, period=None) -> float:
    """Sum over pairs of the Eq. 6 PnL (no costs, log returns: the default reading) of
    buy-and-hold carried through gaps, from complete shifted hourly bars: long from a pair's
    first available bar (bar t with neighbours t-1 and t+1, the panel's availability rule; a
    train split's last bar is unavailable), earning log(C_{t+1}/C_t) on available bars and,
    elsewhere, the log move of the last known closes inside the split (and period)."""
    from data_pipeline.synthetic import generate_minutes, preset_config

    cfg = preset_config("tiny")
    split_at = pd.Timestamp(cfg.train_end, tz="UTC")
    total = 0.0
    for df in generate_minutes(cfg, 0).values():
        s = df.set_index("timestamp")["close"]
        g = s.resample("1h", offset=f"{shift}min")
        bars = g.last()[g.count() == 60]
        gap = bars.index.to_series().diff()
        ok_prev = gap == pd.Timedelta("1h")
        ok_next = gap.shift(-1) == pd.Timedelta("1h")
        ret = np.log(bars.shift(-1) / bars)[ok_prev & ok_next]
        grid = pd.date_range(bars.index[0], bars.index[-1], freq="1h")
        inside = grid < split_at if split == "train" else grid >= split_at
        if period is not None:
            inside &= (grid >= period[0]) & (grid < period[1])
        grid = grid[inside]
        if not len(grid):
            continue
        avail = grid.isin(ret.index)
        if split == "train" and bars.index[-1] >= split_at and period is None:
            avail[-1] = False                      # the bar before the test period
        if not avail.any():
            continue
        filled = bars.reindex(grid).ffill().to_numpy()
        nxt = np.append(filled[1:], filled[-1])    # no close after the window
        across = np.nan_to_num(np.log(nxt / filled))
        earned = np.where(avail, ret.reindex(grid).to_numpy(), across)
        total += float(earned[int(np.argmax(avail)):].sum())
    return total


def test_parse_range_and_period():
    assert parse_range("-15..15") == list(range(-15, 16))
    assert parse_range("-15..15:5") == [-15, -10, -5, 0, 5, 10, 15]
    assert parse_range("5,0,-5") == [-5, 0, 5]
    with pytest.raises(ValueError, match="LOW..HIGH"):
        parse_range("15..-15")
    with pytest.raises(ValueError, match="START..END"):
        parse_period("2021-01-01")
    with pytest.raises(ValueError, match="after START"):
        parse_period("2021-02-01..2021-01-01")


def test_shifted_panels_use_unshifted_statistics(panels):
    from data_pipeline.synthetic import synthetic_panel

    assert panels[0].fingerprint() == load_panel(TINY).fingerprint()
    assert panels[-7].fingerprint() == synthetic_panel("tiny", shift_minutes=-7).fingerprint()
    ts = pd.Timestamp(panels[-7].timestamps[0])
    assert ts.minute == 53  # bars open at HH:00 - 7 min
    assert all(p.meta["stats_shift_minutes"] == 0 for p in panels.values())


@pytest.mark.slow
def test_flat_is_zero_and_buy_and_hold_is_the_sum_of_shifted_returns(panels):
    batch = stack_shifts(panels)
    assert batch.panel.n_pairs == 2 * len(SHIFTS) * 4
    pnl = sweep(batch, {"flat": flat, "hold": buy_and_hold}, cost_model=CostModel(commission=0.0))
    assert pnl["flat"].shape == (2, len(SHIFTS), 4)
    np.testing.assert_array_equal(pnl["flat"], 0.0)
    got = pnl["hold"].sum(axis=2)
    want = np.array([[_pandas_hold_pnl(k, s) for k in SHIFTS] for s in ("train", "test")])
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)
    assert len(np.unique(np.round(got[0], 9))) == len(SHIFTS)  # shifts really differ
    # With costs every entry and exit pays c: PnL drops, by a multiple of c.
    costly = sweep(batch, {"hold": buy_and_hold}, CostModel(commission=1e-3))["hold"]
    costly = costly.sum(axis=2)
    n_trades = (got - costly) / 1e-3
    assert np.all(np.round(n_trades) >= 4) and np.allclose(n_trades, np.round(n_trades))


def test_sub_period(panels):
    period = parse_period("2021-02-01..2021-02-10")
    batch = stack_shifts(panels, period=period)
    assert batch.bars[1].sum() == 0 and batch.bars[0].min() > 200  # all inside train
    pnl = sweep(batch, {"hold": buy_and_hold}, cost_model=CostModel(commission=0.0))["hold"]
    assert np.isnan(pnl[1]).all()
    p = tuple(pd.Timestamp(x, tz="UTC") for x in period)
    want = [_pandas_hold_pnl(k, "train", p) for k in SHIFTS]
    np.testing.assert_allclose(pnl[0].sum(axis=1), want, rtol=1e-9, atol=1e-12)


@pytest.mark.slow
def test_sweep_of_a_trained_experiment(tmp_path):
    from tests._train import tiny_config

    root = tmp_path / "exp"
    spec = ExperimentSpec(config=tiny_config(), lambdas=[0.0, 0.3], seeds=[0], epochs=2,
                          data=TINY)
    run_experiment(spec, root, workers=1)
    seen = []
    summary = run_shift_sweep(root, [-5, 0, 5], progress=lambda i, n, name: seen.append(name))
    assert seen == ["lambda0_seed0", "lambda0.3_seed0"]
    for lam in ("0.0", "0.3"):
        m = summary["methods"][lam]
        done = json.loads((root / "runs" / f"lambda{float(lam):g}_seed0" / "done.json")
                          .read_text())["result"]
        # Shift 0 of the batched sweep = the run's own per-split backtest.
        assert m["test"]["mean"][1] == pytest.approx(done["test_pnl"], abs=1e-12)
        assert m["train"]["mean"][1] == pytest.approx(done["train_pnl"], abs=1e-12)
        st = m["test"]["stability"]
        vals = np.array(m["test"]["per_seed"]["0"])
        assert st["per_seed_range"][0] == pytest.approx(vals.max() - vals.min())
        assert st["per_seed_std"][0] == pytest.approx(vals.std())
    frame = pd.read_parquet(root / "shift" / "shift_pnl.parquet")
    # Two worker processes give the same numbers (and the same file) as one.
    parallel = run_shift_sweep(root, [-5, 0, 5], workers=2)
    assert json.dumps(parallel["methods"]) == json.dumps(summary["methods"])  # NaN-safe
    pd.testing.assert_frame_equal(pd.read_parquet(root / "shift" / "shift_pnl.parquet"),
                                  frame)
    saved = json.loads((root / "shift" / "shift.json").read_text())
    assert saved["shifts"] == [-5, 0, 5] and "buy_and_hold" in saved["baselines"]
    assert len(frame) == 2 * 2 * 3 * 4  # runs x splits x shifts x pairs
    assert "std across shifts" in (root / "shift" / "shift.md").read_text()


def _momentum(panel):
    """Long after an up bar, short after a down bar: trades often, and depends only on each
    column's own bars, so it means the same in the stacked batch and in the panel."""
    return np.sign(panel.features[:, :, 2]).astype(np.int8) * panel.available


def test_shift_zero_columns_equal_the_panel_backtest_with_holes_and_listings():
    """Preset 'small' has late listings, an exchange outage and random holes: the shift-0
    columns of the batch give exactly the per-split backtest of the panel, commission
    included (a split ends at its own last bar, not at the longest shift's)."""
    from backtests.engine import backtest_panel
    from backtests.metrics import compute_metrics

    panels = shifted_panels(asdict(DataSpec(kind="synthetic", preset="small")), [-15, 0, 15])
    assert not panels[0].available.all()
    batch = stack_shifts(panels)
    pnl = sweep(batch, {"hold": buy_and_hold, "momentum": _momentum})
    for name, fn in (("hold", buy_and_hold), ("momentum", _momentum)):
        for si, split in enumerate(("train", "test")):
            part = panels[0].split(split)
            res = backtest_panel(panels[0], fn(part), split)
            assert compute_metrics(res)["overall"]["n_trades"] > 5
            np.testing.assert_allclose(pnl[name][si, 1], res.total_per_pair, rtol=0,
                                       atol=1e-12)
