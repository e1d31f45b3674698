"""`tradelab train`: run folder, resume == uninterrupted, determinism, errors, backtest."""

from __future__ import annotations

import csv

import pytest
import torch

from backtests.costs import CostModel
from backtests.engine import backtest_panel
from dashboards.result_files import read_result
from data_pipeline.synthetic import synthetic_panel
from strategies.checkpoint import load_checkpoint
from tests._train import write_small_toml
from tradelab.policies import checkpoint_positions


@pytest.fixture
def small_config(tmp_path):
    """Long enough for a resume in the middle: 4 epochs of 8 envs x 48 bars, two passes,
    a checkpoint and an evaluation every 2 epochs."""
    return write_small_toml(tmp_path / "small.toml", n_envs=8, rollout_len=48, ppo_passes=2,
                            epochs=4, episode_length=48, checkpoint_every=2, eval_every=2)


def _rows(run_dir):
    with open(run_dir / "metrics.csv", newline="") as fh:
        return list(csv.DictReader(fh))


def _weights(path):
    tr = load_checkpoint(path)["trainer"]
    return {f"{net}.{k}": v for net in ("actor", "critic") for k, v in tr[net].items()}


def _same(a, b):
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


@pytest.mark.slow
def test_train_writes_metrics_tensorboard_checkpoints_and_backtests(cli, tiny_features,
                                                                   small_config, tmp_path):
    out = tmp_path / "run"
    res = cli("train", "--config", small_config, "--features", tiny_features, "--out", out,
              "--lambda", "0.3", "--seed", "1")
    assert res.exit_code == 0, res.stderr + res.stdout
    rows = _rows(out)
    assert [int(r["epoch"]) for r in rows] == [1, 2, 3, 4]
    for col in ("z_abs_mean", "entropy", "contractive_ratio", "contractive", "rollout_pnl",
                "train_pnl", "test_pnl"):
        assert col in rows[0]
    assert float(rows[-1]["contractive"]) > 0 and float(rows[-1]["z_abs_mean"]) > 0
    assert any((out / "tb").iterdir())
    payload = load_checkpoint(out / "final.pt")
    assert payload["epoch"] == 4 and '"lam": 0.3' in payload["config_json"]
    assert payload["panel"]["fingerprint"] == synthetic_panel("tiny", seed=0).fingerprint()
    assert (out / "last.pt").exists()

    # `tradelab backtest --strategy CHECKPOINT`: the checkpoint's deterministic policy on
    # the test split, through the real policy runner, and its result folder.
    res = cli("backtest", "--strategy", out / "final.pt", "--features", tiny_features,
              "--split", "test", "--out", tmp_path / "bt")
    assert res.exit_code == 0, res.stderr + res.stdout
    assert "PnL" in res.stdout
    panel = synthetic_panel("tiny", seed=0)
    test = panel.split("test")
    positions = checkpoint_positions(out / "final.pt", test)
    assert positions.shape == (test.n_bars, test.n_pairs)
    want = backtest_panel(panel, positions, "test", CostModel(returns="log"))  # its config's
    back = read_result(tmp_path / "bt")
    assert back.meta["strategy"] == str(out / "final.pt") and back.meta["split"] == "test"
    assert back.metrics["overall"]["total_pnl"] == pytest.approx(want.total, abs=1e-12)
    assert (back.wide("position").to_numpy() == positions).all()


