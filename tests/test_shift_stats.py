"""A shift changes the bars and nothing else: shifted panels built from a short window of
1-minute candles are normalised with the trained agents' statistics (never refitted on
the window), a shift of 0 from 1m bars gives the agent exactly its training panel's
observations where the bars agree, pairs with no 1m bars before the split are fine, and
the sweep reports the share of bars whose position changes with the shift."""

from __future__ import annotations

import json
from dataclasses import asdict

import numpy as np
import pandas as pd
import pytest

from backtests.shift import position_change, stack_shifts
from data_pipeline.panels import PanelRecipe, ShiftedPanels, coarsest_source
from data_pipeline.resample import resample
from data_pipeline.store import CandleStore
from data_pipeline.synthetic import generate_minutes, preset_config
from strategies.baselines import buy_and_hold, random
from tradelab.envs.trading import TradingVectorEnv
from tradelab.experiments.trading.data import DataSpec

CFG = preset_config("tiny")
SPLIT = CFG.train_end                         # 2021-02-15
WINDOW = ("2021-02-18", "2021-02-26")          # 1m candles only here: after the split


@pytest.fixture(scope="module")
def minutes():
    return generate_minutes(CFG, 0)


@pytest.fixture(scope="module")
def trained(minutes):
    """The 'training panel': hourly candles of the whole period, statistics fitted on its
    training bars (what `data build` makes from 1h candles)."""
    hourly = ((p, resample(df, "1h", 0), "1h") for p, df in minutes.items())
    built = ShiftedPanels.from_candles(hourly, [0], PanelRecipe("1h", SPLIT))
    return built.base, built.stats


def _window(df):
    ts = df["timestamp"]
    return df[(ts >= pd.Timestamp(WINDOW[0], tz="UTC"))
              & (ts < pd.Timestamp(WINDOW[1], tz="UTC"))].reset_index(drop=True)


def test_shift_zero_from_1m_window_gives_the_training_observations(minutes, trained):
    base, stats = trained
    window = {p: _window(df) for p, df in minutes.items()}
    candles = [(p, df, "1m") for p, df in window.items()]
    # Fitting on the window itself is refused: no bar before the split (and would be a
    # different scale anyway).
    with pytest.raises(ValueError, match="fewer than 2 training bars"):
        ShiftedPanels.from_candles(candles, range(-15, 16), PanelRecipe("1h", SPLIT))
    built = ShiftedPanels.from_candles(candles, range(-15, 16), PanelRecipe("1h", SPLIT),
                                       stats)
    assert built.stats is stats
    zero = built.panel(0)
    rows = np.searchsorted(base.timestamps, zero.timestamps)
    assert np.array_equal(base.timestamps[rows], zero.timestamps)
    both = zero.available & base.available[rows]
    assert both.sum() > 0.9 * zero.available.size   # all but the window's edges
    np.testing.assert_array_equal(zero.features[both], base.features[rows][both])
    np.testing.assert_array_equal(zero.returns[both], base.returns[rows][both])
    # ... and so the env hands the agent the same observations, bar for bar.
    ev = TradingVectorEnv.evaluation(zero, "test")
    obs, _ = ev.reset()
    for t in range(5):
        r = rows[ev.market.offset + t]
        ok = both[ev.market.offset + t]
        np.testing.assert_array_equal(obs["features"][ok], base.features[r][ok])
        obs, *_ = ev.step(np.full(zero.n_pairs, 1))
    # every shifted panel is on the training scale too: shifted features have about the
    # training panel's spread (refitting on the window's bars would make them ~1 by
    # construction, whatever the scale the agent saw)
    for k in (-15, -7, 5):
        p = built.panel(k)
        assert p.meta["stats_train_end"] == stats.train_end
    refit = ShiftedPanels.from_candles(
        [(p, df, "1m") for p, df in window.items()], [0],
        PanelRecipe("1h", WINDOW[0] + " 12:00")).stats
    assert not np.allclose(np.asarray(refit.std), np.asarray(stats.std), rtol=0.05)


def test_coarsest_source():
    assert coarsest_source(["1m", "5m", "1h"], "1h", [0]) == "1h"
    assert coarsest_source(["1m", "5m", "1h"], "1h", [-15, -10, 0, 5]) == "5m"
    assert coarsest_source(["1m", "5m", "1h"], "1h", range(-15, 16)) == "1m"
    assert coarsest_source(["5m", "1h"], "1h", [-7, 0]) is None


