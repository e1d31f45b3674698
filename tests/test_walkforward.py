"""Walk-forward evaluation: fold boundaries by hand (rolling, anchored, gaps, errors), no
look-ahead across a fold boundary (a fold's training panel and statistics do not change
when every later bar does), the per-fold and stitched statistics by hand, and a real
walk-forward through the runner: its per-fold and stitched PnL equal the runs' backtests,
resume retrains nothing, another spec is refused, the CLI's bad input and the page."""

from __future__ import annotations

import json
from dataclasses import asdict

import numpy as np
import pandas as pd
import pytest

from backtests.walkforward import Fold, FoldSpec, make_folds, parse_length, summarize
from tradelab.experiments.trading.walkforward import (
    WalkForwardSpec,
    fold_panel,
    hourly_bars,
    run_walkforward,
)

D = np.datetime64


def _bounds(folds):
    return [(str(f.train_start)[:10], str(f.test_start)[:10], str(f.test_end)[:10])
            for f in folds]


def test_fold_boundaries_by_hand():
    start, end = D("2017-08-17T04:00"), D("2021-03-15T00:00")
    rolling = make_folds(FoldSpec("24M", "3M", "3M", folds=4), start, end)
    assert _bounds(rolling) == [
        ("2018-03-15", "2020-03-15", "2020-06-15"), ("2018-06-15", "2020-06-15", "2020-09-15"),
        ("2018-09-15", "2020-09-15", "2020-12-15"), ("2018-12-15", "2020-12-15", "2021-03-15")]
    assert [f.name for f in rolling] == ["fold00", "fold01", "fold02", "fold03"]
    # all that fit: the first test window starts 24 months after the data's start at least
    every = make_folds(FoldSpec("24M", "3M", "3M"), start, end)
    assert len(every) == 6 and every[0].train_start >= start
    assert _bounds(every)[0] == ("2017-09-15", "2019-09-15", "2019-12-15")
    assert _bounds(every)[-4:] == _bounds(rolling)
    assert all(a.test_end == b.test_start for a, b in zip(every, every[1:], strict=False))
    anchored = make_folds(FoldSpec("24M", "3M", "3M", anchored=True, folds=3), start, end)
    assert {str(f.train_start)[:16] for f in anchored} == {"2017-08-17T04:00"}
    assert _bounds(anchored)[-1][1:] == ("2020-12-15", "2021-03-15")
    with pytest.raises(ValueError, match="overlap"):
        FoldSpec("24M", "3M", "1M")
    with pytest.raises(ValueError, match="not a single fold"):
        make_folds(FoldSpec("48M", "3M", "3M"), start, end)
    for bad in ("3", "0M", "3Y", "-1D"):
        with pytest.raises(ValueError, match="unit"):
            parse_length(bad, "--test")
    assert parse_length("36h") == pd.Timedelta(hours=36)


def test_a_step_longer_than_the_test_window_leaves_gaps():
    gaps = make_folds(FoldSpec("10D", "2D", "5D", folds=3), D("2021-01-01"), D("2021-02-01"))
    assert _bounds(gaps) == [("2021-01-10", "2021-01-20", "2021-01-22"),
                             ("2021-01-15", "2021-01-25", "2021-01-27"),
                             ("2021-01-20", "2021-01-30", "2021-02-01")]
    for a, b in zip(gaps, gaps[1:], strict=False):
        assert b.test_start - a.test_end == np.timedelta64(3, "D")       # a gap of 3 days


@pytest.fixture(scope="module")
def bars():
    return hourly_bars({"kind": "synthetic", "preset": "tiny", "seed": 0, "signal": None})


