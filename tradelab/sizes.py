"""Memory estimates from a config, checked before anything is allocated.

A config with ``[ppo] n_envs = 10**12`` or ``[network] lstm_hidden = 10**8``, or
``--seeds 0-100000000``, would otherwise allocate until the machine swaps or the allocator
gives up with a traceback. The commands call :func:`check_train_memory` and
:func:`check_grid` first: the estimate is refused above the memory this machine has
available (:func:`available_memory`) in one line naming the option to lower
(:class:`~tradelab.errors.ConfigError`, exit code 2), before a file is written.

The estimates count the big arrays only (float32 tensors of the rollout buffer, the
networks' parameters with their gradients and optimiser moments, the activations one
minibatch keeps for the backward pass, the env's per-env state), calibrated against
the peak RSS of one epoch (``python`` on :func:`tradelab.training.build_trading_ppo` and
``train_epoch``, ``resource.getrusage``): the estimate is 0.45-1.3x the measured peak
over n_envs 32-2048, rollout_len 64-512, lstm_hidden 32-1024 on both backends, so a config
that fits is not refused and an absurd one (1000x too big) always is.

The Python API checks the same way at its constructors, naming the parameter instead of
the option: :func:`check_env` in :class:`~tradelab.envs.trading.TradingVectorEnv` (so the
gymnasium registration's ``make_vec``) and :class:`~tradelab.envs.sb3.SB3VecEnv`
(``num_envs=...``), :mod:`strategies.sizes` in ``RecurrentNet``, ``RecurrentPPO`` and
the rollout worker (``NetConfig.lstm_hidden=...``, ``PPOConfig.n_envs=...``). The reader
of the available memory and the refusal are :mod:`data_pipeline.memory`'s, shared by all.

See docs/experiments.md (sizes).
"""

from __future__ import annotations

from data_pipeline.memory import Part, available_memory, check_parts, fmt_bytes
from strategies.sizes import TOML
from strategies.sizes import train_parts as _train_parts
from tradelab.errors import ConfigError

__all__ = ["GRID_CONFIRM", "Part", "available_memory", "check_grid", "check_parts",
           "check_train_memory", "count_range", "count_seeds", "env_bytes_per_env",
           "check_env", "fmt_bytes", "train_parts"]

GRID_CONFIRM = 1_000
"""A grid of more runs than this needs ``--yes`` (a typo such as ``--seeds 0-100000``
would otherwise start a month of training)."""

# Bookkeeping per run of a grid held in memory while it runs (its Job, its result dict,
# the progress counters): a lower bound measured as ~2-6 KB per run of `tradelab
# experiment`.
RUN_BOOKKEEPING_BYTES = 2_000

_FLOAT = 4  # float32


def train_parts(ppo, net, n_features: int | None = None, n_pairs: int | None = None,
                n_bars: int | None = None) -> list[Part]:
    """The memory of one training run of ``ppo`` (:class:`~strategies.config.PPOConfig`)
    and ``net`` (:class:`~strategies.networks.NetConfig`) on a panel of ``n_bars`` x
    ``n_pairs`` bars of ``n_features`` features (unknown: the smallest, 1 feature and no
    panel), in bytes per part, spelled as the config file's keys: the parts of
    :func:`strategies.sizes.train_parts` and the env's copy of the panel's split."""
    parts = _train_parts(ppo, net, n_features, TOML)
    if n_pairs and n_bars:  # the env's copy of the panel's split
        f = int(net.obs_dim or n_features or 1)
        parts.append(Part("the env's copy of the panel", n_bars * n_pairs * (_FLOAT * f + 18),
                          f"the panel ({n_bars:,} bars x {n_pairs} pairs)",
                          "--features (a smaller panel)"))
    return parts


# ------------------------------------------------------------------ the env
# SB3VecEnv's own per-env objects (the info dict of every env at each step, the
# terminal-observation dicts at an episode end, sb3's per-env seed and option lists):
# measured ~1,030 bytes per env above the env's own (env_bytes_per_env's command).
SB3_BYTES_PER_ENV = 1_000


def env_bytes_per_env(n_features: int) -> int:
    """Bytes one env of :class:`~tradelab.envs.trading.TradingVectorEnv` holds: its batched
    observation and action spaces (bounds and flags of F + 3 floats, 72 + 10 F bytes),
    its state (pair, bar, step, position) and one step's observations twice (the
    returned and the final ones), reward and index temporaries (~100 + 8 F bytes).
    Measured as the peak RSS (``resource.getrusage``) per env of
    ``TradingVectorEnv(synthetic_panel("tiny"), N, episode_length=64)`` with a reset and
    70 steps (N = 10**6 and 2 x 10**6): 246-257 bytes at F = 3, the estimate 228 (0.9x);
    behind ``SB3VecEnv.from_panel`` 1,281-1,369 bytes, the estimate 1,228."""
    return 174 + 18 * int(n_features)


