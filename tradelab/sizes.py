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
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from tradelab.errors import ConfigError

GRID_CONFIRM = 1_000
"""A grid of more runs than this needs ``--yes`` (a typo such as ``--seeds 0-100000``
would otherwise start a month of training)."""

# Bookkeeping per run of a grid held in memory while it runs (its Job, its result dict,
# the progress counters): a lower bound measured as ~2-6 KB per run of `tradelab
# experiment`.
RUN_BOOKKEEPING_BYTES = 2_000

_FLOAT = 4  # float32


def available_memory() -> int:
    """Bytes of memory this process can still allocate without swapping: ``MemAvailable``
    of /proc/meminfo (else the free physical pages of ``os.sysconf``), capped by the
    cgroup's limit (a container) where one is set."""
    avail = None
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    avail = int(line.split()[1]) * 1024
                    break
    except (OSError, ValueError):
        pass
    if avail is None:
        try:
            avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):  # no sysconf (Windows): no limit
            return 1 << 62
    cgroup = _cgroup_room()
    return min(avail, cgroup) if cgroup is not None else avail


def _cgroup_room() -> int | None:
    """Bytes left under the cgroup v2 memory limit (``memory.max - memory.current``)."""
    try:
        with open("/sys/fs/cgroup/memory.max", encoding="ascii") as fh:
            limit = fh.read().strip()
        if limit == "max":
            return None
        with open("/sys/fs/cgroup/memory.current", encoding="ascii") as fh:
            used = int(fh.read().strip())
        return max(0, int(limit) - used)
    except (OSError, ValueError):
        return None


def fmt_bytes(n: float) -> str:
    """``3.2 TB``, ``22 GB``, ``512 MB`` (decimal units, two significant digits)."""
    for unit, size in (("EB", 1e18), ("PB", 1e15), ("TB", 1e12), ("GB", 1e9), ("MB", 1e6),
                       ("kB", 1e3)):
        if n >= size:
            v = n / size
            return f"{v:.1f} {unit}" if v < 10 else f"{v:,.0f} {unit}"
    return f"{int(n)} B"


@dataclass(frozen=True)
class Part:
    """One term of an estimate: ``nbytes`` for ``what``, lowered through ``option``
    (``setting`` spells the option with its value, e.g. ``[ppo] n_envs = 128``)."""

    what: str
    nbytes: int
    setting: str
    option: str


def train_parts(ppo, net, n_features: int | None = None, n_pairs: int | None = None,
                n_bars: int | None = None) -> list[Part]:
    """The memory of one training run of ``ppo`` (:class:`~strategies.config.PPOConfig`)
    and ``net`` (:class:`~strategies.networks.NetConfig`) on a panel of ``n_bars`` x
    ``n_pairs`` bars of ``n_features`` features (unknown: the smallest, 1 feature and no
    panel), in bytes per part.

    Shapes (float32 unless said): the rollout buffer holds per step and env the
    observation (F + 3), the actor's LSTM output (H), logits (3), value, reward, the
    Gumbel noise (2 x 3) and the GAE terms, about twice while it is stacked (x 2.5 for
    the per-step copies and the allocator, measured); the
    networks (actor and critic) hold 4H(F + H + 2) LSTM weights plus the MLP and head,
    each with a gradient and two optimiser moments (16 bytes per parameter); one
    minibatch keeps ~8H + 4M activations per (step, env) for each network's backward
    pass, twice for the contractive term; the env holds per env its observation, the
    LSTM states (h, c) of both networks and the step's gate activations.
    """
    f = int(net.obs_dim or n_features or 1)
    h, m = int(net.lstm_hidden), int(net.mlp_hidden)
    ph = int(net.pos_hidden) if net.pos_dim else 0
    n, t, b = int(ppo.n_envs), int(ppo.rollout_len), int(ppo.minibatch_envs)
    # x 2.5: the tensors' own sizes are 40 % of the peak RSS a rollout measures on the
    # reference backend (per-step copies, the final stacking, the allocator's slack);
    # tradelab/sizes.py's module docstring has the command.
    per_step = int(2.5 * (2 * (_FLOAT * (f + h + 3 + 3 + 1) + 1 + 8 + 12) + _FLOAT * 16))
    lstm_params = 4 * h * (f + h + 2)
    other_params = (net.pos_dim * ph + ph) + (h + ph) * m + m + m * 3 + 3
    params = 2 * (lstm_params + other_params)
    acts = 2 * 2 * t * b * _FLOAT * (8 * h + ph + 4 * m + 8)
    env = n * (_FLOAT * (3 * (f + 3) + 2 * 2 * 2 * h + 2 * 8 * h + 2 * m) + 128)
    parts = [
        Part("the rollout buffer", t * n * per_step,
             f"[ppo] n_envs = {n} x [ppo] rollout_len = {t}", "[ppo] n_envs or "
             "[ppo] rollout_len"),
        Part("the networks' weights, gradients and optimiser state", 16 * params,
             f"[network] lstm_hidden = {h}" if 4 * h * h >= (h + ph) * m
             else f"[network] mlp_hidden = {m}",
             "[network] lstm_hidden" if 4 * h * h >= (h + ph) * m
             else "[network] mlp_hidden"),
        Part("the activations of a minibatch", acts,
             f"[ppo] minibatch_envs = {b} x [ppo] rollout_len = {t} x [network] "
             f"lstm_hidden = {h}", "[ppo] minibatch_envs, [ppo] rollout_len or "
             "[network] lstm_hidden"),
        Part("the envs' state", env, f"[ppo] n_envs = {n}", "[ppo] n_envs"),
    ]
    if n_pairs and n_bars:  # the env's copy of the panel's split
        parts.append(Part("the env's copy of the panel", n_bars * n_pairs * (_FLOAT * f + 18),
                          f"the panel ({n_bars:,} bars x {n_pairs} pairs)",
                          "--features (a smaller panel)"))
    # the first rows are the ones a user can lower; ties go to the first listed
    return parts


def check_parts(parts: list[Part], runs_at_once: int = 1, how: str = "",
                available: int | None = None, source: str = "") -> None:
    """Raise :class:`ConfigError` when ``runs_at_once`` x the sum of ``parts`` exceeds the
    available memory, naming the largest part's option. ``how`` says why several runs
    are held at once (e.g. ``"--workers 4"``); ``source`` prefixes the message (the
    config file)."""
    total = sum(p.nbytes for p in parts) * max(1, runs_at_once)
    avail = available_memory() if available is None else available
    if total <= avail:
        return
    big = max(parts, key=lambda p: p.nbytes)
    at_once = f" for {runs_at_once} runs at once, {how}" if runs_at_once > 1 else ""
    whole = (f" ({fmt_bytes(total)} in all{at_once})"
             if total > 1.5 * big.nbytes or at_once else "")
    fix = f"lower {big.option}" + (" or --workers" if at_once else "")
    prefix = f"{source}: " if source else ""
    raise ConfigError(f"{prefix}{big.setting} needs about {fmt_bytes(big.nbytes)} for "
                      f"{big.what}{whole}, this machine has {fmt_bytes(avail)} available; "
                      f"{fix}")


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
