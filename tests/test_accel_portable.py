"""The portable baseline build on another architecture: the fused LSTM forward compiled for
aarch64 (gcc's vector extensions lowered to NEON) and run under qemu-user, against a plain
double-precision LSTM (strategies/accel/check/lstm_check.c). Needs Debian's
gcc-aarch64-linux-gnu and qemu-user (.ci/run installs them); the same check also runs
natively on this machine's baseline build."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

ACCEL = Path(__file__).resolve().parents[1] / "strategies" / "accel"
FLAGS = ["-O3", "-ffast-math", "-fopenmp-simd", "-DTL_ISA_BASELINE=1"]


def _build_and_run(cc: str, tmp_path: Path, runner: list[str]) -> str:
    obj, exe = tmp_path / "lstm.o", tmp_path / "check"
    subprocess.run([cc, *FLAGS, "-c", str(ACCEL / "src" / "lstm.c"), "-o", str(obj)],
                   check=True, capture_output=True, timeout=300)
    subprocess.run([cc, "-O2", str(ACCEL / "check" / "lstm_check.c"), str(obj), "-o",
                    str(exe), "-lm", "-static"], check=True, capture_output=True, timeout=300)
    out = subprocess.run([*runner, str(exe)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    return out.stdout


@pytest.mark.slow
@pytest.mark.tool("gcc")
def test_baseline_lstm_matches_a_double_precision_lstm_here(tmp_path):
    out = _build_and_run("gcc", tmp_path, [])
    assert out.strip().endswith("ok") and out.count("float32") == 3


@pytest.mark.slow
@pytest.mark.tool("aarch64-cross")
def test_baseline_lstm_on_aarch64_neon_under_qemu(tmp_path):
    cc, qemu = shutil.which("aarch64-linux-gnu-gcc"), shutil.which("qemu-aarch64")
    out = _build_and_run(cc, tmp_path, [qemu])
    assert out.strip().endswith("ok") and out.count("float64") == 3
    # The build really is vector code: NEON fused multiply-adds on four float32 lanes.
    dis = subprocess.run(["aarch64-linux-gnu-objdump", "-d", str(tmp_path / "lstm.o")],
                         capture_output=True, text=True, check=True).stdout
    assert dis.count("fmla") > 100 and ".4s" in dis
