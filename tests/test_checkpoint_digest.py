"""Checkpoints are verified: a sha256 digest of their tensors and config is checked on every
load (backtest, train --resume, RecurrentPPO.load, RecurrentAgent.load), and a checkpoint
records what it trained on, so a backtest on another kind of panel is refused unless
``--allow-other-panel``; a different feature scaling is always named."""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import shutil
import struct
import zipfile
from pathlib import Path

import pytest
import torch

from data_pipeline.features import stats_path
from data_pipeline.panel import MarketPanel, panel_path
from data_pipeline.synthetic import preset_config, synthetic_shifted_panels
from strategies.checkpoint import (
    CheckpointError,
    feature_stats_digest,
    load_checkpoint,
    payload_digest,
)
from tests._cli import main_exit_code
from tests._train import write_small_toml


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny `tradelab train` run on the synthetic tiny market (panel + its statistics,
    as `tradelab data build` writes them) and the features folder it trained on."""
    root = tmp_path_factory.mktemp("ckpt")
    built = synthetic_shifted_panels(preset_config("tiny"), 0, [0])
    path = built.panel(0).save(panel_path(root / "features", "1h", 0))
    built.stats.save(stats_path(path))
    write_small_toml(root / "small.toml", minibatch_envs=2, epochs=2)
    code = main_exit_code("train", "--config", root / "small.toml", "--features",
                          root / "features", "--out", root / "run")
    assert code == 0
    return root


def _tensor_entries(path: Path) -> list[tuple[str, int, int]]:
    """(name, offset of the first data byte, size) of every tensor storage in a torch zip."""
    out = []
    with zipfile.ZipFile(path) as z:
        infos = [i for i in z.infolist() if "/data/" in i.filename and i.file_size >= 4]
    with open(path, "rb") as fh:
        for info in infos:
            assert info.compress_type == zipfile.ZIP_STORED
            fh.seek(info.header_offset)
            head = fh.read(30)
            n, m = struct.unpack("<HH", head[26:30])
            out.append((info.filename, info.header_offset + 30 + n + m, info.file_size))
    return out


def _flip(src: Path, dst: Path, offset: int) -> None:
    data = bytearray(src.read_bytes())
    data[offset] ^= 0x10
    dst.write_bytes(bytes(data))


def _flip_offsets(path: Path, n: int = 6) -> list[int]:
    """``n`` bytes inside the tensor storages (the largest first: the weights; one storage
    each while there are enough, else several places in one), at different positions."""
    entries = sorted(_tensor_entries(path), key=lambda e: -e[2])
    assert entries
    picks = [entries[i % len(entries)] for i in range(n)]
    return [off + (size * (i + 1)) // (n + 2) for i, (_, off, size) in enumerate(picks)]


def test_an_intact_checkpoint_loads_and_records_what_it_trained_on(trained, cli, tmp_path):
    payload = load_checkpoint(trained / "run" / "final.pt")
    assert payload["digest"] == payload_digest(payload)
    assert payload["digest"].startswith("sha256:") and len(payload["digest"]) == 7 + 64
    rec = payload["trained_on"]
    stats = MarketPanel.load(panel_path(trained / "features"))
    assert rec["kind"] == "synthetic"
    assert rec["source"]["preset"] == "tiny" and rec["source"]["seed"] == 0
    assert rec["pairs"] == list(stats.pairs) and rec["timeframe"] == "1h"
    import json

    want = json.loads(stats_path(panel_path(trained / "features")).read_text())
    assert rec["feature_stats_digest"] == feature_stats_digest(want)
    assert rec["returns"] == json.loads(payload["config_json"])["env"]["returns"]
    res = cli("backtest", "--strategy", trained / "run" / "final.pt", "--features",
              trained / "features", "--out", tmp_path / "bt")
    assert res.exit_code == 0, res.stdout + res.stderr
    assert "digest" not in res.stderr and "statistics" not in res.stderr


def test_a_flipped_byte_in_the_weights_is_refused_by_backtest(trained, cli, tmp_path):
    src = trained / "run" / "final.pt"
    for i, offset in enumerate(_flip_offsets(src)):
        bad = tmp_path / f"flipped{i}.pt"
        _flip(src, bad, offset)
        assert hashlib.sha256(bad.read_bytes()).digest() != hashlib.sha256(
            src.read_bytes()).digest()
        res = cli("backtest", "--strategy", bad, "--features", trained / "features",
                  "--out", tmp_path / f"bt{i}")
        assert res.exit_code == 2, (offset, res.stdout + res.stderr)
        err = " ".join(res.stderr.split())
        assert f"{bad}: checkpoint digest mismatch" in err and "retrain or restore" in err
        assert not (tmp_path / f"bt{i}").exists()


def test_a_flipped_last_pt_is_refused_by_resume(trained, cli, tmp_path):
    src = trained / "run"
    offsets = _flip_offsets(src / "last.pt", 4)
    for i, offset in enumerate(offsets):
        run = tmp_path / f"run{i}"
        shutil.copytree(src, run)
        _flip(src / "last.pt", run / "last.pt", offset)
        before = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
        res = cli("train", "--resume", run, "--epochs", "4", "--features",
                  trained / "features")
        assert res.exit_code == 2, res.stdout + res.stderr
        err = " ".join(res.stderr.split())
        assert f"{run / 'last.pt'}: checkpoint digest mismatch" in err
        assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()} == before


def test_an_edited_config_string_is_refused(trained, tmp_path):
    """The config is covered too: the same-length edit of the commission inside the
    pickled config string still unpickles, and is caught by the digest."""
    src = trained / "run" / "final.pt"
    data = src.read_bytes()
    assert data.count(b'"commission": 2e-05') == 1
    bad = tmp_path / "edited.pt"
    bad.write_bytes(data.replace(b'"commission": 2e-05', b'"commission": 9e-05'))
    with pytest.raises(CheckpointError, match="digest mismatch"):
        load_checkpoint(bad)


def test_a_damaged_digest_entry_is_refused(trained, tmp_path):
    """The digest's own name damaged (so the file seems to carry none) is not taken for an
    older, undigested checkpoint."""
    src = trained / "run" / "final.pt"
    data = src.read_bytes()
    name = b"X\x06\x00\x00\x00digest"  # the pickled key (BINUNICODE, 6 bytes)
    assert data.count(name) == 1
    bad = tmp_path / "renamed.pt"
    bad.write_bytes(data.replace(name, b"X\x06\x00\x00\x00digesu"))
    with pytest.raises(CheckpointError, match="digest mismatch.*digest is missing"):
        load_checkpoint(bad)


def test_recurrent_ppo_and_agent_loads_check_the_digest(tmp_path):
    from strategies.agent import RecurrentAgent
    from strategies.config import PPOConfig
    from strategies.ppo import RecurrentPPO
    from tradelab.experiments.cartpole.env import BatchedCartPole

    model = RecurrentPPO(BatchedCartPole(4, seed=0), PPOConfig(n_envs=4, minibatch_envs=2,
                                                               rollout_len=16, seed=0))
    model.learn(64, progress_bar=False)
    path = model.save(tmp_path / "model.pt")
    agent_path = model.agent().save(tmp_path / "agent.pt")
    RecurrentPPO.load(path)  # intact: loads
    RecurrentAgent.load(agent_path)
    for src, loader in ((path, RecurrentPPO.load), (path, RecurrentAgent.load),
                        (agent_path, RecurrentAgent.load)):
        for i, offset in enumerate(_flip_offsets(src, 3)):
            bad = tmp_path / f"bad_{src.stem}{i}.pt"
            _flip(src, bad, offset)
            with pytest.raises(CheckpointError, match=f"{bad}: checkpoint digest mismatch"):
                loader(bad)


def test_the_digest_is_canonical():
    a = {"format": "tradelab-ppo-x", "config_json": '{"b": 1, "a": 0.5}',
         "w": {"x": torch.arange(6, dtype=torch.float32).reshape(2, 3), "n": 3}}
    b = {"w": {"n": 3, "x": torch.arange(6, dtype=torch.float32).reshape(2, 3)},
         "config_json": '{"a": 0.5, "b": 1}', "format": "tradelab-ppo-x"}
    assert payload_digest(a) == payload_digest(b)  # key order and JSON key order
    assert payload_digest({**a, "digest": "sha256:00"}) == payload_digest(a)
    x = a["w"]["x"]
    for other in (x.reshape(3, 2), x.view(torch.int32), x.t(), x + 1e-7):
        assert payload_digest({**a, "w": {"x": other, "n": 3}}) != payload_digest(a)
    assert payload_digest({**a, "config_json": '{"b": 1, "a": 0.6}'}) != payload_digest(a)
    assert payload_digest({**a, "w": {"x": x, "n": 3.0}}) != payload_digest(a)


def test_a_checkpoint_without_a_digest_loads_with_a_warning(trained, tmp_path, caplog):
    payload = load_checkpoint(trained / "run" / "final.pt")
    del payload["digest"], payload["trained_on"]  # as written before either existed
    old = tmp_path / "old.pt"
    torch.save(payload, old)
    with caplog.at_level(logging.WARNING):
        assert load_checkpoint(old)["epoch"] == payload["epoch"]
    assert f"{old} carries no digest" in caplog.text
    payload["trained_on"] = {}  # an entry only digested files have: not an old file
    torch.save(payload, old)
    with pytest.raises(CheckpointError, match="digest is missing"):
        load_checkpoint(old)


# ------------------------------------------------------------------ which panel
def _exchange_copy(trained: Path, out: Path) -> Path:
    """The training panel as exchange data (the same bars, ``synthetic`` off, no synthetic
    provenance) with its statistics, in a features folder."""
    panel = MarketPanel.load(panel_path(trained / "features"))
    meta = {k: v for k, v in panel.meta.items() if k not in ("preset", "seed", "signal")}
    ex = dataclasses.replace(panel, synthetic=False, meta={**meta, "source": "store"})
    path = ex.save(panel_path(out, "1h", 0))
    shutil.copy(stats_path(panel_path(trained / "features")), stats_path(path))
    return out


def test_a_synthetic_checkpoint_on_an_exchange_panel_is_refused_unless_allowed(
        trained, cli, tmp_path):
    feats = _exchange_copy(trained, tmp_path / "exchange")
    ckpt = trained / "run" / "final.pt"
    res = cli("backtest", "--strategy", ckpt, "--features", feats, "--out", tmp_path / "a")
    assert res.exit_code == 2, res.stdout + res.stderr
    err = " ".join(res.stderr.split())
    assert f"{ckpt} was trained on synthetic data (preset tiny, seed 0)" in err
    assert "this panel is exchange data" in err and "--allow-other-panel" in err
    assert len(res.stderr.strip().splitlines()) == 1 and not (tmp_path / "a").exists()
    res = cli("backtest", "--strategy", ckpt, "--features", feats, "--out", tmp_path / "b",
              "--allow-other-panel")
    assert res.exit_code == 0, res.stdout + res.stderr
    assert "this panel is exchange data" in " ".join(res.stderr.split())
    assert (tmp_path / "b" / "metrics.json").exists()


def test_other_pairs_and_timeframes_are_refused(trained, cli, tmp_path):
    from tradelab.errors import ConfigError
    from tradelab.provenance import check_checkpoint_panel

    panel = MarketPanel.load(panel_path(trained / "features"))
    other = dataclasses.replace(panel, pairs=(*panel.pairs[:-1], "DOGE/USDT"))
    other.save(panel_path(tmp_path / "f", "1h", 0))
    ckpt = trained / "run" / "final.pt"
    res = cli("backtest", "--strategy", ckpt, "--features", tmp_path / "f", "--out",
              tmp_path / "a")
    assert res.exit_code == 2
    assert "pairs it never trained on (DOGE/USDT)" in " ".join(res.stderr.split())
    rec = load_checkpoint(ckpt)["trained_on"]
    with pytest.raises(ConfigError, match="this panel has 4h bars"):
        check_checkpoint_panel(rec, dataclasses.replace(panel, timeframe="4h"),
                               checkpoint=ckpt)
    assert check_checkpoint_panel(rec, panel.split("test"), checkpoint=ckpt) == [
        f"{ckpt} trained on features scaled with statistics "
        f"{rec['feature_stats_digest'][:19]}; this panel's statistics are unknown (no "
        ".stats.json beside it), so the scale of its inputs cannot be checked"]


def test_a_different_feature_scaling_is_always_named(trained, cli, tmp_path):
    import json

    feats = tmp_path / "f"
    shutil.copytree(trained / "features", feats)
    spath = stats_path(panel_path(feats))
    stats = json.loads(spath.read_text())
    stats["std"][0][0] *= 2
    spath.write_text(json.dumps(stats))
    ckpt = trained / "run" / "final.pt"
    res = cli("backtest", "--strategy", ckpt, "--features", feats, "--out", tmp_path / "a")
    assert res.exit_code == 0, res.stdout + res.stderr
    assert "scaled with other statistics" in " ".join(res.stderr.split())
    ex = _exchange_copy(trained, tmp_path / "ex")
    stats_path(panel_path(ex)).write_text(json.dumps(stats))
    res = cli("backtest", "--strategy", ckpt, "--features", ex, "--out", tmp_path / "b",
              "--allow-other-panel")
    err = " ".join(res.stderr.split())
    assert res.exit_code == 0 and "scaled with other statistics" in err
    assert "this panel is exchange data" in err


def test_an_exchange_model_on_the_synthetic_market_is_refused(trained, cli, tmp_path):
    """The reverse, through ``RecurrentPPO.save`` (which records the env's panel): a model
    of the trading env over exchange data is refused on the synthetic market's panel."""
    from strategies.config import PPOConfig
    from strategies.networks import NetConfig
    from strategies.ppo import RecurrentPPO
    from tradelab.envs.trading import EnvConfig, TradingVectorEnv

    ex = MarketPanel.load(panel_path(_exchange_copy(trained, tmp_path / "ex")))
    env = TradingVectorEnv(ex, num_envs=4, config=EnvConfig(episode_length=32), seed=0)
    model = RecurrentPPO(env, PPOConfig(n_envs=4, minibatch_envs=2, rollout_len=16),
                         NetConfig.trading())
    path = model.save(tmp_path / "model.pt")
    rec = load_checkpoint(path)["trained_on"]
    assert rec["kind"] == "exchange" and rec["pairs"] == list(ex.pairs)
    assert rec["returns"] == env.config.cost_model.returns
    res = cli("backtest", "--strategy", path, "--features", trained / "features", "--out",
              tmp_path / "a")
    assert res.exit_code == 2
    err = " ".join(res.stderr.split())
    assert f"{path} was trained on exchange data" in err
    assert "this panel is synthetic data" in err
