"""One version, read from one place: ``tradelab.__version__``. pyproject.toml declares the
version dynamic and reads that attribute, the package metadata built from the tree carries
it, and ``tradelab --version`` prints it."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import tomllib
from importlib.metadata import PackageNotFoundError, distribution
from pathlib import Path

import pytest

import tradelab

ROOT = Path(__file__).resolve().parents[1]


def test_the_cli_prints_the_package_version(cli):
    res = cli("--version")
    assert res.exit_code == 0, res.stderr
    assert res.stdout.strip() == f"tradelab {tradelab.__version__}"
    assert re.fullmatch(r"\d+\.\d+\.\d+", tradelab.__version__)


def test_pyproject_has_no_version_of_its_own():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert "version" not in project["project"]
    assert "version" in project["project"]["dynamic"]
    dynamic = project["tool"]["setuptools"]["dynamic"]["version"]
    assert dynamic == {"attr": "tradelab.__version__"}


def test_metadata_built_from_the_tree_has_the_same_version(tmp_path):
    """setuptools' own metadata build (what pip install runs) on a copy of the files it
    reads: the METADATA it writes says ``Version: <tradelab.__version__>``."""
    for name in ("pyproject.toml", "README.md", "tradelab/__init__.py"):
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(ROOT / name, tmp_path / name)
    out = tmp_path / "meta"
    out.mkdir()
    code = ("import sys; from setuptools import build_meta; "
            "print(build_meta.prepare_metadata_for_build_wheel(sys.argv[1]))")
    res = subprocess.run([sys.executable, "-c", code, str(out)], cwd=tmp_path,
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    info = out / res.stdout.strip().splitlines()[-1]
    meta = (info / "METADATA").read_text()
    assert f"\nVersion: {tradelab.__version__}\n" in meta


def test_the_installed_metadata_of_this_tree_agrees():
    """When this source tree is the installed (editable) distribution, its metadata says
    the same version; a stale install (built before a version change) fails here: run
    ``pip install -e .`` again."""
    try:
        dist = distribution("tradelab")
    except PackageNotFoundError:
        pytest.skip("tradelab is not installed (running from the source tree)")
    url = json.loads(dist.read_text("direct_url.json") or "{}").get("url", "")
    if Path(url.removeprefix("file://")).resolve() != ROOT:
        pytest.skip(f"the installed tradelab is {url or 'a wheel'}, not this tree {ROOT}")
    assert dist.version == tradelab.__version__, (
        f"installed metadata says {dist.version}, tradelab.__version__ is "
        f"{tradelab.__version__}: reinstall (pip install -e .)")
