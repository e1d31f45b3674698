"""Build of the compiled parts; everything else is in pyproject.toml.

Plain C shared libraries (no Python.h) loaded with ctypes, built ahead of time by ``pip
install`` (editable or wheel); each is optional: if one does not compile, pip only warns
and the code that would use it reports why it is unavailable.

* ``backtests._fused``: the backtester's kernel. -O3 and portable code generation (no
  -march=native, the wheel may run on another CPU); no -ffast-math (it changes results);
  -ffp-contract=off so that no multiply-add is fused and the roundings are numpy's.
* ``strategies.accel._kernels_<class>``: the kernels of :mod:`strategies.accel`
  (strategies/accel/src), one library per ISA class, the loader picking at run time the
  best one the CPU can run: ``avx512`` (AVX-512 F/VL/BW/DQ + FMA, 64-byte vectors) and
  ``avx2`` (AVX2 + FMA, 32-byte) on x86-64 only, and ``baseline`` (no -m flags: SSE2 on
  x86-64, NEON on aarch64; 16-byte) everywhere. -ffast-math at COMPILE time only: linking
  with it would add crtfastmath.o, whose constructor turns on flush-to-zero for the whole
  process (every later torch and numpy op). It stays whole (no -fno-finite-math-only):
  that flag undefines __FAST_MATH__, without which glibc's math.h does not declare the
  libmvec vector variants of exp/tanh and the float64 loops go back to scalar calls; the
  kernels are written for finite-math (clamped exp arguments, NaN tests on the bits).
  Linked with libm, and libmvec where the compiler can link it (glibc on x86-64 and recent
  aarch64). Where it cannot (musl, older aarch64 glibc, a toolchain without it), the
  kernels are compiled with -U__FAST_MATH__ so that math.h declares no vector variants:
  the float64 exp/tanh loops then call scalar libm (slower, same numbers). On Linux they
  are linked with -z defs, so that a symbol nothing resolves fails the build (pip's
  warning) instead of the import. Next to them the build writes
  ``strategies/accel/_built_from.json``: the sha256 of each C source it compiled
  (:mod:`strategies.accel.mirrors`), so that kernels older than their sources (an editable
  install not rebuilt) send backend 'auto' to the reference (docs/accel.md).

``TRADELAB_BUILD_ISAS=baseline`` (a comma list of avx512, avx2, baseline; default all that
apply to this machine) builds only those kernel libraries: a quicker build for a throwaway
copy of the tree; the loader then picks among what was built.
"""

import os
import platform
import runpy
import shutil
import sys
import tempfile

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

_FUSED_FLAGS = ["-O3", "-ffp-contract=off"]

_ACCEL_SRC = "strategies/accel/src"
_ACCEL_KERNELS = ["lstm.c", "mlp_head.c", "contractive.c", "ppo_loss.c", "info.c"]
_ACCEL_HEADERS = ["common.h", "real_f32.h", "real_f64.h", "real_undef.h", "lstm_body.h",
                  "mlp_head_body.h", "contractive_body.h", "ppo_loss_body.h"]
_ACCEL_FLAGS = ["-O3", "-ffast-math", "-fopenmp-simd", "-fPIC", "-fvisibility=hidden"]
# ISA class -> compile flags; only the baseline holds cpu.c (run-time detection).
_ACCEL_ISAS = {
    "avx512": ["-mavx512f", "-mavx512vl", "-mavx512bw", "-mavx512dq", "-mavx2", "-mfma"],
    "avx2": ["-mavx2", "-mfma"],
    "baseline": [],
}
_ROOT = os.path.dirname(os.path.abspath(__file__))
_X86_64 = platform.machine().lower() in ("x86_64", "amd64", "x64")


