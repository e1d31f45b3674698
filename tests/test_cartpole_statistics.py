"""CartPole statistics per arm (tradelab/experiments/cartpole/statistics.py) and the
grid over regularizers (--regularizers, --set ppo.regularizer.KEY=VALUE): the statistics
against independent computations (scipy's trapezoid and Welch test, P(better) counted
pair by pair), the arms a grid of regularizers lays out, and a tiny grid through the CLI
whose regularized member trains as its run alone."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import integrate
from scipy import stats as sps

from data_pipeline.errors import ConfigError
from strategies.config import RegularizerConfig
from tradelab.experiments.cartpole.experiment import CartPoleGrid, job_name
from tradelab.experiments.cartpole.protocol import load_protocol
from tradelab.experiments.cartpole.statistics import (
    STATISTICS,
    arm_statistics,
    compare_arms,
    curve_statistics,
    write_statistics,
)
from tradelab.experiments.cartpole.table_two import compare, summarize

STEPS = [10_240, 20_224, 30_208, 40_192, 50_176, 60_160]


def test_curve_statistics_equal_their_definitions():
    rng = np.random.default_rng(3)
    for k in (1, 2, 3, 6):
        steps = np.cumsum(rng.integers(100, 5000, k))
        scores = rng.uniform(0, 500, k)
        got = curve_statistics(steps, scores)
        assert got["final"] == scores[-1] and got["best"] == scores.max()
        assert got["last3"] == pytest.approx(np.mean(scores[-3:]))
        if k == 1:
            assert got["auc"] == scores[0]
        else:
            area = integrate.trapezoid(scores, steps)
            assert got["auc"] == pytest.approx(area / (steps[-1] - steps[0]))
    # In reward units: a flat curve's area is its level, a straight line's its midpoint.
    assert curve_statistics(STEPS, [321.0] * 6)["auc"] == pytest.approx(321.0)
    line = np.linspace(0, 500, 6)
    assert curve_statistics(np.linspace(0, 1e5, 6), line)["auc"] == pytest.approx(250.0)
    # Unequal spacing weighs each score by the steps around it.
    assert curve_statistics([0, 10, 100], [0, 100, 100])["auc"] == pytest.approx(
        ((0 + 100) / 2 * 10 + 100 * 90) / 100)
    with pytest.raises(ValueError, match="must increase"):
        curve_statistics([10, 10], [1, 2])
    with pytest.raises(ValueError, match="K >= 1"):
        curve_statistics([], [])


def _result(seed, lam, curve, method=None, protocol="zoo-ppo", env="CartPole-v1",
            noise=False):
    """A run result as run_cartpole writes it, with the fields the statistics read;
    noisy runs are evaluated on both envs (the clean curve 10 points higher)."""
    envs = {"noisy": 0.0, "clean": 10.0} if noise else {"clean": 0.0}
    evals = [{"epoch": i + 1, "env_steps": s, "train_seconds": 1.0 + i, "eval_env": name,
              "mean": min(500.0, v + shift), "std": 0.0, "min": 0.0, "max": 500.0}
             for i, (s, v) in enumerate(zip(STEPS, curve, strict=True))
             for name, shift in envs.items()]
    by_env = {name: {"final_score": min(500.0, curve[-1] + shift), "time_to_475_s": None,
                     "steps_to_475": None, "final_std": 0.0, "best_score": 0.0}
              for name, shift in envs.items()}
    return {"env": env, "protocol": protocol, "method": method or (
        "baseline" if lam == 0 else "contractive"), "lam": lam, "seed": seed,
        "noise": noise, "by_eval_env": by_env, "evals": evals, "train_seconds": 10.0,
        **by_env["noisy" if noise else "clean"]}


def _curves(rng, n, level):
    return [np.clip(level + rng.normal(0, 80, len(STEPS)).cumsum() / 3, 0, 500).tolist()
            for _ in range(n)]


def test_arms_their_statistics_and_comparisons_against_independent_maths(tmp_path):
    rng = np.random.default_rng(0)
    base, contr, wd = _curves(rng, 20, 250), _curves(rng, 20, 320), _curves(rng, 19, 240)
    results = ([_result(s, 0.0, c) for s, c in enumerate(base)]
               + [_result(s, 0.3, c) for s, c in enumerate(contr)]
               + [_result(s, 0.3, c, method="weight_decay") for s, c in enumerate(wd)])
    arms = arm_statistics(reversed(results))  # order of the results does not matter
    assert [(a.method, a.lam, len(a.seeds)) for a in arms] == [
        ("baseline", 0.0, 20), ("contractive", 0.3, 20), ("weight_decay", 0.3, 19)]
    b, c, w = arms
    assert b.seeds == tuple(range(20))
    for arm, curves in ((b, base), (c, contr), (w, wd)):
        for name in STATISTICS:
            want = [curve_statistics(STEPS, cv)[name] for cv in curves]
            assert arm.per_seed[name] == pytest.approx(want)
            assert arm.summary[name]["mean"] == pytest.approx(np.mean(want))
            assert arm.summary[name]["std"] == pytest.approx(np.std(want, ddof=1))
    # the final statistic is Table II's number (its std there has ddof 0)
    (row_b, row_c, row_w) = summarize(results)
    assert row_c.mean == pytest.approx(c.summary["final"]["mean"])
    assert row_c.std == pytest.approx(np.std(c.per_seed["final"]))
    assert [x.method for x in compare([row_b, row_c, row_w])] == ["contractive",
                                                                 "weight_decay"]

    comps = compare_arms(arms)
    assert [(x.method, x.n_baseline, x.n_arm) for x in comps] == [
        ("contractive", 20, 20), ("weight_decay", 20, 19)]
    for comp, arm in zip(comps, (c, w), strict=True):
        for name in STATISTICS:
            got = comp.by_statistic[name]
            xb, xa = np.array(b.per_seed[name]), np.array(arm.per_seed[name])
            assert got["diff_of_means"] == pytest.approx(xa.mean() - xb.mean())
            welch = sps.ttest_ind(xa, xb, equal_var=False)
            assert got["welch"]["p_value"] == pytest.approx(welch.pvalue)
            better = sum(1.0 if ya > yb else 0.5 if ya == yb else 0.0
                         for ya in xa for yb in xb) / (len(xa) * len(xb))
            assert got["prob_improvement"] == pytest.approx(better)
            lo, hi = got["bootstrap"]["low"], got["bootstrap"]["high"]
            assert lo < got["diff_of_means"] < hi
            assert got["prob_improvement_ci"]["low"] <= better <= \
                got["prob_improvement_ci"]["high"]

    write_statistics(tmp_path, results)
    saved = json.loads((tmp_path / "statistics.json").read_text())
    assert [a["method"] for a in saved["arms"]] == ["baseline", "contractive",
                                                    "weight_decay"]
    assert saved["comparisons"][0]["by_statistic"]["auc"]["diff_of_means"] == \
        pytest.approx(comps[0].by_statistic["auc"]["diff_of_means"])
    md = (tmp_path / "statistics.md").read_text()
    assert "reward units" in md and "ddof 1" in md
    assert md.count("| zoo-ppo |") == 3 + 2 * len(STATISTICS)  # arms, then comparisons
    auc = comps[1].by_statistic["auc"]
    assert (f"| weight_decay | 0.3 | 20 / 19 | {STATISTICS['auc']} "
            f"| {auc['diff_of_means']:+.0f} |") in md


def test_noisy_runs_are_two_arms_and_arms_pair_only_with_their_own_baseline():
    rng = np.random.default_rng(1)
    results = ([_result(s, 0.0, c, noise=True) for s, c in enumerate(_curves(rng, 3, 200))]
               + [_result(s, 0.3, c, noise=True) for s, c in enumerate(_curves(rng, 3, 200))]
               + [_result(s, 0.3, c, env="CartPoleNoVel")
                  for s, c in enumerate(_curves(rng, 3, 200))]
               + [_result(s, 0.0, c, method="sb3-contrib", protocol="zoo", noise=True)
                  for s, c in enumerate(_curves(rng, 2, 200))])
    arms = arm_statistics(results)
    keys = [(a.env, a.protocol, a.eval_env, a.method) for a in arms]
    assert keys == [("CartPole-v1", "zoo", "noisy", "sb3-contrib"),
                    ("CartPole-v1", "zoo", "clean", "sb3-contrib"),
                    ("CartPole-v1", "zoo-ppo", "noisy", "baseline"),
                    ("CartPole-v1", "zoo-ppo", "noisy", "contractive"),
                    ("CartPole-v1", "zoo-ppo", "clean", "baseline"),
                    ("CartPole-v1", "zoo-ppo", "clean", "contractive"),
                    ("CartPoleNoVel", "zoo-ppo", "clean", "contractive")]
    noisy_b, clean_b = arms[2], arms[4]
    assert np.subtract(clean_b.per_seed["best"], noisy_b.per_seed["best"]) == \
        pytest.approx(10.0, abs=10.0)  # the clean curve is 10 higher, capped at 500
    # the NoVel arm has no baseline and sb3-contrib is a reference: neither is compared
    assert [(c.eval_env, c.method) for c in compare_arms(arms)] == [
        ("noisy", "contractive"), ("clean", "contractive")]


# --------------------------------------------------------------------------- the grid
def test_a_grid_over_regularizers_runs_lambda_zero_once_and_names_each_kind(tmp_path):
    zoo_ppo = load_protocol("zoo-ppo")
    sgd = RegularizerConfig(optimizer="sgd")
    grid = CartPoleGrid(tmp_path, [zoo_ppo], [False], [0.0, 0.3], [0, 1],
                        regularizers=[RegularizerConfig(), sgd,
                                      RegularizerConfig(kind="weight_decay")])
    names = [j.name for j in grid.run_order()]
    assert names == [f"CartPole-v1_zoo-ppo_clean{reg}_lam{lam}_seed{s}" for s in (0, 1)
                     for lam, reg in (("0", ""), ("0.3", ""),
                                      ("0.3", "_contractive-optimizer-sgd"),
                                      ("0.3", "_weight_decay"))]
    assert grid.n_runs() == len(names) == 8
    jobs = {j.name: j for j in grid.jobs()}
    # the default regularizer is not written into the job: earlier grids' folders resume
    assert "regularizer" not in jobs["CartPole-v1_zoo-ppo_clean_lam0.3_seed0"].kwargs
    assert "regularizer" not in jobs["CartPole-v1_zoo-ppo_clean_lam0_seed0"].kwargs
    kw = jobs["CartPole-v1_zoo-ppo_clean_contractive-optimizer-sgd_lam0.3_seed1"].kwargs
    assert RegularizerConfig.from_table(kw["regularizer"]) == sgd
    assert kw["protocol"] == zoo_ppo.to_dict()  # the protocol's record is unchanged
    # a protocol whose own regularizer is not the default: its lambda-0 run is the baseline
    own = zoo_ppo.with_settings({"ppo": {"regularizer": {"kind": "weight_decay"}}})
    grid = CartPoleGrid(tmp_path, [own], [False], [0.0, 0.3], [4])
    (base, wd) = grid.jobs()
    assert base.name == "CartPole-v1_zoo-ppo_clean_lam0_seed4"
    assert RegularizerConfig.from_table(base.kwargs["regularizer"]) == RegularizerConfig()
    assert wd.name == "CartPole-v1_zoo-ppo_clean_weight_decay_lam0.3_seed4"
    assert "regularizer" not in wd.kwargs
    assert own.ppo_config(0.3, 4).regularizer.kind == "weight_decay"
    assert job_name("CartPole-v1", True, 0.1, 2, "paper", RegularizerConfig()) == \
        "CartPole-v1_paper_noise_lam0.1_seed2"
    with pytest.raises(ConfigError, match="must be distinct"):
        CartPoleGrid(tmp_path, [zoo_ppo], [False], [0.3], [0], regularizers=[sgd, sgd])


def test_regularizer_options_parse_labels_and_set_keys():
    from tradelab.commands.cartpole import _grid, parse_regularizer, split_regularizers

    assert split_regularizers("weight_decay, contractive(target=z,norm=squared)") == [
        "weight_decay", "contractive(target=z,norm=squared)"]
    label = RegularizerConfig(kind="sa_ppo", sigma=0.2, pgd_steps=3).label
    assert parse_regularizer(label) == RegularizerConfig(kind="sa_ppo", sigma=0.2,
                                                         pgd_steps=3)
    assert parse_regularizer("contractive", {"optimizer": "adam", "lr": 1e-4}) == \
        RegularizerConfig(optimizer="adam", lr=1e-4)

    def grid(*sets, regularizers=""):
        return _grid("zoo-ppo", False, "0,0.3", "0-1", "", list(sets), False, 1, None,
                     False, True, regularizers)

    plain = grid()
    assert plain.regularizers == [] and plain.n_runs() == 4
    one = grid("ppo.regularizer.optimizer=sgd", "run.timesteps=2048")
    assert one.regularizers == [RegularizerConfig(optimizer="sgd")]
    assert one.protocols[0].ppo == plain.protocols[0].ppo  # not a protocol setting
    assert one.protocols[0].run.timesteps == 2048
    two = grid("ppo.regularizer.lr=0.01",
               regularizers="contractive(optimizer=sgd),contractive(optimizer=adam)")
    assert two.regularizers == [RegularizerConfig(optimizer=o, lr=0.01)
                                for o in ("sgd", "adam")]
    assert two.n_runs() == 2 * 3


@pytest.mark.parametrize("args,msg", [
    (("--regularizers", "nope"), "--regularizers item 'nope': ppo.regularizer.kind 'nope'"),
    (("--regularizers", "contractive(target=z"), "brackets balanced"),
    (("--regularizers", "weight_decay,,input_noise"), "no empty item"),
    (("--regularizers", "contractive(bogus=1)"), "unknown key(s) ['bogus']"),
    (("--regularizers", "contractive(coef=0.3)"), "coef is ppo.lam, set by --lambdas"),
    (("--regularizers", "weight_decay,weight_decay"), "must be distinct"),
    (("--set", "ppo.regularizer.kind=nope"), "ppo.regularizer.kind 'nope' unknown"),
    (("--set", "ppo.regularizer.coef=0.3"), "ppo.lam is set by --lambdas"),
    (("--set", "ppo.regularizer.bogus=1"), "[ppo.regularizer] has no key 'bogus'"),
])
def test_bad_regularizer_options_exit_2_naming_them(cli, tmp_path, args, msg):
    res = cli("cartpole", "--protocol", "zoo-ppo", "--no-noise", *args, "--out",
              tmp_path / "x")
    assert res.exit_code == 2 and msg in res.stderr, res.stderr
    assert not (tmp_path / "x").exists()


def test_a_population_member_trains_with_its_own_regularizer(tmp_path):
    """In one population, the member whose regularizer is the paper's penalty stepped by
    plain SGD gets it (the reference backend; the losses and penalties of its run alone),
    the other member the paper's reading in J."""
    from tradelab.experiments.cartpole.grid import run_cartpole
    from tradelab.experiments.cartpole.population import train_cartpole_population

    # the paper protocol: its constant lr trains in one rollout (a linear schedule's last
    # update, as sb3's, has lr 0)
    short = {"timesteps": 256, "eval_every": 256, "eval_episodes": 2,
             "protocol": load_protocol("paper")}
    members = [{"lam": 0.3, "seed": 2},
               {"lam": 0.3, "seed": 2, "regularizer": {"optimizer": "sgd"}}]
    dirs = [tmp_path / "paper", tmp_path / "sgd"]
    pop = train_cartpole_population(dirs, members, **short)
    assert [r["method"] for r in pop] == ["contractive", "contractive(optimizer=sgd)"]
    assert pop[1]["backend"]["name"] == "reference"
    assert "contractive(optimizer=sgd)" in pop[1]["backend"]["reason"]
    alone = run_cartpole(tmp_path / "alone", 0.3, 2, regularizer={"optimizer": "sgd"},
                         **short)
    assert alone["evals"][0]["mean"] == pop[1]["evals"][0]["mean"]
    assert alone["backend"] == pop[1]["backend"]
    rows = {d.name: (d / "metrics.csv").read_text().splitlines()
            for d in (*dirs, tmp_path / "alone")}
    head = rows["sgd"][0].split(",")
    keep = [i for i, k in enumerate(head) if not k.endswith("_seconds")  # means over the
            and k not in ("rollout_entropy", "z_abs_mean")]  # population's buffer
    assert head[keep[-1]] == "clip_eps" and float(rows["sgd"][1].split(",")[keep[-2]]) > 0

    def values(name):
        return [[line.split(",")[i] for i in keep] for line in rows[name][1:]]

    assert values("sgd") == values("alone") != values("paper")


