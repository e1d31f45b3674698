"""Find, check and load the compiled kernels of :mod:`strategies.accel` (ctypes).

``pip install`` builds one shared library per ISA class from ``strategies/accel/src``
(setup.py): ``strategies.accel._kernels_avx512`` (AVX-512 F/VL/BW/DQ + FMA, 64-byte
vectors) and ``_kernels_avx2`` (AVX2 + FMA, 32-byte) on x86-64, ``_kernels_baseline``
(no -m flags: SSE2 on x86-64, NEON on aarch64, 16-byte) everywhere. Once per process, on
first use, :func:`active` picks the best one this CPU can run (the baseline library's
``tl_cpu_features``, i.e. CPUID and the OS's register-state check; /proc/cpuinfo when the
baseline is missing), loads it with ctypes, checks its version and ISA class and sets the
argument types of every function once (plain ints and None then pass straight through).

``TRADELAB_ISA=avx512|avx2|baseline`` (read at the first use) forces a variant; forcing
one the CPU cannot run or one that is not built raises :class:`AccelError` naming the
variant and the CPU's flags. :func:`load` loads any variant explicitly and
:func:`using` makes one the active one for a while (tests and benchmarks compare them in
one process: the libraries export only their entry points and are loaded RTLD_LOCAL, so
they do not bind to each other).

See docs/accel.md.
"""

from __future__ import annotations

import contextlib
import ctypes
import importlib.util
import os
import platform
from collections.abc import Iterator
from types import SimpleNamespace
from typing import Any

import torch

ENV = "TRADELAB_ISA"
VERSION = 1  # must equal TL_ACCEL_VERSION in src/common.h
VARIANTS = ("avx512", "avx2", "baseline")  # best first
VECTOR_BYTES = {"avx512": 64, "avx2": 32, "baseline": 16}
# The CPU features each variant's instructions need (its -m flags).
REQUIRES = {"avx512": ("avx512f", "avx512vl", "avx512bw", "avx512dq", "avx2", "fma"),
            "avx2": ("avx2", "fma"), "baseline": ()}
# Bits of tl_cpu_features (src/cpu.c).
_CPU_BITS = {"sse2": 1, "avx2": 2, "fma": 4, "avx512f": 8, "avx512vl": 16, "avx512bw": 32,
             "avx512dq": 64, "neon": 128}
FLAGS = tuple(_CPU_BITS)
_X86 = platform.machine().lower() in ("x86_64", "amd64", "x64", "i386", "i686")


class AccelError(RuntimeError):
    """A variant cannot be used: not built, stale, or not runnable on this CPU."""


_L, _P, _D, _I = ctypes.c_long, ctypes.c_void_p, ctypes.c_double, ctypes.c_int
# C function (without the tl_ prefix and the _f32 / _f64 suffix) -> (argtypes, restype).
SIGNATURES: dict[str, tuple[list, object]] = {
    "lstm_fwd": ([_L] * 4 + [_P] * 6 + [_L] + [_P] * 9, None),
    "lstm_bwd": ([_L] * 3 + [_P] * 12, None),
    "lstm_wgrad": ([_L] * 2 + [_P] * 2, None),
    "head_fwd": ([_L] * 5 + [_P] * 7, _I),   # nonzero: out of memory
    "head_bwd": ([_L] * 5 + [_P] * 11, _I),
    "run_fwd": ([_L] * 4 + [_P] * 9, None),
    "run_bwd": ([_L] * 4 + [_P] * 16, None),
    "ppo_loss": ([_L] * 2 + [_P] * 6 + [_D] * 3 + [_P] * 3, None),
}
_SUFFIX = {torch.float32: "f32", torch.float64: "f64"}


class Kernels:
    """One loaded variant: ``variant``, ``path``, ``vector_bytes``, and per dtype a
    namespace of its typed C functions (:meth:`fns`: ``fns(torch.float32).lstm_fwd``)."""

    def __init__(self, variant: str, path: str, lib: ctypes.CDLL, vector_bytes: int):
        self.variant, self.path, self.lib, self.vector_bytes = variant, path, lib, vector_bytes
        self._by_dtype = {}
        for dtype, sfx in _SUFFIX.items():
            ns = SimpleNamespace()
            for name, (argtypes, restype) in SIGNATURES.items():
                fn = getattr(lib, f"tl_{name}_{sfx}")
                fn.argtypes, fn.restype = argtypes, restype
                setattr(ns, name, fn)
            self._by_dtype[dtype] = ns

    def fns(self, dtype: torch.dtype) -> SimpleNamespace:
        """The C functions for tensors of ``dtype`` (float32 or float64)."""
        try:
            return self._by_dtype[dtype]
        except KeyError:
            raise TypeError(f"strategies.accel kernels take float32 or float64 tensors, "
                            f"got {dtype}") from None

    def __repr__(self) -> str:
        return f"Kernels({self.variant!r}, {self.path!r})"


