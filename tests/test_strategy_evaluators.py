"""Every evaluator takes any strategy: ``tradelab robustness --strategy``, ``tradelab shift
--strategy`` and ``tradelab walkforward --strategy`` with a user's signal function and a
fit/positions model class from a file, on the tiny synthetic market; what reaches the
strategy under a perturbation (noisy prices, missing bars) and what the backtest pays (the
real returns); fit per fold on the fold's training bars only and the stitched
out-of-sample series equal to the folds' test backtests; the paired block bootstrap; the
pages of the three folders; the bad input of the three commands."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from backtests.paired import block_length, paired_compare
from backtests.perturb import (
    SuiteSpec,
    noisy_prices,
    observation_variants,
    observed_variants,
    price_scale,
    stack_variants,
)
from backtests.stacking import stacked_positions
from tests._cli import main_exit_code, one_red_line
from tests._panels import random_panel

RULES = '''\
import numpy as np


def cross(frame, fast=3, slow=10):
    """A moving-average crossover on the close: a price-based rule."""
    c = frame["close"]
    return np.sign(c.rolling(fast).mean() - c.rolling(slow).mean()).fillna(0)


def always_long(frame):
    """Long on every bar: what it earns does not depend on what it observes."""
    return frame["available"].astype(float)


def half_cross(frame, fast=3, slow=10):
    """Half a unit of the crossover: fractional positions."""
    return 0.5 * cross(frame, fast, slow)


class Recorder:
    """Learns the median of the last feature on the training bars; long above it. Every
    fit and positions call is recorded (first, last timestamp, bars)."""

    calls = []

    def __init__(self, scale=1.0):
        self.params = {"scale": scale}
        self.cut = None
        self.name = "recorder"

    def fit(self, train):
        self.cut = float(np.median(train.features[..., -1][train.available]))
        Recorder.calls.append(("fit", train.timestamps[0], train.timestamps[-1],
                               train.n_bars))

    def positions(self, panel):
        Recorder.calls.append(("positions", panel.timestamps[0], panel.timestamps[-1],
                               panel.n_bars))
        return np.where(panel.features[..., -1] > self.cut, 1, -1) * panel.available
'''


def _module_of(src: Path):
    """The user's module as the loader imported it (tradelab.strategy_loading)."""
    want = str(src.resolve())
    return next(m for m in list(sys.modules.values())
                if getattr(m, "__file__", None) == want)


@pytest.fixture(scope="module")
def rules(tmp_path_factory) -> Path:
    src = tmp_path_factory.mktemp("user") / "rules.py"
    src.write_text(RULES)
    return src


# --- the paired block bootstrap -------------------------------------------------------------

