"""The CartPole experiment (paper Table II): evaluation, table maths, the grid CLI.

The learning test itself is tests/test_ppo.py::test_cartpole_learns."""

from __future__ import annotations

import csv
import json

import gymnasium as gym
import numpy as np
import pytest
import torch

from backtests.stats import bootstrap_diff
from strategies.backend import select
from tradelab.experiments.cartpole.env import BatchedCartPole, CartPoleConfig
from tradelab.experiments.cartpole.grid import (
    actor_policy,
    evaluate_actor,
    evaluate_policy,
    evaluate_saved,
    paper_ppo_config,
    run_cartpole,
)
from tradelab.experiments.cartpole.table_two import compare, summarize, table_markdown


def _angle_policy(obs: np.ndarray, start: np.ndarray) -> np.ndarray:
    """Push towards the side the pole leans to: balances for tens to hundreds of steps."""
    return (obs[:, 2] + 0.05 * obs[:, 1] > 0).astype(np.int64)


def _start_states(n: int, config: CartPoleConfig, seed: int) -> np.ndarray:
    env = BatchedCartPole(n, config, seed=seed)
    env.reset(seed=seed)
    return env.state.copy()


def _gym_returns(step_fn, starts: np.ndarray, max_steps: int = 500) -> np.ndarray:
    """One gymnasium CartPole-v1 episode per start state, stepped one env at a time."""
    out = []
    for s in starts:
        env = gym.make("CartPole-v1", max_episode_steps=max_steps)
        env.reset(seed=0)
        env.unwrapped.state = s.copy()
        obs, total, done, first = np.asarray(s, dtype=np.float32), 0.0, False, True
        step = step_fn()
        while not done:
            obs, reward, term, trunc, _ = env.step(int(step(obs, first)))
            total += reward
            done, first = term or trunc, False
        out.append(total)
    return np.array(out)


def test_batched_eval_equals_gymnasium_loop_for_a_fixed_policy():
    cfg = CartPoleConfig()
    got = evaluate_policy(_angle_policy, cfg, episodes=10, seed=5)
    ref = _gym_returns(lambda: (lambda o, first: _angle_policy(o[None], None)[0]),
                       _start_states(10, cfg, 5))
    np.testing.assert_array_equal(got, ref)
    assert len(set(got)) > 3 and got.min() >= 9  # varied lengths: a discriminating check
    # Only each env's first episode counts: a policy that falls in ~10 steps scores ~10,
    # not 500 steps' worth of auto-reset episodes; truncation caps at max_episode_steps.
    right = evaluate_policy(lambda o, s: np.ones(len(o), np.int64), cfg, 10, 5)
    assert right.max() < 20
    capped = evaluate_policy(_angle_policy, CartPoleConfig(max_episode_steps=30), 10, 5)
    np.testing.assert_array_equal(capped, np.minimum(ref, 30))


def test_actor_eval_is_deterministic_batched_and_matches_a_single_env_loop():
    from strategies.networks import NetConfig, build_actor_critic

    torch.manual_seed(3)
    actor, _ = build_actor_critic(NetConfig.cartpole(4), 2)
    with torch.no_grad():  # a policy that reacts to the angle, so episodes vary
        actor.head[1].weight.add_(torch.randn_like(actor.head[1].weight))
    cfg = CartPoleConfig()
    got = evaluate_actor(actor, cfg, episodes=6, seed=11)
    np.testing.assert_array_equal(got, evaluate_actor(actor, cfg, episodes=6, seed=11))

    def single():
        state = [actor.initial_state(1)]

        def step(obs, first):
            with torch.no_grad():
                logits, _, state[0] = actor.forward_step(
                    torch.as_tensor(obs[None]), None, state[0], torch.tensor([first]))
            return int(logits.argmax())
        return step

    np.testing.assert_array_equal(got, _gym_returns(single, _start_states(6, cfg, 11)))
    # Noisy evaluation is seeded: same seed -> same scores.
    noisy = CartPoleConfig(noise=True)
    a = evaluate_policy(actor_policy(actor), noisy, 6, 11)
    np.testing.assert_array_equal(a, evaluate_policy(actor_policy(actor), noisy, 6, 11))


def _run(method_lam, noise, seed, final, t475=None, env="CartPole-v1", train=10.0,
         protocol="paper", clean=None, method=None):
    """A run result as run_cartpole returns it (only what the table reads); ``clean``: the
    final score of a noisy run on the clean env (default: the same as ``final``)."""
    own = {"final_score": final, "time_to_475_s": t475,
           "steps_to_475": None if t475 is None else 1000 * t475}
    by_env = {"noisy": own, "clean": {**own, "final_score": final if clean is None
                                      else clean}} if noise else {"clean": own}
    return {"env": env, "protocol": protocol,
            "method": method or ("baseline" if method_lam == 0 else "contractive"),
            "lam": method_lam, "noise": noise, "seed": seed, **own, "by_eval_env": by_env,
            "train_seconds": train, "evals": []}