# ---------------------------------------------------------------- the CPU

def _cpuinfo() -> tuple[str | None, set[str]]:
    """(model name, flag words) from /proc/cpuinfo (Linux); (None, empty) elsewhere."""
    model: str | None = None
    words: set[str] = set()
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                key, _, value = line.partition(":")
                key = key.strip().lower()
                if model is None and key in ("model name", "cpu model", "hardware"):
                    model = value.strip()
                elif key in ("flags", "features") and not words:
                    words = set(value.split())
    except OSError:
        pass
    return model, words


_cpu_cache: dict[str, Any] = {}


def cpu() -> dict:
    """{"model": name or None, "flags": {flag: bool} for :data:`FLAGS`, "source": where
    they came from}. The baseline library's ``tl_cpu_features`` (CPUID + the OS's
    register-state check) when it is built, else /proc/cpuinfo."""
    if not _cpu_cache:
        model, words = _cpuinfo()
        if model is None:
            model = platform.processor() or None
        flags, source = None, "/proc/cpuinfo"
        path = _path("baseline")
        if path is not None:
            try:
                lib = ctypes.CDLL(path)
                lib.tl_cpu_features.restype = ctypes.c_int
                bits = lib.tl_cpu_features()
                flags = {k: bool(bits & b) for k, b in _CPU_BITS.items()}
                source = "tl_cpu_features (baseline library)"
            except (OSError, AttributeError):
                flags = None
        if flags is None:
            flags = {k: k in words for k in _CPU_BITS}
            flags["neon"] = "asimd" in words or "neon" in words or (
                platform.machine().lower() in ("aarch64", "arm64"))
            flags["sse2"] = flags["sse2"] or (_X86 and platform.machine().endswith("64"))
        _cpu_cache.update(model=model, flags=flags, source=source)
    return {"model": _cpu_cache["model"], "flags": dict(_cpu_cache["flags"]),
            "source": _cpu_cache["source"]}


def _flag_text() -> str:
    info = cpu()
    have = [k for k, v in info["flags"].items() if v]
    return (f"{info['model'] or platform.machine()} with "
            f"{', '.join(have) if have else 'none of ' + ', '.join(FLAGS)}")


def cpu_can_run(variant: str) -> tuple[bool, str | None]:
    """Whether this CPU can run ``variant``'s instructions, and why not."""
    if variant not in VARIANTS:
        raise AccelError(f"unknown variant {variant!r}: use one of {', '.join(VARIANTS)}")
    if variant != "baseline" and not _X86:
        return False, (f"the {variant} variant is x86-64 only; this is "
                       f"{platform.machine()}")
    flags = cpu()["flags"]
    missing = [f for f in REQUIRES[variant] if not flags.get(f)]
    if missing:
        return False, (f"the {variant} variant needs {', '.join(REQUIRES[variant])}; this "
                       f"CPU ({_flag_text()}) lacks {', '.join(missing)}")
    return True, None


# ---------------------------------------------------------------- the libraries

def module_name(variant: str) -> str:
    return f"strategies.accel._kernels_{variant}"


def _path(variant: str) -> str | None:
    """The built library of ``variant``, or None."""
    try:
        spec = importlib.util.find_spec(module_name(variant))
    except (ImportError, ValueError):
        return None
    path = spec.origin if spec is not None else None
    return path if path and os.path.isfile(path) else None


def built(variant: str) -> str | None:
    """The file of ``variant``'s library when it is built, else None."""
    return _path(variant)


_loaded: dict[str, Kernels] = {}