def test_paired_block_bootstrap_by_hand():
    rng = np.random.default_rng(1)
    a = rng.normal(0, 1, 200)
    res = paired_compare(a, a + 0.01)             # b beats a on every bar by the same amount
    assert res["diff_of_means"] == pytest.approx(2.0)
    assert res["bootstrap"]["low"] == pytest.approx(2.0)
    assert res["bootstrap"]["high"] == pytest.approx(2.0)
    assert res["prob_improvement"] == 1.0 and res["block"] == block_length(200) == 6
    assert res["welch"]["p_value"] is None and res["n_a"] == res["n_b"] == 1
    # the block sums equal resampling the bars explicitly with the same draws
    b = rng.normal(0, 1, 200)
    d, size, n_boot = b - a, 7, 50
    got = paired_compare(a, b, block=size, n_boot=n_boot, seed=3)
    k = -(-len(d) // size)
    picks = np.random.default_rng(3).integers(0, len(d), (n_boot, k))
    idx = ((picks[:, :, None] + np.arange(size)) % len(d)).reshape(n_boot, -1)[:, :len(d)]
    totals = d[idx].sum(axis=1)
    lo, hi = np.quantile(totals, [0.025, 0.975])
    assert got["bootstrap"]["low"] == pytest.approx(lo)
    assert got["bootstrap"]["high"] == pytest.approx(hi)
    assert got["prob_improvement"] == pytest.approx((totals > 0).mean())
    assert paired_compare([], [])["diff_of_means"] is None


# --- what a strategy observes, what the backtest pays ---------------------------------------

def test_stacked_positions_put_each_members_bars_in_its_rows():
    panel = random_panel(120, 2, seed=4)
    other = random_panel(120, 2, seed=5)
    members = {"a": panel, "b": other}
    rng = np.random.default_rng(0)
    pos = {k: rng.integers(-1, 2, (120, 2)).astype(np.int8) for k in members}
    out = stacked_positions(members, pos, ("train", "test"))
    n_train = int(panel.train_mask.sum())
    # column (s * M + m) * P + p; row r of a split is its r-th bar
    for si, rows in enumerate((slice(0, n_train), slice(n_train, 120))):
        for mi, k in enumerate(members):
            cols = slice((si * 2 + mi) * 2, (si * 2 + mi + 1) * 2)
            want = pos[k][rows].copy()
            if si == 0:
                want[-1] = 0     # the train split's last bar (unavailable there) has none
            n = want.shape[0]
            np.testing.assert_array_equal(out[:n, cols], want)
            assert not out[n:, cols].any()
    assert out.dtype == np.int8
    frac = {k: v * 0.5 for k, v in pos.items()}
    assert stacked_positions(members, frac, ("test",)).dtype == np.float64


def test_noise_moves_the_observed_prices_not_the_paid_returns():
    panel = random_panel(300, 3, seed=2)
    spec = SuiteSpec(noise=(0.0, 1.0), dropout=(0.1,), delay=(), commission=(), presets=())
    variants, shifts = observation_variants(panel, spec)
    seen = observed_variants(variants, spec)
    # sigma 0: the same prices; sigma 1: every existing close moves, in units of its std
    np.testing.assert_array_equal(seen["noise 0"].close, panel.close)
    moved = seen["noise 1"].close
    ok = np.isfinite(panel.close)
    assert (moved[ok] != panel.close[ok]).mean() > 0.99
    logdev = np.log(moved[ok] / panel.close[ok]).reshape(-1, 3) if ok.all() else None
    if logdev is not None:
        np.testing.assert_allclose(logdev.std(axis=0), price_scale(panel), rtol=0.2)
    # the returns the backtest pays and the availability are untouched
    for name in ("noise 0", "noise 1"):
        np.testing.assert_array_equal(seen[name].returns, panel.returns)
        np.testing.assert_array_equal(variants[name].close, panel.close)
    # a dropped bar: no prices, no features, unavailable for the strategy; the paid
    # variant keeps its real closes (a position is carried through it)
    drop = seen["dropout 0.1"]
    paid = variants["dropout 0.1"]
    gone = np.isnan(drop.close) & np.isfinite(panel.close)
    assert gone.any() and not drop.available[gone].any() and not drop.features[gone].any()
    np.testing.assert_array_equal(paid.close, panel.close)
    np.testing.assert_array_equal(paid.available, drop.available)
    # the stacked batch the suite backtests pays the same returns in every noise column
    batch = stack_variants(variants, shifts)
    none = batch.panel.returns[:, batch.columns("test", "none")]
    np.testing.assert_array_equal(batch.panel.returns[:, batch.columns("test", "noise 1")], none)
    # independent of later bars: the noise of bar t is the same whatever the panel's length
    short = panel.slice_bars(slice(0, 150))
    a = noisy_prices(panel, 1.0, np.random.default_rng(7)).close
    b = noisy_prices(short, 1.0, np.random.default_rng(7)).close
    scale = price_scale(panel) / price_scale(short)
    np.testing.assert_allclose(np.log(b / short.close),
                               np.log(a[:150] / panel.close[:150]) / scale, rtol=1e-9)


# --- tradelab robustness --strategy ----------------------------------------------------------

SUITE = ("--noise", "0,0.5", "--dropout", "0.05", "--delay", "1", "--commission", "1,10",
         "--presets", "zero", "--shifts", "none")


@pytest.fixture(scope="module")
def suite(rules, tiny_features, tmp_path_factory):
    out = tmp_path_factory.mktemp("suite") / "rob"
    code = main_exit_code("robustness", "--strategy", f"{rules}:cross", "--param", "fast=4",
                          "--strategy", f"{rules}:Recorder", "--strategy",
                          f"{rules}:always_long", *SUITE, "--features", tiny_features,
                          "--out", out)
    assert code == 0
    return out


def test_robustness_of_a_signal_and_a_model(suite, rules, tiny_features):
    from data_pipeline.panel import load_panel

    summary = json.loads((suite / "robustness.json").read_text())
    assert [m["method"] for m in summary["methods"]] == ["cross", "recorder",
                                                           "always_long"]
    prov = json.loads((suite / "provenance.json").read_text())["strategies"]
    assert [r["kind"] for r in prov] == ["signal", "model", "signal"]
    assert prov[0]["params"] == {"fast": 4} and len(prov[0]["source_sha256"]) == 64
    # one run per strategy: the one value, no std across seeds
    none = summary["methods"][0]["perturbations"][0]["test"]["pnl"]
    assert none["n"] == 1 and none["std"] is None
    # fitted once, on the unperturbed training bars; positions on every variant's splits
    calls = _module_of(rules).Recorder.calls
    fits = [c for c in calls if c[0] == "fit"]
    panel = load_panel(tiny_features, "1h", 0)
    train = panel.split("train")
    assert len(fits) == 1 and fits[0][1:] == (train.timestamps[0], train.timestamps[-1],
                                              train.n_bars)
    assert len([c for c in calls if c[0] == "positions"]) == 2 * 4   # 4 variants x 2 splits
    frame = pd.read_parquet(suite / "robustness.parquet")

    def pnl(method, label):
        return frame[(frame.method == method) & (frame.label == label)
                     & (frame.split == "test")]["pnl"].item()

    # noise reaches a price-based rule: its decisions change; sigma 0 changes nothing
    cross = frame[(frame.method == "cross") & (frame.split == "test")].set_index("label")
    assert cross.loc["noise 0.5", "position_change"] > 0.01
    assert cross.loc["noise 0", "position_change"] == 0 and pnl("cross", "noise 0") == \
        pnl("cross", "none")
    # the paid returns are not perturbed: always long earns the same under noise
    assert pnl("always_long", "noise 0.5") == pytest.approx(pnl("always_long", "none"),
                                                            abs=1e-12)
    # the unperturbed row is the strategy's backtest
    from strategies.protocol import SignalStrategy, fit_and_position
    from tradelab.experiments.trading.backtest import run_backtest

    run = run_backtest(SignalStrategy(_module_of(rules).cross, fast=4), "test",
                       features=tiny_features, out=suite.parent / "bt")
    assert pnl("cross", "none") == pytest.approx(run.result.total, abs=1e-9)
    del fit_and_position
    # comparisons: each strategy against the first, by the paired block bootstrap
    comps = summary["comparisons"]
    assert {c["method"] for c in comps} == {"recorder", "always_long"}
    assert all(c["baseline"] == "cross" and c["pnl"]["test"] == "paired block bootstrap"
               for c in comps)
    md = (suite / "robustness.md").read_text()
    assert "n = 1" in md and "paired block bootstrap" in md


def test_fractional_positions_scale_every_row(rules, tiny_features, tmp_path):
    """Eq. 6 is linear in the position: half a unit of the crossover earns half its PnL
    under every perturbation (the same observations, the same paid returns)."""
    from backtests.costs import CostModel
    from backtests.engine import backtest

    try:
        backtest(np.full((3, 1), 0.5), np.zeros((3, 1)), CostModel())
    except ValueError as exc:
        if "fractional" not in str(exc):
            raise
        pytest.skip("the backtester takes fractional positions once they are merged")
    out = tmp_path / "frac"
    assert main_exit_code("robustness", "--strategy", f"{rules}:cross", "--strategy",
                          f"{rules}:half_cross", *SUITE, "--features", tiny_features,
                          "--out", out) == 0
    frame = pd.read_parquet(out / "robustness.parquet").set_index(["method", "label",
                                                                   "split"])
    np.testing.assert_allclose(frame.loc["half_cross", "pnl"], 0.5 * frame.loc["cross", "pnl"],
                               rtol=1e-12, atol=1e-12)



def _whole_split(panel, split: str) -> str:
    """--period text holding every bar of ``split`` of an hourly ``panel`` and no other."""
    part = panel.split(split)
    end = part.timestamps[-1] + np.timedelta64(1, "h")
    return "..".join(np.datetime_as_string(t, "m") for t in (part.timestamps[0], end))


def test_a_period_inside_the_test_split_decides_on_that_split_only(suite, rules,
                                                                  tiny_features, tmp_path):
    """--period that holds no training bar: no strategy is run on the training split (its
    rollout would be thrown away), and every test-split number equals the suite's without
    --period, whose test split is the same bars. The shift sweep skips it the same way."""
    from data_pipeline.panel import load_panel
    from tradelab.experiments.trading.data import shifted_panels

    test = load_panel(tiny_features, "1h", 0).split("test")
    calls = _module_of(rules).Recorder.calls
    calls.clear()
    out = tmp_path / "rob"
    assert main_exit_code("robustness", "--strategy", f"{rules}:cross", "--param", "fast=4",
                          "--strategy", f"{rules}:Recorder", "--strategy",
                          f"{rules}:always_long", *SUITE, "--features", tiny_features,
                          "--period", _whole_split(load_panel(tiny_features, "1h", 0),
                                                   "test"), "--out", out) == 0
    seen = [c for c in calls if c[0] == "positions"]
    # 4 variants x the test split, each decided on (the model sees the training bars before
    # the split as history); without --period there are 4 more calls ending at the train end
    assert len(seen) == 4 and all(c[2] == test.timestamps[-1] for c in seen)
    cut, full = (pd.read_parquet(f / "robustness.parquet") for f in (out, suite))
    assert cut[cut.split == "train"]["pnl"].isna().all()          # no bar of it in the period

    def test_rows(frame):
        return frame[frame.split == "test"].set_index(["method", "label"]).sort_index()

    np.testing.assert_allclose(test_rows(cut)["pnl"], test_rows(full)["pnl"], rtol=0,
                               atol=1e-12)
    np.testing.assert_array_equal(test_rows(cut)["position_change"],
                                  test_rows(full)["position_change"])

    tiny = shifted_panels({"kind": "synthetic", "preset": "tiny", "seed": 0, "signal": None},
                          [-10, 0, 10])
    means = {}
    for name, extra in (("all", ()), ("test", ("--period", _whole_split(tiny[0], "test")))):
        calls.clear()
        assert main_exit_code("shift", "--strategy", f"{rules}:Recorder", "--synthetic",
                              "tiny", "--shifts", "-10,10", *extra,
                              "--out", tmp_path / f"sh_{name}") == 0
        ends = sorted(c[2] for c in calls if c[0] == "positions")
        splits = ("test",) if name == "test" else ("train", "test")
        assert ends == sorted(tiny[k].split(s).timestamps[-1] for k in tiny for s in splits)
        summary = json.loads((tmp_path / f"sh_{name}" / "shift.json").read_text())
        means[name] = summary["methods"]["recorder"]["test"]["mean"]
    np.testing.assert_allclose(means["test"], means["all"], rtol=0, atol=1e-12)


# --- tradelab shift --strategy ---------------------------------------------------------------

def test_shift_sweep_of_a_signal_and_a_model(rules, tmp_path):
    from backtests.engine import backtest_panel
    from strategies.protocol import SignalStrategy, fit_and_position
    from tradelab.experiments.trading.backtest import strategy_costs
    from tradelab.experiments.trading.data import shifted_panels

    out = tmp_path / "sh"
    code = main_exit_code("shift", "--strategy", f"{rules}:cross", "--strategy",
                          f"{rules}:Recorder", "--synthetic", "tiny", "--shifts", "-10,10",
                          "--out", out)
    assert code == 0
    summary = json.loads((out / "shift.json").read_text())
    assert summary["shifts"] == [-10, 0, 10] and list(summary["methods"]) == ["cross",
                                                                              "recorder"]
    assert [r["kind"] for r in summary["strategies"]] == ["signal", "model"]
    # the shift-0 column is the strategy's own backtest of each split
    panel = shifted_panels({"kind": "synthetic", "preset": "tiny", "seed": 0,
                            "signal": None}, [0])[0]
    for split in ("train", "test"):
        pos = fit_and_position(SignalStrategy(_module_of(rules).cross), panel, split)
        want = backtest_panel(panel, pos, split, strategy_costs(None)).total
        assert summary["methods"]["cross"][split]["mean"][1] == pytest.approx(want, abs=1e-9)
    # the bars move with the shift: so does a price rule's PnL
    test = summary["methods"]["cross"]["test"]["mean"]
    assert len(set(np.round(test, 9))) == 3
    frame = pd.read_parquet(out / "shift_pnl.parquet")
    assert set(frame["method"]) == {"cross", "recorder"} and set(frame["shift"]) == {-10, 0,
                                                                                   10}
    assert "one run per strategy" in summary["units"]


# --- tradelab walkforward --strategy ---------------------------------------------------------

WF = ("--synthetic", "tiny", "--train", "20D", "--test", "10D", "--step", "10D", "--folds",
      "2", "--min-train-bars", "100")


@pytest.fixture(scope="module")
def walk(rules, tmp_path_factory):
    out = tmp_path_factory.mktemp("walk") / "wf"
    _module_of_or_none = [m for m in sys.modules.values()
                          if getattr(m, "__file__", None) == str(rules.resolve())]
    if _module_of_or_none:
        _module_of_or_none[0].Recorder.calls.clear()
    code = main_exit_code("walkforward", "--strategy", f"{rules}:cross", "--strategy",
                          f"{rules}:Recorder", *WF, "--out", out)
    assert code == 0
    return out


def test_walkforward_fits_each_fold_on_its_training_bars_only(walk, rules):
    from data_pipeline.panel import load_panel

    summary = json.loads((walk / "walkforward_summary.json").read_text())
    calls = [c for c in _module_of(rules).Recorder.calls]
    fits = [c for c in calls if c[0] == "fit"]
    seen = [c for c in calls if c[0] == "positions"]
    assert len(fits) == len(summary["folds"]) == 2
    for i, f in enumerate(summary["folds"]):
        panel = load_panel(walk / "folds" / f"fold{i:02d}" / "features", "1h", 0)
        train = panel.split("train")
        test_start = np.datetime64(f["test_start"], "ns")
        # exactly the fold's training bars: its train window, no test bar
        assert fits[i][1:] == (train.timestamps[0], train.timestamps[-1], train.n_bars)
        assert fits[i][1] >= np.datetime64(f["train_start"], "ns")
        assert fits[i][2] < test_start
        # the test positions saw the fold's training bars as history, nothing after it
        assert any(s[1] == panel.timestamps[0] and s[2] == panel.timestamps[-1]
                   for s in seen)
        assert panel.timestamps[-1] < np.datetime64(f["test_end"], "ns")


def test_walkforward_stitched_oos_is_the_folds_test_backtests(walk, rules):
    from backtests.engine import backtest_panel
    from data_pipeline.panel import load_panel
    from strategies.protocol import SignalStrategy, split_positions
    from tradelab.experiments.trading.backtest import strategy_costs

    summary = json.loads((walk / "walkforward_summary.json").read_text())
    oos = pd.read_parquet(walk / "walkforward_oos.parquet")
    cross = summary["methods"][0]
    assert cross["method"] == "cross"
    total = 0.0
    for i, f in enumerate(summary["folds"]):
        panel = load_panel(walk / "folds" / f"fold{i:02d}" / "features", "1h", 0)
        pos = split_positions(SignalStrategy(_module_of(rules).cross), panel, "test")
        res = backtest_panel(panel, pos, "test", strategy_costs(None))
        mine = oos[(oos["method"] == "cross") & (oos["fold"] == i)]
        np.testing.assert_allclose(mine["pnl"].to_numpy(), res.portfolio_pnl, atol=1e-12)
        ts = pd.to_datetime(mine["timestamp"], utc=True)
        assert ts.min() >= pd.Timestamp(f["test_start"], tz="UTC")
        assert ts.max() < pd.Timestamp(f["test_end"], tz="UTC")
        assert cross["folds"][i]["test_pnl"]["mean"] == pytest.approx(res.total, abs=1e-12)
        assert cross["folds"][i]["test_pnl"]["std"] is None        # n = 1
        total += res.total
    assert cross["stitched"]["test_pnl"]["mean"] == pytest.approx(total, abs=1e-12)
    run = oos[oos["method"] == "cross"]
    np.testing.assert_allclose(run["cum_pnl"], np.cumsum(run["pnl"]), atol=1e-12)
    assert summary["comparisons"][0]["stitched"]["test"] == "paired block bootstrap"
    prov = json.loads((walk / "provenance.json").read_text())["strategies"]
    assert [r["spec"] for r in prov] == [f"{rules}:cross", f"{rules}:Recorder"]


def test_walkforward_resumes_and_refuses_another_spec(walk, rules, cli):
    done = walk / "runs" / "fold00_cross" / "done.json"
    before = done.stat().st_mtime_ns
    assert main_exit_code("walkforward", "--strategy", f"{rules}:cross", "--strategy",
                          f"{rules}:Recorder", *WF, "--out", walk) == 0
    assert done.stat().st_mtime_ns == before
    res = cli("walkforward", "--strategy", f"{rules}:cross", "--param", "fast=5", *WF,
              "--out", walk)
    assert res.exit_code == 2 and "different spec" in one_red_line(res)


# --- the pages ----------------------------------------------------------------------------

def test_each_folder_has_its_page(suite, walk, tmp_path, rules):
    from dashboards.run_page import build_dashboard

    html = build_dashboard(suite, tmp_path / "rob.html").read_text()
    assert "Perturbation suite: PnL and decision stability" in html
    assert "each strategy minus cross" in html and '"name":"recorder"' in html
    html = build_dashboard(walk, tmp_path / "wf.html").read_text()
    assert "Stitched out-of-sample PnL" in html and '"name":"recorder"' in html
    assert "one run per strategy" in html


@pytest.mark.slow
def test_the_pages_render_in_headless_chromium(suite, walk, rules, tmp_path):
    from dashboards.browser import check_page, find_chromium
    from dashboards.run_page import build_dashboard

    if find_chromium() is None:
        pytest.skip("no Chromium")
    out = tmp_path / "sh"
    assert main_exit_code("shift", "--strategy", f"{rules}:cross", "--synthetic", "tiny",
                          "--shifts", "-5,5", "--out", out) == 0
    for folder in (suite, walk, out):
        page = build_dashboard(folder, tmp_path / f"{folder.name}.html")
        check = check_page(page)
        assert check.ok, (folder, check)


# --- bad input ----------------------------------------------------------------------------

@pytest.mark.parametrize("args, says", [
    (("robustness", "RUN", "--strategy", "flat"), "not both"),
    (("robustness",), "or --strategy"),
    (("robustness", "--strategy", "nonsense"), "neither a baseline"),
    (("robustness", "--strategy", "RULES:cross", "--param", "fast=3,5"), "not a grid"),
    (("robustness", "--strategy", "flat", "--param", "fast=3"), "no --strategy takes"),
    (("shift", "--run", "RUN", "--strategy", "flat"), "not both"),
    (("shift", "--strategy", "RULES:nothing", "--synthetic", "tiny"), "has no 'nothing'"),
    (("shift", "--strategy", "flat", "--workers", "2", "--synthetic", "tiny"), "--workers"),
    (("shift", "--param", "fast=3"), "goes with --strategy"),
    (("walkforward", "--strategy", "flat", "--lambdas", "0", "--synthetic", "tiny"),
     "--lambdas"),
    (("walkforward", "--strategy", "nonsense", "--synthetic", "tiny"), "neither a baseline"),
    (("walkforward", "--param", "fast=3", "--synthetic", "tiny"), "goes with --strategy"),
])
def test_bad_input_is_one_line(cli, rules, tmp_path, args, says):
    (tmp_path / "RUN").mkdir()
    args = [str(tmp_path / "RUN") if a == "RUN" else a.replace("RULES", str(rules))
            for a in args]
    res = cli(*args, "--out", tmp_path / "out")
    assert res.exit_code == 2
    assert says in one_red_line(res)
    assert not (tmp_path / "out").exists()