def test_position_change_of_a_fixed_and_a_random_policy(minutes, trained):
    _, stats = trained
    window = [(p, _window(df), "1m") for p, df in minutes.items()]
    built = ShiftedPanels.from_candles(window, [-10, 0, 10], PanelRecipe("1h", SPLIT),
                                       stats)
    batch = stack_shifts(built.panels([-10, 0, 10]))
    still = position_change(batch, buy_and_hold(batch.panel))
    assert np.isnan(still[0]).all()                  # no train bars in the window
    np.testing.assert_array_equal(still[1], 0.0)     # always long: nothing changes
    moving = position_change(batch, random(batch.panel, 1))
    assert moving[1, 1] == 0.0 and 0.55 < moving[1, 0] < 0.78 and 0.55 < moving[1, 2] < 0.78


@pytest.mark.slow
def test_sweep_from_a_1m_store_uses_the_runs_statistics(tmp_path, minutes, cli):
    """End to end: an experiment on the synthetic market, then `tradelab shift --candles`
    from a store of 1m candles. With the whole period stored, shift 0 is the run's own
    backtest; with a window (no bar before the split, one pair missing), the sweep runs
    on the window's test bars only, the missing pair listed."""
    from tests._train import tiny_config
    from tradelab.experiments.trading.grid import ExperimentSpec, run_experiment
    from tradelab.experiments.trading.shift_sweep import run_shift_sweep

    root = tmp_path / "exp"
    spec = ExperimentSpec(config=tiny_config(), lambdas=[0.0], seeds=[0], epochs=2,
                          data=asdict(DataSpec(kind="synthetic", preset="tiny")))
    run_experiment(spec, root, workers=1)
    full = CandleStore(tmp_path / "full")
    for p, df in minutes.items():
        full.write(p, "1m", df)
    # the store's candles are not labelled synthetic: exchange data to the sweep, which
    # the synthetic-trained agents are evaluated on only when that is asked for
    with pytest.raises(ValueError, match="this panel is exchange data.*--allow-other-panel"):
        run_shift_sweep(root, [-5, 0, 5], candles=full.root, out=root / "refused")
    assert not (root / "refused").exists()
    res = cli("shift", "--run", root, "--shifts", "0", "--candles", full.root, "--out",
              root / "cli")
    errors = [ln for ln in res.stderr.splitlines() if ln.startswith("error:")]
    assert res.exit_code == 2 and len(errors) == 1, res.stderr  # (after the progress bar)
    assert "--allow-other-panel" in errors[0] and not (root / "cli").exists()
    res = cli("shift", "--run", root, "--shifts", "0", "--candles", full.root, "--out",
              root / "cli", "--allow-other-panel")
    assert res.exit_code == 0, res.stdout + res.stderr
    summary = run_shift_sweep(root, [-5, 0, 5], candles=full.root, out=root / "shift-1m",
                              allow_other_panel=True)
    done = json.loads((root / "runs" / "lambda0_seed0" / "done.json").read_text())["result"]
    m = summary["methods"]["0.0"]
    assert m["test"]["mean"][1] == pytest.approx(done["test_pnl"], abs=1e-12)
    assert m["train"]["mean"][1] == pytest.approx(done["train_pnl"], abs=1e-12)
    assert m["test"]["position_change"]["mean"][1] == 0.0
    assert summary["source"]["source_timeframes"] == {p: "1m" for p in minutes}
    assert (root / "shift-1m" / "shift.md").exists() and not (root / "shift").exists()

    win = CandleStore(tmp_path / "window")
    pairs = list(minutes)
    for p in pairs[:-1]:
        win.write(p, "1m", _window(minutes[p]))
    win.write(pairs[-1], "1h", resample(minutes[pairs[-1]], "1h", 0))  # no 1m: left out
    summary = run_shift_sweep(root, range(-15, 16), candles=win.root, out=root / "w",
                              allow_other_panel=True)
    assert summary["pairs"] == pairs[:-1]
    assert pairs[-1] in summary["source"]["skipped_pairs"]
    assert sum(summary["bars"]["train"]) == 0 and min(summary["bars"]["test"]) > 150
    m = summary["methods"]["0.0"]
    assert all(v is None or v != v for v in m["train"]["mean"])   # no train bars: NaN
    assert np.isfinite(m["test"]["mean"]).all()
    change = m["test"]["position_change"]
    assert change["mean"][15] == 0.0 and change["mean_over_shifts"] is not None
    text = (root / "w" / "shift.md").read_text()
    assert "buy_and_hold (same shifted bars) | test" in text and "| train |" not in text
    assert "position changes" in text


