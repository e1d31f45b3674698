"""The bake-off (``tradelab bakeoff``): members as written, the choice by the recorded
scores, the windows (report folds after the inner validation window, checked on the
panels and the runs' own test bars; no bar from the holdout date loaded), and one real
bake-off on the tiny synthetic market: the tables against the runs' files, resume, another
spec refused; bad input is one line and exit 2, nothing written."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pandas as pd
import pytest

from backtests.stats import compare, compare_paired
from tests._cli import one_red_line
from tradelab.errors import ConfigError
from tradelab.experiments.trading.bakeoff import load_bars
from tradelab.experiments.trading.bakeoff_members import (
    READING_STRENGTHS,
    member_table,
    parse_member,
    parse_members,
)
from tradelab.experiments.trading.bakeoff_spec import (
    BakeoffSpec,
    report_folds,
    selection_fold,
)
from tradelab.experiments.trading.bakeoff_tables import (
    candidates,
    choose,
    grad_ratio,
    run_diagnostics,
)

D = np.datetime64
# The tiny synthetic market spans 2021-01-01 .. 2021-03-02: validation 01-21 .. 01-31,
# report folds of 10 days up to 02-20 (one before 01-31 is left out).
WINDOWS = {"val_start": "2021-01-21", "val_end": "2021-01-31", "train": "20D",
           "test": "10D", "step": "10D", "report_end": "2021-02-20",
           "holdout_from": "2021-02-20", "min_train_bars": 100}
OPTIONS = ["--synthetic", "tiny", "--val-start", "2021-01-21", "--val-end", "2021-01-31",
           "--train", "20D", "--test", "10D", "--step", "10D", "--report-end", "2021-02-20",
           "--min-train-bars", "100", "--epochs", "2", "--eval-every", "1"]


def _spec(**changes) -> BakeoffSpec:
    from tests._train import tiny_config

    members = parse_members(["contractive@0.1,1"])
    return BakeoffSpec(**{"config": tiny_config(), "members": [m.to_dict() for m in members],
                          "select_seeds": [0, 1], "seeds": [0, 1], "epochs": 2,
                          "eval_every": 1, **WINDOWS, **changes})


# ------------------------------------------------------------------ members
def test_a_member_is_a_kind_its_options_and_its_strengths():
    table, strengths = member_table("contractive:target=z,norm=squared@0.1,1")
    assert table == {"kind": "contractive", "target": "z", "norm": "squared"}
    assert strengths == "0.1,1"
    # a value holding a colon (a custom function) stays whole; numbers are TOML literals
    assert member_table("custom:function=tests.mine:penalty,optimizer=sgd")[0] == {
        "kind": "custom", "function": "tests.mine:penalty", "optimizer": "sgd"}
    assert member_table("contractive:lr=0.001,optimizer=adam")[0]["lr"] == 0.001
    m = parse_member("contractive:optimizer=sgd@0.3,0.03")
    assert m.strengths == (0.3, 0.03) and m.label == "contractive(optimizer=sgd)"
    assert m.slug == "contractive_optimizer-sgd" and m.kind == "contractive"
    assert parse_member("contractive").strengths == (0.003, 0.03, 0.3)
    assert parse_member("contractive", {"contractive": (1.0, 2.0)}).strengths == (1.0, 2.0)
    # a reading whose scale differs has its own defaults
    assert dict(((k, v), s) for k, v, s in READING_STRENGTHS)[("target", "z")] == (
        0.001, 0.01, 0.1)
    assert parse_member("contractive:target=z").strengths == (0.001, 0.01, 0.1)
    # the baseline is always first, added where not written
    names = [x.name for x in parse_members(["contractive", "baseline"])]
    assert names == ["baseline", "contractive"]


@pytest.mark.parametrize("text, message", [
    ("nope", "unknown kind 'nope'"),
    ("contractive:colour=red", "colour"),
    ("contractive:target", "is not KEY=VALUE"),
    ("contractive:target=zz,target=z", "target is given twice"),
    ("contractive:lam=0.3", "lam is not an option of a member"),
    ("contractive:target=sideways", "ppo.regularizer.target 'sideways' unknown"),
    ("contractive@0,1", "must be a finite number > 0"),
    ("contractive@-1", "must be a finite number > 0"),
    ("contractive@nan", "must be a finite number > 0"),
    ("contractive@a,b", "are not numbers"),
    ("contractive@0.1,0.1", "repeat a value"),
    ("contractive@0.1,,1", "empty item"),
])
def test_a_bad_member_is_one_line_naming_it(text, message):
    with pytest.raises(ConfigError, match=message) as info:
        parse_member(text)
    assert "\n" not in str(info.value) and repr(text) in str(info.value)


def test_a_kind_this_tradelab_cannot_build_is_refused_before_any_run(monkeypatch):
    from strategies import config, regularizers

    # a kind the config knows whose module is not there (as a family member before it is
    # merged)
    monkeypatch.setattr(config, "REGULARIZER_KINDS", (*config.REGULARIZER_KINDS, "ghost"))
    monkeypatch.setitem(regularizers.KINDS, "ghost", "strategies.regularizers.ghost:Ghost")
    with pytest.raises(ConfigError, match="kind 'ghost' is not available in this tradelab"):
        parse_member("ghost@0.1")


def test_the_same_regularizer_twice_is_refused():
    with pytest.raises(ConfigError, match="again"):
        parse_members(["contractive@0.1", "contractive@1"])


# ------------------------------------------------------------------ the choice
def test_the_choice_is_the_best_mean_over_seeds_of_the_recorded_scores():
    rows = []
    # member a: lam 0.1 peaks at epoch 2 (mean 1.5), lam 1 at epoch 1 (mean 1.0)
    for seed, vals in ((0, {(0.1, 1): 0.0, (0.1, 2): 1.0, (1.0, 1): 2.0, (1.0, 2): -1.0}),
                       (1, {(0.1, 1): 0.5, (0.1, 2): 2.0, (1.0, 1): 0.0, (1.0, 2): 0.0})):
        for (lam, epoch), v in vals.items():
            rows.append({"member": "a", "label": "a", "kind": "contractive", "lam": lam,
                         "seed": seed, "epoch": epoch, "val_pnl": v,
                         "grad_ratio": 0.1 * lam})
    # the baseline: a tie between epochs 1 and 2 goes to the fewer epochs
    for seed in (0, 1):
        for epoch in (1, 2):
            rows.append({"member": "baseline", "label": "baseline", "kind": "baseline",
                         "lam": 0.0, "seed": seed, "epoch": epoch, "val_pnl": 0.25,
                         "grad_ratio": math.nan})
    cands = candidates(pd.DataFrame(rows))
    a = cands[cands["member"] == "a"].set_index(["lam", "epoch"])
    assert a.loc[(0.1, 2), "score"] == 1.5 and a.loc[(1.0, 1), "score"] == 1.0
    assert a.loc[(0.1, 2), "std"] == pytest.approx(np.std([1.0, 2.0], ddof=1))
    assert (a["n"] == 2).all()
    chosen = choose(cands)
    assert chosen["a"] == {"lam": 0.1, "epochs": 2, "score": 1.5,
                           "std": pytest.approx(np.std([1.0, 2.0], ddof=1)), "n": 2,
                           "grad_ratio": pytest.approx(0.01)}
    assert chosen["baseline"]["epochs"] == 1 and chosen["baseline"]["grad_ratio"] is None
    # a tie between strengths at one epoch goes to the smaller strength
    tie = cands.copy()
    tie.loc[tie["member"] == "a", "score"] = 0.0
    assert choose(tie)["a"]["lam"] == 0.1 and choose(tie)["a"]["epochs"] == 1


def test_grad_ratio_and_the_diagnostics_are_read_where_recorded():
    rows = [{"epoch": "1", "grad_ratio": "0.5"}, {"epoch": "2", "grad_ratio": "nan"},
            {"epoch": "3", "grad_ratio": "1.5"}]
    assert grad_ratio(rows) == 1.0 and grad_ratio(rows, upto=2) == 0.5
    assert grad_ratio([{"epoch": "1", "loss": "1"}]) is None
    result = {"test": {"total_pnl": 1.0, "flip_rate": 0.1, "ignores_market": 0.25},
              "diagnostics": {"epochs": 10, "z_abs": 0.05, "entropy": 1.09},
              "policy_diagnostics": {"test": {"z_abs": 0.04, "pnl_sampled": -0.5,
                                              "bars": 100, "test_pnl": 1.0},
                                     "train": {"z_abs": 9.0}}}
    assert run_diagnostics(result) == {"z_abs": 0.05, "entropy": 1.09,
                                       "policy_diagnostics.z_abs": 0.04,
                                       "pnl_sampled": -0.5, "ignores_market": 0.25}


# ------------------------------------------------------------------ the windows
def test_report_folds_start_after_the_validation_window():
    spec = _spec(val_start="2020-03-15", val_end="2020-09-15", train="12M", test="3M",
                 step="3M", report_end="2021-03-15", holdout_from="2021-03-15")
    span = (D("2017-08-17T04:00", "ns"), D("2021-03-15", "ns"))
    folds, dropped = report_folds(spec, span)
    assert [(str(f.test_start)[:10], str(f.test_end)[:10]) for f in folds] == [
        ("2020-09-15", "2020-12-15"), ("2020-12-15", "2021-03-15")]
    assert [f.index for f in folds] == [0, 1]
    assert all(f.test_start >= D("2020-09-15", "ns") for f in folds)
    assert dropped and all(d["test_start"] < "2020-09-15" for d in dropped)
    assert all("--val-end" in d["why"] for d in dropped)
    with pytest.raises(ConfigError, match="no report fold"):
        report_folds(_spec(val_start="2020-03-15", val_end="2021-01-15", train="12M",
                           test="3M", step="3M", report_end="2021-03-15",
                           holdout_from="2021-03-15"), span)


def test_the_selection_window_is_the_training_length_before_it():
    spec = _spec(val_start="2019-03-15", val_end="2020-03-15", train="18M", test="6M",
                 step="6M", report_end="2021-03-15", holdout_from="2021-03-15")
    fold = selection_fold(spec, D("2017-08-17T04:00", "ns"))
    assert (str(fold.train_start)[:10], str(fold.test_start)[:10],
            str(fold.test_end)[:10]) == ("2017-09-15", "2019-03-15", "2020-03-15")
    with pytest.raises(ConfigError, match="before the data's first bar"):
        selection_fold(BakeoffSpec(**{**spec.to_dict(), "train": "24M"}),
                       D("2017-08-17T04:00", "ns"))
    anchored = BakeoffSpec(**{**spec.to_dict(), "train": "24M", "anchored": True})
    assert selection_fold(anchored, D("2017-08-17T04:00", "ns")).train_start == D(
        "2017-08-17T04:00", "ns")


@pytest.mark.parametrize("changes, message", [
    ({"val_end": "2021-01-11"}, "must be in that order"),
    ({"report_end": "2021-01-25"}, "must be in that order"),
    ({"holdout_from": "2021-02-10"}, "after --holdout-from"),
    ({"eval_every": 3}, "--eval-every 3 must lie in 1..--epochs 2"),
    ({"val_start": "soon"}, "use a date"),
    ({"seeds": [0, 0]}, "each once"),
])
def test_a_spec_out_of_order_is_one_line(changes, message):
    with pytest.raises(ConfigError, match=message):
        _spec(**changes)


def test_no_bar_from_the_holdout_date_is_loaded():
    data = {"kind": "synthetic", "preset": "tiny", "seed": 0, "signal": None}
    bars = load_bars(data, "2021-02-01")
    assert len(bars) == 4
    for b in bars.values():
        ts = pd.to_datetime(b["timestamp"], utc=True)
        assert ts.max() < pd.Timestamp("2021-02-01", tz="UTC") <= ts.max() + pd.Timedelta(
            hours=1)


# ------------------------------------------------------------------ bad input (CLI)
@pytest.mark.parametrize("args, message", [
    (["-m", "nope"], "--member 'nope': unknown kind 'nope'"),
    (["-m", "contractive@0"], "strength 0 must be a finite number > 0"),
    (["-m", "contractive:colour=red"], "colour"),
    (["--strengths", "contractive=0.1,x"], "are not numbers"),
    (["--strengths", "nope=0.1"], "use KIND=L1,L2"),
    (["-m", "contractive", "--set", "ppo.lam=0.3"], "ppo.lam is set by --member"),
    (["-m", "contractive", "--set", "ppo.regularizer.kind=sa_ppo"], "set by --member"),
    (["-m", "contractive", "--costs", "binance-spot", "--set", "env.commission=0"],
     "leave out one of the two"),
    (["-m", "contractive", "--seeds", "0,0"], "distinct"),
    (["-m", "contractive", "--val-end", "2021-01-11"], "must be in that order"),
    (["-m", "contractive", "--holdout-from", "2021-02-01"], "after --holdout-from"),
    (["-m", "contractive", "--train", "40D"], "before the data's first bar"),
    (["-m", "contractive", "--test", "10X"], "--test '10X'"),
    (["-m", "contractive@0.1", "--seeds", "0-999"], "pass --yes to run them all"),
])
def test_bad_input_is_one_red_line_and_exit_2_and_writes_nothing(cli, tmp_path, args,
                                                                 message):
    res = cli("bakeoff", *OPTIONS, *args, "--out", tmp_path / "out")
    assert res.exit_code == 2, res.stdout + res.stderr
    assert message in one_red_line(res)
    assert not (tmp_path / "out").exists()


# ------------------------------------------------------------------ a real bake-off
@pytest.fixture(scope="module")
def bakeoff(tmp_path_factory):
    from tests._train import tiny_config
    from tradelab.experiments.trading.bakeoff import run_bakeoff

    root = tmp_path_factory.mktemp("bakeoff") / "b"
    config = tiny_config()  # 8 updates an epoch at lr 1e-2: the policies move in 2 epochs
    config["ppo"].update(n_envs=8, ppo_passes=4, lr=1e-2)
    spec = _spec(config=config, members=[m.to_dict() for m in parse_members(
        ["contractive@0.1,1", "contractive:optimizer=sgd@0.3"])])
    summary = run_bakeoff(spec, root, workers=1)
    return spec, root, summary


def _validation(path) -> list[tuple[int, float]]:
    with open(path / "validation.csv", newline="") as fh:
        return [(int(r["epoch"]), float(r["val_pnl"])) for r in csv.DictReader(fh)]


@pytest.mark.slow
def test_the_choice_is_the_best_mean_validation_pnl_of_the_runs(bakeoff):
    spec, root, summary = bakeoff
    runs = root / "selection" / "runs"
    for m in summary["members"]:
        scores = {}
        for lam in m["strengths"]:
            per_seed = [dict(_validation(runs / f"{_slug(m['member'])}_lambda{lam:g}"
                                         f"_seed{s}")) for s in spec.select_seeds]
            for epoch in per_seed[0]:
                scores[lam, epoch] = np.mean([p[epoch] for p in per_seed])
        assert len(set(scores.values())) > 1  # a choice among different scores
        best = max(scores.values())
        first = min((e, lam) for (lam, e), v in scores.items() if v == best)
        assert (m["chosen"]["epochs"], m["chosen"]["lam"]) == first
        assert m["chosen"]["score"] == pytest.approx(best, abs=1e-12)
    cands = pd.read_parquet(root / "bakeoff_candidates.parquet")
    assert len(cands) == sum(len(m["strengths"]) * spec.epochs for m in summary["members"])


def _slug(name: str) -> str:
    from tradelab.experiments.trading.bakeoff_members import Member

    return Member(name, {"kind": "x"}).slug


@pytest.mark.slow
def test_the_validation_pnl_is_the_backtest_of_the_runs_policy(bakeoff):
    """The last row of a selection run's validation.csv is the Eq. 6 PnL of its final
    checkpoint's deterministic policy on the selection panel's test split (the
    validation window), backtested here from the checkpoint alone."""
    from backtests.engine import backtest_panel
    from data_pipeline.panel import load_panel
    from tradelab.policies import agent_positions, load_agent

    spec, root, _ = bakeoff
    panel = load_panel(root / "selection" / "features", "1h", 0)
    for name in ("contractive_lambda0.1_seed1", "contractive_optimizer-sgd_lambda0.3_seed0",
                 "baseline_lambda0_seed0"):
        run = root / "selection" / "runs" / name
        agent, env = load_agent(run / "final.pt")
        part = panel.split("test")
        want = backtest_panel(panel, agent_positions(agent, part, env), "test",
                              env.cost_model).total
        rows = _validation(run)
        assert [e for e, _ in rows] == list(range(1, spec.epochs + 1))
        assert rows[-1][1] == pytest.approx(want, abs=1e-9)


@pytest.mark.slow
def test_report_test_bars_lie_after_the_validation_window(bakeoff):
    from data_pipeline.panel import load_panel

    spec, root, summary = bakeoff
    val_start = pd.Timestamp(spec.val_start, tz="UTC")
    val_end = pd.Timestamp(spec.val_end, tz="UTC")
    sel = load_panel(root / "selection" / "features", "1h", 0)
    ts = pd.to_datetime(sel.split("test").timestamps, utc=True)
    assert ts.min() >= val_start and ts.max() < val_end
    assert pd.to_datetime(sel.split("train").timestamps, utc=True).max() < val_start
    doc = json.loads((root / "bakeoff.json").read_text())
    assert len(summary["folds"]) == 2 and doc["dropped_folds"]
    holdout = pd.Timestamp(spec.holdout_from, tz="UTC")
    for f in summary["folds"]:
        panel = load_panel(root / "report" / "folds" / f["name"] / "features", "1h", 0)
        test = pd.to_datetime(panel.split("test").timestamps, utc=True)
        assert test.min() >= val_end and test.max() < holdout
        # every report run's out-of-sample bars are its fold's test bars
        for run in (root / "report" / "runs").glob(f"{f['name']}_*"):
            port = pd.read_parquet(run / "eval" / "test" / "portfolio.parquet")
            bars = pd.to_datetime(port["timestamp"], utc=True)
            assert bars.min() >= val_end and bars.min() >= pd.Timestamp(
                f["test_start"], tz="UTC") and bars.max() < holdout
    assert "2021-02-20" in doc["holdout"] and doc["last_bar"] < "2021-02-20"


@pytest.mark.slow
def test_report_tables_against_the_runs_files(bakeoff):
    spec, root, summary = bakeoff
    runs = root / "report" / "runs"
    per = {}
    for m in summary["members"]:
        ch = m["chosen"]
        for i, f in enumerate(summary["folds"]):
            vals = []
            for s in spec.seeds:
                name = (f"{f['name']}_{_slug(m['member'])}_lambda{ch['lam']:g}_epochs"
                        f"{ch['epochs']}_seed{s}")
                done = json.loads((runs / name / "done.json").read_text())["result"]
                assert done["epochs"] == ch["epochs"] and done["lam"] == ch["lam"]
                vals.append(done["test_pnl"])
            assert m["folds"][i]["test_pnl"]["mean"] == pytest.approx(np.mean(vals),
                                                                        abs=1e-12)
            per[m["member"], i] = vals
        stitched = [sum(per[m["member"], i][k] for i in range(2)) for k in range(2)]
        assert m["stitched"]["test_pnl"]["mean"] == pytest.approx(np.mean(stitched))
        per[m["member"], "stitched"] = stitched
    for m in summary["members"][1:]:
        for got, (a, b) in ((m["stitched"]["vs_baseline"], ("stitched", "stitched")),
                            (m["folds"][1]["vs_baseline"], (1, 1))):
            want = compare(per["baseline", a], per[m["member"], b])
            for key in ("diff_of_means", "prob_improvement"):
                assert got[key] == pytest.approx(want[key], abs=1e-12)
            for part in ("bootstrap", "prob_improvement_ci"):
                assert (got[part]["low"], got[part]["high"]) == pytest.approx(
                    (want[part]["low"], want[part]["high"]), abs=1e-12)
    # seed by seed: the same seeds' differences
    for m in summary["members"][1:]:
        for got, key in ((m["stitched"]["vs_baseline_paired"], "stitched"),
                         (m["folds"][1]["vs_baseline_paired"], 1)):
            want = compare_paired(dict(enumerate(per["baseline", key])),
                                  dict(enumerate(per[m["member"], key])))
            assert got["mean_diff"] == pytest.approx(want["mean_diff"], abs=1e-12)
            assert got["n"] == 2 and got["n_better"] + got["n_worse"] + got["n_tied"] == 2
            assert (got["bootstrap"]["low"], got["bootstrap"]["high"]) == pytest.approx(
                (want["bootstrap"]["low"], want["bootstrap"]["high"]), abs=1e-12)
    table = pd.read_parquet(root / "bakeoff_runs.parquet")
    assert len(table) == 3 * 2 * 2
    for col in ("member", "lam", "epochs", "fold", "seed", "test_pnl", "train_pnl",
                "test_turnover", "test_flip_rate", "diag_z_abs", "diag_entropy"):
        assert col in table.columns, col
    # every number column has its unit
    units = summary["units"]
    for col in ("val_pnl", "test_pnl", "train_pnl", "lam", "epochs", "grad_ratio",
                "test_turnover", "test_flip_rate", "z_abs", "entropy"):
        assert units[col], col
    for col in table.columns:
        if col.startswith("diag_"):
            assert units[col[len("diag_"):]], col
    md = (root / "bakeoff.md").read_text()
    assert "P(better)" in md and "Units:" in md and summary["holdout"] in md
    assert "paired - baseline" in md and units["paired_diff"] in md
    assert "sum of log returns" in md
    # this tradelab's metrics.csv may not log the gradient ratio: then it says why
    for m in summary["members"]:
        assert (m["grad_ratio"] is None) == ("grad_ratio_missing" in m)
    # the gradient ratio is the runs' metrics.csv column, mean over each run's epochs
    for m in summary["members"]:
        if m["grad_ratio"] is None:
            continue
        ch, means = m["chosen"], []
        for f in summary["folds"]:
            for s in spec.seeds:
                name = (f"{f['name']}_{_slug(m['member'])}_lambda{ch['lam']:g}_epochs"
                        f"{ch['epochs']}_seed{s}")
                with open(runs / name / "metrics.csv", newline="") as fh:
                    vals = [float(r["grad_ratio"]) for r in csv.DictReader(fh)]
                vals = [v for v in vals if math.isfinite(v)]
                if vals:
                    means.append(np.mean(vals))
        if m["label"] == "baseline":                 # no penalty: no ratio
            assert means == [] and m["grad_ratio"]["mean"] is None
        else:
            assert len(means) == 4 and m["grad_ratio"]["mean"] == pytest.approx(
                np.mean(means), rel=1e-9)
    # a diagnostic of the runs' done.json is its column, per run
    for _, row in table.iterrows():
        name = (f"fold{int(row['fold']):02d}_{_slug(row['member'])}_lambda{row['lam']:g}"
                f"_epochs{int(row['epochs'])}_seed{int(row['seed'])}")
        done = json.loads((runs / name / "done.json").read_text())["result"]
        assert row["diag_z_abs"] == pytest.approx(done["diagnostics"]["z_abs"])
        policy = done.get("policy_diagnostics") or {}
        for key in ("ignores_market", "input_sensitivity"):
            if policy.get(key) is not None:
                assert row[f"diag_{key}"] == pytest.approx(policy[key]), key


@pytest.mark.slow
def test_the_page_of_a_bakeoff(bakeoff, tmp_path):
    from dashboards.run_page import build_dashboard

    _, root, summary = bakeoff
    html = build_dashboard(root, tmp_path / "b.html").read_text()
    for title in ("Each member minus the baseline", "Test PnL per fold", "Report",
                  "Diagnostics", "Selection: validation PnL by epoch",
                  "Selection: every candidate"):
        assert title in html, title
    assert "SYNTHETIC" in html and summary["holdout"] in html
    assert "paired - baseline [95%] (seeds +/-/=)" in html        # the report's column
    assert "paired: mean per-seed difference" in html             # the figure's trace


@pytest.mark.slow
def test_rerunning_resumes_and_another_spec_is_refused(bakeoff):
    from tradelab.experiments.trading.bakeoff import run_bakeoff

    spec, root, _ = bakeoff
    finals = sorted(root.glob("*/runs/*/final.pt"))
    assert len(finals) == 4 * 2 + 3 * 2 * 2
    before = {p: p.stat().st_mtime_ns for p in finals}
    run_bakeoff(spec, root, workers=1)
    assert {p: p.stat().st_mtime_ns for p in finals} == before
    with pytest.raises(ConfigError, match="different spec"):
        run_bakeoff(BakeoffSpec(**{**spec.to_dict(), "seeds": [0, 1, 2]}), root, workers=1)


@pytest.mark.slow
def test_a_resumed_selection_run_logs_what_an_uninterrupted_one_does(bakeoff, tmp_path):
    """A selection run stopped after epoch 2 that had logged a validation row past its
    checkpoint (a kill between the two) resumes to epoch 3 with the rows of a run that
    was never stopped."""
    from tradelab.experiments.trading.bakeoff_selection import read_validation, select_run

    spec, root, _ = bakeoff
    kwargs = {"config": json.loads((root / "selection" / "runs" /
                                    "contractive_lambda0.1_seed0" / "config.json"
                                    ).read_text()),
              "data": {"kind": "features", "preset": "tiny", "seed": 0, "signal": None,
                       "features": str((root / "selection" / "features").resolve()),
                       "timeframe": "1h"}, "lam": 0.1, "seed": 0, "every": 1}
    kwargs["config"].pop("backend", None)
    whole = select_run(tmp_path / "whole", epochs=3, **kwargs)
    select_run(tmp_path / "cut", epochs=2, **kwargs)
    with open(tmp_path / "cut" / "validation.csv", "a") as fh:
        fh.write("3,999.0\n")                      # logged by a run killed after epoch 3
    resumed = select_run(tmp_path / "cut", epochs=3, **kwargs)
    assert read_validation(tmp_path / "cut") == read_validation(tmp_path / "whole")
    assert [e for e, _ in read_validation(tmp_path / "whole")] == [1, 2, 3]
    assert resumed["validation"] == whole["validation"]


@pytest.mark.slow
def test_costs_train_and_evaluate_every_run_under_the_preset(cli, tmp_path):
    from tests._train import write_small_toml

    config = write_small_toml(tmp_path / "small.toml")
    out = tmp_path / "spot"
    res = cli("bakeoff", *OPTIONS, "--config", config, "-m", "contractive@0.1",
              "--select-seeds", "0", "--seeds", "0", "--folds", "1", "--epochs", "1",
              "--costs", "binance-spot", "--workers", "1", "--out", out)
    assert res.exit_code == 0, res.stderr
    for run in [*out.glob("selection/runs/*"), *out.glob("report/runs/*")]:
        env = json.loads((run / "config.json").read_text())["env"]
        assert (env["commission"], env["range_spread"]) == (0.001, 0.02), run
    summary = json.loads((out / "bakeoff_summary.json").read_text())
    assert "commission 0.001, range spread 0.02" in summary["units"]["test_pnl"]
    assert "bake-off: out-of-sample test PnL" in res.stdout
