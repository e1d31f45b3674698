"""CartPole runs trained as one population (:class:`strategies.population.PopulationPPO`):
the default of ``tradelab cartpole`` (``--no-population`` trains one run per process).

The members share a protocol, the train-noise setting and CartPoleNoVel or not, and differ
in seed, lambda and regularizer. Each member keeps what it has alone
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

import json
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

POPULATION_KEY = "tradelab.experiments.cartpole.population:population_key"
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


def train_cartpole_population(out_dirs: list[Path] | None, members: list[dict],
                              noise: bool = False, no_velocity: bool = False,
                              timesteps: int | None = None, eval_every: int | None = None,
                              eval_episodes: int | None = None,
                              ppo_passes: int | None = None, protocol=None,
                              update: str = "members", rollout: str = "members"
                              ) -> list[dict]:
    """Train the runs ``members`` (``{"lam", "seed"}`` each, and ``"regularizer"``, the
    ``[ppo.regularizer]`` table of a run whose regularizer is not the protocol's) as one
    population; write
    member p into ``out_dirs[p]`` as :func:`~tradelab.experiments.cartpole.grid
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
    configs = [proto.ppo_config(m["lam"], m["seed"], regularizer=m.get("regularizer"))
               for m in members]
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
    record["runs"] = [Path(d).name for d in out_dirs] if out_dirs is not None else None
    results = []
    for p, run in enumerate(runs):
        result = run.result(pop.env_steps, pop.members[p].backend.record())
        result["population"] = {**record, "member": p}
        results.append(result)
    if out_dirs is not None:
        for p, (run, out) in enumerate(zip(runs, out_dirs, strict=True)):
            run.write(out, partial(save_member, pop, p))
    return results


def population_key(out_dir: Path, protocol: dict, noise: bool, no_velocity: bool,
                   lam: float | None = None, seed: int | None = None,
                   regularizer: dict | None = None) -> str | None:
    """What our runs must share to train as one population (the runner's
    :class:`tradelab.runner.Batching` key, called with a job's folder and keyword
    arguments): the protocol, the train noise and CartPoleNoVel or not; they differ in
    seed, lambda and regularizer (each member's own update runs its regularizer). None
    (one process each) for a job without a lambda: an sb3-contrib
    reference run."""
    if lam is None:
        return None
    return json.dumps([protocol, noise, no_velocity], sort_keys=True)


def run_cartpole_population(out_dirs: list[Path], kwargs: list[dict], **options
                            ) -> list[dict]:
    """The runner's population target: the runs whose :func:`run_cartpole` keyword
    arguments are ``kwargs`` (one :func:`population_key`) trained together into their
    folders ``out_dirs`` (:func:`train_cartpole_population`, ``options`` its ``update``
    and ``rollout``); one result per run, in order (the runner writes each
    ``done.json``)."""
    own = ("lam", "seed", "regularizer")
    shared = {k: v for k, v in kwargs[0].items() if k not in own}
    for kw in kwargs[1:]:
        if {k: v for k, v in kw.items() if k not in own} != shared:
            raise ValueError("a CartPole population's runs may differ only in seed, lam "
                             "and regularizer")
    members = [{k: kw[k] for k in own if k in kw} for kw in kwargs]
    return train_cartpole_population(list(out_dirs), members, **shared, **options)
