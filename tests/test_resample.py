"""Shifted resampling: equals pandas on minute data with holes; one-pass = per-shift;
impossible shifts are refused."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from data_pipeline.resample import resample, resample_all_shifts

PRICE = ["timestamp", "open", "high", "low", "close"]


def _minutes(n: int = 6000, seed: int = 0, start: str = "2020-02-28 22:47",
             drop: float = 0.002) -> pd.DataFrame:
    """Random 1m candles with scattered missing minutes and one 3-hour hole."""
    rng = np.random.default_rng(seed)
    t0 = pd.Timestamp(start, tz="UTC").value // 60_000_000_000
    m = t0 + np.arange(n)
    keep = rng.random(n) > drop
    keep[2000:2180] = False
    m = m[keep]
    c = 100 * np.exp(np.cumsum(rng.normal(0, 1e-3, len(m))))
    o = np.r_[100.0, c[:-1]]
    return pd.DataFrame({
        "timestamp": pd.to_datetime(m * 60_000_000_000, utc=True),
        "open": o, "high": np.maximum(o, c) * (1 + rng.random(len(m)) * 1e-3),
        "low": np.minimum(o, c) * (1 - rng.random(len(m)) * 1e-3), "close": c,
        "volume": rng.exponential(5.0, len(m)),
    })


def _pandas(df: pd.DataFrame, rule: str, k: int, per_bar: int) -> pd.DataFrame:
    """Reference: pandas resample with an offset, complete bars only."""
    s = df.set_index("timestamp")
    r = s.resample(rule, offset=f"{k}min", label="left", closed="left")
    out = r.agg({"open": "first", "high": "max", "low": "min", "close": "last",
                 "volume": "sum"})
    out = out[r["close"].count() == per_bar]
    return out.reset_index()


def _assert_same(a: pd.DataFrame, b: pd.DataFrame) -> None:
    assert len(a) == len(b)
    for col in PRICE:
        np.testing.assert_array_equal(a[col].to_numpy(), b[col].to_numpy(), err_msg=col)
    np.testing.assert_allclose(a["volume"], b["volume"], rtol=1e-12)


@pytest.mark.parametrize("k", [-15, -7, -1, 0, 1, 5, 13, 15])
def test_resample_equals_pandas(k):
    df = _minutes(seed=k + 20)
    ours = resample(df, "1h", k)
    _assert_same(ours, _pandas(df, "1h", k, 60))
    assert len(ours) > 50
    assert (pd.DatetimeIndex(ours["timestamp"]).minute == k % 60).all()
    assert str(ours["timestamp"].dtype) == "datetime64[ns, UTC]"


def test_all_shifts_equals_single_shifts():
    df = _minutes(seed=3)
    allk = resample_all_shifts(df, "1h")
    assert sorted(allk) == list(range(-15, 16))
    for k, bars in allk.items():
        _assert_same(bars, resample(df, "1h", k))


def test_all_shifts_other_timeframes():
    df = _minutes(n=5000, seed=4)
    for tf, rule, per_bar, ks in (("4h", "4h", 240, [-15, 0, 9]), ("15m", "15min", 15, [-7, 4])):
        allk = resample_all_shifts(df, tf, ks)
        for k in ks:
            _assert_same(allk[k], _pandas(df, rule, k, per_bar))


def test_incomplete_bars_are_dropped():
    df = _minutes(n=600, drop=0.0, start="2021-01-01 00:00")
    df = df.drop(index=[130]).reset_index(drop=True)  # minute 02:10 missing
    bars = resample(df, "1h", 0)
    hours = pd.DatetimeIndex(bars["timestamp"]).hour
    assert 2 not in hours and {0, 1, 3, 4}.issubset(set(hours))
    shifted = resample(df, "1h", 15)  # [01:15, 02:15) and nothing else contains 02:10
    assert pd.Timestamp("2021-01-01 01:15", tz="UTC") not in set(shifted["timestamp"])
    assert pd.Timestamp("2021-01-01 02:15", tz="UTC") in set(shifted["timestamp"])


def test_five_minute_source_for_multiples_of_five():
    m1 = _minutes(n=4000, drop=0.0, start="2021-05-01 00:00")
    m5 = resample(m1, "5m", 0)
    for k in (-15, -5, 0, 10):
        _assert_same(resample(m5, "1h", k), resample(m1, "1h", k))
        _assert_same(resample_all_shifts(m5, "1h", [k])[k], resample(m1, "1h", k))


def test_impossible_shift_is_a_clear_error():
    m5 = resample(_minutes(n=3000, drop=0.0, start="2021-05-01 00:00"), "5m", 0)
    with pytest.raises(ValueError, match="shift of 3 minutes needs candles whose size divides"):
        resample(m5, "1h", 3)
    with pytest.raises(ValueError, match="use 1m data"):
        resample_all_shifts(m5, "1h", range(-15, 16))
    with pytest.raises(ValueError, match="cannot be built from 5m"):
        resample(m5, "7m", 0)
    with pytest.raises(ValueError, match="not smaller than one 1h bar"):
        resample(_minutes(n=300), "1h", 60)


def test_bad_input_is_refused():
    df = _minutes(n=300, drop=0.0)
    with pytest.raises(ValueError, match="sorted and unique"):
        resample(df.iloc[::-1], "1h")
    with pytest.raises(ValueError, match="not on the 5m grid"):
        resample(df.iloc[::5].iloc[1:].assign(timestamp=lambda d: d.timestamp), "1h",
                 source_timeframe="5m")
    with pytest.raises(ValueError, match="no 'timestamp' column"):
        resample(df.drop(columns="timestamp"), "1h")


def test_empty_input():
    df = _minutes(n=10).iloc[:0]
    assert resample(df, "1h", 5).empty
    assert resample_all_shifts(df, "1h", [0, 5])[5].empty
