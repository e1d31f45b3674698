"""The perturbation suite of a trained experiment (tradelab robustness): the unperturbed
row is each run's own backtest, sigma 0 and commission x1 reproduce it, the files, the
comparisons with P(better), the CLI with its bad input, and the dashboard section."""

from __future__ import annotations

import json
from dataclasses import asdict

import pandas as pd
import pytest

from backtests.perturb import SuiteSpec
from tradelab.experiments.trading.data import DataSpec
from tradelab.experiments.trading.grid import ExperimentSpec, run_experiment
from tradelab.experiments.trading.robustness import run_robustness

TINY = asdict(DataSpec(kind="synthetic", preset="tiny"))
SPEC = SuiteSpec(noise=(0.0, 1.0), dropout=(0.05,), delay=(1,), commission=(1.0, 10.0),
                 presets=("paper", "binance-spot"), shifts=(5,))


@pytest.fixture(scope="module")
def experiment(tmp_path_factory):
    from tests._train import tiny_config

    root = tmp_path_factory.mktemp("robust") / "exp"
    spec = ExperimentSpec(config=tiny_config(), lambdas=[0.0, 0.3], seeds=[0, 1], epochs=2,
                          data=TINY)
    run_experiment(spec, root, workers=1)
    return root


@pytest.mark.slow
def test_suite_of_a_trained_experiment(experiment):
    seen = []
    summary = run_robustness(experiment, SPEC, progress=lambda i, n, name: seen.append(name))
    assert len(seen) == 4
    frame = pd.read_parquet(experiment / "robustness" / "robustness.parquet")
    assert len(frame) == 4 * len(SPEC.perturbations()) * 2          # runs x perts x splits
    for _, run in frame[frame["kind"] == "none"].iterrows():
        done = json.loads((experiment / "runs" / f"lambda{run['lam']:g}_seed{run['seed']}" /
                           "done.json").read_text())["result"]
        # the batched unperturbed column = the run's own backtest of that split
        assert run["pnl"] == pytest.approx(done[f"{run['split']}_pnl"], abs=1e-12)
    key = ["lam", "seed", "split"]
    none = frame[frame["label"] == "none"].set_index(key)
    for label in ("noise 0", "commission x1", "preset paper"):
        same = frame[frame["label"] == label].set_index(key)
        pd.testing.assert_series_equal(same["pnl"], none["pnl"])
        assert (same["position_change"] == 0).all() and (same["degradation"] == 0).all()
    heavy = frame[frame["label"] == "noise 1"]
    assert (heavy["position_change"] > 0).any()     # (a 2-epoch agent may ignore its inputs)
    assert (frame[frame["label"] == "commission x10"]["pnl"].to_numpy()
            <= none["pnl"].to_numpy() + 1e-12).all()
    pairs = pd.read_parquet(experiment / "robustness" / "robustness_pnl.parquet")
    total = pairs.groupby(["lam", "seed", "label", "split"])["pnl"].sum()
    mine = frame.set_index(["lam", "seed", "label", "split"])["pnl"]
    pd.testing.assert_series_equal(total.sort_index(), mine.sort_index(), check_names=False)
    # per perturbation: the contractive-minus-baseline comparison with P(better)
    assert len(summary["comparisons"]) == len(SPEC.perturbations())
    c = summary["comparisons"][0]
    assert c["label"] == "none" and c["pnl"]["n_a"] == 2 and c["pnl"]["n_b"] == 2
    assert 0.0 <= c["pnl"]["prob_improvement"] <= 1.0
    md = (experiment / "robustness" / "robustness.md").read_text()
    assert "P(better)" in md and "noise 1" in md and "shift +5" in md
    test_span = summary["nominal_range"]["test"]  # readable UTC, not numpy's repr
    assert f"test bars {test_span[0][:10]} {test_span[0][11:16]} .. " in md and "T00:" not in md
    saved = json.loads((experiment / "robustness" / "robustness.json").read_text())
    assert saved["spec"]["shifts"] == [5] and saved["synthetic"] is True


@pytest.mark.slow
def test_robustness_cli_and_dashboard(experiment, cli, tmp_path):
    res = cli("robustness", experiment, "--noise", "0.5", "--dropout", "0.02", "--delay",
              "1", "--commission", "1,5", "--shifts", "none", "--out", tmp_path / "r")
    assert res.exit_code == 0, res.stdout + res.stderr
    assert "perturbation suite" in res.stdout and "P(better)" in res.stdout
    assert (tmp_path / "r" / "robustness.parquet").exists()
    for bad in (("--noise", "nan"), ("--dropout", "1.5"), ("--commission", "abc"),
                ("--presets", "kraken")):
        res = cli("robustness", experiment, *bad, "--out", tmp_path / "bad")
        assert res.exit_code == 2, bad
        assert len(res.stderr.strip().splitlines()) == 1 and "error" in res.stderr
    assert not (tmp_path / "bad").exists()
    # the page of the experiment shows the suite (its default folder) and renders
    run_robustness(experiment, SPEC)
    from dashboards.run_page import build_dashboard

    page = build_dashboard(experiment, tmp_path / "page.html")
    html = page.read_text()
    assert "Perturbation suite: PnL and decision stability over strength" in html
    assert "Cost presets on the same positions" in html


