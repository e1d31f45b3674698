"""Inputs are checked at the door (issue 20, items 9 and 12): pair names, each file's bar
size, timestamps after the present, absurd prices, empty list items, integer ranges (seeds
above all), empty panels, and no folder or partial config left behind by a command that
fails. Every case runs the real CLI and checks exit code 2, the one red line (naming the
option or file) and that nothing was written.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from data_pipeline.validate import CandleError, normalize_candles, validate_candles
from tests._cli import one_red_line, tree_hash, typed_options
from tests._train import write_small_toml

BAD_PAIRS = ["A=B/USDT", "BT C/USDT", "BTC-USDT", "BTCUSDT", "BTC/USDT:USDT", "BTC/",
             "/USDT", "BTC/US/DT", "BTC_/USDT", "ÄBC/USDT", "../X/USDT"]


def minutes(n: int, start: str = "2021-01-01", step: str = "1min") -> pd.DataFrame:
    """``n`` valid candles ``step`` apart (a slow random walk), epoch-ms timestamps."""
    rng = np.random.default_rng(0)
    close = 100 * np.exp(np.cumsum(rng.normal(0, 1e-3, n)))
    open_ = np.r_[100.0, close[:-1]]
    ts = pd.date_range(start, periods=n, freq=step, tz="UTC")
    return pd.DataFrame({"timestamp": ts.as_unit("ms").asi8, "open": open_,
                         "high": np.maximum(open_, close) * 1.001,
                         "low": np.minimum(open_, close) * 0.999, "close": close,
                         "volume": rng.uniform(1, 10, n)})


def write_csv(df: pd.DataFrame, path: Path) -> Path:
    df.to_csv(path, index=False)
    return path


@pytest.fixture
def good_csv(tmp_path) -> Path:
    return write_csv(minutes(200), tmp_path / "good.csv")


# ---------------------------------------------------------------------------- pair names

@pytest.mark.parametrize("pair", BAD_PAIRS)
def test_import_refuses_a_pair_that_is_not_base_slash_quote(cli, tmp_path, good_csv, pair):
    store = tmp_path / "store"
    res = cli("data", "import", good_csv, "--pair", pair, "--store", store)
    assert res.exit_code == 2, res.stdout
    line = one_red_line(res)
    assert f"--pair {pair!r} is not a pair name" in line and "BASE/QUOTE" in line, line
    assert not store.exists()


@pytest.mark.parametrize("pair", ["A=B/USDT", "BTC-USDT", "BTC/USDT:USDT"])
def test_download_and_build_refuse_the_same_pairs_before_any_request(cli, tmp_path, pair):
    store = tmp_path / "store"
    res = cli("data", "download", "--pairs", f"ETH/USDT,{pair}", "--store", store,
              "--api-url", "http://127.0.0.1:9", "--no-progress")
    assert res.exit_code == 2
    assert f"--pairs {pair!r} is not a pair name" in one_red_line(res)
    res = cli("data", "build", "--pair", pair, "--store", store, "--out", tmp_path / "f")
    assert res.exit_code == 2
    assert f"--pair {pair!r} is not a pair name" in one_red_line(res)
    assert list(tmp_path.iterdir()) == []


def test_a_lower_case_pair_is_the_same_pair(cli, tmp_path, good_csv):
    """The check normalises before it refuses: btc/usdt is BTC/USDT, and data info finds
    it (the orphaned-folder case of 'A=B/USDT' cannot happen to a valid name)."""
    store = tmp_path / "store"
    res = cli("data", "import", good_csv, "--pair", "btc/usdt", "--store", store)
    assert res.exit_code == 0, res.stderr
    info = cli("data", "info", "--store", store)
    assert "BTC/USDT" in info.stdout and "200" in info.stdout
    assert [p.name for p in (store / "1m").iterdir()] == ["pair=BTC-USDT"]


def test_check_pair_takes_what_exchanges_list():
    from data_pipeline.pairs import PairError, check_pair, check_pairs

    assert check_pair(" 1000shib/usdt ") == "1000SHIB/USDT"
    assert check_pairs(["BTC/USDT", "eth/btc"]) == ("BTC/USDT", "ETH/BTC")
    with pytest.raises(PairError, match="given twice"):
        check_pairs(["BTC/USDT", "btc/usdt"])
    with pytest.raises(PairError, match="empty pair name"):
        check_pairs(["BTC/USDT", ""])


def test_the_store_itself_refuses_a_bad_pair(tmp_path):
    from data_pipeline.pairs import PairError
    from data_pipeline.store import CandleStore

    store = CandleStore(tmp_path / "store")
    frame = normalize_candles(minutes(10))
    with pytest.raises(PairError, match="'A=B/USDT' is not a pair name"):
        store.write("A=B/USDT", "1m", frame)
    assert not (tmp_path / "store").exists()


# ------------------------------------------------------------------------------ bar size

def test_a_file_mixing_1m_and_5m_candles_is_refused_naming_both_and_the_line(cli, tmp_path):
    one = minutes(600)
    five = minutes(100, start="2021-01-01 10:00", step="5min")
    path = write_csv(pd.concat([one, five], ignore_index=True), tmp_path / "mixed.csv")
    store = tmp_path / "store"
    res = cli("data", "import", path, "--pair", "BTC/USDT", "--timeframe", "1m",
              "--store", store)
    assert res.exit_code == 2
    line = one_red_line(res)
    # line 1 is the header, so the first 5m-spaced candle (data row 601) is line 602 + 1
    assert f"{path}: candles of two bar sizes: from line 2 they are 1m apart, from line " \
        "603 5m apart (99 in a row)" in line, line
    assert not store.exists()


def test_5m_first_then_1m_is_refused_too(cli, tmp_path):
    five = minutes(50, step="5min")
    one = minutes(300, start="2021-01-01 06:00")
    path = write_csv(pd.concat([five, one], ignore_index=True), tmp_path / "mixed.csv")
    res = cli("data", "import", path, "--pair", "BTC/USDT", "--store", tmp_path / "s")
    assert res.exit_code == 2
    line = one_red_line(res)
    assert "from line 2 they are 5m apart, from line 53 1m apart" in line, line
    assert not (tmp_path / "s").exists()


def test_a_5m_file_with_a_stray_1m_candle_names_its_line(cli, tmp_path):
    five = minutes(100, step="5min")
    stray = five.iloc[[40]].copy()
    stray["timestamp"] += 60_000
    path = write_csv(pd.concat([five, stray]).sort_values("timestamp"), tmp_path / "x.csv")
    res = cli("data", "import", path, "--pair", "BTC/USDT", "--timeframe", "1m",
              "--store", tmp_path / "s")
    assert res.exit_code == 2
    line = one_red_line(res)
    assert "mostly 5m apart, but line 43 is 1m after the previous one" in line, line


def test_a_1m_file_with_outages_is_one_bar_size(cli, tmp_path):
    """Holes (single wide spacings, or a few) are outages, not a second bar size."""
    df = minutes(1000)
    df = df.drop(index=list(range(100, 160)) + list(range(500, 503))
                 + list(range(700, 900, 2))[:5])
    path = write_csv(df, tmp_path / "holes.csv")
    res = cli("data", "import", path, "--pair", "BTC/USDT", "--store", tmp_path / "s")
    assert res.exit_code == 0, res.stderr
    assert f"imported {len(df):,} new 1m candles" in " ".join(res.stdout.split())


@pytest.mark.parametrize("step, timeframe, message", [
    ("1min", "5m", "the candles are 1m apart, but the timeframe is 5m (--timeframe); give "
     "the file's real bar size (e.g. --timeframe 1m)"),
    ("1h", "1m", "consecutive bars are never less than 1h apart, but the timeframe is 1m "
     "(--timeframe); give the file's real bar size (e.g. --timeframe 1h)"),
])
def test_a_file_of_another_bar_size_than_the_timeframe(cli, tmp_path, step, timeframe,
                                                       message):
    path = write_csv(minutes(50, step=step), tmp_path / "c.csv")
    res = cli("data", "import", path, "--pair", "BTC/USDT", "--timeframe", timeframe,
              "--store", tmp_path / "s")
    assert res.exit_code == 2
    assert one_red_line(res) == f"error: {path}: {message}"
    assert not (tmp_path / "s").exists()


def test_the_timeframe_of_a_file_name_is_named_as_such(cli, tmp_path):
    path = write_csv(minutes(50), tmp_path / "BTC_USDT-1h.csv")
    res = cli("data", "import", path, "--store", tmp_path / "s")
    assert res.exit_code == 2
    assert "the timeframe is 1h (from the file's name)" in one_red_line(res)


# ---------------------------------------------------------------- timestamps and prices

@pytest.mark.parametrize("change, message", [
    (lambda df: df.assign(timestamp=df["timestamp"] + 78 * 365 * 86_400_000),
     "timestamp is in the future (now is "),
    (lambda df: df.assign(**{c: np.where(df.index == 7, 1e300, df[c])
                             for c in ("open", "high", "low", "close")}),
     "a price above 1e+12, which no market has"),
    (lambda df: df.assign(volume=np.where(df.index == 3, 1e300, df["volume"])),
     "volume 1e+300 is above 1e+20"),
    (lambda df: df.assign(low=np.where(df.index == 5, df["high"] * 2, df["low"])),
     "low "),
    (lambda df: df.assign(close=np.where(df.index == 9, -1.0, df["close"])),
     "non-positive price"),
])
def test_future_timestamps_and_absurd_prices_are_refused(cli, tmp_path, change, message):
    path = write_csv(change(minutes(50)), tmp_path / "bad.csv")
    store = tmp_path / "store"
    res = cli("data", "import", path, "--pair", "BTC/USDT", "--store", store)
    assert res.exit_code == 2
    line = one_red_line(res)
    assert line.startswith(f"error: {path}: line ") and message in line, line
    assert not store.exists()


def test_one_validator_for_every_entry_future_bars_and_the_store(tmp_path):
    """The same rules in validate_candles: the store's write refuses a candle from the
    future as the importer does; the tolerance is one bar (at least an hour)."""
    from data_pipeline.store import CandleStore

    now = pd.Timestamp("2024-01-01 12:00", tz="UTC")
    ok = normalize_candles(minutes(30, start="2024-01-01 11:50"))  # up to 12:19
    validate_candles(ok, "1m", now=now)
    late = normalize_candles(minutes(3, start="2024-01-01 13:01"))
    with pytest.raises(CandleError, match="in the future"):
        validate_candles(late, "1m", now=now)
    with pytest.raises(CandleError, match="in the future"):
        CandleStore(tmp_path / "s").write("BTC/USDT", "1m",
                                          normalize_candles(minutes(5, start="2099-01-01")))
    assert not (tmp_path / "s" / "1m").exists()


# ----------------------------------------------------------------------- empty list items

EMPTY_ITEMS = [
    (["experiment", "--lambdas", "0,,0.3"], "--lambdas '0,,0.3': item 2 of 3 is empty"),
    (["experiment", "--seeds", "0,"], "--seeds '0,': item 2 of 2 is empty"),
    (["cartpole", "--lambdas", ",0.3"], "--lambdas ',0.3': item 1 of 2 is empty"),
    (["cartpole", "--seeds", "0,,1"], "--seeds '0,,1': item 2 of 3 is empty"),
    (["cartpole", "--sb3-seeds", "0,,1"], "--sb3-seeds '0,,1': item 2 of 3 is empty"),
    (["cartpole", "--protocol", "paper,,zoo"], "--protocol 'paper,,zoo': item 2 of 3"),
    (["walkforward", "--synthetic", "tiny", "--lambdas", "0,,1"], "--lambdas '0,,1'"),
    (["walkforward", "--synthetic", "tiny", "--seeds", "1,"], "--seeds '1,': item 2"),
    (["demo", "--seeds", "0,,1"], "--seeds '0,,1': item 2 of 3 is empty"),
    (["demo", "--shifts", "0,,5"], "--shifts '0,,5': item 2 of 3 is empty"),
    (["shift", "--shifts", "1,,2"], "--shifts '1,,2': item 2 of 3 is empty"),
    (["robustness", "RUN", "--noise", "0.1,,0.2"], "--noise '0.1,,0.2': item 2 of 3"),
    (["robustness", "RUN", "--dropout", ",0.1"], "--dropout ',0.1': item 1 of 2"),
    (["robustness", "RUN", "--delay", "1,"], "--delay '1,': item 2 of 2"),
    (["robustness", "RUN", "--commission", "1,,5"], "--commission '1,,5': item 2 of 3"),
    (["robustness", "RUN", "--presets", "paper,,zero"], "--presets 'paper,,zero': item 2"),
    (["data", "download", "--pairs", "BTC/USDT,,ETH/USDT", "--no-progress"],
     "--pairs: an empty pair name"),
]


@pytest.mark.parametrize("args, message", EMPTY_ITEMS, ids=[" ".join(a) for a, _ in EMPTY_ITEMS])
def test_an_empty_list_item_is_refused_naming_the_option(cli, tmp_path, monkeypatch, args,
                                                         message):
    monkeypatch.chdir(tmp_path)  # nothing may be written; if it were, it lands here
    monkeypatch.setenv("TRADELAB_DATA", str(tmp_path / "data"))
    args = [str(tmp_path / "run") if a == "RUN" else a for a in args]
    res = cli(*args)
    assert res.exit_code == 2, res.stdout
    line = one_red_line(res)
    assert message in line, line
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------- integer options


def test_the_walker_finds_the_integer_options():
    found = {(" ".join(c), o) for c, o, _ in typed_options(int)}
    assert {("train", "--seed"), ("backtest", "--seed"), ("data synth", "--seed"),
            ("robustness", "--seed"), ("experiment", "--synthetic-seed"),
            ("train", "--epochs"), ("data download", "--concurrency"),
            ("walkforward", "--folds")} <= found
    assert len(found) >= 26


@pytest.mark.slow
def test_every_integer_option_refuses_values_outside_its_range(cli, tmp_path, monkeypatch):
    """Below the range and far above it (2**64: numpy/torch/C overflow), each integer
    option gives '--option must be an integer in LO..HI, got V' before anything runs."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("TRADELAB_DATA", str(tmp_path / "data"))
    positional = {"robustness": [str(tmp_path / "run")]}
    for command, option, callback in typed_options(int):
        assert callback is not None and hasattr(callback, "bounds"), (command, option)
        lo, hi = callback.bounds
        for value in (lo - 1, 2**64):
            res = cli(*command, *positional.get(command[-1], []), f"{option}={value}")
            assert res.exit_code == 2, (command, option, value, res.stdout)
            line = one_red_line(res)
            assert line.startswith(f"error: {option} must be an integer in {lo}.."), line
            assert line.endswith(f", got {value}"), line
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("command", [["train"], ["backtest", "--strategy", "random"],
                                     ["data", "synth"], ["robustness", "RUN"]])
