"""This CPU's peak fp32 multiply-add throughput on one core, measured: the microkernel
benchmarks/fma_peak.c compiled with the system C compiler for every ISA variant the CPU
runs (avx512, avx2, portable) and called through ctypes; and, as a second reference, one
thread of ``torch.mm`` on 2048 x 2048 float32 matrices (what a large, well-blocked matmul
reaches).

Where no C compiler is found (``$CC``, ``cc``, ``gcc``), or none of the variants builds,
the limit is the torch.mm figure, said so in the output.

    python benchmarks/_fma_peak.py
"""

from __future__ import annotations

import ctypes
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

HERE = Path(__file__).resolve().parent
SOURCE = HERE / "fma_peak.c"
sys.path.insert(0, str(HERE.parent))

# variant -> (compiler flags beyond -O2, CPU features it needs); best first
VARIANTS: dict[str, tuple[list[str], tuple[str, ...]]] = {
    "avx512": (["-mavx512f", "-mfma"], ("avx512f", "fma")),
    "avx2": (["-mavx2", "-mfma"], ("avx2", "fma")),
    "portable": ([], ()),
}


@dataclass(frozen=True)
class Peak:
    """One measurement: ``gflops`` (best of the repeats, CPU seconds of this process)."""

    name: str           # 'avx2', 'avx512', 'portable' or 'torch.mm'
    gflops: float
    detail: str         # flags / chains x lanes, or the matmul size

    def line(self) -> str:
        return f"{self.name:9s} {self.gflops:7.1f} GFLOP/s  ({self.detail})"


def compiler() -> str | None:
    """The C compiler to use: ``$CC``, else ``cc``, else ``gcc`` on PATH (None: none)."""
    cc = os.environ.get("CC")
    if cc and shutil.which(cc):
        return cc
    return shutil.which("cc") or shutil.which("gcc")


def cpu_has(features: tuple[str, ...]) -> tuple[bool, str | None]:
    """Whether this CPU has every one of ``features`` (strategies.accel's CPUID check)."""
    from strategies.accel import _loader

    flags = _loader.cpu()["flags"]
    missing = [f for f in features if not flags.get(f)]
    return (not missing, f"this CPU lacks {', '.join(missing)}" if missing else None)


def _build(cc: str, variant: str, folder: Path) -> tuple[ctypes.CDLL | None, str]:
    flags = ["-O2", *VARIANTS[variant][0]]
    lib = folder / f"fma_peak_{variant}.so"
    cmd = [cc, *flags, "-shared", "-fPIC", "-o", str(lib), str(SOURCE)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        return None, f"{' '.join(flags)}: the compiler failed: {proc.stderr.strip()[:200]}"
    dll = ctypes.CDLL(str(lib))
    dll.fma_peak.restype = ctypes.c_double
    dll.fma_peak.argtypes = [ctypes.c_long, ctypes.c_float, ctypes.c_float]
    dll.fma_variant.restype = ctypes.c_char_p
    return dll, " ".join(flags)


def _time_kernel(dll: ctypes.CDLL, seconds: float, repeat: int) -> tuple[float, int, int]:
    """Best GFLOP/s (CPU time) of runs of about ``seconds`` each; (gflops, chains, lanes)."""
    chains, lanes = int(dll.fma_chains()), int(dll.fma_lanes())
    iters = 1 << 16
    while True:  # calibrate: double the iterations until one run takes 1/8 of the target
        t0 = time.process_time()
        dll.fma_peak(iters, 0.999999, 1e-6)
        if time.process_time() - t0 > seconds / 8 or iters > 1 << 36:
            break
        iters *= 2
    iters *= 8
    best = 0.0
    for _ in range(repeat):
        t0 = time.process_time()
        dll.fma_peak(iters, 0.999999, 1e-6)
        dt = time.process_time() - t0
        best = max(best, 2.0 * chains * lanes * iters / dt / 1e9)
    return best, chains, lanes


def fma_peaks(seconds: float = 0.2, repeat: int = 3) -> tuple[list[Peak], list[str]]:
    """Each runnable variant's peak (best first) and one line per variant skipped."""
    cc = compiler()
    if cc is None:
        return [], ["no C compiler found ($CC, cc or gcc on PATH): the microkernel "
                    "benchmarks/fma_peak.c cannot be built"]
    peaks, notes = [], []
    with tempfile.TemporaryDirectory(prefix="fma_peak_") as tmp:
        for variant, (_, needs) in VARIANTS.items():
            ok, why = cpu_has(needs)
            if not ok:
                notes.append(f"{variant} skipped: {why}")
                continue
            dll, flags = _build(cc, variant, Path(tmp))
            if dll is None:
                notes.append(f"{variant} skipped: {flags}")
                continue
            built = dll.fma_variant().decode()
            gflops, chains, lanes = _time_kernel(dll, seconds, repeat)
            peaks.append(Peak(variant, gflops, f"{Path(cc).name} {flags}: {built}, {chains} "
                                               f"chains x {lanes} lanes"))
    return peaks, notes


def torch_mm_peak(n: int = 2048, repeat: int = 3) -> Peak:
    """GFLOP/s (CPU time, best of ``repeat``) of one-thread torch.mm on n x n float32."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        a, b = torch.randn(n, n), torch.randn(n, n)
        out = torch.empty(n, n)
        torch.mm(a, b, out=out)
        best = 0.0
        for _ in range(repeat):
            t0 = time.process_time()
            torch.mm(a, b, out=out)
            best = max(best, 2.0 * n ** 3 / (time.process_time() - t0) / 1e9)
    finally:
        torch.set_num_threads(threads)
    return Peak("torch.mm", best, f"{n} x {n} float32, one thread")


def machine_limit(quick: bool = False) -> tuple[Peak, list[Peak], list[str]]:
    """(the FLOP limit, every measurement, notes): the limit is the best microkernel
    variant, or torch.mm where none could be built."""
    peaks, notes = fma_peaks(seconds=0.1 if quick else 0.2)
    mm = torch_mm_peak()
    if not peaks:
        notes.append("the FLOP limit falls back to torch.mm's large-matmul GFLOP/s")
        return mm, [mm], notes
    return peaks[0], [*peaks, mm], notes


if __name__ == "__main__":
    limit, all_peaks, all_notes = machine_limit()
    for peak in all_peaks:
        print(peak.line())
    for note in all_notes:
        print(note)
    print(f"limit: {limit.name} {limit.gflops:.1f} GFLOP/s")