def test_features_folder_with_refitted_statistics_is_refused(tmp_path, trained):
    from data_pipeline.features import stats_path
    from data_pipeline.panel import panel_path
    from tradelab.experiments.trading.shift_sweep import _check_stats

    base, stats = trained
    feats = tmp_path / "features"
    for k in (0, 5):
        path = base.save(panel_path(feats, "1h", k))
        stats.save(stats_path(path))
    data = asdict(DataSpec(kind="features", features=str(feats)))
    _check_stats({0: base, 5: base}, data, stats)   # the agents' statistics: fine
    other = json.loads(stats_path(panel_path(feats, "1h", 5)).read_text())
    other["std"][0][0] *= 0.5
    stats_path(panel_path(feats, "1h", 5)).write_text(json.dumps(other))
    with pytest.raises(ValueError, match="shift \\+5 panel .* other statistics"):
        _check_stats({0: base, 5: base}, data, stats)


@pytest.mark.slow
def test_data_build_stats_option(cli, tmp_path, minutes, trained):
    """`data build --all-shifts --stats FILE` on a store holding only a 1m window after the
    split: panels on the training scale (refused without --stats: no training bars)."""
    from data_pipeline.features import FeatureStats, stats_path
    from data_pipeline.panel import MarketPanel, panel_path

    base, stats = trained
    store = CandleStore(tmp_path / "store")
    for p, df in minutes.items():
        store.write(p, "1m", _window(df))
    sfile = stats.save(tmp_path / "train.stats.json")
    r = cli("data", "build", "--all-shifts", "--store", store.root, "--out", tmp_path / "f",
            "--split-date", SPLIT)
    assert r.exit_code == 2 and "leaves no training period" in " ".join(r.stderr.split())
    r = cli("data", "build", "--all-shifts", "--store", store.root, "--out", tmp_path / "f",
            "--stats", sfile)
    assert r.exit_code == 0, r.stdout + r.stderr
    zero = MarketPanel.load(panel_path(tmp_path / "f", "1h", 0))
    assert FeatureStats.load(stats_path(panel_path(tmp_path / "f", "1h", 7))) == stats
    rows = np.searchsorted(base.timestamps, zero.timestamps)
    cols = [base.pairs.index(p) for p in zero.pairs]          # the store lists pairs sorted
    both = zero.available & base.available[rows][:, cols]
    assert both.sum() > 0.9 * zero.available.size
    np.testing.assert_array_equal(zero.features[both], base.features[rows][:, cols][both])


def test_a_candle_window_that_covers_part_of_the_period_is_named(minutes, tiny_features,
                                                                 tmp_path, cli):
    """`robustness --strategy --candles` and `shift --strategy --candles` from a store whose
    1m candles cover only a window of the test split: the suite warns that the rest of
    the data's bars are evaluated as missing, names the window, and records the coverage;
    with --period inside the window it does not warn."""
    store = CandleStore(tmp_path / "window")
    for p, df in minutes.items():
        store.write(p, "1m", _window(df))
    suite = ("--noise", "none", "--dropout", "0.05", "--delay", "1", "--commission", "1",
             "--presets", "zero")
    runs = {"robustness": ("robustness", "-s", "buy_and_hold", *suite, "--shifts", "-5,5"),
            "shift": ("shift", "-s", "buy_and_hold", "--shifts", "-5,5")}
    for name, args in runs.items():
        res = cli(*args, "--features", tiny_features, "--candles", store.root,
                  "--out", tmp_path / name)
        assert res.exit_code == 0, res.stdout + res.stderr
        said = " ".join(res.stderr.split())
        assert "of the test split's (bar, pair) cells" in said and "2021-02-1" in said
        cov = json.loads((tmp_path / name / f"{name}.json").read_text())["candle_coverage"]
        test, train = cov["test"], cov["train"]
        assert train["data_bars"] > 0 and train["built_bars"] == 0 and train["share"] == 0
        assert 0.3 < test["share"] < 0.8 and test["first"].startswith("2021-02-18")
        assert test["last"].startswith("2021-02-25")
        res = cli(*args, "--features", tiny_features, "--candles", store.root,
                  "--period", "2021-02-18T01:00..2021-02-25T23:00",
                  "--out", tmp_path / f"{name}_in")
        assert res.exit_code == 0 and "cells the data has" not in res.stderr, res.stderr
        cov = json.loads((tmp_path / f"{name}_in" / f"{name}.json").read_text())
        assert cov["candle_coverage"]["test"]["share"] >= 0.99
