"""Epochs done across every run of an experiment, read from the runs' folders while the
workers train (each writes one ``metrics.csv`` row per epoch), so a progress bar can move
every epoch instead of once per finished run, whatever process or Ray worker trains it.

The count of a run is its ``metrics.csv`` rows, or its full epoch budget once ``done.json``
is there (a Ray worker on another machine writes neither here until the run is done: its
progress shows at the end). Files are read incrementally (only the bytes added since the
last poll); a file that shrank (a resumed run truncates epochs logged past its last
checkpoint) is counted again from the start.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from tradelab.runner import DONE

METRICS = "metrics.csv"


@dataclass
class _FileCount:
    offset: int = 0
    lines: int = 0


@dataclass
class EpochCounter:
    """Counts the epochs done by the runs ``names`` under ``runs_dir``.

    Attributes:
        runs_dir: the experiment's ``runs/`` folder.
        names: the run folder names (``lambda0.3_seed2``, ...).
        epochs: the epoch budget of every run (the bar's total is ``len(names) * epochs``).
    """

    runs_dir: Path
    names: list[str]
    epochs: int
    _files: dict[str, _FileCount] = field(default_factory=dict)

    @property
    def total(self) -> int:
        return len(self.names) * self.epochs

    def done(self) -> int:
        """Epochs done so far, summed over the runs (each capped at ``epochs``)."""
        return sum(self.run_epochs(name) for name in self.names)

    def run_epochs(self, name: str) -> int:
        folder = Path(self.runs_dir) / name
        if (folder / DONE).exists():
            return self.epochs
        return min(self.epochs, self._rows(folder / METRICS, name))

    def _rows(self, path: Path, key: str) -> int:
        """Data rows of a CSV file (lines after the header), read incrementally."""
        state = self._files.setdefault(key, _FileCount())
        try:
            size = path.stat().st_size
        except FileNotFoundError:
            self._files[key] = _FileCount()
            return 0
        if size < state.offset:
            state = self._files[key] = _FileCount()
        if size > state.offset:
            with open(path, "rb") as fh:
                fh.seek(state.offset)
                chunk = fh.read(size - state.offset)
            # Count only complete lines; a half-written last line is read next time.
            end = chunk.rfind(b"\n") + 1
            state.lines += chunk.count(b"\n", 0, end)
            state.offset += end
        return max(0, state.lines - 1)
