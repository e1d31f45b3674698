"""Issue 20, re-tested as a hostile user on the merged tree: what still misbehaved.

Each test is one input the audit found wrong (a wrong label or unit, an exit 0 on bad
input, a message naming an internal), run through the real CLI entry point where it was
found there. docs/bad-input.md's audit rows point here.
"""

from __future__ import annotations

import dataclasses
import errno
import json
import os
import subprocess

import numpy as np
import pytest

from data_pipeline.marker import MARKER_FILE, read_marker, write_marker
from data_pipeline.panel import MarketPanel, panel_path
from data_pipeline.synthetic import synthetic_panel
from tests._cli import one_red_line, tree_hash
from tests._train import write_small_toml
from tests.test_bad_input_os import _mount
from tests.test_door import minutes, write_csv
from tradelab.errors import os_error_line


# ------------------------------------------- a synth that did not finish leaves no label
def test_a_label_left_by_an_unfinished_synth_does_not_mark_exchange_candles(cli, tmp_path):
    """`data synth` records a series in SYNTHETIC.json before writing it; on a full disk
    it stops there. Exchange candles imported (or downloaded) into that empty series were
    then labelled SYNTHETIC, and so was every panel built from them."""
    store = tmp_path / "store"
    # exactly what `data synth --preset tiny` leaves when its first write hits ENOSPC
    write_marker(store, {"BTC/USDT 1m": {"preset": "tiny", "seed": 0, "signal": 0.15,
                                         "train_end": "2021-02-15 00:00", "rows": 86400}})
    assert "BTC/USDT 1m" in read_marker(store)["series"]
    csv = write_csv(minutes(3 * 1440), tmp_path / "btc.csv")
    res = cli("data", "import", csv, "--pair", "BTC/USDT", "--store", store)
    assert res.exit_code == 0, res.stderr
    assert "BTC/USDT 1m" not in read_marker(store)["series"]
    res = cli("data", "build", "--store", store, "--out", tmp_path / "f",
              "--split-date", "2021-01-02 12:00")
    assert res.exit_code == 0, res.stderr
    assert MarketPanel.load(panel_path(tmp_path / "f", "1h", 0)).synthetic is False


def test_a_synthetic_series_with_candles_still_refuses_exchange_candles(cli, tmp_path):
    store = tmp_path / "store"
    assert cli("data", "synth", "--preset", "tiny", "--store", store).exit_code == 0
    before = (store / MARKER_FILE).read_text()
    csv = write_csv(minutes(100), tmp_path / "btc.csv")
    res = cli("data", "import", csv, "--pair", "BTC/USDT", "--store", store)
    assert res.exit_code == 2 and "SYNTHETIC" in one_red_line(res)
    assert (store / MARKER_FILE).read_text() == before


# ------------------------------------ a RecurrentPPO.save model is scored in its own unit
def test_recurrent_ppo_save_model_backtests_in_the_reading_it_trained_on(cli, tmp_path,
                                                                         tiny_features):
    """RecurrentPPO.save keeps its PPO config only, no [env] table: `tradelab backtest`
    took that for a legacy run and scored a log-return agent on simple returns."""
    from strategies.ppo import PPOConfig, RecurrentPPO
    from tradelab.envs.trading import TradingVectorEnv

    env = TradingVectorEnv(panel_path(tiny_features, "1h", 0), num_envs=2)
    assert env.config.cost_model.returns == "log"
    model = RecurrentPPO(env, PPOConfig(n_envs=2, minibatch_envs=2, rollout_len=8))
    path = model.save(tmp_path / "model.pt")
    res = cli("backtest", "--strategy", path, "--split", "test", "--features",
              tiny_features, "--out", tmp_path / "bt")
    assert res.exit_code == 0, res.stderr
    assert "return reading: log" in res.stdout, res.stdout
    assert "total Eq. 6 PnL on log returns" in res.stdout


# --------------------------------------------- an experiment on a panel with no test bars
def test_experiment_refuses_a_panel_without_an_available_test_bar(cli, tmp_path):
    panel = synthetic_panel("tiny", seed=0)
    test = panel.timestamps >= np.datetime64(panel.train_end)
    available = panel.available.copy()
    available[test] = False
    feats = tmp_path / "features"
    dataclasses.replace(panel, available=available).save(panel_path(feats, "1h", 0))
    config = write_small_toml(tmp_path / "small.toml")
    out = tmp_path / "exp"
    res = cli("experiment", "--features", feats, "--config", config, "--seeds", "0",
              "--lambdas", "0", "--epochs", "1", "--out", out)
    assert res.exit_code == 2, res.stdout
    line = one_red_line(res)
    assert "none available" in line and "'test' split" in line, line
    assert "pick another --split" not in line  # experiment has no --split option
    assert not out.exists()


