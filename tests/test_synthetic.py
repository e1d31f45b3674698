"""The synthetic market: determinism, stylised facts, and a planted signal that is learnable
at the default strength and absent at signal=0."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from data_pipeline.resample import resample
from data_pipeline.synthetic import (
    PRESETS,
    SynthConfig,
    generate_minutes,
    preset_config,
    synthetic_panel,
)


def _rule_tstat(panel) -> float:
    """t-statistic of the per-bar PnL of 'position = sign of the last close change'."""
    pos = np.sign(panel.features[..., 2])
    pnl = (pos * panel.returns)[panel.available]
    return float(pnl.mean() / pnl.std() * np.sqrt(len(pnl)))


def _kurtosis(x: np.ndarray) -> float:
    x = x - x.mean()
    return float((x**4).mean() / (x**2).mean() ** 2)


def _autocorr(x: np.ndarray, lag: int = 1) -> float:
    return float(np.corrcoef(x[:-lag], x[lag:])[0, 1])


@pytest.fixture(scope="module")
def small_minutes():
    return generate_minutes(preset_config("small"), seed=3)


def test_tiny_panel_shape_and_label():
    p = synthetic_panel("tiny", seed=0)
    assert p.synthetic and p.meta["source"] == "synthetic" and p.meta["preset"] == "tiny"
    assert p.pairs == PRESETS["tiny"].pairs and p.n_bars == 60 * 24
    assert p.timeframe == "1h" and p.shift_minutes == 0
    assert np.isfinite(p.features).all() and np.isfinite(p.returns).all()
    assert p.available[1:-1].all() and not p.available[[0, -1]].any()
    train, test = p.split("train"), p.split("test")
    assert train.n_bars == 45 * 24 and test.n_bars == 15 * 24
    # z-scored on train: roughly unit scale there
    assert 0.7 < train.features[train.available].std() < 1.3


def test_panel_deterministic_per_seed():
    a, b = synthetic_panel("tiny", seed=5), synthetic_panel("tiny", seed=5)
    assert a.fingerprint() == b.fingerprint()
    assert synthetic_panel("tiny", seed=6).fingerprint() != a.fingerprint()


def test_minutes_deterministic_and_pair_independent():
    cfg = preset_config("tiny")
    a = generate_minutes(cfg, seed=1)
    b = generate_minutes(cfg, seed=1)
    for pair in cfg.pairs:
        pd.testing.assert_frame_equal(a[pair], b[pair])
    # A pair's data does not depend on which other pairs are generated.
    only = generate_minutes(SynthConfig(**{**cfg.__dict__, "pairs": ("XRP/USDT",)}), seed=1)
    pd.testing.assert_frame_equal(only["XRP/USDT"], a["XRP/USDT"])
    assert not a["BTC/USDT"]["close"].equals(generate_minutes(cfg, seed=2)["BTC/USDT"]["close"])


def test_shifted_panel_uses_unshifted_stats():
    p0 = synthetic_panel("tiny", seed=0)
    p7 = synthetic_panel("tiny", seed=0, shift_minutes=7)
    assert p7.shift_minutes == 7 and p7.synthetic
    assert (pd.DatetimeIndex(p7.timestamps).minute == 7).all()
    assert not np.array_equal(p0.features, p7.features[: p0.n_bars])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_default_signal_is_exploitable(seed):
    panel = synthetic_panel("tiny", seed=seed)
    assert _rule_tstat(panel) > 4.0
    # Net of the paper's cost c = 2e-5 per unit of position change, on the test period too.
    for part in (panel, panel.split("test")):
        pos = np.where(part.available, np.sign(part.features[..., 2]), 0.0)
        turnover = np.abs(np.diff(pos, axis=0, prepend=0.0))
        net = (pos * part.returns - turnover * 2e-5).sum(axis=0)  # per pair, over all bars
        assert net.mean() > 0.05 and (net > 0).sum() >= 3, net


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_zero_signal_has_no_edge(seed):
    assert abs(_rule_tstat(synthetic_panel("tiny", seed=seed, signal=0.0))) < 3.0


@pytest.mark.slow
def test_signal_strength_orders_edge():
    ts = [np.mean([_rule_tstat(synthetic_panel("tiny", seed=s, signal=g)) for s in range(3)])
          for g in (0.0, 0.05, 0.15)]
    assert ts[0] < ts[1] < ts[2]


def test_stylised_facts(small_minutes):
    btc = small_minutes["BTC/USDT"]
    r_min = np.diff(np.log(btc["close"].to_numpy()))
    hourly = resample(btc, "1h")
    r_h = np.diff(np.log(hourly["close"].to_numpy()))
    assert _kurtosis(r_min) > 5 and _kurtosis(r_h) > 3  # heavy tails
    assert _autocorr(np.abs(r_h)) > 0.1                  # volatility clustering
    assert _autocorr(np.abs(r_min)) > 0.1
    # intraday seasonality: the 15:00 UTC hour is more volatile than the 03:00 hour
    hour = pd.DatetimeIndex(hourly["timestamp"]).hour[1:]
    assert np.abs(r_h[hour == 15]).mean() > 1.2 * np.abs(r_h[hour == 3]).mean()
    # prices stay positive and OHLC consistent
    assert (btc["low"] > 0).all()
    assert (btc["high"] >= btc[["open", "close"]].max(axis=1)).all()
    assert (btc["low"] <= btc[["open", "close"]].min(axis=1)).all()


def test_regimes_change_volatility():
    from data_pipeline.synthetic import REGIMES, _market

    cfg = preset_config("small")
    mk = _market(cfg, seed=3)
    assert len(mk.blocks) >= 5 and set(mk.regime.tolist()) == set(range(len(REGIMES)))
    btc = generate_minutes(preset_config("small", pairs=("BTC/USDT",)), seed=3)["BTC/USDT"]
    hourly = resample(btc, "1h")
    r = np.abs(np.diff(np.log(hourly["close"].to_numpy())))
    hour_idx = ((hourly["timestamp"] - pd.Timestamp(cfg.start, tz="UTC"))
                // pd.Timedelta(hours=1)).to_numpy()[1:]
    reg = mk.regime[hour_idx]
    calm, turbulent = r[reg == 0].mean(), r[reg == 2].mean()
    assert turbulent > 1.5 * calm


def test_listing_dates_and_outage(small_minutes):
    first = {p: df["timestamp"].iloc[0] for p, df in small_minutes.items()}
    assert first["BTC/USDT"] == pd.Timestamp("2019-03-01", tz="UTC")
    assert first["ATOM/USDT"] == pd.Timestamp("2019-04-29 04:00", tz="UTC")
    assert first["BTCB/USDT"] == pd.Timestamp("2019-06-20 08:00", tz="UTC")
    ts = small_minutes["ETH/USDT"]["timestamp"]
    in_outage = (ts >= pd.Timestamp("2019-05-15 03:00", tz="UTC")) & (
        ts < pd.Timestamp("2019-05-15 11:00", tz="UTC"))
    assert not in_outage.any() and len(ts) < 184 * 1440
    for df in small_minutes.values():
        assert df.attrs["synthetic"]
        assert df["timestamp"].is_monotonic_increasing and df["timestamp"].is_unique


def test_bad_config_is_refused():
    with pytest.raises(ValueError, match="unknown synthetic preset"):
        preset_config("huge")
    with pytest.raises(ValueError, match="too strong"):
        preset_config("tiny", signal=0.9)
    with pytest.raises(ValueError, match="whole hours"):
        SynthConfig(start="2021-01-01 00:30")


@pytest.mark.slow
def test_cli_synth_then_build(cli, tmp_path):
    from data_pipeline.features import FeatureStats, stats_path
    from data_pipeline.panel import MarketPanel, panel_path
    from data_pipeline.store import CandleStore

    store, out = tmp_path / "store", tmp_path / "features"
    r = cli("data", "synth", "--preset", "tiny", "--seed", "2", "--store", store)
    assert r.exit_code == 0, r.stdout + r.stderr
    assert "SYNTHETIC" in r.stdout
    st = CandleStore(store)
    assert st.pairs("1m") == sorted(PRESETS["tiny"].pairs)
    minutes = generate_minutes(preset_config("tiny"), seed=2)
    stored = st.read("ETH/USDT", "1m")
    np.testing.assert_array_equal(stored["close"], minutes["ETH/USDT"]["close"])
    # Same recipe again: nothing new; another seed: refused unless --overwrite.
    assert cli("data", "synth", "--preset", "tiny", "--seed", "2", "--store", store).exit_code == 0
    r = cli("data", "synth", "--preset", "tiny", "--seed", "3", "--store", store)
    assert r.exit_code == 2 and "--overwrite" in r.stderr + r.stdout
    np.testing.assert_array_equal(st.read("ETH/USDT", "1m")["close"],
                                  minutes["ETH/USDT"]["close"])
    # --overwrite rewrites each series whole, then back to seed 2 for the build below.
    r = cli("data", "synth", "--preset", "tiny", "--seed", "3", "--store", store, "--overwrite")
    assert r.exit_code == 0, r.stdout + r.stderr
    seed3 = generate_minutes(preset_config("tiny"), seed=3)["ETH/USDT"]
    pd.testing.assert_series_equal(st.read("ETH/USDT", "1m")["close"], seed3["close"])
    assert cli("data", "synth", "--preset", "tiny", "--seed", "2", "--store", store,
               "--overwrite").exit_code == 0
    # no scratch folder left behind (.locks holds the empty lock files of the store)
    assert sorted(p.name for p in store.iterdir()) == [".locks", "1m", "SYNTHETIC.json"]

    r = cli("data", "build", "--store", store, "--out", out, "--split-date", "2021-02-15",
            "--shift", "5")
    assert r.exit_code == 0, r.stdout + r.stderr
    assert "SYNTHETIC" in r.stdout
    p5 = MarketPanel.load(panel_path(out, "1h", 5))
    assert p5.synthetic and p5.shift_minutes == 5 and p5.meta["synthetic_pairs"]
    ref = synthetic_panel("tiny", seed=2)
    stats = FeatureStats.load(stats_path(panel_path(out, "1h", 5)))
    assert stats.shift_minutes == 0 and list(stats.pairs) == sorted(ref.pairs)
    r = cli("data", "build", "--store", store, "--out", out, "--split-date", "2021-02-15")
    assert r.exit_code == 0
    p0 = MarketPanel.load(panel_path(out, "1h", 0))
    # The store path gives the same panel as the in-memory path (pairs in sorted order).
    order = [ref.pairs.index(p) for p in p0.pairs]
    np.testing.assert_array_equal(p0.features, ref.features[:, order])
    np.testing.assert_array_equal(p0.available, ref.available[:, order])


def test_cli_build_refuses_impossible_shift(cli, tmp_path):
    from data_pipeline.resample import resample
    from data_pipeline.store import CandleStore

    store = tmp_path / "store"
    minutes = generate_minutes(preset_config("tiny", pairs=("BTC/USDT",)), seed=0)
    CandleStore(store).write("BTC/USDT", "5m", resample(minutes["BTC/USDT"], "5m"))
    r = cli("data", "build", "--store", store, "--out", tmp_path / "f", "--shift", "3",
            "--split-date", "2021-02-15")
    assert r.exit_code == 2
    assert "needs candles whose size divides" in r.stdout + r.stderr
    r = cli("data", "build", "--store", store, "--out", tmp_path / "f", "--shift", "10",
            "--split-date", "2021-02-15")
    assert r.exit_code == 0, r.stdout + r.stderr
    r = cli("data", "build", "--store", store, "--out", tmp_path / "f", "--pair", "DOGE/USDT")
    assert r.exit_code == 2 and "no candles for DOGE/USDT" in r.stdout + r.stderr
    r = cli("data", "build", "--store", tmp_path / "empty", "--out", tmp_path / "f")
    assert r.exit_code == 2 and "empty" in r.stdout + r.stderr


def test_cli_synth_never_touches_exchange_data(cli, tmp_path):
    from data_pipeline.store import CandleStore

    store = CandleStore(tmp_path / "store")
    real = generate_minutes(preset_config("tiny", pairs=("ETH/USDT",)), seed=9)["ETH/USDT"]
    real = real.iloc[:5000]
    store.write("ETH/USDT", "1m", real)
    for extra in ([], ["--overwrite"]):
        r = cli("data", "synth", "--preset", "tiny", "--store", store.root, *extra)
        assert r.exit_code == 2 and "not synthetic" in r.stdout + r.stderr
    assert store.pairs() == ["ETH/USDT"]  # nothing written, not even the other pairs
    pd.testing.assert_frame_equal(store.read("ETH/USDT", "1m"), real.reset_index(drop=True),
                                  check_like=True)
    assert not (store.root / "SYNTHETIC.json").exists()