@pytest.mark.parametrize("value", [-1, 2**32, 2**64])
def test_seed_says_its_range(cli, tmp_path, monkeypatch, command, value):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("TRADELAB_DATA", str(tmp_path / "data"))
    command = [str(tmp_path / "run") if a == "RUN" else a for a in command]
    res = cli(*command, "--seed", str(value))
    assert res.exit_code == 2
    assert one_red_line(res) == ("error: --seed must be an integer in 0..4294967295 "
                                 f"(2**32-1), got {value}")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("text", ["-1", "0-4294967296", "4294967296"])
def test_seed_lists_say_the_range_too(cli, tmp_path, text):
    res = cli("experiment", "--seeds", text, "--synthetic", "tiny", "--out", tmp_path / "x")
    assert res.exit_code == 2
    assert one_red_line(res) == (f"error: --seeds {text!r}: every seed must be an integer in "
                                 "0..4294967295 (2**32-1)")
    assert not (tmp_path / "x").exists()


# ------------------------------------------------------------ robustness option names

@pytest.mark.parametrize("args, message", [
    (["--noise", "-1"], "--noise '-1': -1 is not a sigma >= 0"),
    (["--dropout", "1"], "--dropout '1': 1 is not a probability in [0, 1)"),
    (["--delay", "1.5"], "--delay '1.5': 1.5 is not a whole number of bars >= 0"),
    (["--commission", "-2"], "--commission '-2': -2 is not a factor >= 0"),
    (["--presets", "paper,cheap"], "--presets 'paper,cheap': unknown cost preset 'cheap'"),
    (["--shifts", "60"], "--shifts '60': 60 is not a shift in minutes (-59..59)"),
    (["--noise", "nan"], "--noise 'nan': every value must be a finite number"),
    (["--period", "2021"], "--period '2021': use START..END"),
])
def test_robustness_errors_name_the_option_not_the_spec(cli, tmp_path, args, message):
    """Checked before the experiment folder is read: the option is the mistake."""
    res = cli("robustness", tmp_path / "run", *args)
    assert res.exit_code == 2
    line = one_red_line(res)
    assert message in line and "SuiteSpec" not in line, line
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------------------- empty panel