def load(variant: str) -> Kernels:
    """The kernels of ``variant`` (loaded once per process), or :class:`AccelError`: an
    unknown name, a CPU that cannot run it, a library that is not built, does not load,
    or is of another version (a stale build) or class."""
    if variant in _loaded:
        return _loaded[variant]
    ok, why = cpu_can_run(variant)
    if not ok:
        raise AccelError(why)
    path = _path(variant)
    if path is None:
        raise AccelError(f"{module_name(variant)} is not built, so the {variant} variant "
                         f"is unavailable (pip install -e . builds it; it needs gcc or "
                         f"clang). CPU: {_flag_text()}")
    try:
        lib = ctypes.CDLL(path)
        lib.tl_accel_version.restype = ctypes.c_int
        lib.tl_accel_isa.restype = ctypes.c_char_p
        lib.tl_accel_vector_bytes.restype = ctypes.c_int
        version = lib.tl_accel_version()
        if version != VERSION:
            raise AccelError(f"{path} is version {version}, strategies.accel needs "
                             f"{VERSION}: reinstall (pip install -e .) to rebuild it")
        isa = lib.tl_accel_isa().decode()
        if isa != variant:
            raise AccelError(f"{path} was built for {isa}, not {variant}: reinstall "
                             f"(pip install -e .) to rebuild it")
        kernels = Kernels(variant, path, lib, lib.tl_accel_vector_bytes())
    except OSError as e:
        raise AccelError(f"{path} could not be loaded: {e}") from e
    except AttributeError as e:  # a function missing: built from other sources
        raise AccelError(f"{path} lacks a function ({e}): a stale build, reinstall "
                         f"(pip install -e .) to rebuild it") from e
    _loaded[variant] = kernels
    return kernels


def variant_table() -> list[tuple[str, bool, str | None]]:
    """(variant, whether to test it, why not) for every variant, best first: what the
    tests parametrise over. A variant is tested where this CPU can run it, built or not
    (a build that lacks it fails its tests), unless nothing at all is built (a tree
    without compiled code, e.g. no C compiler: every variant is skipped with that
    reason)."""
    if not any(_path(v) for v in VARIANTS):
        why = (f"strategies.accel is not built ({', '.join(map(module_name, VARIANTS))} "
               f"missing: pip install -e . builds them, with gcc or clang)")
        return [(v, False, why) for v in VARIANTS]
    return [(v, *cpu_can_run(v)) for v in VARIANTS]


def runnable() -> list[str]:
    """The variants this CPU can run that are built, best first."""
    return [v for v in VARIANTS if cpu_can_run(v)[0] and _path(v) is not None]


# ---------------------------------------------------------------- the active variant

_state: dict[str, Any] = {}  # "kernels": Kernels | None, "reason", "forced"


def _select() -> None:
    forced = os.environ.get(ENV, "").strip().lower() or None
    if forced in ("auto",):
        forced = None
    _state.update(kernels=None, reason=None, forced=forced)
    if forced is not None:
        if forced not in VARIANTS:
            _state["reason"] = (f"{ENV}={forced!r}: use one of {', '.join(VARIANTS)} (or "
                                f"leave it unset for the best one this CPU runs)")
            return
        try:
            _state["kernels"] = load(forced)
        except AccelError as e:
            _state["reason"] = f"{ENV}={forced}: {e}"
        return
    reasons = []
    for v in VARIANTS:
        ok, why = cpu_can_run(v)
        if not ok:
            continue
        try:
            _state["kernels"] = load(v)
            return
        except AccelError as e:
            reasons.append(str(e))
    _state["reason"] = "; ".join(reasons) or "no variant is built for this CPU"


def active() -> Kernels:
    """The kernels in use (selected on first call), or :class:`AccelError` with the
    reason."""
    kernels = _state.get("kernels")
    if kernels is not None:
        return kernels
    if not _state:
        _select()
        kernels = _state["kernels"]
        if kernels is not None:
            return kernels
    raise AccelError(f"strategies.accel kernels unavailable: {_state['reason']}")


def state() -> dict:
    """{"kernels", "reason", "forced"} after selection (selects on first call)."""
    if not _state:
        _select()
    return dict(_state)


def reselect() -> None:
    """Forget the selection (the next use reads ``TRADELAB_ISA`` again). For tests."""
    _state.clear()


@contextlib.contextmanager
def using(variant: str) -> Iterator[Kernels]:
    """Make ``variant`` the active kernels inside the block (tests and benchmarks; not
    thread-safe). Raises :class:`AccelError` if it cannot be loaded."""
    kernels = load(variant)
    saved = dict(state())
    _state.update(kernels=kernels, reason=None, forced=variant)
    try:
        yield kernels
    finally:
        _state.clear()
        _state.update(saved)