@pytest.mark.slow
def test_a_regularized_member_trains_as_its_run_alone_through_the_cli(cli, tmp_path):
    """A tiny grid of the zoo-ppo protocol over two regularizers (the paper's Eq. 4 and
    the same penalty stepped by plain SGD), as one population: the SGD member runs on the
    reference backend, its folder and numbers are its run alone's, and its weights are
    not the paper-reading member's; statistics.md has an arm per regularizer."""
    import torch

    from strategies.ppo import RecurrentPPO
    from tradelab.experiments.cartpole.grid import run_cartpole

    out = tmp_path / "grid"
    res = cli("cartpole", "--protocol", "zoo-ppo", "--no-noise", "--lambdas", "0,0.3",
              "--seeds", "1", "--regularizers", "contractive,contractive(optimizer=sgd)",
              "--set", "run.timesteps=512", "--set", "run.eval_every=256", "--set",
              "run.eval_episodes=2", "--workers", "1", "--out", out)
    assert res.exit_code == 0, res.stderr
    assert "1 populations of 3 members" in res.stderr
    sgd_name = "CartPole-v1_zoo-ppo_clean_contractive-optimizer-sgd_lam0.3_seed1"
    assert sorted(p.name for p in (out / "jobs").iterdir()) == sorted([
        "CartPole-v1_zoo-ppo_clean_lam0_seed1", "CartPole-v1_zoo-ppo_clean_lam0.3_seed1",
        sgd_name])
    done = json.loads((out / "jobs" / sgd_name / "done.json").read_text())["result"]
    assert done["method"] == done["regularizer"] == "contractive(optimizer=sgd)"
    assert done["backend"]["name"] == "reference"
    assert "contractive(optimizer=sgd)" in done["backend"]["reason"]
    alone = run_cartpole(tmp_path / "alone", 0.3, 1, protocol=load_protocol("zoo-ppo"),
                         timesteps=512, eval_every=256, eval_episodes=2,
                         regularizer={"optimizer": "sgd"})
    assert [{k: v for k, v in e.items() if k != "train_seconds"} for e in alone["evals"]] \
        == [{k: v for k, v in e.items() if k != "train_seconds"} for e in done["evals"]]
    weights = {n: RecurrentPPO.load(d / "final.pt").actor.state_dict() for n, d in (
        ("sgd", out / "jobs" / sgd_name), ("alone", tmp_path / "alone"),
        ("paper", out / "jobs" / "CartPole-v1_zoo-ppo_clean_lam0.3_seed1"))}
    for k, v in weights["sgd"].items():
        assert torch.equal(v, weights["alone"][k]), k
    assert any(not torch.equal(v, weights["paper"][k]) for k, v in weights["sgd"].items())
    saved = json.loads((out / "statistics.json").read_text())
    assert [a["method"] for a in saved["arms"]] == ["baseline", "contractive",
                                                    "contractive(optimizer=sgd)"]
    assert [c["method"] for c in saved["comparisons"]] == ["contractive",
                                                           "contractive(optimizer=sgd)"]
    assert "arm − baseline" in res.stdout
    config = json.loads((out / "config.json").read_text())
    assert config["regularizers"] == ["contractive", "contractive(optimizer=sgd)"]