def _unavailable(panel, split: str):
    part = panel.timestamps >= panel.train_end
    rows = part if split == "test" else ~part
    av, f, r = panel.available.copy(), panel.features.copy(), panel.returns.copy()
    av[rows], f[rows], r[rows] = False, 0.0, 0.0
    return dataclasses.replace(panel, available=av, features=f, returns=r)


@pytest.fixture(scope="module")
def tiny():
    from data_pipeline.synthetic import synthetic_panel

    return synthetic_panel("tiny", seed=0)


def test_a_split_with_no_available_bar_is_an_error(cli, tmp_path, tiny):
    from data_pipeline.panel import panel_path

    for split in ("test", "train"):
        feats = tmp_path / f"features-{split}"
        path = _unavailable(tiny, split).save(panel_path(feats, "1h", 0))
        before = tree_hash(feats)
        res = cli("backtest", "--strategy", "buy_and_hold", "--split", split, "--features",
                  feats, "--out", tmp_path / "bt")
        assert res.exit_code == 2, res.stdout
        line = one_red_line(res)
        assert f"the panel {path} has 360 bars but none available" in line or \
            f"the panel {path} has 1,080 bars but none available" in line, line
        assert f"in the {split!r} split" in line and "--split" in line
        assert tree_hash(feats) == before
    cfg = write_small_toml(tmp_path / "small.toml")
    feats = tmp_path / "features-train"
    res = cli("train", "--config", cfg, "--features", feats, "--out", tmp_path / "run")
    assert res.exit_code == 2
    assert "none available (every pair is missing or in an outage there) in the 'train' " \
        "split" in one_red_line(res)
    res = cli("experiment", "--config", cfg, "--features", feats, "--seeds", "0", "--lambdas",
              "0", "--workers", "1", "--out", tmp_path / "exp")
    assert res.exit_code == 2
    assert "in the 'train' split" in one_red_line(res)
    assert not (tmp_path / "bt").exists() and not (tmp_path / "run").exists()
    assert not (tmp_path / "exp").exists()


