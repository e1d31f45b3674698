"""The CLI's choice-typed options and their shell completion, and the
experiment's progress in epochs across all workers."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import typer

from tests._train import write_small_toml
from tradelab.commands._common import EpochCounter
from tradelab.commands.choices import DemoPreset, Preset, Returns, Source, Split

TRADELAB = Path(sys.executable).parent / "tradelab"


def _completions(command_path: list[str], option: str, incomplete: str = "") -> list[str]:
    """What the CLI's own shell completion offers for ``option`` of a command."""
    from tradelab.cli import app

    cmd = typer.main.get_command(app)
    ctx = cmd.make_context("tradelab", [], resilient_parsing=True)
    for name in command_path:
        cmd = cmd.get_command(ctx, name)
        ctx = cmd.make_context(name, [], parent=ctx, resilient_parsing=True)
    param = next(p for p in cmd.params if option in getattr(p, "opts", ()))
    return [item.value for item in param.shell_complete(ctx, incomplete)]


@pytest.mark.parametrize("path,option,choices", [
    (["experiment"], "--engine", ["local", "ray"]),
    (["experiment"], "--synthetic", ["tiny", "small", "demo", "full"]),
    (["demo"], "--preset", ["tiny", "small", "demo"]),
    (["backtest"], "--split", ["train", "test", "all"]),
    (["data", "synth"], "--preset", ["tiny", "small", "demo", "full"]),
    (["data", "download"], "--source", ["api", "archive"]),
])
def test_fixed_choice_options_complete_their_choices(path, option, choices):
    assert _completions(path, option) == choices
    assert _completions(path, option, choices[1][:2]) == [c for c in choices
                                                          if c.startswith(choices[1][:2])]


def test_the_enums_repeat_the_library_names():
    """The CLI's choice enums repeat names the library owns (so the CLI starts without
    importing it): each member is one the library takes, and none is missing. (The choices
    a user sees are pinned by the completion test above.)"""
    from backtests.costs import RETURN_KINDS
    from data_pipeline.download import DownloadConfig
    from data_pipeline.synthetic import PRESETS
    from tests._panels import random_panel

    assert [p.value for p in Preset] == list(PRESETS)
    assert set(DemoPreset) <= set(Preset)
    assert [r.value for r in Returns] == list(RETURN_KINDS)
    panel = random_panel(n_bars=60, n_pairs=2, seed=0)
    parts = {s: panel.split(s) for s in Split}
    assert parts[Split.ALL] is panel
    assert len(parts[Split.TRAIN].timestamps) + len(parts[Split.TEST].timestamps) == 60
    for source in Source:
        assert DownloadConfig(source=source).source == source
    with pytest.raises(ValueError, match="source must be 'api' or 'archive'"):
        DownloadConfig(source="ftp")


def test_shell_completion_completes_the_choices(tmp_path):
    env = {**os.environ, "_TRADELAB_COMPLETE": "complete_bash",
           "COMP_WORDS": "tradelab experiment --engine ", "COMP_CWORD": "3"}
    out = subprocess.run([str(TRADELAB)], env=env, capture_output=True, text=True,
                         timeout=120, cwd=tmp_path)
    assert out.returncode == 0 and out.stdout.split() == ["local", "ray"]
    # The shell named, not detected from the parent processes (which a CI runner or a
    # detached job may not show): typer's switch for exactly that.
    named = {**os.environ, "_TYPER_COMPLETE_TEST_DISABLE_SHELL_DETECTION": "1"}
    script = subprocess.run([str(TRADELAB), "--show-completion", "bash"], capture_output=True,
                            text=True, timeout=120, cwd=tmp_path, env=named)
    assert "_TRADELAB_COMPLETE" in script.stdout


def test_a_wrong_choice_exits_2_naming_the_choices(cli, tmp_path):
    r = cli("experiment", "--engine", "spark", "--out", tmp_path / "x")
    assert r.exit_code == 2 and "'local'" in r.stderr and "'ray'" in r.stderr
    r = cli("backtest", "--strategy", "flat", "--split", "valid")
    assert r.exit_code == 2 and "'train'" in r.stderr
    assert not (tmp_path / "x").exists()


def test_epoch_counter_follows_a_real_training_run(tmp_path):
    from data_pipeline.synthetic import synthetic_panel
    from tradelab.config import load_train_config
    from tradelab.runner import DONE
    from tradelab.training import TrainingRun

    cfg = load_train_config(write_small_toml(
        tmp_path / "c.toml", minibatch_envs=2, rollout_len=16, epochs=3, episode_length=16,
        checkpoint_every=3))
    runs = tmp_path / "runs"
    counter = EpochCounter(runs, ["a", "b"], epochs=3)
    assert counter.total == 6 and counter.done() == 0
    seen = []
    run = TrainingRun(runs / "a", cfg, synthetic_panel("tiny", seed=0))
    run.run(on_epoch=lambda row: seen.append(counter.done()), hparams=False)
    assert seen == [1, 2, 3]                       # one more at every epoch, incrementally
    # A half-written line is not counted; a file that shrank is recounted.
    csv = runs / "b" / "metrics.csv"
    csv.parent.mkdir(parents=True)
    csv.write_text("epoch,x\n1,0.5\n2,0.")
    assert counter.done() == 3 + 1
    csv.write_text("epoch,x\n1,0.5\n")
    assert counter.done() == 3 + 1
    csv.write_text("epoch,x\n")
    assert counter.done() == 3
    (runs / "b" / DONE).write_text("{}")          # a finished run counts its whole budget
    assert counter.done() == 6
