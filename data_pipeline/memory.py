"""How much memory this machine has left, and the one-line refusal of an estimate above it.

Every layer that allocates by a size its caller chose (the env's ``num_envs``, the
network's ``lstm_hidden``, PPO's ``n_envs`` x ``rollout_len``, a grid's runs) estimates
the bytes first, as :class:`Part` terms, and calls :func:`check_parts` before allocating:
an absurd size then ends in one :class:`~data_pipeline.errors.ConfigError` (a
``ValueError``) naming the setting to lower, instantly, instead of an allocation
traceback or a swapping machine. It lives in the lowest layer so that ``strategies`` and
``tradelab`` share the one reader of the available memory.

See docs/experiments.md (sizes).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from data_pipeline.errors import ConfigError

__all__ = ["Part", "available_memory", "check_parts", "fmt_bytes"]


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
    (``setting`` spells the option with its value, e.g. ``[ppo] n_envs = 128`` in a
    config file, ``num_envs=128`` in the Python API)."""

    what: str
    nbytes: int
    setting: str
    option: str


def check_parts(parts: list[Part], runs_at_once: int = 1, how: str = "",
                available: int | None = None, source: str = "") -> None:
    """Raise :class:`ConfigError` when ``runs_at_once`` x the sum of ``parts`` exceeds the
    available memory (:func:`available_memory` unless ``available`` bytes are given),
    naming the largest part's option::

        num_envs=1000000000000 needs about 228 TB for the env's per-env arrays, this
        machine has 21 GB available; lower num_envs

    ``how`` says why several runs are held at once (e.g. ``"--workers 4"``); ``source``
    prefixes the message (the config file)."""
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