# ----------------------------------------------------------- no folder left behind

def test_a_walkforward_window_longer_than_the_data_leaves_no_folder(cli, tmp_path):
    out = tmp_path / "wf"
    res = cli("walkforward", "--synthetic", "tiny", "--train", "24M", "--test", "3M",
              "--step", "3M", "--epochs", "1", "--out", out)
    assert res.exit_code == 2
    assert "not a single fold of train 24M + test 3M fits in the data" in one_red_line(res)
    assert not out.exists()


def test_train_with_an_absurd_lr_writes_nothing(cli, tmp_path, tiny):
    from data_pipeline.panel import panel_path

    feats = tmp_path / "features"
    tiny.save(panel_path(feats, "1h", 0))
    cfg = write_small_toml(tmp_path / "lr.toml", lr=1e308)
    res = cli("train", "--config", cfg, "--features", feats, "--out", tmp_path / "run")
    assert res.exit_code == 2
    assert one_red_line(res) == (f"error: {cfg}: ppo.lr must be in (0, 1] (paper: 5e-5), "
                                 "got 1e+308")
    assert not (tmp_path / "run").exists()


def test_a_run_that_diverges_before_its_first_checkpoint_leaves_no_folder(cli, tmp_path,
                                                                          tiny):
    """A valid config whose first update is non-finite (a value-loss weight of 1e308):
    the error says no checkpoint was written, and config.json, tb/ and the folder (and
    the parent the command made) are gone."""
    from data_pipeline.panel import panel_path

    feats = tmp_path / "features"
    tiny.save(panel_path(feats, "1h", 0))
    cfg = write_small_toml(tmp_path / "c1.toml", c1=1e308)
    out = tmp_path / "runs" / "one"
    res = cli("train", "--config", cfg, "--features", feats, "--out", out)
    assert res.exit_code == 2
    line = one_red_line(res)
    assert "training stopped: non-finite loss at epoch 1" in line
    assert line.endswith("No checkpoint was written yet"), line
    assert not (tmp_path / "runs").exists()