# ------------------------------------------------------- [download] pairs in a TOML list
def test_download_config_pairs_are_checked_like_the_option(cli, tmp_path):
    from data_pipeline.download import DownloadConfig
    from data_pipeline.pairs import PairError

    assert DownloadConfig(pairs=["btc/usdt", "eth/usdt"]).pairs == ("BTC/USDT", "ETH/USDT")
    with pytest.raises(PairError, match="given twice"):
        DownloadConfig(pairs=["btc/usdt", "BTC/USDT"])
    for items, expect in [('["BTC/USDT", nan]', "download.pairs 'nan' is not a pair name"),
                          ('["btc/usdt", "BTC/USDT"]', "BTC/USDT is given twice"),
                          ('["BTC/USDT", ""]', "download.pairs: an empty pair name")]:
        config = tmp_path / "tl.toml"
        config.write_text(f'[exchange]\napi_url = "http://127.0.0.1:9"\n[download]\n'
                          f"pairs = {items}\n")
        res = cli("data", "download", "--store", tmp_path / "s", "--config", config,
                  "--since", "2021-05-01", "--until", "2021-05-02", "--no-progress")
        assert res.exit_code == 2, (items, res.stdout)
        assert expect in one_red_line(res), (items, res.stderr)
        assert not (tmp_path / "s").exists()


# ------------------------------------------ an episode longer than the training period
def test_an_episode_longer_than_the_training_period_names_the_config_key(cli, tmp_path,
                                                                        tiny_features):
    config = write_small_toml(tmp_path / "long.toml", episode_length=100000)
    before = tree_hash(tmp_path)
    res = cli("train", "--config", config, "--features", tiny_features,
              "--out", tmp_path / "run")
    assert res.exit_code == 2
    line = one_red_line(res)
    assert f"{config}: [env] episode_length = 100000 is longer than the panel's training " \
           "period (1,080 1h bars)" in line, line
    assert "EnvConfig" not in line
    res = cli("experiment", "--config", config, "--features", tiny_features, "--seeds",
              "0", "--lambdas", "0", "--epochs", "1", "--out", tmp_path / "exp")
    assert res.exit_code == 2
    line = one_red_line(res)
    assert "[env] episode_length = 100000" in line and "EnvConfig" not in line, line
    assert tree_hash(tmp_path) == before and not (tmp_path / "run").exists()
    assert not (tmp_path / "exp").exists()


# ------------------------------------------- an unreadable checkpoint, in the user's words
@pytest.mark.parametrize("content,why", [
    (b"", "it is empty"), (b"hello", "truncated, damaged or not a checkpoint"),
    ("half", "truncated, damaged or not a checkpoint")])
