"""CartPole grids trained as populations (tradelab/experiments/cartpole/population.py): a
member's folder is the run alone's (evaluations, metrics, final.pt with its carried env
state, VecNormalize statistics) bit for bit by default, and to float32 rounding on the
faster paths (shared rollout, batched update), on the reference and on every native
variant; checkpoints move between a population and a run alone; the grid groups what
batches and the CLI gives the same table with and without --no-population."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
import torch

from strategies.checkpoint import load_checkpoint
from strategies.population import PopulationPPO
from strategies.population_env import ConcatVectorEnv
from strategies.ppo import RecurrentPPO
from tradelab.experiments.cartpole.env import CartPoleConfig
from tradelab.experiments.cartpole.experiment import CartPoleGrid
from tradelab.experiments.cartpole.grid import (
    cartpole_protocol,
    run_cartpole,
    set_adam_eps,
    training_env,
)
from tradelab.experiments.cartpole.population import (
    set_population_adam_eps,
    train_cartpole_population,
)
from tradelab.experiments.cartpole.protocol import load_protocol
from tradelab.runner import Population, plan

MEMBERS = [(0, 0.0), (1, 0.3), (2, 0.3)]  # (seed, lam)
# float32 rounding after a few Adam steps (the weights are O(0.5); LSTM cell states O(5))
ATOL = 2e-5


def _protocol(backend: str) -> dict:
    """The paper protocol, normalised as the zoo's (a VecNormalize per run), constant
    schedules (so that no epoch runs at clip 0, where the clip fraction counts rounding),
    a tiny budget: 2 rollouts of 256 steps, 2 passes, an evaluation after each."""
    proto = load_protocol("paper").with_settings({
        "ppo": {"backend": backend, "ppo_passes": 2},
        "normalize": {"obs": True, "reward": True},
        "run": {"timesteps": 512, "eval_every": 256, "eval_episodes": 4}})
    return proto.to_dict()


def _members() -> list[dict]:
    return [{"name": f"lam{lam:g}_seed{seed}", "lam": lam, "seed": seed}
            for seed, lam in MEMBERS]


def _metrics(path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def _scores(evals: list[dict]) -> list[dict]:  # everything but the wall time
    return [{k: v for k, v in e.items() if k != "train_seconds"} for e in evals]


def _flat(tree, prefix: str = "") -> dict:
    if isinstance(tree, dict):
        return {k: v for key, val in tree.items() for k, v in _flat(val, f"{prefix}/{key}").items()}
    if isinstance(tree, (list, tuple)):
        return {k: v for i, val in enumerate(tree) for k, v in _flat(val, f"{prefix}/{i}").items()}
    return {prefix: tree}


def _assert_states_equal(mine: dict, theirs: dict, skip: tuple[str, ...] = (),
                         atol: float = ATOL) -> None:
    """Two training states (RecurrentPPO.state_dict()'s format) equal: float32 tensors
    within ``atol`` (0: bit for bit), everything else (generators, counters, flags, the
    env's physics and statistics) exactly."""
    a, b = _flat(mine), _flat(theirs)
    assert a.keys() == b.keys()
    for key in a:
        if any(s in key for s in skip):
            continue
        x, y = a[key], b[key]
        if torch.is_tensor(x) and x.is_floating_point() and x.dtype == torch.float32:
            if atol == 0:
                assert torch.equal(x, y), key
            else:
                torch.testing.assert_close(x, y, rtol=0, atol=atol, msg=key)
        elif torch.is_tensor(x):
            assert torch.equal(x, y), key
        else:
            assert x == y, key


def _check_folders_equal(tmp_path, backend: str, update: str = "members",
                         rollout: str = "members") -> None:
    """The members' folders against the runs' alone: bit for bit on the default path
    (the members' own networks and updates), to rounding on the faster ones."""
    exact = (update, rollout) == ("members", "members")
    protocol = _protocol(backend)
    members = _members()
    results = train_cartpole_population([tmp_path / "pop" / m["name"] for m in members],
                                        members, noise=True, protocol=protocol,
                                        update=update, rollout=rollout)
    stats = []
    for member, mine in zip(_members(), results, strict=True):
        alone_dir = tmp_path / "alone" / member["name"]
        theirs = run_cartpole(alone_dir, member["lam"], member["seed"], noise=True,
                              protocol=protocol)
        pop_dir = tmp_path / "pop" / member["name"]
        assert sorted(p.name for p in pop_dir.iterdir()) == sorted(
            p.name for p in alone_dir.iterdir()) == ["evals.csv", "final.pt", "metrics.csv",
                                                      "normalizer.json"]
        # evaluations after each rollout, on the noisy and the clean env, as alone
        assert len(mine["evals"]) == 4
        assert _scores(mine["evals"]) == _scores(theirs["evals"])
        assert mine["final_score"] == theirs["final_score"]
        assert mine["backend"] == theirs["backend"]
        assert mine["population"]["size"] == 3 and mine["population"]["update"] == update
        assert mine["population"]["rollout"] == rollout
        for row, other in zip(_metrics(pop_dir / "metrics.csv"),
                              _metrics(alone_dir / "metrics.csv"), strict=True):
            for key, value in row.items():
                if key.endswith("_seconds") or value == "nan" or exact and key not in (
                        "rollout_entropy", "z_abs_mean"):  # means over the whole buffer
                    assert key.endswith("_seconds") or other[key] == value, key
                    continue
                assert float(value) == pytest.approx(float(other[key]), rel=1e-4,
                                                     abs=1e-6), key
        # the statistics of the member's own VecNormalize: those of the run alone
        mine_stats = json.loads((pop_dir / "normalizer.json").read_text())
        assert mine_stats == json.loads((alone_dir / "normalizer.json").read_text())
        stats.append(mine_stats["obs_rms"]["mean"])
        saved, alone_saved = (load_checkpoint(d / "final.pt") for d in (pop_dir, alone_dir))
        assert "carry" in saved["trainer"]
        _assert_states_equal(saved["trainer"], alone_saved["trainer"], atol=0 if exact
                             else ATOL)
        assert saved["config_json"] == alone_saved["config_json"]
    assert stats[0] != stats[1] != stats[2]  # each member counted its own observations


PATHS = [("members", "members"), ("members", "batched"), ("batched", "batched")]


@pytest.mark.parametrize("update,rollout", PATHS)
def test_a_member_folder_equals_the_run_alone_on_the_reference(tmp_path, update, rollout):
    _check_folders_equal(tmp_path, "reference", update, rollout)


@pytest.mark.parametrize("update,rollout", PATHS)
def test_a_member_folder_equals_the_run_alone_on_every_native_variant(tmp_path, variant,
                                                                      update, rollout):
    _check_folders_equal(tmp_path, "native", update, rollout)


def test_the_default_path_is_the_run_alone_bit_for_bit_in_a_population_of_any_size():
    """Twelve rollouts with episodes cut at 24 steps (truncations bootstrapped every few
    steps): a member's weights, optimizer state and carry are those of its run alone and
    of itself in a population of one, exactly (the shared rollout's are off by rounding
    there, about 6e-8)."""
    proto = cartpole_protocol(_protocol("auto"), ppo_passes=5)
    env_cfg = CartPoleConfig(noise=True, max_episode_steps=24)
    configs = [proto.ppo_config(lam, seed) for seed, lam in MEMBERS]

    def population(cfgs):
        envs = [training_env(proto, cfg, env_cfg)[0] for cfg in cfgs]
        pop = PopulationPPO(ConcatVectorEnv(envs), cfgs, proto.network, update="members",
                            rollout="members")
        set_population_adam_eps(pop, proto.optimizer.adam_eps)
        return pop

    three, one = population(configs), population(configs[2:])
    alone = RecurrentPPO(training_env(proto, configs[2], env_cfg)[0], configs[2],
                         proto.network)
    set_adam_eps(alone, proto.optimizer.adam_eps)
    truncated = 0
    for _ in range(12):
        rows = three.train_epoch()
        one.train_epoch()
        m = alone.train_epoch()
        assert rows[2].loss == m.loss and rows[2].episodes == m.episodes
        truncated += m.episodes
    assert truncated > 12 * 8 * 32 / 24 / 2  # most episodes end at the time limit
    skip = ("/backend", "/torch_rng")
    _assert_states_equal(three.member_state(2), alone.state_dict(), skip=skip, atol=0)
    _assert_states_equal(one.member_state(0), alone.state_dict(), skip=skip, atol=0)


def _population(protocol: dict, update: str) -> PopulationPPO:
    proto = cartpole_protocol(protocol)
    env_cfg = CartPoleConfig(noise=True)
    configs = [proto.ppo_config(lam, seed) for seed, lam in MEMBERS]
    envs = [training_env(proto, cfg, env_cfg)[0] for cfg in configs]
    pop = PopulationPPO(ConcatVectorEnv(envs), configs, proto.network, update=update)
    set_population_adam_eps(pop, proto.optimizer.adam_eps)
    return pop


def _alone(protocol: dict, p: int) -> RecurrentPPO:
    proto = cartpole_protocol(protocol)
    seed, lam = MEMBERS[p]
    cfg = proto.ppo_config(lam, seed)
    model = RecurrentPPO(training_env(proto, cfg, CartPoleConfig(noise=True))[0], cfg,
                         proto.network)
    set_adam_eps(model, proto.optimizer.adam_eps)
    return model


@pytest.mark.parametrize("update", ["batched", "members"])
def test_carried_rollouts_resume_between_a_population_and_runs_alone(update):
    """The carry (envs, VecNormalize statistics, LSTM states, episode starts and running
    returns) of a member's state continues alone, and a population continues from the
    states of runs alone, to rounding; the resumed population's states equal those of the
    population trained straight through."""
    protocol = _protocol("auto")
    # torch_rng: a run alone saves the process's global generator, which the next model
    # built in this process reseeds; the folder test above compares it, one save each
    skip = ("/backend", "/torch_rng")
    pop = _population(protocol, update)
    pop.train_epoch()
    states = [pop.member_state(p) for p in range(len(MEMBERS))]
    assert all("carry" in s for s in states)
    pop.train_epoch()
    alone = [_alone(protocol, p) for p in range(len(MEMBERS))]
    for p, model in enumerate(alone):
        model.train_epoch()
        _assert_states_equal(states[p], model.state_dict(), skip=skip)
    # member 1 continues alone from its state after epoch 1
    resumed_alone = _alone(protocol, 1)
    resumed_alone.load_state_dict(states[1])
    resumed_alone.train_epoch()
    # a fresh population continues from the runs alone after epoch 1
    joined = _population(protocol, update)
    for p, model in enumerate(alone):
        joined.load_member_state(p, model.state_dict())
    joined.train_epoch()
    for model in alone:
        model.train_epoch()
    for p in range(len(MEMBERS)):
        straight = pop.member_state(p)
        _assert_states_equal(joined.member_state(p), straight, skip=skip)
        _assert_states_equal(alone[p].state_dict(), straight, skip=skip)
    _assert_states_equal(resumed_alone.state_dict(), pop.member_state(1), skip=skip)


def test_adam_eps_reaches_every_optimizer_a_population_steps():
    pop = _population(_protocol("auto"), "members")
    optimizers = [pop.optimizer, *(m.step.optimizer for m in pop.members)]
    assert {g["eps"] for o in optimizers for g in o.param_groups} == {1e-5}


def _grid(tmp_path, workers: int = 2, population: bool = True, sb3_seeds=()) -> CartPoleGrid:
    paper, zoo = load_protocol("paper"), load_protocol("zoo")
    return CartPoleGrid(tmp_path, [paper, zoo], [False, True], [0.0, 0.3], [0, 1, 2],
                        list(sb3_seeds), zoo if sb3_seeds else None, workers=workers,
                        population=population)


def _units(grid: CartPoleGrid, done=()) -> list:
    """What the runner makes of the grid's unfinished jobs: populations (as lists of run
    names) and jobs alone (names)."""
    todo = [j for j in grid.run_order() if j.name not in done]
    return [[j.name for j in u.jobs] if isinstance(u, Population) else u.name
            for u in plan(todo, grid.root, grid.batching(), grid.n_workers())]


def test_the_grid_groups_what_batches_over_the_workers_and_keeps_sb3_runs_alone(tmp_path):
    grid = _grid(tmp_path, workers=2, sb3_seeds=[0])
    runs = [j.name for j in grid.jobs() if "sb3" not in j.name]
    units = _units(grid)
    alone = [u for u in units if isinstance(u, str)]
    assert alone == [j.name for j in grid.jobs() if "sb3" in j.name]  # first, one each
    pops = [u for u in units if isinstance(u, list)]
    # 2 protocols x 2 noise settings: 4 populations of the 6 runs (3 seeds x 2 lambdas)
    assert len(pops) == 4 and all(len(p) == 6 for p in pops)
    assert sorted(n for p in pops for n in p) == sorted(runs)
    for pop in pops:
        assert len({n.split("_lam")[0] for n in pop}) == 1  # one protocol and noise
    # finished runs are left out; what is left is split so that every worker gets one,
    # each with both lambdas
    left = [n for n in runs if "_paper_clean_" in n]
    parts = _units(grid, done=set(runs) - set(left) | set(alone))
    assert [len(p) for p in parts] == [3, 3]
    assert sorted(n for p in parts for n in p) == sorted(left)
    assert all({"_lam0_" in n for n in p} == {True, False} for p in parts)
    # --workers 8 over 24 runs: populations of 3
    assert {len(p) for p in _units(_grid(tmp_path, workers=8))} == {3}
    # --no-population: one job per run, as before
    assert _units(_grid(tmp_path, population=False, sb3_seeds=[0])) == [
        j.name for j in grid.run_order()]
    assert grid.trained_at_once() == 24 and _grid(tmp_path, population=False
                                                  ).trained_at_once() == 2


def test_help_names_the_population_flags(cli):
    res = cli("cartpole", "--help")
    assert res.exit_code == 0
    assert "--no-population" in res.stdout and "--population" in res.stdout


def _table(stdout: str) -> list[str]:
    """The printed tables without the per-run train time (the one column that differs)."""
    rows = []
    for line in stdout.splitlines():
        cells = line.split("│")
        if len(cells) == 12:  # a row of the main table: drop "Train s/run"
            cells = cells[:10] + cells[11:]
        if "grid wall time" not in line:
            rows.append("│".join(cells))
    return rows


@pytest.mark.slow
def test_the_cli_gives_the_same_table_with_and_without_populations_and_resumes(cli,
                                                                               tmp_path):
    args = ("cartpole", "--protocol", "paper,zoo", "--noise", "--lambdas", "0,0.3",
            "--seeds", "0-1", "--set", "run.timesteps=768", "--set", "run.eval_every=512",
            "--workers", "2")
    pop = cli(*args, "--out", tmp_path / "pop")
    assert pop.exit_code == 0, pop.stderr
    assert "population training: the runs of each protocol" in pop.stderr
    alone = cli(*args, "--no-population", "--out", tmp_path / "alone")
    assert alone.exit_code == 0, alone.stderr
    assert "one process per run (--no-population)" in alone.stderr
    assert _table(pop.stdout) == _table(alone.stdout)
    # the main table's 8 arms, the comparisons' 4 and the statistics' comparisons' 4
    assert sum("│ zoo " in row or "│ paper " in row for row in _table(pop.stdout)) == 8 + 4 + 4
    assert "method − baseline" in pop.stdout and "arm − baseline" in pop.stdout
    names = sorted(p.name for p in (tmp_path / "pop" / "jobs").iterdir())
    assert names == sorted(p.name for p in (tmp_path / "alone" / "jobs").iterdir())
    assert len(names) == 8
    for name in names:
        mine, theirs = (json.loads((tmp_path / d / "jobs" / name / "done.json").read_text())
                        for d in ("pop", "alone"))
        assert mine["job"] == theirs["job"] == name
        assert _scores(mine["result"]["evals"]) == _scores(theirs["result"]["evals"])
        assert "population" in mine["result"] and "population" not in theirs["result"]
    summary = json.loads((tmp_path / "pop" / "summary.json").read_text())
    other = json.loads((tmp_path / "alone" / "summary.json").read_text())
    drop = ("train_seconds", "time_to_475_s")
    assert [{k: v for k, v in s.items() if k not in drop} for s in summary] == [
        {k: v for k, v in s.items() if k not in drop} for s in other]

    # a killed grid: two runs of a population not finished; the rerun trains only them
    lost = ["CartPole-v1_zoo_noise_lam0.3_seed1", "CartPole-v1_zoo_noise_lam0_seed0"]
    kept = {n: (tmp_path / "pop" / "jobs" / n / "done.json").stat().st_mtime_ns
            for n in names if n not in lost}
    before = {n: json.loads((tmp_path / "pop" / "jobs" / n / "done.json").read_text())
              for n in lost}
    for n in lost:
        (tmp_path / "pop" / "jobs" / n / "done.json").unlink()
    again = cli(*args[:-2], "--workers", "1", "--out", tmp_path / "pop")  # one population
    assert again.exit_code == 0 and "6 already done" in again.stderr
    assert {n: (tmp_path / "pop" / "jobs" / n / "done.json").stat().st_mtime_ns
            for n in kept} == kept
    for n in lost:
        after = json.loads((tmp_path / "pop" / "jobs" / n / "done.json").read_text())
        assert _scores(after["result"]["evals"]) == _scores(before[n]["result"]["evals"])
        assert after["result"]["population"]["size"] == 2
    assert _table(again.stdout) == _table(pop.stdout)
    assert not math.isnan(np.mean([s["mean"] for s in summary]))