def test_table_ii_maths_on_known_numbers():
    runs = [_run(0.0, False, 0, 500.0, 40.0), _run(0.0, False, 1, 400.0),
            _run(0.0, False, 2, 450.0, 60.0, train=20.0),
            _run(0.3, False, 0, 500.0, 30.0), _run(0.3, False, 1, 500.0, 50.0),
            _run(0.3, True, 0, 480.0, 70.0, clean=500.0), _run(0.3, True, 1, 470.0,
                                                               clean=300.0),
            _run(0.0, True, 0, 100.0, clean=200.0), _run(0.0, True, 1, 300.0, clean=400.0),
            _run(0.0, False, 0, 123.0, env="CartPoleNoVel"),
            _run(0.0, True, 3, 490.0, 80.0, protocol="zoo", method="sb3-contrib"),
            _run(0.3, False, 0, 480.0, protocol="zoo"), _run(0.0, False, 0, 100.0,
                                                             protocol="zoo")]
    rows = summarize(runs)
    assert [(r.env, r.protocol, r.noise, r.eval_env, r.method) for r in rows] == [
        ("CartPole-v1", "paper", False, "clean", "baseline"),
        ("CartPole-v1", "paper", False, "clean", "contractive"),
        ("CartPole-v1", "paper", True, "noisy", "baseline"),
        ("CartPole-v1", "paper", True, "noisy", "contractive"),
        ("CartPole-v1", "paper", True, "clean", "baseline"),
        ("CartPole-v1", "paper", True, "clean", "contractive"),
        ("CartPole-v1", "zoo", False, "clean", "baseline"),
        ("CartPole-v1", "zoo", False, "clean", "contractive"),
        ("CartPole-v1", "zoo", True, "noisy", "sb3-contrib"),
        ("CartPole-v1", "zoo", True, "clean", "sb3-contrib"),
        ("CartPoleNoVel", "paper", False, "clean", "baseline")]
    base, contr, nb, nc, cb, cc = rows[:6]
    # 500, 400, 450: mean 450, population std sqrt((50^2 + 50^2 + 0) / 3) = 40.82
    assert base.mean == pytest.approx(450.0) and base.std == pytest.approx(40.8248, abs=1e-4)
    assert base.seeds == 3 and base.reached == 2 and base.final_475 == 1
    assert base.finals == (500.0, 400.0, 450.0) and base.seed_list == (0, 1, 2)
    assert base.time_to_475_s == pytest.approx(50.0) and base.steps_to_475 == pytest.approx(5e4)
    assert base.train_seconds == pytest.approx(40.0 / 3)
    assert (contr.mean, contr.std, contr.reached, contr.final_475) == (500.0, 0.0, 2, 2)
    assert (nc.mean, nc.std, nc.time_to_475_s, nc.final_475) == (475.0, 5.0, 70.0, 1)
    assert (cc.mean, cc.final_475, cb.mean) == (400.0, 1, 300.0)  # the clean reading
    # The paper's noisy rows stand next to both readings.
    assert (nb.paper_mean, cb.paper_mean, nc.paper_mean, cc.paper_mean) == (469, 469, 489, 489)
    assert (base.paper_mean, contr.paper_mean) == (453.0, 500.0)
    assert rows[8].paper_mean is None and rows[10].paper_mean is None
    assert rows[10].time_to_475_s is None

    comps = compare(rows)
    assert [(c.protocol, c.noise, c.eval_env) for c in comps] == [
        ("paper", False, "clean"), ("paper", True, "noisy"), ("paper", True, "clean"),
        ("zoo", False, "clean")]  # no sb3 comparison, no group without a baseline
    c = comps[2]  # clean reading: contractive (500, 300) vs baseline (200, 400)
    assert c.diff == pytest.approx(100.0)
    boot = bootstrap_diff([200.0, 400.0], [500.0, 300.0])
    assert (c.low, c.high) == (boot["low"], boot["high"]) and c.low < 100 < c.high
    from scipy import stats

    assert c.p_value == pytest.approx(stats.ttest_ind([500, 300], [200, 400],
                                                      equal_var=False).pvalue)
    assert comps[3].p_value is None and comps[3].low == comps[3].high == 380.0  # one seed
    md = table_markdown(rows, comps)
    assert ("| CartPole-v1 | paper | no | clean | baseline | 0 | 3 | 450 ± 41 | 453 ± 42 "
            "| 1/3 | 2/3 | 50,000 | 13 |") in md
    assert "| CartPole-v1 | paper | yes | clean | contractive | 0.3 | +100 |" in md
    assert "| CartPoleNoVel | paper | no | clean | baseline | 0 | 1 | 123 ± 0 | - | 0/1 |" in md