@pytest.mark.slow
def test_resume_equals_uninterrupted_and_same_seed_same_result(cli, tiny_features, small_config,
                                                               tmp_path):
    base = ["train", "--config", small_config, "--features", tiny_features]
    assert cli(*base, "--out", tmp_path / "a").exit_code == 0
    assert cli(*base, "--out", tmp_path / "b").exit_code == 0
    # "killed" after 2 epochs (the checkpoint of epoch 2 is the last one), then resumed.
    assert cli(*base, "--out", tmp_path / "c", "--epochs", "2").exit_code == 0
    res = cli("train", "--resume", tmp_path / "c", "--features", tiny_features, "--epochs", "4")
    assert res.exit_code == 0, res.stderr + res.stdout

    wa, wb, wc = (_weights(tmp_path / n / "final.pt") for n in "abc")
    assert _same(wa, wb), "same seed and config must give the same weights"
    assert _same(wa, wc), "resumed run must end with the uninterrupted run's weights"
    ra, rc = _rows(tmp_path / "a"), _rows(tmp_path / "c")
    keys = ("epoch", "loss", "rollout_pnl", "train_pnl", "test_pnl")
    assert [[r[k] for k in keys] for r in ra] == [[r[k] for k in keys] for r in rc]
    panel = synthetic_panel("tiny", seed=0).split("test")
    pa = checkpoint_positions(tmp_path / "a" / "final.pt", panel)
    pb = checkpoint_positions(tmp_path / "b", panel)  # a run folder works too
    assert pa.shape == (panel.n_bars, panel.n_pairs) and (pa == pb).all()

    # A different seed gives different weights (the comparison above can fail).
    assert cli(*base, "--out", tmp_path / "d", "--seed", "5", "--epochs", "1").exit_code == 0
    assert cli(*base, "--out", tmp_path / "e", "--epochs", "1").exit_code == 0
    assert not _same(_weights(tmp_path / "d" / "final.pt"), _weights(tmp_path / "e" / "final.pt"))


@pytest.mark.slow
def test_nan_loss_stops_with_message_and_keeps_last_good_checkpoint(cli, tiny_features,
                                                                    small_config, tmp_path,
                                                                    monkeypatch):
    from strategies.ppo import RecurrentPPO

    original = RecurrentPPO.minibatch_terms

    def poisoned(self, mb):
        terms = original(self, mb)
        if self.epoch >= 2:  # the third epoch diverges
            terms.loss = terms.loss * float("nan")
        return terms

    monkeypatch.setattr(RecurrentPPO, "minibatch_terms", poisoned)
    out = tmp_path / "nan"
    res = cli("train", "--config", small_config, "--features", tiny_features, "--out", out)
    assert res.exit_code == 2
    assert "non-finite loss" in res.stderr and "last good checkpoint" in res.stderr
    assert load_checkpoint(out / "last.pt")["epoch"] == 2
    assert not (out / "final.pt").exists()


def test_clear_errors(cli, tiny_features, small_config, tmp_path):
    res = cli("train", "--config", small_config, "--features", tmp_path / "nowhere",
              "--out", tmp_path / "x")
    assert res.exit_code == 2 and "no 1h market panel" in res.stderr
    bad = tmp_path / "bad.toml"
    bad.write_text("[ppo]\nlearning_rate = 1\n")
    res = cli("train", "--config", bad, "--features", tiny_features, "--out", tmp_path / "y")
    assert res.exit_code == 2 and "learning_rate" in res.stderr
    bad.write_text("[ppo]\nn_envs = 10\nminibatch_envs = 4\n")
    res = cli("train", "--config", bad, "--features", tiny_features, "--out", tmp_path / "y")
    assert res.exit_code == 2 and "must divide" in res.stderr
    res = cli("train", "--resume", tmp_path / "missing", "--features", tiny_features)
    assert res.exit_code == 2 and "cannot resume" in res.stderr
    res = cli("backtest", "--strategy", small_config, "--features", tiny_features)
    assert res.exit_code == 2 and "not a readable tradelab checkpoint" in res.stderr


def _files(run_dir):
    return {p.name: p.read_bytes() for p in sorted(run_dir.iterdir()) if p.is_file()}


@pytest.mark.slow
def test_resume_with_epochs_refuses_a_smaller_total_and_extends_a_larger_one(
        cli, tiny_features, small_config, tmp_path):
    run = tmp_path / "run"
    base = ["train", "--config", small_config, "--features", tiny_features]
    assert cli(*base, "--out", run).exit_code == 0  # 4 epochs, finished
    before = _files(run)
    res = cli("train", "--resume", run, "--features", tiny_features, "--epochs", "2")
    assert res.exit_code == 2
    assert f"cannot resume {run} with 2 epochs: it has trained 4 already and --epochs is the " \
        "new total; give --epochs 5 or more" in " ".join(res.stderr.split())
    assert _files(run) == before, "a refused resume changes nothing"
    res = cli("train", "--resume", run, "--features", tiny_features)  # finished: nothing to do
    assert res.exit_code == 0, res.stderr
    assert "has already finished its 4 epochs: nothing to do, nothing rewritten" in \
        " ".join(res.stderr.split())
    assert _files(run) == before
    res = cli("train", "--resume", run, "--features", tiny_features, "--epochs", "6")
    assert res.exit_code == 0, res.stderr
    assert f"extending {run} from 4 to 6 epochs in total" in " ".join(res.stderr.split())
    assert load_checkpoint(run / "final.pt")["epoch"] == 6
    assert [int(r["epoch"]) for r in _rows(run)] == [1, 2, 3, 4, 5, 6]
    import json

    assert json.loads((run / "config.json").read_text())["ppo"]["epochs"] == 6
    # extending gives the weights of a run trained for 6 epochs from the start
    assert cli(*base, "--out", tmp_path / "six", "--epochs", "6").exit_code == 0
    assert _same(_weights(run / "final.pt"), _weights(tmp_path / "six" / "final.pt"))


