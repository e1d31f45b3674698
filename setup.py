"""Build of the one compiled part: the backtester's fused C kernel (``backtests._fused``).

Everything else is in pyproject.toml. The kernel is a plain C shared library (no Python.h)
that ``backtests.engine`` loads with ctypes; it is built ahead of time by ``pip install``
(editable or wheel) and is optional: if it does not compile, pip only warns and the engine
runs its numpy path. Flags: -O3 and portable code generation (no -march=native, the wheel
may run on another CPU); no -ffast-math (it changes results, and linking with it turns on
flush-to-zero for the whole process); -ffp-contract=off so that no multiply-add is fused
and the roundings are numpy's.
"""

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

_UNIX_FLAGS = ["-O3", "-ffp-contract=off"]


class _BuildExt(build_ext):
    """Adds the flags for gcc/clang-like compilers (MSVC keeps its defaults)."""

    def build_extensions(self) -> None:
        if self.compiler.compiler_type == "unix":
            for ext in self.extensions:
                ext.extra_compile_args = [*_UNIX_FLAGS, *ext.extra_compile_args]
        super().build_extensions()


setup(
    ext_modules=[Extension("backtests._fused", ["backtests/_fused.c"], optional=True)],
    cmdclass={"build_ext": _BuildExt},
)
