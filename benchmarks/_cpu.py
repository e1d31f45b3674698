"""What the benchmarks ran on, in one line: the strategies.accel variant in use (and how it
was chosen), the variants built, the CPU model and its relevant flags.

    python benchmarks/_cpu.py
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def cpu_line() -> str:
    """``strategies.accel.describe()`` on one line."""
    from strategies import accel

    return accel.describe_line()


def print_cpu_line() -> None:
    print(cpu_line(), flush=True)


def start_kernel_bench(requested: str | None = None) -> list[str]:
    """Set up a process to time the compiled kernels: one torch thread, glibc's allocator in
    a trainer's steady state, the CPU line printed. Returns the ISA variants to time: every
    runnable one, or those of the comma-separated ``requested`` that run here."""
    import torch

    from strategies.accel import _loader

    torch.set_num_threads(1)
    # glibc serves allocations above its mmap threshold (128 KB at start) with fresh pages,
    # page faults on first touch in every call. Freeing one large block raises the
    # threshold to its size, the state a trainer process reaches by itself.
    torch.empty(1 << 22).fill_(0)
    print_cpu_line()
    variants = _loader.runnable()
    if requested:
        variants = [v for v in requested.split(",") if v in variants]
    return variants


if __name__ == "__main__":
    print_cpu_line()