def check_env(num_envs: int, n_features: int, sb3: bool = False,
              available: int | None = None) -> None:
    """Refuse a :class:`~tradelab.envs.trading.TradingVectorEnv` (``sb3``: behind
    :class:`~tradelab.envs.sb3.SB3VecEnv`) of ``num_envs`` envs whose per-env arrays exceed the
    available memory, in one :class:`ConfigError` naming ``num_envs``."""
    per = env_bytes_per_env(n_features) + (SB3_BYTES_PER_ENV if sb3 else 0)
    what = ("the env's per-env arrays and sb3's per-env info dicts" if sb3
            else "the env's per-env arrays")
    check_parts([Part(what, int(num_envs) * per, f"num_envs={num_envs}", "num_envs")],
                available=available)


def check_train_memory(cfg, n_features: int | None = None, n_pairs: int | None = None,
                       n_bars: int | None = None, runs_at_once: int = 1, how: str = "",
                       source: str = "") -> None:
    """:func:`check_parts` of :func:`train_parts` for a
    :class:`~tradelab.config.TrainConfig` (``cfg.ppo``, ``cfg.network``)."""
    check_parts(train_parts(cfg.ppo, cfg.network, n_features, n_pairs, n_bars),
                runs_at_once, how, source=source)


# ------------------------------------------------------------------ grid sizes
def count_seeds(text: str) -> int | None:
    """How many seeds ``--seeds`` TEXT names ('0-4' -> 5, '0,2,5' -> 3), counted from the
    range bounds without expanding them; None when TEXT does not parse (the parser then
    gives the error)."""
    from tradelab.items import SEED_MAX

    total = 0
    for part in text.split(","):
        part = part.strip()
        try:
            if "-" in part[1:]:
                lo, hi = (int(p) for p in part.split("-", 1))
            else:
                lo = hi = int(part)
        except ValueError:
            return None
        if hi < lo or lo < 0 or hi > SEED_MAX:  # not a valid list: its parser says why
            return None
        total += hi - lo + 1
    return total


def count_range(text: str) -> int | None:
    """How many integers ``LOW..HIGH[:STEP]`` or a comma list names, without expanding
    a range; None when TEXT does not parse."""
    text = text.strip()
    try:
        if ".." in text:
            lo, _, rest = text.partition("..")
            hi, _, step = rest.partition(":")
            lo_i, hi_i, st = int(lo), int(hi), int(step or 1)
            if st < 1 or hi_i < lo_i:
                return None
            return (hi_i - lo_i) // st + 1
        return len([x for x in text.split(",") if x.strip()])
    except ValueError:
        return None


def check_grid(n_runs: int, option: str, yes: bool, what: str = "runs",
               available: int | None = None, lower: str | None = None) -> None:
    """Refuse a grid of ``n_runs`` (``option`` names what sets its size, e.g.
    ``--seeds '0-100000' x --lambdas '0,0.3'``) whose bookkeeping alone exceeds the
    available memory, and one of more than :data:`GRID_CONFIRM` runs unless ``yes``
    (``--yes``). ``lower`` names what to lower (default: the first word of ``option``)."""
    lower = lower or option.split()[0]
    need = n_runs * RUN_BOOKKEEPING_BYTES
    avail = available_memory() if available is None else available
    if need > avail:
        raise ConfigError(f"{option} is {n_runs:,} {what}, which need about "
                          f"{fmt_bytes(need)} of bookkeeping alone, this machine has "
                          f"{fmt_bytes(avail)} available; lower {lower}")
    if n_runs > GRID_CONFIRM and not yes:
        raise ConfigError(f"{option} is {n_runs:,} {what} (more than {GRID_CONFIRM:,}): "
                          f"pass --yes to run them all, or lower {lower}")


# The most members of one population (tradelab.runner.Batching.max_size): a grid larger
# than workers x this trains as more populations than workers, one after another, so that
# its runs at once stay bounded.
MAX_POPULATION = 64


def population_size(n_runs: int, workers: int, max_size: int = MAX_POPULATION) -> int:
    """The members of each population of ``n_runs`` runs that batch on ``workers``
    workers: ``ceil(n_runs / workers)``, at most ``max_size`` (at least 1)."""
    import math

    return max(1, min(max_size, math.ceil(n_runs / max(1, workers))))


def check_grid_memory(cfg, n_runs: int, engine: str = "local",
                      workers: int | None = None, population: bool = False) -> None:
    """Refuse a grid whose runs at once (the local pool's processes, ``workers`` or every
    core; one on Ray, whose nodes check their own; with ``population`` every run of the
    grid locally, a population's share of them on Ray) need more memory than this
    machine has, before any file: :func:`check_train_memory` of ``cfg`` (a
    :class:`~tradelab.config.TrainConfig`)."""
    import math
    import os

    cores = workers or os.cpu_count() or 1
    if population:  # populations_of(n_runs) members, min(cores, populations) at once
        size = population_size(n_runs, cores)
        at_once = size if engine == "ray" else min(cores, math.ceil(n_runs / size)) * size
        how = (f"--workers {workers}" if workers else f"--workers default: all {cores} "
               "cores") + (f", populations of {size}" if size > 1 else "")
        check_train_memory(cfg, runs_at_once=max(1, min(at_once, n_runs)), how=how)
        return
    at_once = 1 if engine == "ray" else max(1, min(cores, n_runs))
    how = f"--workers {workers}" if workers else f"--workers default: all {at_once} cores"
    check_train_memory(cfg, runs_at_once=at_once, how=how)