def test_removed_on_failure_keeps_what_it_did_not_make_and_what_can_resume(tmp_path):
    from tradelab.commands.cleanup import removed_on_failure

    made = tmp_path / "a" / "b"
    with pytest.raises(RuntimeError), removed_on_failure(made):
        (made / "tb").mkdir(parents=True)
        (made / "config.json").write_text("{}")
        raise RuntimeError
    assert not (tmp_path / "a").exists()  # the outermost folder it created
    resumable = tmp_path / "r"
    with pytest.raises(KeyboardInterrupt), removed_on_failure(resumable):
        (resumable / "runs" / "x").mkdir(parents=True)
        (resumable / "runs" / "x" / "last.pt").write_bytes(b"ckpt")
        raise KeyboardInterrupt
    assert (resumable / "runs" / "x" / "last.pt").exists()
    there = tmp_path / "there"
    there.mkdir()
    with pytest.raises(ValueError), removed_on_failure(there):
        (there / "partial").write_text("x")
        raise ValueError
    assert (there / "partial").exists()  # not this command's folder: untouched
    with removed_on_failure(tmp_path / "ok"):
        (tmp_path / "ok").mkdir()
    assert (tmp_path / "ok").exists()


@pytest.mark.parametrize("value", [-1, 2**32, 2**64])
def test_a_config_seed_says_its_range(cli, tmp_path, value):
    cfg = tmp_path / "seed.toml"
    cfg.write_text(f"[ppo]\nseed = {value}\n")
    res = cli("train", "--config", cfg, "--features", tmp_path / "none", "--out",
              tmp_path / "run")
    assert res.exit_code == 2
    assert one_red_line(res) == (f"error: {cfg}: ppo.seed must be an integer in "
                                 f"0..4294967295 (2**32-1), got {value}")
    assert not (tmp_path / "run").exists()


