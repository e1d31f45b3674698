"""Build, cache and load the small C kernels of :mod:`strategies` (ctypes, no torch headers).

A kernel is one C source string; :func:`load_kernel` compiles it on first use with the system
C compiler (``gcc -O3 -march=native``, ~1 s), caches the shared library in
``~/.cache/tradelab/kernels/`` (``$TRADELAB_CACHE`` overrides; the file name carries a hash of
source, flags and CPU, and is written by atomic rename so concurrent builders race
harmlessly) and loads it with ctypes. It returns None (and logs one warning) when there is
no compiler or the build fails, or when the kernel is switched off by its environment
variable (``TRADELAB_<NAME>_KERNEL=eager``) or by ``TRADELAB_KERNELS=eager`` (all kernels):
callers then run their eager PyTorch version.

:func:`instantiate` turns a template written with ``real_t``, ``SFX``, ``EXP``, ``TANH``,
``SQRT``, ``CLAMP(`` into a float32 (``_f32``) and a float64 (``_f64``) copy; float32 uses the
inlined :data:`C_FAST_MATH` exp/tanh (float32 accuracy), float64 glibc's.
"""

from __future__ import annotations

import ctypes
import hashlib
import logging
import os
import platform
import shutil
import subprocess
import tempfile
from pathlib import Path

import torch

log = logging.getLogger(__name__)

# -ffast-math only at COMPILE time: linking with it would add crtfastmath.o, whose
# constructor turns on flush-to-zero for the whole process (every later torch op).
CFLAGS = ["-O3", "-march=native", "-ffast-math", "-fopenmp-simd", "-fPIC"]
LDLIBS = ["-lmvec", "-lm"]

# float32: an inlined exp (Cody-Waite 2^n split + degree-6 Taylor on |r| <= ln2/2, relative
# error ~2e-7, i.e. float32 rounding) instead of libmvec calls, which were most of the
# kernels' time; double keeps libm/libmvec exp and tanh (the 1e-9 tests).
C_FAST_MATH = r"""
#include <math.h>
#include <stdint.h>
#include <string.h>
static inline float fast_expf(float x) {
  x = x < -87.0f ? -87.0f : (x > 87.0f ? 87.0f : x);
  float n = rintf(x * 1.44269504088896341f);
  float r = x - n * 0.693145751953125f - n * 1.428606765330187e-06f;
  float p = 1.0f + r * (1.0f + r * (0.5f + r * (1.0f / 6 + r * (1.0f / 24 + r * (
      1.0f / 120 + r * (1.0f / 720))))));
  union { int32_t i; float f; } s;
  s.i = ((int32_t)n + 127) << 23;
  return p * s.f;
}
static inline float fast_tanhf(float x) {
  x = x < -40.0f ? -40.0f : (x > 40.0f ? 40.0f : x);
  if (x > -0.0625f && x < 0.0625f) {  /* avoid 1 - 2/(1+e^2x) cancellation near 0 */
    float x2 = x * x;
    return x * (1.0f - x2 * (1.0f / 3 - x2 * (2.0f / 15)));
  }
  return 1.0f - 2.0f / (1.0f + fast_expf(2.0f * x));
}
"""

# Arguments past exp's range only round sigmoid to 0 or 1 anyway; clamping keeps the
# fast-math build (which assumes finite values) away from inf.
_TYPES = {"f32": ("float", "fast_expf", "fast_tanhf", "sqrtf", "80.0f"),
          "f64": ("double", "exp", "tanh", "sqrt", "700.0")}

_libs: dict[str, ctypes.CDLL | None] = {}


def instantiate(template: str) -> str:
    """The float32 and float64 copies of ``template`` after :data:`C_FAST_MATH`."""
    parts = [C_FAST_MATH]
    for sfx, (real, exp, tanh, sqrt, lim) in _TYPES.items():
        body = template
        for a, b in (("SFX", sfx), ("real_t", real), ("EXP", exp), ("TANH", tanh),
                     ("SQRT", sqrt)):
            body = body.replace(a, b)
        body = body.replace("CLAMP(", f"CLAMP_{sfx}(")
        parts.append(f"#define CLAMP_{sfx}(x) ((x) < -{lim} ? -{lim} : ((x) > {lim} ? "
                     f"{lim} : (x)))\n{body}")
    return "\n".join(parts)