@pytest.mark.slow
def test_checkpoint_backtests_of_two_runs_never_share_a_folder(cli, tiny_features, small_config,
                                                               tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for name, seed in (("a", "1"), ("b", "2")):
        assert cli("train", "--config", small_config, "--features", tiny_features, "--out",
                   tmp_path / name, "--epochs", "1", "--seed", seed).exit_code == 0
    for name in "ab":
        res = cli("backtest", "--strategy", tmp_path / name / "final.pt", "--features",
                  tiny_features)
        assert res.exit_code == 0, res.stderr
    folders = sorted(p.name for p in (tmp_path / "runs" / "backtests").iterdir())
    assert folders == ["a_final_test_shift+0", "b_final_test_shift+0"]
    a_dir = tmp_path / "runs" / "backtests" / "a_final_test_shift+0"
    a_before = _files(a_dir)
    res = cli("backtest", "--strategy", tmp_path / "b" / "final.pt", "--features", tiny_features,
              "--out", a_dir)
    assert res.exit_code == 2
    assert f"{a_dir} already holds the backtest of {tmp_path / 'a' / 'final.pt'}" in \
        " ".join(res.stderr.split())
    assert _files(a_dir) == a_before
    # the same checkpoint again is a rerun: allowed (a run folder names the same file too)
    assert cli("backtest", "--strategy", tmp_path / "a" / "final.pt", "--features", tiny_features,
               "--out", a_dir).exit_code == 0
    assert cli("backtest", "--strategy", "flat", "--features", tiny_features, "--out",
               a_dir).exit_code == 2


@pytest.mark.slow
def test_schedule_options_reach_the_trainer(cli, tiny_features, small_config, tmp_path):
    """--lr-schedule / --clip-schedule linear: the update after epoch k of 4 uses
    value x (1 - k / 4) (sb3's progress remaining after the rollout), as metrics.csv logs;
    the same from the TOML; the default is constant; bad values and changes on resume
    are refused."""
    out = tmp_path / "lin"
    res = cli("train", "--config", small_config, "--features", tiny_features, "--out", out,
              "--lr-schedule", "linear", "--clip-schedule", "linear")
    assert res.exit_code == 0, res.stderr
    rows = _rows(out)
    remaining = [1 - k / 4 for k in (1, 2, 3, 4)]
    assert [float(r["lr"]) for r in rows] == pytest.approx([1e-3 * p for p in remaining])
    assert [float(r["clip_eps"]) for r in rows] == pytest.approx([0.2 * p for p in remaining])
    assert '"lr_schedule": "linear"' in load_checkpoint(out / "final.pt")["config_json"]
    toml = tmp_path / "lin.toml"
    toml.write_text(small_config.read_text().replace("[ppo]\n", '[ppo]\nlr_schedule = '
                                                     '"linear"\n'))
    assert cli("train", "--config", toml, "--features", tiny_features, "--out",
               tmp_path / "toml").exit_code == 0
    assert [float(r["lr"]) for r in _rows(tmp_path / "toml")] == pytest.approx(
        [1e-3 * p for p in remaining])
    assert {float(r["clip_eps"]) for r in _rows(tmp_path / "toml")} == {0.2}
    res = cli("train", "--config", small_config, "--features", tiny_features, "--out",
              tmp_path / "x", "--lr-schedule", "cosine")
    assert res.exit_code == 2 and "--lr-schedule 'cosine': use constant or linear" in res.stderr
    res = cli("train", "--resume", out, "--features", tiny_features, "--clip-schedule", "constant")
    assert res.exit_code == 2 and "--clip-schedule cannot change on --resume" in res.stderr