def test_an_unreadable_checkpoint_is_one_line_without_torch_internals(cli, tmp_path,
                                                                      tiny_features,
                                                                      content, why):
    from strategies.ppo import PPOConfig, RecurrentPPO
    from tradelab.envs.trading import TradingVectorEnv

    bad = tmp_path / "bad.pt"
    if content == "half":
        env = TradingVectorEnv(panel_path(tiny_features, "1h", 0), num_envs=2)
        good = RecurrentPPO(env, PPOConfig(n_envs=2, minibatch_envs=2)).save(
            tmp_path / "good.pt").read_bytes()
        content = good[: len(good) // 2]
    bad.write_bytes(content)
    res = cli("backtest", "--strategy", bad, "--features", tiny_features,
              "--out", tmp_path / "bt")
    assert res.exit_code == 2
    line = one_red_line(res)
    assert f"{bad} is not a readable tradelab checkpoint ({why}): retrain or restore it" \
        in line, line
    for internal in ("miniz", "PytorchStreamReader", "KeyError", "EOFError", "RuntimeError"):
        assert internal not in line, line
    assert not (tmp_path / "bt").exists()


# ----------------------------------------------------------------- --timeframe by name
@pytest.mark.parametrize("args", [
    ["data", "build", "--store", "{tmp}/s", "--out", "{tmp}/f"],
    ["data", "download", "--pairs", "BTC/USDT", "--store", "{tmp}/s", "--api-url",
     "http://127.0.0.1:9", "--no-progress"],
    ["data", "import", "{tmp}/x.csv", "--pair", "BTC/USDT", "--store", "{tmp}/s"],
    ["data", "repair", "--store", "{tmp}/s"],
])
def test_a_bad_timeframe_names_the_option(cli, tmp_path, args):
    write_csv(minutes(10), tmp_path / "x.csv")
    before = tree_hash(tmp_path)
    res = cli(*[a.format(tmp=tmp_path) for a in args], "--timeframe", "7x")
    assert res.exit_code == 2
    line = one_red_line(res)
    assert "--timeframe '7x' is not a bar size" in line and "1h" in line, line
    assert tree_hash(tmp_path) == before and not (tmp_path / "s").exists()


# ------------------------------------ OS errors on an atomic write name the user's file
def test_os_error_on_a_temp_file_names_the_file_and_the_option():
    """`dashboard --out ro/d.html` failed on its temp file '.d.html.<pid>.tmp' and the
    line named that file and no option."""
    exc = OSError(errno.EROFS, os.strerror(errno.EROFS), "/mnt/ro/.d.html.1234.tmp")
    line = os_error_line(exc, ["dashboard", "runs/x", "--out", "/mnt/ro/d.html"], environ={})
    assert line.startswith("--out /mnt/ro/d.html is on a read-only file system: point "
                           "--out at"), line
    exc = OSError(errno.ENOSPC, os.strerror(errno.ENOSPC),
                  "/big/st/1m/pair=BTC-USDT/.2021-05.parquet.77.0123abcd.tmp")
    line = os_error_line(exc, ["data", "import", "--store", "/big/st"], environ={})
    assert "writing /big/st/1m/pair=BTC-USDT/2021-05.parquet" in line, line
    assert ".tmp" not in line


def test_os_error_on_a_folder_to_be_made_names_the_option(tmp_path):
    """`--out ro/new/d.html`: mkdir ro/new fails; the option still chose that folder."""
    missing = tmp_path / "ro" / "new"
    exc = OSError(errno.EROFS, os.strerror(errno.EROFS), str(missing))
    line = os_error_line(exc, ["dashboard", "x", "--out", str(missing / "d.html")],
                         environ={})
    assert line.startswith(f"--out {missing / 'd.html'}: {missing} is on a read-only "
                           "file system: point --out at"), line


def test_result_json_of_the_recurrent_ppo_backtest_says_log(cli, tmp_path, tiny_features):
    """The same unit in the result files as in the printed line."""
    from strategies.ppo import PPOConfig, RecurrentPPO
    from tradelab.envs.trading import TradingVectorEnv

    env = TradingVectorEnv(panel_path(tiny_features, "1h", 0), num_envs=2)
    path = RecurrentPPO(env, PPOConfig(n_envs=2, minibatch_envs=2)).save(tmp_path / "m.pt")
    assert cli("backtest", "--strategy", path, "--features", tiny_features,
               "--out", tmp_path / "bt").exit_code == 0
    texts = [p.read_text() for p in (tmp_path / "bt").glob("*.json")]
    assert texts and any('"log"' in t for t in texts)
    assert not any('"returns": "simple"' in t for t in texts), texts
    for t in texts:
        json.loads(t)


def test_a_negative_commission_names_the_option(cli, tmp_path, tiny_features):
    res = cli("backtest", "--strategy", "buy_and_hold", "--features", tiny_features,
              "--commission", "-1", "--out", tmp_path / "bt")
    assert res.exit_code == 2
    assert one_red_line(res) == "error: --commission must be >= 0, got -1"
    assert not (tmp_path / "bt").exists()


def test_resume_on_another_panel_names_the_one_it_trained_on(cli, tmp_path, tiny_features):
    config = write_small_toml(tmp_path / "small.toml")
    run = tmp_path / "run"
    assert cli("train", "--config", config, "--features", tiny_features, "--out",
               run).exit_code == 0
    other = tmp_path / "other"
    synthetic_panel("tiny", seed=1).save(panel_path(other, "1h", 0))
    before = tree_hash(run)
    res = cli("train", "--resume", run, "--epochs", "2", "--features", other)
    assert res.exit_code == 2
    line = one_red_line(res)
    assert "the market panel differs" in line, line
    assert line.endswith(f"it trained on {panel_path(tiny_features, '1h', 0)}: pass "
                         f"--features {tiny_features}"), line
    assert tree_hash(run) == before


def test_synth_into_a_file_prints_no_banner_before_its_error(cli, tmp_path):
    (tmp_path / "afile").write_text("x")
    res = cli("data", "synth", "--preset", "tiny", "--store", tmp_path / "afile")
    assert res.exit_code == 2
    assert one_red_line(res) == (f"error: --store {tmp_path / 'afile'} is not a folder: "
                                 "point --store at a folder, or move the file away")
    assert res.stdout.strip() == ""  # was: the SYNTHETIC market banner, then the error
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"]


def test_full_disk_line_for_an_output_file_option():
    exc = OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), "/big/.d.html.9.tmp")
    line = os_error_line(exc, ["dashboard", "r", "--out", "/big/d.html"], environ={})
    assert line.startswith("--out /big/d.html: no space left on the device writing "
                           "/big/d.html: free some space (df -h) or point --out at"), line


