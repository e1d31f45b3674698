"""CartPole runs trained as one population (:class:`strategies.population.PopulationPPO`):
the default of ``tradelab cartpole`` (``--no-population`` trains one run per process).

The members share a protocol, the train-noise setting and CartPoleNoVel or not, and differ
in seed and lambda. Each member keeps what it has alone
(:func:`tradelab.experiments.cartpole.grid.run_cartpole`): its own
:class:`~tradelab.experiments.cartpole.env.BatchedCartPole` seeded with its seed, its own
:class:`~tradelab.experiments.cartpole.vec_normalize.VecNormalize` (statistics of its own
observations and returns) where the protocol normalises, its env state carried across
rollouts, its evaluations every ``run.eval_every`` steps on its own evaluation seed. The
members' envs are stepped together (:class:`strategies.population_env.ConcatVectorEnv`),
and by default each member's own networks step its envs and its own update (the compiled
kernels where they run) trains them (:class:`strategies.population.PopulationPPO` with
``update='members'``, ``rollout='members'``): each member's numbers are then its run
alone's bit for bit, in a population of any size. CartPole's training (20 Adam passes
over each rollout) grows a float32 rounding difference about tenfold every two or three
rollouts, so the faster paths
(``rollout='batched'``: one stacked network call for all members; ``update='batched'``)
match a run alone to rounding for a few rollouts only, as two ISA variants of the kernels
do, and a whole run ends elsewhere (docs/cartpole.md, "Population training").

Each member's folder is the folder of the run alone (``evals.csv``, ``metrics.csv``,
``final.pt`` with the carried env state, ``normalizer.json``, ``done.json``) with the same
numbers; only the timings differ: a member's ``train_seconds`` (and ``rollout_seconds``,
``update_seconds``) is its share, the population's training time over its size, and its
result records the population (``population``).

See docs/cartpole.md ("Population training").
"""

from __future__ import annotations

import time
from functools import partial
from pathlib import Path

import torch

from tradelab.experiments.cartpole.grid import (
    RunLog,
    cartpole_protocol,
    set_adam_eps,
    training_env,
)

POPULATION_TARGET = "tradelab.experiments.cartpole.population:run_cartpole_population"


def set_population_adam_eps(pop, eps: float) -> None:
    """Adam's epsilon of every optimizer a population steps: the stacked one (update
    'batched') and each member's own (update 'members')."""
    for group in pop.optimizer.param_groups:
        group["eps"] = float(eps)
    for shell in pop.members:
        set_adam_eps(shell, eps)


def member_actor(pop, p: int):
    """Member p's actor with its current weights (its own network where each member
    updates itself, else a copy of its slice of the stacked weights)."""
    return pop.members[p].actor if pop.update_path == "members" else pop.actor.member(p)


def save_member(pop, p: int, path: Path) -> None:
    """Save member p as the run alone saves itself (:meth:`strategies.ppo.RecurrentPPO
    .save` of a model on its own env, in the state the population holds: weights,
    optimizer, generators, the carried env and LSTM states)."""
    from strategies.ppo import RecurrentPPO

    rng = torch.get_rng_state()
    model = RecurrentPPO(pop.member_env(p), pop.configs[p], pop.net_config)
    state = pop.member_state(p)
    state["backend"] = model.backend.label  # the member's record of its own backend
    model.load_state_dict(state)            # (the global torch RNG state: the member's)
    model.save(path)
    torch.set_rng_state(rng)


def train_cartpole_population(root: str | Path | None, members: list[dict],
                              noise: bool = False, no_velocity: bool = False,
                              timesteps: int | None = None, eval_every: int | None = None,
                              eval_episodes: int | None = None,
                              ppo_passes: int | None = None, protocol=None,
                              update: str = "members", rollout: str = "members"
                              ) -> list[dict]:
    """Train the runs ``members`` (``{"name", "lam", "seed"}`` each) as one population;
    write each into ``root/<name>`` as :func:`~tradelab.experiments.cartpole.grid
    .run_cartpole` writes a run alone (None: write nothing). The other arguments are
    :func:`run_cartpole`'s; ``update`` and ``rollout`` are
    :class:`strategies.population.PopulationPPO`'s (default: the members' own networks
    and updates, each member's numbers its run alone's bit for bit). Returns the
    members' results, in order."""
    from strategies.population import PopulationPPO
    from strategies.population_env import ConcatVectorEnv
    from tradelab.experiments.cartpole.env import CartPoleConfig

    proto = cartpole_protocol(protocol, timesteps, eval_every, eval_episodes, ppo_passes)
    env_cfg = CartPoleConfig(noise=noise, no_velocity=no_velocity)
    configs = [proto.ppo_config(m["lam"], m["seed"]) for m in members]
    envs = [training_env(proto, cfg, env_cfg) for cfg in configs]
    pop = PopulationPPO(ConcatVectorEnv([env for env, _ in envs]), configs, proto.network,
                        update=update, rollout=rollout)
    set_population_adam_eps(pop, proto.optimizer.adam_eps)
    runs = [RunLog(proto, cfg, env_cfg, normalizer)
            for cfg, (_, normalizer) in zip(configs, envs, strict=True)]
    for _ in range(configs[0].epochs):
        t0 = time.perf_counter()
        rows = pop.train_epoch()
        share = (time.perf_counter() - t0) / pop.size
        for p, (run, m) in enumerate(zip(runs, rows, strict=True)):
            run.epoch_done(m, share, member_actor(pop, p))
    record = {k: v for k, v in pop.record().items() if k != "members"}
    results = []
    for p, run in enumerate(runs):
        result = run.result(pop.env_steps, pop.members[p].backend.record())
        result["population"] = {**record, "member": p,
                                "runs": [m["name"] for m in members]}
        results.append(result)
    if root is not None:
        for p, (run, member) in enumerate(zip(runs, members, strict=True)):
            run.write(Path(root) / member["name"], partial(save_member, pop, p))
    return results


def run_cartpole_population(out_dir: str | Path, members: list[dict], **settings) -> dict:
    """The runner's job of a population (:func:`tradelab.runner.run_grid`): the job is
    named after its first member and runs in that member's folder ``out_dir``; it trains
    every member (:func:`train_cartpole_population`, ``settings`` its keyword arguments),
    marks the others' folders done and returns the first member's result (the runner
    marks its folder done last, so a finished first member means a finished
    population)."""
    from tradelab.runner import write_done

    out_dir = Path(out_dir)
    if members[0]["name"] != out_dir.name:
        raise ValueError(f"a population job runs in its first member's folder: "
                         f"{members[0]['name']!r}, not {out_dir.name!r}")
    results = train_cartpole_population(out_dir.parent, members, **settings)
    for member, result in zip(members[1:], results[1:], strict=True):
        write_done(out_dir.parent / member["name"], member["name"], result)
    return results[0]