def test_no_look_ahead_across_a_fold_boundary(bars):
    fold = Fold(0, D("2021-01-05", "ns"), D("2021-01-25", "ns"), D("2021-02-04", "ns"))
    panel, stats, skipped = fold_panel(bars, fold, min_train_bars=100)
    assert skipped == {} and panel.timestamps[0] >= fold.train_start
    assert panel.timestamps[-1] < fold.test_end
    # Every bar opening at or after the test start changed: the training part is unchanged.
    rng = np.random.default_rng(0)
    later = {}
    for pair, b in bars.items():
        b = b.copy()
        after = pd.to_datetime(b["timestamp"], utc=True) >= pd.Timestamp("2021-01-25", tz="UTC")
        for col in ("open", "high", "low", "close"):
            b.loc[after, col] *= rng.uniform(0.5, 1.5, after.sum())
        later[pair] = b
    other, other_stats, _ = fold_panel(later, fold, min_train_bars=100)
    assert other_stats == stats                                   # fitted on train bars only
    tr, tr2 = panel.split("train"), other.split("train")
    np.testing.assert_array_equal(tr.features, tr2.features)
    np.testing.assert_array_equal(tr.returns, tr2.returns)
    np.testing.assert_array_equal(tr.available, tr2.available)
    assert not np.array_equal(panel.split("test").returns, other.split("test").returns)
    # the last training bar's return would need the first test bar's close: not trained on
    assert not tr.available[-1].any() and (tr.returns[-1] == 0).all()
    # the statistics are the training bars' own (z-scores of the train bars have mean ~0)
    z = tr.features[tr.available]
    assert np.abs(z.mean(axis=0)).max() < 0.05
    # the pair-wise training windows of the env never reach the test period
    from tradelab.envs.trading import EnvConfig, TradingVectorEnv

    env = TradingVectorEnv(panel, 8, EnvConfig(episode_length=32, split="train"), seed=0)
    last = env._starts // panel.n_pairs + 32 - 1 + env.market.offset
    assert panel.timestamps[last.max()] < fold.test_start


def test_pairs_without_enough_training_bars_are_left_out(bars):
    late = dict(bars)
    b = bars["ADA/USDT"]
    late["ADA/USDT"] = b[pd.to_datetime(b["timestamp"], utc=True)
                         >= pd.Timestamp("2021-01-20", tz="UTC")].reset_index(drop=True)
    fold = Fold(1, D("2021-01-05", "ns"), D("2021-01-25", "ns"), D("2021-02-04", "ns"))
    panel, _, skipped = fold_panel(late, fold, min_train_bars=200)
    assert "ADA/USDT" not in panel.pairs and "ADA/USDT" in skipped
    assert len(panel.pairs) == 3


def test_per_fold_and_stitched_statistics_by_hand():
    folds = [Fold(i, D("2021-01-01", "ns"), D(f"2021-02-0{2 * i + 1}", "ns"),
                  D(f"2021-02-0{2 * i + 3}", "ns")) for i in range(2)]
    runs = pd.DataFrame({"fold": [0, 0, 1, 1, 0, 0, 1, 1], "lam": [0.0] * 4 + [0.3] * 4,
                         "seed": [0, 1] * 4,
                         "test_pnl": [1.0, 3.0, -1.0, 0.0, 2.0, 4.0, 1.0, 1.0],
                         "train_pnl": [0.5] * 8, "test_sharpe": [1.0] * 8})
    ts = pd.date_range("2021-02-01", periods=4, freq="1h", tz="UTC")
    oos = []
    for (lam, seed), g in runs.groupby(["lam", "seed"]):
        for _, r in g.iterrows():   # each fold's PnL spread over two bars
            half = r["test_pnl"] / 2
            rows = ts[2 * int(r["fold"]):2 * int(r["fold"]) + 2]
            oos.append(pd.DataFrame({"lam": lam, "seed": seed, "fold": r["fold"],
                                     "timestamp": rows, "pnl": [half, half]}))
    s = summarize(runs, pd.concat(oos), folds, 8760.0)
    base, con = s["methods"]
    assert base["folds"][0]["test_pnl"] == {"mean": 2.0, "std": pytest.approx(np.sqrt(2)),
                                            "n": 2}
    assert base["stitched"]["per_seed"] == {"0": 0.0, "1": 3.0}   # summed over folds
    assert con["stitched"]["per_seed"] == {"0": 3.0, "1": 5.0}
    st = s["comparisons"][0]["stitched"]
    assert st["diff_of_means"] == pytest.approx(2.5)
    assert st["prob_improvement"] == 0.875                      # (1 + 1 + 1 + 0.5) / 4
    f1 = s["comparisons"][0]["per_fold"][1]                     # [-1, 0] vs [1, 1]
    assert f1["prob_improvement"] == 1.0 and f1["diff_of_means"] == pytest.approx(1.5)
    # the stitched Sharpe by hand: seed 0 earns [0.5, 0.5, -0.5, -0.5] over its four bars
    # (mean 0), seed 1 [1.5, 1.5, 0, 0]
    one = np.array([1.5, 1.5, 0.0, 0.0])
    want = (0.0 + one.mean() / one.std(ddof=1) * np.sqrt(8760)) / 2
    assert base["stitched"]["test_sharpe"]["mean"] == pytest.approx(want)