def test_a_seed_range_is_counted_before_it_is_made(cli, tmp_path):
    """0-4294967295 is valid seed by seed but 2**32 runs: refused from the count, at once
    (expanding it first would take 34 GB): by the grid's size check where the command has
    one (experiment), else by the parser's cap of 1,000,000 seeds."""
    res = cli("experiment", "--seeds", "0-4294967295", "--synthetic", "tiny", "--out",
              tmp_path / "x")
    assert res.exit_code == 2
    assert one_red_line(res).startswith("error: --seeds '0-4294967295' x --lambdas '0,0.3' "
                                        "is 8,589,934,592 runs")
    from tradelab.commands.cartpole import parse_seeds
    from tradelab.errors import ConfigError

    with pytest.raises(ConfigError, match="4,294,967,296 seeds, at most 1,000,000"):
        parse_seeds("0-4294967295")
    assert not (tmp_path / "x").exists()


def test_a_store_with_a_folder_of_a_bad_pair_name_still_lists_the_rest(cli, tmp_path,
                                                                       good_csv):
    """A store written before names were checked (``pair=BT C-USDT``): `data info` lists
    the valid series and names the folder to rename or remove, instead of failing."""
    import shutil

    store = tmp_path / "store"
    assert cli("data", "import", good_csv, "--pair", "BTC/USDT", "--store", store
               ).exit_code == 0
    shutil.copytree(store / "1m" / "pair=BTC-USDT", store / "1m" / "pair=BT C-USDT")
    res = cli("data", "info", "--store", store)
    assert res.exit_code == 0, res.stderr
    assert "BTC/USDT" in res.stdout and "BT C" not in res.stdout
    assert "not a pair folder" in " ".join(res.stderr.split())
