"""Bad input ends with one red line and exit code 2, and changes nothing (README, "Commands").

Non-finite numbers in every float option of the CLI (found by walking the command tree, so a
new option cannot forget the check), in every TOML value and in list options; wrong types
in TOML naming the key; corrupt panels; refused checkpoints.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from tests._cli import one_red_line, typed_options
from tests._train import write_small_toml

NON_FINITE = ("nan", "inf", "-inf")


def _float_options() -> list[tuple[list[str], str]]:
    """(command path, option flag) of every float option of the CLI."""
    return [(path, flag) for path, flag, _ in typed_options(float)]


def test_the_walker_finds_the_float_options():
    found = {(" ".join(c), o) for c, o in _float_options()}
    assert {("train", "--lambda"), ("cartpole", "--lambda"), ("backtest", "--commission"),
            ("data synth", "--signal"), ("data build", "--clip"),
            ("data download", "--rate-limit-ms")} <= found


@pytest.mark.parametrize("value", NON_FINITE)
def test_every_float_option_refuses_non_finite_numbers(cli, tmp_path, monkeypatch, value):
    monkeypatch.chdir(tmp_path)  # nothing may be written; if it were, it lands here
    monkeypatch.setenv("TRADELAB_DATA", str(tmp_path / "data"))
    for command, option in _float_options():
        res = cli(*command, f"{option}={value}")
        assert res.exit_code == 2, (command, option, res.stdout, res.stderr)
        line = one_red_line(res)
        assert f"{option} must be a finite number" in line, line
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("args", [
    ["experiment", "--lambdas", "0,nan"], ["experiment", "--lambdas", "inf"],
    ["cartpole", "--lambdas", "-inf,0.3"], ["cartpole", "--lambdas", "0.3,NaN"],
])
def test_list_options_refuse_non_finite_numbers(cli, tmp_path, monkeypatch, args):
    monkeypatch.chdir(tmp_path)
    res = cli(*args, "--out", tmp_path / "out")
    assert res.exit_code == 2
    assert "every value must be a finite number" in one_red_line(res)
    assert not (tmp_path / "out").exists()


TRAIN_TOML = [
    ("[ppo]\nlam = nan", "ppo.lam must be a finite number, got nan"),
    ("[ppo]\nlam = inf", "ppo.lam must be a finite number, got inf"),
    ('[ppo]\nlam = "abc"', "ppo.lam must be a number, got 'abc' (str)"),
    ("[ppo]\nlam = -1", "ppo.lam must be >= 0, got -1"),
    ("[ppo]\nn_envs = 8.5", "ppo.n_envs must be a whole number, got 8.5"),
    ("[ppo]\nnormalize_advantages = 1", "ppo.normalize_advantages must be true or false"),
    ("[network]\nmlp_dropout = nan", "network.mlp_dropout must be a finite number"),
    ('[network]\nlstm_hidden = "32"', "network.lstm_hidden must be a whole number"),
    ("[env]\ncommission = nan", "env.commission must be a finite number, got nan"),
    ("[env]\ncommission = -inf", "env.commission must be a finite number, got -inf"),
    ("[run]\ncheckpoint_every = nan", "run.checkpoint_every must be a whole number"),
    ("[run]\neval_every = inf", "run.eval_every must be a whole number"),
]


@pytest.mark.parametrize("text, message", TRAIN_TOML)
def test_train_config_values_name_the_key(cli, tmp_path, text, message):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text + "\n")
    res = cli("train", "--config", cfg, "--features", tmp_path / "none", "--out",
              tmp_path / "run")
    assert res.exit_code == 2
    line = one_red_line(res)
    assert line == f"error: {cfg}: {message}" or line.startswith(f"error: {cfg}: {message}"), \
        line
    assert ": :" not in line and not (tmp_path / "run").exists()


DOWNLOAD_TOML = [
    ("[download]\nbackoff_base_s = nan", "download.backoff_base_s must be a finite number"),
    ("[download]\nbackoff_max_s = inf", "download.backoff_max_s must be a finite number"),
    ('[download]\nconcurrency = "8"', "download.concurrency must be a whole number"),
    ("[exchange]\nrate_limit_ms = inf", "exchange.rate_limit_ms must be a finite number"),
    ("[exchange]\ntimeout_ms = nan", "exchange.timeout_ms must be a whole number"),
]


@pytest.mark.parametrize("text, message", DOWNLOAD_TOML)
def test_download_config_values_name_the_key(cli, tmp_path, text, message):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text + "\n")
    res = cli("data", "download", "--config", cfg, "--store", tmp_path / "s", "--no-progress")
    assert res.exit_code == 2
    assert message in one_red_line(res)
    assert not (tmp_path / "s").exists()


@pytest.fixture(scope="module")
def good_panel(tmp_path_factory):
    from data_pipeline.panel import panel_path
    from data_pipeline.synthetic import synthetic_panel

    root = tmp_path_factory.mktemp("panel")
    return synthetic_panel("tiny", seed=0).save(panel_path(root, "1h", 0))


def _panel_arrays(path: Path) -> dict:
    import numpy as np

    with np.load(path) as z:
        return {k: z[k].copy() for k in z.files}


def _train_and_backtest(cli, feats: Path, tmp_path: Path) -> list:
    cfg = write_small_toml(tmp_path / "small.toml")
    return [cli("backtest", "--strategy", "buy_and_hold", "--features", feats, "--out",
                tmp_path / "bt"),
            cli("train", "--config", cfg, "--features", feats, "--out", tmp_path / "run")]


@pytest.mark.parametrize("cut", [0.5, 0.9, 0.999])
def test_a_truncated_panel_is_one_line_for_train_and_backtest(cli, tmp_path, good_panel, cut):
    feats = tmp_path / "features"
    feats.mkdir()
    blob = good_panel.read_bytes()
    (feats / good_panel.name).write_bytes(blob[:int(len(blob) * cut)])
    for res in _train_and_backtest(cli, feats, tmp_path):
        assert res.exit_code == 2, res.stderr
        line = one_red_line(res)
        assert f"{feats / good_panel.name}: not a readable market panel" in line
        assert "rebuild it with `tradelab data build`" in line
    assert not (tmp_path / "bt").exists() and not (tmp_path / "run").exists()


@pytest.mark.parametrize("array, bad, where", [
    ("features", float("nan"), (300, 1, 2)), ("features", float("inf"), (17, 0, 0)),
    ("returns", float("nan"), (1000, 3)), ("returns", float("-inf"), (5, 2)),
])
def test_non_finite_values_in_a_panel_name_array_pair_and_bar(cli, tmp_path, good_panel, array,
                                                              bad, where):
    import numpy as np

    from data_pipeline.panel import MarketPanel

    arrays = _panel_arrays(good_panel)
    arrays[array][where] = bad
    feats = tmp_path / "features"
    feats.mkdir()
    np.savez_compressed(feats / good_panel.name, **arrays)
    pair = MarketPanel.load(good_panel).pairs[where[1]]
    ts = str(arrays["timestamps"].astype("datetime64[ns]")[where[0]].astype("datetime64[m]"))
    for res in _train_and_backtest(cli, feats, tmp_path):
        assert res.exit_code == 2, res.stderr
        line = one_red_line(res)
        assert f"MarketPanel.{array} is NaN or infinite at bar {where[0]} " \
            f"({ts.replace('T', ' ')} UTC) of {pair}" in line, line
        assert str(feats / good_panel.name) in line
    assert not (tmp_path / "bt").exists() and not (tmp_path / "run").exists()


def test_a_pickled_checkpoint_is_refused_in_one_line_without_running_it(cli, tmp_path,
                                                                        good_panel):
    import torch

    marker = tmp_path / "code-ran"

    class Payload:
        def __reduce__(self):
            return (Path.touch, (marker,))

    evil = tmp_path / "evil.pt"
    torch.save({"format": "tradelab-ppo-train-v2", "trainer": Payload()}, evil)
    res = cli("backtest", "--strategy", evil, "--features", good_panel.parent, "--out",
              tmp_path / "bt")
    assert res.exit_code == 2
    assert one_red_line(res) == (f"error: {evil}: not a tradelab checkpoint: it contains "
                                 "Python objects that would run code; refusing to load")
    assert not marker.exists() and not (tmp_path / "bt").exists()
    res = cli("train", "--resume", tmp_path, "--features", good_panel.parent)
    assert res.exit_code == 2  # (no config.json there: a clear error too)
    one_red_line(res)
