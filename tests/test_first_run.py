"""The first run works: the synthetic market's split date reaches `data build`, the CLI and
the Python API give the same panel, and every "next:" command the CLI prints runs as
printed (each is parsed like a shell would and run through the real entry point).
"""

from __future__ import annotations

import shlex

import numpy as np
import pytest

from data_pipeline.features import FeatureStats, stats_path
from data_pipeline.panel import MarketPanel, panel_path
from data_pipeline.synthetic import synthetic_panel
from tests._train import write_small_toml


def next_steps(res, label: str = "next") -> list[list[str]]:
    """The argv of every '<label>: tradelab ...' line the command printed."""
    out = []
    for line in (res.stdout + res.stderr).splitlines():
        if line.startswith(f"{label}: "):
            words = shlex.split(line[len(label) + 2:])
            assert words[0] == "tradelab", line
            out.append(words[1:])
    return out


def run_ok(cli, argv):
    res = cli(*argv)
    assert res.exit_code == 0, (argv, res.stdout, res.stderr)
    return res


@pytest.mark.slow
def test_defaults_synth_build_backtest_train_backtest(cli, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("TRADELAB_DATA", raising=False)
    write_small_toml(tmp_path / "small.toml")
    res = run_ok(cli, ["data", "synth", "--preset", "tiny"])
    assert "split date 2021-02-15 00:00 UTC" in res.stdout
    (build,) = next_steps(res)
    assert build == ["data", "build"]
    res = run_ok(cli, build)
    assert "test period from 2021-02-15 00:00 UTC (the synthetic market tiny's split date)" \
        in " ".join(res.stdout.split())
    backtest, train = next_steps(res)
    assert backtest == ["backtest", "--strategy", "buy_and_hold"] and train == ["train"]
    res = run_ok(cli, backtest)
    assert "buy_and_hold on test" in res.stdout

    # The CLI's panel is the Python API's panel: same split, same features.
    cli_panel = MarketPanel.load(panel_path("data/features"))
    api_panel = synthetic_panel("tiny", seed=0)
    assert cli_panel.train_end == api_panel.train_end == np.datetime64("2021-02-15", "ns")
    order = [api_panel.pairs.index(p) for p in cli_panel.pairs]
    np.testing.assert_array_equal(cli_panel.features, api_panel.features[:, order])
    np.testing.assert_array_equal(cli_panel.returns, api_panel.returns[:, order])
    assert FeatureStats.load(stats_path(panel_path("data/features"))).train_end.startswith(
        "2021-02-15")

    # `tradelab train` as printed (with a small budget), then its own next step
    res = run_ok(cli, [*train, "--config", "small.toml"])
    (again,) = next_steps(res, "backtest it")
    assert again == ["backtest", "--strategy", "runs/train/lambda0.3_seed0/final.pt",
                     "--split", "test"]
    res = run_ok(cli, again)
    assert "on test" in res.stdout


@pytest.mark.slow
def test_chosen_folders_and_a_shift_appear_in_the_next_steps(cli, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    store, feats = tmp_path / "my store", tmp_path / "my features"  # spaces: quoted
    write_small_toml(tmp_path / "small.toml")
    res = run_ok(cli, ["data", "synth", "--preset", "tiny", "--store", store])
    (build,) = next_steps(res)
    assert build == ["data", "build", "--store", str(store)]
    res = run_ok(cli, [*build, "--out", feats, "--shift", "5"])
    (backtest,) = next_steps(res)  # no train step: train needs the unshifted panel
    assert backtest == ["backtest", "--strategy", "buy_and_hold", "--features", str(feats),
                        "--shift", "5"]
    run_ok(cli, backtest)
    res = run_ok(cli, [*build, "--out", feats])
    backtest, train = next_steps(res)
    assert train == ["train", "--features", str(feats)]
    run_ok(cli, backtest)
    res = run_ok(cli, [*train, "--config", "small.toml", "--out", tmp_path / "run 1"])
    (again,) = next_steps(res, "backtest it")
    assert again[-2:] == ["--features", str(feats)]
    run_ok(cli, again)


@pytest.mark.slow
def test_experiment_then_shift_then_dashboard_as_printed(cli, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    write_small_toml(tmp_path / "small.toml")
    res = run_ok(cli, ["experiment", "--synthetic", "tiny", "--config", "small.toml",
                       "--seeds", "0", "--lambdas", "0,0.3", "--workers", "1",
                       "--out", tmp_path / "exp"])
    shift, dashboard = next_steps(res)
    assert shift == ["shift", "--run", str(tmp_path / "exp")]
    res = run_ok(cli, [*shift, "--shifts", "-5..5:5"])  # fewer shifts: a smaller sweep
    (dash,) = next_steps(res)
    assert dash == dashboard == ["dashboard", str(tmp_path / "exp")]
    run_ok(cli, dash)
    assert (tmp_path / "exp" / "dashboard.html").exists()


@pytest.fixture
def tiny_store(cli, tmp_path):
    store = tmp_path / "store"
    run_ok(cli, ["data", "synth", "--preset", "tiny", "--store", store])
    return store


@pytest.mark.parametrize("split, side", [("2030-01-01", "test"), ("2021-03-01 23:00", "test"),
                                         ("2020-06-01", "training"),
                                         ("2021-01-01", "training")])
@pytest.mark.slow
def test_a_split_outside_the_data_is_an_error_and_keeps_the_panel(cli, tmp_path, tiny_store,
                                                                  split, side):
    out = tmp_path / "features"
    run_ok(cli, ["data", "build", "--store", tiny_store, "--out", out])
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    res = cli("data", "build", "--store", tiny_store, "--out", out, "--split-date", split)
    assert res.exit_code == 2
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and f"leaves no {side} period" in lines[0] \
        and "the 1h bars open 2021-01-01 00:00 .. 2021-03-01 23:00 UTC" in lines[0] \
        and "Nothing was written" in lines[0], res.stderr
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    res = cli("data", "build", "--store", tiny_store, "--out", out, "--split-date", "soon")
    assert res.exit_code == 2 and "is not a date" in res.stderr
