"""Open a page in headless Chromium and report whether every figure rendered without a
JavaScript error; optionally save a screenshot. Used by the tests and ``tradelab dashboard
--check``.

See docs/experiments.md.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

# Flags that keep headless Chromium from reaching out to the network (none here) and from
# needing a sandbox as root.
_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
          "--disable-background-networking", "--disable-component-update", "--disable-sync",
          "--hide-scrollbars"]


@dataclass(frozen=True)
class PageCheck:
    figures: int
    rendered: int
    errors: str

    @property
    def ok(self) -> bool:
        return self.figures > 0 and self.rendered == self.figures and not self.errors


def find_chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


def _run(args: list[str], timeout: float) -> str:
    chromium = find_chromium()
    if chromium is None:
        raise FileNotFoundError("Chromium not found: install Debian's `chromium` package")
    with tempfile.TemporaryDirectory() as profile:
        proc = subprocess.run([chromium, *_FLAGS, f"--user-data-dir={profile}", *args],
                              capture_output=True, text=True, timeout=timeout)
    return proc.stdout


def dump_dom(path: str | Path, timeout: float = 90, budget_ms: int = 20000) -> str:
    """The page's DOM after its scripts ran for up to ``budget_ms`` of virtual time."""
    url = Path(path).resolve().as_uri()
    return _run([f"--virtual-time-budget={budget_ms}", "--dump-dom", url], timeout)


def check_page(path: str | Path, timeout: float = 90, budget_ms: int = 20000) -> PageCheck:
    """Load ``path`` headless, let scripts run for up to ``budget_ms`` of virtual time, and
    read the page's status element."""
    dom = dump_dom(path, timeout, budget_ms)
    match = re.search(r'<div id="tradelab-status"([^>]*)>', dom)
    if not match:
        return PageCheck(0, 0, "status element missing: the page did not load")
    attrs = dict(re.findall(r'([\w-]+)="([^"]*)"', match.group(1)))
    return PageCheck(int(attrs.get("data-figures", 0)), int(attrs.get("data-rendered", 0)),
                     attrs.get("data-errors", ""))


def screenshot(path: str | Path, png: str | Path, width: int = 1400, height: int = 4000,
               timeout: float = 90) -> Path:
    """Save a PNG of the page as Chromium draws it."""
    png = Path(png).resolve()
    url = Path(path).resolve().as_uri()
    _run([f"--window-size={width},{height}", "--virtual-time-budget=20000",
          f"--screenshot={png}", url], timeout)
    if not png.exists():
        raise RuntimeError(f"Chromium wrote no screenshot for {path}")
    return png