def specialize(template: str, fn: str, cases: list[dict[str, int]]) -> str:
    """Compile-time copies of ``fn`` for common sizes.

    Renames ``void fn_SFX(...)`` of ``template`` to an always-inlined ``fn_impl_SFX`` and
    adds an exported ``fn_SFX`` with the same signature that calls it with the integer
    parameters of each case (e.g. ``{"H": 32, "F": 3}``) as literals when they match, else
    with the run-time values. Why: with the hidden size a constant, gcc unrolls the short
    per-env loops (H = 32 is two AVX-512 vectors) and keeps the per-unit scratch in
    registers; the run-time loop overhead was ~40% of the contractive backward.
    """
    head = f"void {fn}_SFX("
    start = template.index(head)
    end = template.index(") {", start)
    params = [p.strip() for p in template[start + len(head):end].split(",")]
    names = [p.replace("*", " ").split()[-1] for p in params]
    impl = template.replace(head, f"static inline __attribute__((always_inline)) void "
                                  f"{fn}_impl_SFX(", 1)
    lines = [f"{head}{', '.join(params)}) {{"]
    for k, case in enumerate(cases):
        cond = " && ".join(f"{n} == {v}" for n, v in case.items())
        args = ", ".join(str(case.get(n, n)) for n in names)
        lines.append(f"  {'if' if k == 0 else 'else if'} ({cond}) {fn}_impl_SFX({args});")
    lines.append(f"  else {fn}_impl_SFX({', '.join(names)});")
    lines.append("}")
    return impl + "\n" + "\n".join(lines) + "\n"


def suffix(dtype: torch.dtype) -> str:
    """The C function suffix for a float32 / float64 tensor."""
    return "f32" if dtype == torch.float32 else "f64"


def disabled(name: str) -> bool:
    """True when ``TRADELAB_<NAME>_KERNEL=eager`` or ``TRADELAB_KERNELS=eager``."""
    for var in (f"TRADELAB_{name.upper()}_KERNEL", "TRADELAB_KERNELS"):
        if os.environ.get(var, "").lower() == "eager":
            return True
    return False


def _cpu_id() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            return next((ln for ln in fh if ln.startswith("flags")), "")
    except OSError:
        return ""


def load_kernel(name: str, source: str, functions: list[str]) -> ctypes.CDLL | None:
    """The compiled library of ``source`` (cached per process and on disk), or None.

    Args:
        name: kernel name (cache file prefix and the environment switch's NAME).
        source: complete C source.
        functions: exported functions; their ctypes ``restype`` is set to None (void).
    """
    if name in _libs:
        return _libs[name]
    if disabled(name):
        _libs[name] = None
        return None
    cc = shutil.which(os.environ.get("CC", "gcc")) or shutil.which("cc")
    key = hashlib.sha256("\0".join([source, *CFLAGS, *LDLIBS, platform.machine(),
                                    _cpu_id()]).encode()).hexdigest()[:16]
    cache = Path(os.environ.get("TRADELAB_CACHE", Path.home() / ".cache" / "tradelab"))
    so = cache / "kernels" / f"{name}_{key}.so"
    lib = None
    try:
        if not so.exists():
            if cc is None:
                raise RuntimeError("no C compiler (gcc/cc) on PATH")
            so.parent.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryDirectory(dir=so.parent) as tmp:
                c_file, o_file, tmp_so = Path(tmp, "k.c"), Path(tmp, "k.o"), Path(tmp, "k.so")
                c_file.write_text(source)
                subprocess.run([cc, *CFLAGS, "-c", str(c_file), "-o", str(o_file)],
                               check=True, capture_output=True, timeout=300)
                subprocess.run([cc, "-shared", str(o_file), "-o", str(tmp_so), *LDLIBS],
                               check=True, capture_output=True, timeout=300)
                os.replace(tmp_so, so)
        lib = ctypes.CDLL(str(so))
        for fn in functions:
            getattr(lib, fn).restype = None
    except (OSError, RuntimeError, AttributeError, subprocess.SubprocessError) as exc:
        detail = getattr(exc, "stderr", b"") or b""
        log.warning("%s: native kernel unavailable (%s %s); using the eager PyTorch version "
                    "(slower; equal up to float rounding)", name, exc,
                    detail.decode(errors="replace")[-500:])
        lib = None
    _libs[name] = lib
    return lib


def forget(name: str) -> None:
    """Drop the per-process cache entry of ``name`` (the next load re-checks the switch)."""
    _libs.pop(name, None)


def ptr(t: torch.Tensor | None) -> ctypes.c_void_p:
    """Data pointer of a contiguous tensor for a C call (NULL for None)."""
    return ctypes.c_void_p(t.data_ptr() if t is not None else None)


def dims(*n: int) -> list[ctypes.c_long]:
    """Integer arguments as C longs."""
    return [ctypes.c_long(int(v)) for v in n]