@pytest.mark.slow
def test_every_variant_from_a_candle_store_equals_the_same_from_the_data(experiment,
                                                                        tmp_path, cli):
    """--candles builds every observation variant (the unshifted bars too) from a store's
    1-minute candles with the runs' feature statistics: on the synthetic market's own
    minutes those are the bars the experiment's data gives, so every row agrees. A pair the
    store cannot build at every shift is left out of all rows, and reported."""
    from data_pipeline.marker import marker_key, write_marker
    from data_pipeline.resample import resample
    from data_pipeline.store import CandleStore
    from data_pipeline.synthetic import iter_minutes, preset_config

    minutes = dict(iter_minutes(preset_config("tiny"), 0))
    store = CandleStore(tmp_path / "store")
    # recorded as synthetic, as `tradelab data synth` does: the agents trained on synthetic
    # data, and candles of another kind would need --allow-other-panel
    write_marker(store.root, {marker_key(p, "1m"): {"preset": "tiny", "seed": 0}
                              for p in minutes})
    for pair, frame in minutes.items():
        store.write(pair, "1m", frame, synthetic=True)
    spec = SuiteSpec(noise=(0.5,), dropout=(0.05,), delay=(), commission=(), presets=(),
                     shifts=(-7, 5))
    want = run_robustness(experiment, spec, out=tmp_path / "from_data")
    assert want["source"] == {"data": TINY}
    got = run_robustness(experiment, spec, out=tmp_path / "from_candles",
                         candles=tmp_path / "store")
    assert got["source"]["candles"] == str(tmp_path / "store")
    assert set(got["source"]["source_timeframes"].values()) == {"1m"}
    assert got["source"]["skipped_pairs"] == {}
    a = pd.read_parquet(tmp_path / "from_data" / "robustness.parquet")
    b = pd.read_parquet(tmp_path / "from_candles" / "robustness.parquet")
    assert set(b["label"]) == {"none", "noise 0.5", "dropout 0.05", "shift -7", "shift +5"}
    key = ["lam", "seed", "label", "split"]
    for column in ("pnl", "position_change"):
        pd.testing.assert_series_equal(b.set_index(key)[column].sort_index(),
                                       a.set_index(key)[column].sort_index(), rtol=1e-9)
    # a period after the split (as a window of 1m candles in the validation year): the
    # train rows are empty, not an error
    late = run_robustness(experiment, spec, period="2021-02-18..2021-02-26",
                          out=tmp_path / "late", candles=store.root)
    assert late["bars"]["train"] == 0 and late["bars"]["test"] > 100
    rows = pd.read_parquet(tmp_path / "late" / "robustness.parquet")
    assert rows[rows["split"] == "train"]["pnl"].isna().all()
    assert rows[rows["split"] == "test"]["pnl"].notna().all()
    # hourly candles cannot make bars shifted by 7 minutes: that pair is left out of every
    # row (the unperturbed one too), the others are built from their 1m candles
    coarse = CandleStore(tmp_path / "coarse")
    first = next(iter(minutes))
    write_marker(coarse.root, {marker_key(p, "1h" if p == first else "1m"): {"preset": "tiny"}
                               for p in minutes})
    for pair, frame in minutes.items():
        if pair == first:
            coarse.write(pair, "1h", resample(frame, "1h", 0), synthetic=True)
        else:
            coarse.write(pair, "1m", frame, synthetic=True)
    part = run_robustness(experiment, spec, out=tmp_path / "part", candles=coarse.root)
    assert first not in part["pairs"] and len(part["pairs"]) == len(minutes) - 1
    assert "no stored candles" in part["source"]["skipped_pairs"][first]
    pairs = pd.read_parquet(tmp_path / "part" / "robustness_pnl.parquet")
    assert first not in set(pairs["pair"])
    # candles the store does not record as synthetic are exchange data: refused for these
    # synthetic-trained agents unless allow_other_panel (--allow-other-panel)
    unlabelled = CandleStore(tmp_path / "unlabelled")
    for pair, frame in minutes.items():
        unlabelled.write(pair, "1m", frame)
    with pytest.raises(ValueError, match="this panel is exchange data.*--allow-other-panel"):
        run_robustness(experiment, spec, out=tmp_path / "other", candles=unlabelled.root)
    assert not (tmp_path / "other").exists()
    # bad input: no store there; candles and features together
    res = cli("robustness", experiment, "--noise", "none", "--dropout", "none", "--delay",
              "none", "--commission", "none", "--presets", "none", "--shifts", "-7",
              "--candles", tmp_path / "nowhere", "--out", tmp_path / "bad")
    assert res.exit_code == 2 and "no candle store" in res.stderr
    with pytest.raises(ValueError, match="not both"):
        run_robustness(experiment, spec, out=tmp_path / "bad", candles=store.root,
                       features=tmp_path)
    assert not (tmp_path / "bad").exists()  # nothing half-written