def test_paper_config_batch_256_is_one_minibatch_of_the_whole_rollout():
    cfg = paper_ppo_config(0.3, seed=1)
    assert cfg.n_envs * cfg.rollout_len == 256 and cfg.minibatch_envs == cfg.n_envs
    assert cfg.epochs * 256 >= 100_000 > (cfg.epochs - 1) * 256  # sb3's stopping rule
    assert (cfg.ppo_passes, cfg.lr, cfg.gamma, cfg.gae_lambda, cfg.c1, cfg.c2) == (
        20, 1e-3, 0.98, 0.8, 0.5, 0.0)
    assert not cfg.reset_each_epoch and cfg.optimizer == "adam"
    assert (cfg.lr_schedule, cfg.clip_schedule) == ("constant", "constant")


GRID = ("cartpole", "--protocol", "paper", "--no-noise", "--lambdas", "0,0.3", "--seeds",
        "0-1", "--set", "run.timesteps=1024", "--set", "run.eval_every=512", "--workers", "2")


def _result(out, name):
    return json.loads((out / "jobs" / name / "done.json").read_text())["result"]


def _metrics(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.mark.slow
def test_tiny_grid_through_the_cli_writes_everything_and_resumes(cli, tmp_path):
    out = tmp_path / "grid"
    res = cli(*GRID, "--out", out)
    assert res.exit_code == 0, res.stderr
    for name in ("summary.md", "summary.json", "comparisons.json", "evals.csv",
                 "evals.json", "config.json", "provenance.json", "statistics.md",
                 "statistics.json"):
        assert (out / name).exists(), name
    jobs = sorted(p.name for p in (out / "jobs").iterdir())
    assert jobs == ["CartPole-v1_paper_clean_lam0.3_seed0", "CartPole-v1_paper_clean_lam0.3_seed1",
                    "CartPole-v1_paper_clean_lam0_seed0", "CartPole-v1_paper_clean_lam0_seed1"]
    results = {j: _result(out, j) for j in jobs}
    for j, r in results.items():  # evaluations after 512 and 1024 steps (4 rollouts of 256)
        assert [e["env_steps"] for e in r["evals"]] == [512, 1024]
        assert {e["eval_env"] for e in r["evals"]} == {"clean"}
        assert r["final_score"] == r["evals"][-1]["mean"] and r["torch_threads"] == 1
        assert len(_metrics(out / "jobs" / j / "metrics.csv")) == 4
        # The checkpoint evaluates to the final score (no normalisation in this protocol).
        assert not (out / "jobs" / j / "normalizer.json").exists()
        saved = evaluate_saved(out / "jobs" / j, noise=False, seed=10_000 + r["seed"])
        assert saved.mean() == r["final_score"]
    summary = json.loads((out / "summary.json").read_text())
    contr = [s for s in summary if s["lam"] == 0.3][0]
    finals = [results[f"CartPole-v1_paper_clean_lam0.3_seed{s}"]["final_score"] for s in (0, 1)]
    assert contr["mean"] == pytest.approx(np.mean(finals))
    assert contr["std"] == pytest.approx(abs(finals[0] - finals[1]) / 2)
    assert contr["final_475"] == sum(f >= 475 for f in finals)
    base_finals = [results[f"CartPole-v1_paper_clean_lam0_seed{s}"]["final_score"]
                   for s in (0, 1)]
    (comp,) = json.loads((out / "comparisons.json").read_text())
    assert comp["diff"] == pytest.approx(np.mean(finals) - np.mean(base_finals))
    boot = bootstrap_diff(base_finals, finals)
    assert (comp["low"], comp["high"]) == (boot["low"], boot["high"])
    assert len(json.loads((out / "evals.json").read_text())) == 8
    assert "baseline" in res.stdout and "453 ± 42" in res.stdout
    assert "method − baseline" in res.stdout and "arm − baseline" in res.stdout
    prov = json.loads((out / "provenance.json").read_text())
    assert prov["git_commit"]
    ran = select("auto").record()  # the paper protocol's backend, as its runs resolve it
    assert prov["backend"] == ran and json.loads((out / "config.json").read_text())[
        "backend"] == ran
    assert all(r["backend"] == ran for r in results.values())  # each run's own record
    label = ran["name"] + (f" ({ran['variant']})" if ran["variant"] else "")
    assert f"backend {label}: {ran['reason']}" in res.stderr

    stamps = {j: (out / "jobs" / j / "done.json").stat().st_mtime_ns for j in jobs}
    again = cli(*GRID, "--out", out)
    assert again.exit_code == 0 and "4 already done" in again.stderr
    assert {j: (out / "jobs" / j / "done.json").stat().st_mtime_ns for j in jobs} == stamps
    # Other settings in the same folder are refused (finished runs would be mixed in).
    bad = cli(*GRID[:-4], "--set", "run.timesteps=2048", "--out", out)
    assert bad.exit_code == 2 and "use another --out" in bad.stderr
    assert "run.timesteps" in bad.stderr

    # Determinism: the same run in this process gives the worker's numbers.
    one = cli("cartpole", "--protocol", "paper", "--no-noise", "--lambdas", "0.3", "--seeds",
              "1", "--set", "run.timesteps=1024", "--set", "run.eval_every=512", "--workers",
              "1", "--out", tmp_path / "one")
    assert one.exit_code == 0, one.stderr
    solo = _result(tmp_path / "one", "CartPole-v1_paper_clean_lam0.3_seed1")
    def scores(evals):  # everything but the wall time
        return [{k: v for k, v in e.items() if k != "train_seconds"} for e in evals]

    assert scores(solo["evals"]) == scores(
        results["CartPole-v1_paper_clean_lam0.3_seed1"]["evals"])
    m_solo = _metrics(tmp_path / "one" / "jobs" / "CartPole-v1_paper_clean_lam0.3_seed1"
                      / "metrics.csv")
    m_grid = _metrics(out / "jobs" / "CartPole-v1_paper_clean_lam0.3_seed1" / "metrics.csv")
    assert [r["loss"] for r in m_solo] == [r["loss"] for r in m_grid]


@pytest.mark.slow
def test_zoo_protocol_schedules_reach_the_trainer_and_evaluation_uses_frozen_stats(
        cli, tmp_path):
    """--protocol zoo: lr and clip decay as sb3's progress remaining (1 - steps done /
    total, after each rollout) in the metrics the trainer logs; the noisy runs are
    evaluated on the noisy and the clean env with the normalisation statistics frozen, and
    saved with the run; --set ppo.lr_schedule renames and changes only the lr schedule."""
    out = tmp_path / "zoo"
    res = cli("cartpole", "--protocol", "zoo", "--noise", "--lambdas", "0,0.3", "--seeds",
              "0-1", "--set", "run.timesteps=1024", "--set", "run.eval_every=512", "--workers", "1",
              "--out", out)
    assert res.exit_code == 0, res.stderr
    name = "CartPole-v1_zoo_noise_lam0.3_seed1"
    rows = _metrics(out / "jobs" / name / "metrics.csv")
    remaining = [1 - 256 * k / 1024 for k in (1, 2, 3, 4)]
    assert [float(r["lr"]) for r in rows] == pytest.approx([1e-3 * p for p in remaining])
    assert [float(r["clip_eps"]) for r in rows] == pytest.approx([0.2 * p for p in remaining])
    r = _result(out, name)
    assert [(e["env_steps"], e["eval_env"]) for e in r["evals"]] == [
        (512, "noisy"), (512, "clean"), (1024, "noisy"), (1024, "clean")]
    stats = json.loads((out / "jobs" / name / "normalizer.json").read_text())
    assert stats["config"]["obs"] and stats["config"]["reward"]
    # 1024 steps of 8 envs + the reset: 8 * 129 observations counted (+ sb3's 1e-4 prior).
    assert stats["obs_rms"]["count"] == pytest.approx(8 * 129 + 1e-4)
    for noise, key in ((True, "noisy"), (False, "clean")):
        saved = evaluate_saved(out / "jobs" / name, noise=noise, seed=10_001)
        assert saved.mean() == r["by_eval_env"][key]["final_score"]
    summary = json.loads((out / "summary.json").read_text())
    assert {(s["eval_env"], s["method"]) for s in summary} == {
        ("noisy", "baseline"), ("noisy", "contractive"), ("clean", "baseline"),
        ("clean", "contractive")}
    assert len(json.loads((out / "comparisons.json").read_text())) == 2

    lin = cli("cartpole", "--protocol", "paper", "--set", "ppo.lr_schedule=linear",
              "--no-noise", "--lambdas", "0", "--seeds", "0", "--set", "run.timesteps=512",
              "--set", "run.eval_every=512", "--workers", "1", "--out", tmp_path / "lin")
    assert lin.exit_code == 0, lin.stderr
    rows = _metrics(tmp_path / "lin" / "jobs" / "CartPole-v1_paper-lrlinear_clean_lam0_seed0"
                    / "metrics.csv")
    assert [float(r["lr"]) for r in rows] == pytest.approx([5e-4, 0.0])
    assert [float(r["clip_eps"]) for r in rows] == [0.2, 0.2]


@pytest.mark.slow
def test_zoo_protocol_learns_cartpole():
    """The zoo protocol, normalisation wrapper in the loop, for 20k steps with 5 passes
    instead of 20 (the test budget): the deterministic policy must balance (>= 100 steps;
    random ~22; 264-299 measured on both backends)."""
    r = run_cartpole(None, 0.3, 1, protocol="zoo", timesteps=20_480, ppo_passes=5,
                     eval_every=2048)
    scores = [e["mean"] for e in r["evals"]]
    assert scores[0] < 60, scores
    assert r["final_score"] >= 100, scores


@pytest.mark.slow
def test_sb3_reference_row_through_the_cli(cli, tmp_path):
    pytest.importorskip("sb3_contrib")
    from tradelab.experiments.cartpole.protocol import load_protocol
    from tradelab.experiments.cartpole.sb3_reference import sb3_settings

    kw = sb3_settings(load_protocol("zoo"))
    assert (kw["n_steps"], kw["batch_size"], kw["n_epochs"], kw["gamma"],
            kw["gae_lambda"], kw["ent_coef"], kw["vf_coef"]) == (32, 256, 20, 0.98, 0.8, 0.0,
                                                                 0.5)
    assert kw["learning_rate"](0.5) == pytest.approx(5e-4)
    assert kw["clip_range"](0.25) == pytest.approx(0.05)
    assert kw["vec_normalize"] == {"norm_obs": True, "norm_reward": True, "clip_obs": 10.0,
                                   "clip_reward": 10.0, "gamma": 0.98, "epsilon": 1e-8}
    assert kw["policy_kwargs"]["optimizer_kwargs"] == {"eps": 1e-5}
    assert sb3_settings(load_protocol("paper"))["vec_normalize"] is None

    out = tmp_path / "sb3"
    res = cli("cartpole", "--protocol", "paper", "--noise", "--lambdas", "0", "--seeds", "0",
              "--sb3-seeds", "0", "--set", "run.timesteps=512", "--set", "run.eval_every=256",
              "--workers", "1", "--out", out)
    assert res.exit_code == 0, res.stderr
    r = _result(out, "CartPole-v1_sb3-zoo_noise_seed0")
    assert r["method"] == "sb3-contrib" and r["env_steps"] == 512 and r["epochs"] == 2
    assert [(e["env_steps"], e["eval_env"]) for e in r["evals"]] == [
        (256, "noisy"), (256, "clean"), (512, "noisy"), (512, "clean")]
    assert (out / "jobs" / "CartPole-v1_sb3-zoo_noise_seed0" / "vecnormalize.pkl").exists()
    summary = json.loads((out / "summary.json").read_text())
    sb3_rows = [s for s in summary if s["method"] == "sb3-contrib"]
    assert [(s["protocol"], s["eval_env"]) for s in sb3_rows] == [("zoo", "noisy"),
                                                                  ("zoo", "clean")]
    assert sb3_rows[0]["mean"] == r["final_score"] and "sb3-contrib" in res.stdout


@pytest.mark.parametrize("args,msg", [
    (("--seeds", "4-1"), "--seeds"), (("--seeds", "a"), "--seeds"),
    (("--lambdas", "0,x"), "--lambdas"), (("--set", "run.timesteps=0"), "run.timesteps"),
    (("--set", "ppo.lrr=1"), "[ppo] has no key 'lrr'; valid keys: n_envs"),
    (("--workers", "0"), "--workers"),
    (("--protocol", "zoo2"), "use paper, zoo, zoo-ppo or the path"),
    (("--protocol", "paper,paper"), "must be distinct"),
    (("--set", "ppo.lr_schedule=cosine"), "--set ppo.lr_schedule='cosine'"),
    (("--set", "ppo.lam=0.3"), "ppo.lam is set by --lambdas"),
    (("--sb3-seeds", "a"), "--sb3-seeds 'a'"),
])
def test_bad_arguments_exit_2_with_a_clear_message(cli, tmp_path, args, msg):
    res = cli("cartpole", *args, "--out", tmp_path / "x")
    assert res.exit_code == 2 and msg in res.stderr, res.stderr
    assert not (tmp_path / "x" / "jobs").exists()