@pytest.mark.slow
def test_a_walkforward_through_the_runner(tmp_path, cli):
    from tests._train import tiny_config

    spec = WalkForwardSpec(config=tiny_config(), folds=asdict(FoldSpec("20D", "10D", "10D",
                                                                       folds=2)),
                           lambdas=[0.0, 0.3], seeds=[0], epochs=1,
                           data={"kind": "synthetic", "preset": "tiny", "seed": 0,
                                 "signal": None}, min_train_bars=100)
    root = tmp_path / "wf"
    summary = run_walkforward(spec, root, workers=1)
    oos = pd.read_parquet(root / "walkforward_oos.parquet")
    for m in summary["methods"]:
        total = 0.0
        for i, row in enumerate(m["folds"]):
            name = f"fold{i:02d}_lambda{m['lam']:g}_seed0"
            done = json.loads((root / "runs" / name / "done.json").read_text())["result"]
            assert row["test_pnl"]["mean"] == pytest.approx(done["test_pnl"], abs=1e-12)
            # each fold's test PnL lies in its own window only
            mine = oos[(oos["lam"] == m["lam"]) & (oos["fold"] == i)]
            f = summary["folds"][i]
            ts = pd.to_datetime(mine["timestamp"], utc=True)
            assert ts.min() >= pd.Timestamp(f["test_start"], tz="UTC")
            assert ts.max() < pd.Timestamp(f["test_end"], tz="UTC")
            assert mine["pnl"].sum() == pytest.approx(done["test_pnl"], abs=1e-12)
            total += done["test_pnl"]
        assert m["stitched"]["test_pnl"]["mean"] == pytest.approx(total, abs=1e-12)
    run = oos[oos["lam"] == 0.0].sort_values("timestamp")
    np.testing.assert_allclose(run["cum_pnl"], np.cumsum(run["pnl"]), atol=1e-12)
    # the fold panels carry their own statistics, fitted before their test start
    for i, f in enumerate(summary["folds"]):
        st = json.loads((root / "folds" / f"fold{i:02d}" / "features" /
                         "1h_shift+0.stats.json").read_text())
        assert pd.Timestamp(st["train_end"]) == pd.Timestamp(f["test_start"])
    # resume: nothing retrained; another spec refused
    final = root / "runs" / "fold00_lambda0_seed0" / "final.pt"
    before = final.stat().st_mtime_ns
    run_walkforward(spec, root, workers=1)
    assert final.stat().st_mtime_ns == before
    with pytest.raises(ValueError, match="different spec"):
        run_walkforward(WalkForwardSpec(**{**spec.to_dict(), "seeds": [1]}), root)
    assert "P(better)" in (root / "walkforward.md").read_text()
    # the page
    from dashboards.run_page import build_dashboard

    html = build_dashboard(root, tmp_path / "wf.html").read_text()
    assert "Stitched out-of-sample PnL" in html and "Test PnL per fold" in html
    # bad input: one red line, exit 2, nothing written
    for bad in (("--step", "1D"), ("--train", "20X"), ("--synthetic", "huge")):
        res = cli("walkforward", "--synthetic", "tiny", "--test", "10D", *bad, "--out",
                  tmp_path / "bad")
        assert res.exit_code == 2, bad
        assert len(res.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "bad").exists()
