"""Perturbations at evaluation (backtests.perturb) on known policies: noise sigma 0 is the
unperturbed run and a larger sigma flips exactly the decisions a hand computation says;
dropped bars cannot be traded (the position is carried through them); a one-bar delay of
perfect foresight is the hand-computed shifted position; cost stress by hand; the stacked
batch equals evaluating each variant on its own."""

from __future__ import annotations

import numpy as np
import pytest

from backtests.costs import CostModel
from backtests.engine import backtest
from backtests.gaps import gap_returns, split_close_path
from backtests.perturb import (
    Perturbation,
    SuiteSpec,
    _rng,
    delayed,
    dropped,
    observation_variants,
    stack_variants,
    suite_metrics,
)
from data_pipeline.features import build_panel
from tests.test_costs import _bars

C = 2e-5
PPY = 8760.0


@pytest.fixture(scope="module")
def panel():
    bars = {"A/USDT": _bars(400, 0), "B/USDT": _bars(400, 1, drop=(150, 151, 152)),
            "C/USDT": _bars(400, 2).iloc[40:].reset_index(drop=True)}       # listed later
    return build_panel(bars, "2021-01-11")[0]


def momentum(panel):
    """Long after an up close, short after a down one (from the close_pct feature)."""
    return (np.sign(panel.features[:, :, 2]) * panel.available).astype(np.int8)


def always_long(panel):
    return panel.available.astype(np.int8)


def perfect(panel):
    return (np.sign(panel.returns) * panel.available).astype(np.int8)


def _suite(panel, policy, spec, cm=CostModel(commission=C)):
    variants, shifts = observation_variants(panel, spec)
    batch = stack_variants(variants, shifts)
    recs = suite_metrics(batch, policy(batch.panel), spec, cm, PPY)
    return {(r["label"], r["split"]): r for r in recs}, variants


def _carried(pos, part):
    """gaps="carry" by hand, bar by bar: at an unavailable bar the previous position, and
    the move of the last known closes inside the split (none after its last bar)."""
    t, p = pos.shape
    held, earned = np.zeros_like(pos), np.zeros((t, p))
    known = np.full(p, np.nan)
    for i in range(t):  # test-only reference loop
        known = np.where(np.isfinite(part.close[i]), part.close[i], known)
        nxt = part.close[i + 1] if i + 1 < t else np.full(p, np.nan)
        nxt = np.where(np.isfinite(nxt), nxt, known)
        av = part.available[i]
        held[i] = np.where(av, pos[i], held[i - 1] if i else 0)
        with np.errstate(invalid="ignore"):
            earned[i] = np.where(av, part.returns[i], np.nan_to_num(nxt / known - 1.0))
    return held, earned


def _eq6(pos, part, c=C):
    """Eq. 6 PnL (simple returns) of ``pos`` on the split ``part`` under gaps="carry"."""
    pos, ret = _carried(pos, part)
    prev = np.vstack([np.zeros((1, pos.shape[1]), pos.dtype), pos[:-1]])
    # Eq. 6 on log returns, the default reading (ret: the panel's simple returns).
    return float((pos * np.log1p(ret)).sum() - c * np.abs(pos - prev).sum())


def test_noise_sigma_zero_is_the_unperturbed_run_and_sigma_flips_by_hand(panel):
    spec = SuiteSpec(noise=(0.0, 0.5), dropout=(), delay=(), commission=(), presets=())
    out, variants = _suite(panel, momentum, spec)
    for split in ("train", "test"):
        none, zero = out["none", split], out["noise 0", split]
        assert zero["pnl"] == none["pnl"] and zero["sharpe"] == none["sharpe"]
        assert zero["position_change"] == 0.0
    np.testing.assert_array_equal(variants["noise 0"].features, panel.features)
    # sigma 0.5: the decisions that change are those whose feature's sign flips under the
    # seeded noise (drawn once per strength, the same for every agent).
    noise = _rng(0, "noise", 1).standard_normal(panel.features.shape, dtype=np.float32)
    noisy_close = panel.features[:, :, 2] + np.float32(0.5) * noise[:, :, 2]
    test = panel.split("test")
    t0 = panel.n_bars - test.n_bars
    a = panel.available[t0:]
    flipped = (np.sign(noisy_close[t0:]) != np.sign(panel.features[t0:, :, 2])) & a
    assert out["noise 0.5", "test"]["position_change"] == pytest.approx(
        flipped.sum() / a.sum())
    assert 0 < out["noise 0.5", "test"]["position_change"] < 0.5
    pos = (np.sign(noisy_close[t0:]) * a).astype(np.int8)
    assert out["noise 0.5", "test"]["pnl"] == pytest.approx(_eq6(pos, test), abs=1e-12)