def _wanted_isas() -> set[str]:
    """The ISA classes to build: ``$TRADELAB_BUILD_ISAS`` (comma list), default all."""
    text = os.environ.get("TRADELAB_BUILD_ISAS", "").strip()
    if not text:
        return set(_ACCEL_ISAS)
    wanted = {w.strip().lower() for w in text.split(",") if w.strip()}
    unknown = wanted - set(_ACCEL_ISAS)
    if unknown:
        raise SystemExit(f"TRADELAB_BUILD_ISAS={text!r}: unknown {sorted(unknown)}; use some "
                         f"of {', '.join(_ACCEL_ISAS)}")
    return wanted


def _accel_extensions() -> list[Extension]:
    exts = []
    wanted = _wanted_isas()
    for isa, flags in _ACCEL_ISAS.items():
        if isa not in wanted or (isa != "baseline" and not _X86_64):
            continue
        sources = _ACCEL_KERNELS + (["cpu.c"] if isa == "baseline" else [])
        exts.append(Extension(
            f"strategies.accel._kernels_{isa}",
            [f"{_ACCEL_SRC}/{s}" for s in sources],
            depends=[f"{_ACCEL_SRC}/{h}" for h in _ACCEL_HEADERS],
            define_macros=[(f"TL_ISA_{isa.upper()}", "1")],
            extra_compile_args=flags,
            optional=True,
        ))
    return exts


class _BuildExt(build_ext):
    """Adds the flags for gcc/clang-like compilers; the accel kernels need one (GCC vector
    extensions), so with another compiler (MSVC) they are left out. After the build, the
    record of the C sources the kernels were built from goes next to them (in the build
    folder, and in the source tree for an in-place or editable build)."""

    def run(self) -> None:
        super().run()
        accel = [e for e in self.extensions if e.name.startswith("strategies.accel.")]
        self.inplace, inplace = False, self.inplace
        built = [self.get_ext_fullpath(e.name) for e in accel]
        self.inplace = inplace
        if not any(os.path.exists(p) for p in built):
            return  # no kernel compiled: nothing to vouch for
        mirrors = runpy.run_path(os.path.join(_ROOT, "strategies", "accel", "mirrors.py"))
        mirrors["write_record"](_ROOT, os.path.dirname(built[0]))
        if inplace:
            package_dir = self.get_finalized_command("build_py").get_package_dir(
                "strategies.accel")
            mirrors["write_record"](_ROOT, os.path.join(_ROOT, package_dir))

    def build_extensions(self) -> None:
        if self.compiler.compiler_type != "unix":
            self.extensions = [e for e in self.extensions
                               if not e.name.startswith("strategies.accel.")]
        else:
            mvec = self._links("mvec")
            for ext in self.extensions:
                if ext.name.startswith("strategies.accel."):
                    ext.extra_compile_args = [*_ACCEL_FLAGS, *ext.extra_compile_args,
                                              *([] if mvec else ["-U__FAST_MATH__"])]
                    ext.libraries = [*ext.libraries, *(["mvec"] if mvec else []), "m"]
                    if sys.platform.startswith("linux"):
                        ext.extra_link_args = [*ext.extra_link_args, "-Wl,-z,defs"]
                else:
                    ext.extra_compile_args = [*_FUSED_FLAGS, *ext.extra_compile_args]
        super().build_extensions()

    def _links(self, lib: str) -> bool:
        """Whether the compiler can link a program against ``lib``."""
        tmp = tempfile.mkdtemp(prefix="tradelab-probe-")
        try:
            src = os.path.join(tmp, "probe.c")
            with open(src, "w") as fh:
                fh.write("int main(void) { return 0; }\n")
            objs = self.compiler.compile([src], output_dir=tmp)
            self.compiler.link_executable(objs, "probe", output_dir=tmp, libraries=[lib])
            return True
        except Exception:  # CompileError / LinkError: the library is not there
            return False
        finally:
            shutil.rmtree(tmp, ignore_errors=True)


setup(
    ext_modules=[Extension("backtests._fused", ["backtests/_fused.c"], optional=True),
                 *_accel_extensions()],
    cmdclass={"build_ext": _BuildExt},
)
