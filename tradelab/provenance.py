"""What a run folder records so any figure can be traced back and rerun: package versions,
the git commit of the code, and a fingerprint of the data."""

from __future__ import annotations

import importlib.metadata
import platform
import subprocess
from pathlib import Path

PACKAGES = ("tradelab", "numpy", "pandas", "pyarrow", "torch", "gymnasium", "ccxt", "plotly")


def package_versions(packages: tuple[str, ...] = PACKAGES) -> dict[str, str]:
    versions = {"python": platform.python_version()}
    for name in packages:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def git_commit(path: str | Path | None = None) -> str:
    """The commit of the source tree (with '+dirty' for uncommitted changes), or 'unknown'."""
    cwd = Path(path) if path else Path(__file__).resolve().parent
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=cwd, capture_output=True,
                                text=True, timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=cwd, capture_output=True, text=True, timeout=10).stdout
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return commit + ("+dirty" if dirty.strip() else "")


def data_fingerprint(panel) -> dict:
    """Pairs, ranges and a content hash of a :class:`~data_pipeline.panel.MarketPanel`."""
    ts = panel.timestamps
    return {
        "hash": panel.fingerprint(),
        "pairs": list(panel.pairs),
        "first_bar": str(ts[0]) if len(ts) else None,
        "last_bar": str(ts[-1]) if len(ts) else None,
        "bars": int(panel.n_bars),
        "train_end": str(panel.train_end),
        "timeframe": panel.timeframe,
        "shift_minutes": int(panel.shift_minutes),
        "synthetic": bool(panel.synthetic),
    }


def provenance(panel=None) -> dict:
    out = {"versions": package_versions(), "git_commit": git_commit()}
    if panel is not None:
        out["data"] = data_fingerprint(panel)
    return out