def test_dropped_bars_cannot_be_traded(panel):
    spec = SuiteSpec(noise=(), dropout=(0.05,), delay=(), commission=(), presets=())
    out, variants = _suite(panel, always_long, spec)
    d = variants["dropout 0.05"]
    lost = panel.available & ~d.available
    _, again = dropped(panel, 0.05, _rng(0, "dropout", 0))   # the same draw, seeded
    np.testing.assert_array_equal(again, lost)
    # every missing bar takes its neighbours (feature and return need it): about 3 x 5 %
    share = lost.sum() / panel.available.sum()
    assert 0.08 < share < 0.2
    assert (d.features[~d.available] == 0).all() and (d.returns[~d.available] == 0).all()
    test = d.split("test")
    pos = test.available.astype(np.int8)      # long where it can trade, held in between
    assert out["dropout 0.05", "test"]["pnl"] == pytest.approx(_eq6(pos, test), abs=1e-12)
    assert out["dropout 0.05", "test"]["position_change"] == 0.0   # where both have a bar
    # Carried through, an always-long book never needs to trade at a dropped bar: the same
    # PnL; under the flat rule every dropped bar closes and reopens it.
    assert out["dropout 0.05", "test"]["pnl"] == pytest.approx(out["none", "test"]["pnl"],
                                                               abs=1e-12)
    flat, _ = _suite(panel, always_long, spec, CostModel(commission=C, gaps="flat"))
    assert flat["dropout 0.05", "test"]["pnl"] != flat["none", "test"]["pnl"]


def test_one_bar_delay_of_perfect_foresight_is_the_shifted_position(panel):
    spec = SuiteSpec(noise=(), dropout=(), delay=(1,), commission=(), presets=())
    out, _ = _suite(panel, perfect, spec)
    test = panel.split("test")
    r, a = test.returns, test.available
    want = np.zeros_like(r, dtype=np.int8)
    for t in range(1, len(r)):                    # sign(r_{t-1}) when t-1 and t have bars
        want[t] = np.where(a[t] & a[t - 1], np.sign(r[t - 1]), 0)
    assert out["delay 1", "test"]["pnl"] == pytest.approx(_eq6(want, test), abs=1e-12)
    assert out["none", "test"]["pnl"] == pytest.approx(_eq6(perfect(test), test), abs=1e-12)
    assert out["delay 1", "test"]["pnl"] < out["none", "test"]["pnl"]
    # the delayed decisions differ wherever perfect foresight changed its mind
    np.testing.assert_array_equal(delayed(perfect(test), a, 1), want)
    np.testing.assert_array_equal(delayed(perfect(test), a, 0), perfect(test))


def test_cost_stress_and_presets_by_hand(panel):
    spec = SuiteSpec(noise=(), dropout=(), delay=(), commission=(1.0, 10.0),
                     presets=("paper", "binance-spot", "zero"))
    out, _ = _suite(panel, momentum, spec, CostModel(commission=C, returns="log"))
    test = panel.split("test")
    pos, earned = _carried(momentum(test), test)
    g = np.log1p(earned)
    prev = np.vstack([np.zeros((1, 3), np.int8), pos[:-1]])
    traded = np.abs(pos - prev)
    gross = float((pos * g).sum())
    get = lambda label: out[label, "test"]["pnl"]  # noqa: E731
    assert get("commission x1") == get("none")
    assert get("commission x10") == pytest.approx(gross - 10 * C * traded.sum(), abs=1e-12)
    assert get("preset paper") == get("none")
    assert get("preset zero") == pytest.approx(gross, abs=1e-12)
    spot = (traded * (1e-3 + 0.02 * test.bar_range)).sum()
    assert get("preset binance-spot") == pytest.approx(gross - spot, abs=1e-12)
    for label in ("commission x10", "preset binance-spot"):
        assert out[label, "test"]["position_change"] == 0.0   # same decisions, other costs


def test_stacked_batch_equals_each_variant_on_its_own(panel):
    spec = SuiteSpec(noise=(0.25,), dropout=(0.02,), delay=(1,), commission=(5.0,),
                     presets=("binance-spot",))
    out, variants = _suite(panel, momentum, spec)
    for label, variant in (("none", "none"), ("noise 0.25", "noise 0.25"),
                           ("dropout 0.02", "dropout 0.02")):
        for split in ("train", "test"):
            part = variants[variant].split(split)
            cm = CostModel(commission=C)
            ret = gap_returns(part.returns, part.available, split_close_path(part.close), cm)
            res = backtest(momentum(part), ret, cm, PPY, part.available)
            assert out[label, split]["pnl"] == pytest.approx(res.total, abs=1e-12)
            book = res.pnl.sum(axis=1)
            assert out[label, split]["sharpe"] == pytest.approx(
                book.mean() / book.std(ddof=1) * np.sqrt(PPY))


def test_suite_spec_validation_and_labels():
    assert [p.label for p in SuiteSpec(noise=(0.5,), dropout=(0.1,), delay=(1,),
                                       commission=(5.0,), presets=("zero",),
                                       shifts=(-5,)).perturbations()] == [
        "none", "noise 0.5", "dropout 0.1", "delay 1", "commission x5", "preset zero",
        "shift -5"]
    for bad in ({"noise": (float("nan"),)}, {"dropout": (1.0,)}, {"delay": (0.5,)},
                {"commission": (-1.0,)}, {"shifts": (0,)}, {"presets": ("kraken",)}):
        with pytest.raises(ValueError):
            SuiteSpec(**bad)
    with pytest.raises(ValueError, match="unknown perturbation"):
        Perturbation("earthquake")