def test_a_checkpoint_on_a_full_disk_is_an_os_error_not_torch_s_runtime_error(tmp_path,
                                                                              monkeypatch):
    """torch.save's writer reported ENOSPC as 'RuntimeError: [enforce fail at
    inline_container.cc] unexpected pos', a traceback (exit 1) out of `tradelab train`."""
    import pathlib

    from strategies.checkpoint import load_checkpoint, save_checkpoint

    payload = {"format": "tradelab-ppo-agent-v1", "w": __import__("torch").ones(3)}
    good = save_checkpoint(tmp_path / "ok.pt", payload)
    assert load_checkpoint(good)["w"].tolist() == [1.0, 1.0, 1.0]

    def full(self, data):  # what a full disk does to a plain write
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(pathlib.Path, "write_bytes", full)
    with pytest.raises(OSError) as info:
        save_checkpoint(tmp_path / "last.pt", payload)
    assert info.value.errno == errno.ENOSPC
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ok.pt"]  # no temp file left
    line = os_error_line(info.value, ["train", "--out", str(tmp_path)], environ={})
    assert line == (f"--out {tmp_path}: no space left on the device writing "
                    f"{tmp_path / 'last.pt'}: free some space (df -h) or point --out at "
                    "another disk, then rerun"), line


@pytest.fixture
def full_disk(tmp_path):
    """A 40 kB tmpfs (skipped where it cannot be mounted). Unmounted lazily: the failed
    run's TensorBoard writer may still hold a file open on it in this process."""
    where = tmp_path / "full"
    _mount(where, "size=40k")
    yield where
    if subprocess.run(["umount", str(where)], capture_output=True).returncode != 0:
        subprocess.run(["umount", "-l", str(where)], capture_output=True)


def test_train_on_a_full_disk_is_one_line_and_leaves_no_run(cli, tmp_path, tiny_features,
                                                            full_disk):
    """The real thing: a 40 kB tmpfs; the first checkpoint does not fit."""
    full = full_disk
    config = write_small_toml(tmp_path / "small.toml")
    res = cli("train", "--config", config, "--features", tiny_features, "--out", full / "r")
    assert res.exit_code == 2, res.stderr
    line = one_red_line(res)
    assert line.startswith(f"error: --out {full / 'r'}: no space left on the device "
                           f"writing {full / 'r'}"), line
    assert list(full.iterdir()) == []  # the run folder of a run that never was is removed


def test_walkforward_fold_without_enough_training_bars_names_the_options(cli, tmp_path):
    out = tmp_path / "wf"
    res = cli("walkforward", "--synthetic", "tiny", "--train", "30D", "--test", "10D",
              "--seeds", "0", "--lambdas", "0", "--epochs", "1", "--out", out)
    assert res.exit_code == 2
    line = one_red_line(res)
    assert "fold00: no pair has 720 available training bars (--min-train-bars; the most " \
           "is 718): lengthen --train or lower --min-train-bars" in line, line
    assert not out.exists()


def test_the_issue_s_own_orphan_folder_is_named_by_data_info(cli, tmp_path):
    """Why 7's case exactly: `--pair 'A=B/USDT'` (before names were checked) wrote
    pair=A=B-USDT/, which `data info` skipped without a word (a '=' in the key)."""
    import shutil

    store = tmp_path / "store"
    csv = write_csv(minutes(100), tmp_path / "x.csv")
    assert cli("data", "import", csv, "--pair", "BTC/USDT", "--store", store).exit_code == 0
    shutil.copytree(store / "1m" / "pair=BTC-USDT", store / "1m" / "pair=A=B-USDT")
    res = cli("data", "info", "--store", store)
    assert res.exit_code == 0, res.stderr
    said = "".join(res.stderr.split())  # rich wraps long paths
    assert f"{store / '1m' / 'pair=A=B-USDT'}:notapairfolder" in said, res.stderr
    assert "BTC/USDT" in res.stdout and "A=B" not in res.stdout
