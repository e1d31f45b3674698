"""Holes of a stored series that the exchange answered it does not have (outages).

A hole between stored candles is either an **outage** (the exchange has no candles there)
or history that is simply **not stored**; only the exchange's answer tells them apart. So
a hole ``[start, end)`` becomes an outage only through :mod:`data_pipeline.holes`, which
asks for the candles from ``start`` to the stored candle at ``end``: an answer whose first
candle is the one at ``end`` proves the hole, and is kept with the record as its
**evidence**; an empty answer proves nothing and records nothing.

The record is ``<store>/<timeframe>/pair=<PAIR-KEY>/_outages.json``, written atomically
under the series' write lock (:meth:`CandleStore.record_outages`). Entries without evidence
(written before format version 2) count as unverified until a download or ``tradelab data
repair`` checks them again. docs/store.md ("Layout": the outage record) is the reference:
the file's format and what "verified" means."""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import pandas as pd

from data_pipeline.atomic import write_text_atomic
from data_pipeline.errors import DataError
from data_pipeline.validate import TimestampLike

OUTAGES_FILE = "_outages.json"
FORMAT_VERSION = 2  # entries carry the evidence of the exchange's answer
LEGACY_OUTAGES_FILE = "outages.json"  # the name before the hive store layout

# (start, end) of a confirmed hole, epoch nanoseconds, half-open.
Interval = tuple[int, int]


def _ns(ts: TimestampLike) -> int:
    t = pd.Timestamp(ts)
    t = t.tz_localize("UTC") if t.tzinfo is None else t.tz_convert("UTC")
    return int(t.as_unit("ns").value)


def _iso(ns: int) -> str:
    return pd.Timestamp(int(ns), unit="ns", tz="UTC").strftime("%Y-%m-%dT%H:%M:%SZ")


def read_outages(series_dir: str | Path) -> list[dict]:
    """The recorded outages of one series folder, sorted by start (``[]`` when none).
    Each entry: start, end (ISO UTC), bars, source and, from version 2 on, evidence
    (see the module docstring; :func:`verified`). A malformed file is a
    :class:`DataError` naming it."""
    path = Path(series_dir) / OUTAGES_FILE
    if not path.exists():
        path = Path(series_dir) / LEGACY_OUTAGES_FILE
    if not path.exists():
        return []
    try:
        doc = json.loads(path.read_text())
        entries = doc["outages"]
        for e in entries:  # every entry must parse now, not in the middle of a download
            if _ns(e["end"]) <= _ns(e["start"]):
                raise ValueError(f"entry {e} ends before it starts")
            ev = e.get("evidence")
            if ev is not None:
                if not isinstance(ev, dict):
                    raise ValueError(f"entry {e}: evidence is not an object")
                for k in ("since", "until", "first"):
                    _ns(ev[k])
    except (ValueError, KeyError, TypeError) as exc:
        raise DataError(f"{path} is not a valid outage record ({exc}); delete it and the "
                        "next `tradelab data download` checks the holes again") from None
    return sorted(entries, key=lambda e: _ns(e["start"]))


def intervals(entries: Iterable[dict]) -> list[Interval]:
    """Recorded entries -> sorted, merged (start_ns, end_ns) intervals."""
    raw = sorted((_ns(e["start"]), _ns(e["end"])) for e in entries)
    merged: list[list[int]] = []
    for a, b in raw:
        if merged and a <= merged[-1][1]:
            merged[-1][1] = max(merged[-1][1], b)
        else:
            merged.append([a, b])
    return [(a, b) for a, b in merged]


def verified(entry: dict) -> bool:
    """Whether a recorded entry is a fact: the evidence of an exchange answer that covers it,
    or a hole of the synthetic market. Entries of older tradelab versions (no evidence)
    are not."""
    if str(entry.get("source", "")) == "synthetic":
        return True
    ev = entry.get("evidence")
    if not isinstance(ev, dict):
        return False
    try:
        since, until, first = _ns(ev["since"]), _ns(ev["until"]), _ns(ev["first"])
    except (KeyError, ValueError, TypeError):
        return False
    return since <= _ns(entry["start"]) and _ns(entry["end"]) <= first <= until


def evidence(since_ns: int, until_ns: int, first_ns: int) -> dict:
    """The evidence of one answer: the request's since .. until (open times, inclusive) and
    the first candle the answer held."""
    return {"since": _iso(since_ns), "until": _iso(until_ns), "first": _iso(first_ns)}


def covered(start_ns: int, end_ns: int, known: list[Interval]) -> bool:
    """Whether the hole [start_ns, end_ns) lies inside one merged confirmed interval."""
    return any(a <= start_ns and end_ns <= b for a, b in known)


def merge_entries(old: list[dict], new: Iterable[dict], drop: Iterable[Interval] = (),
                  ) -> list[dict]:
    """``old`` without the non-synthetic entries that overlap a span of ``drop`` (holes
    just checked again: their old verdict is replaced), plus the ``new`` entries (each with
    start, end, bars, source, evidence). An entry already recorded with the same start and
    end is replaced by the new one. Sorted by start."""
    drop = list(drop)
    new = list(new)
    spans = {(_ns(e["start"]), _ns(e["end"])) for e in new}

    def keep(e: dict) -> bool:
        a, b = _ns(e["start"]), _ns(e["end"])
        if (a, b) in spans:
            return False
        if str(e.get("source", "")) == "synthetic":
            return True
        return not any(a < y and x < b for x, y in drop)

    out = [e for e in old if keep(e)] + new
    return sorted(out, key=lambda e: (_ns(e["start"]), str(e.get("source", ""))))


def entry(start_ns: int, end_ns: int, bar_ns: int, source: str,
          proof: dict | None) -> dict:
    """One record entry for the hole [start_ns, end_ns) (``proof``: :func:`evidence`)."""
    out = {"start": _iso(start_ns), "end": _iso(end_ns), "bars": int((end_ns - start_ns)
                                                                   // bar_ns),
           "source": source}
    if proof is not None:
        out["evidence"] = proof
    return out


def write_outages(series_dir: str | Path, entries: list[dict]) -> Path:
    """Write the record atomically (the caller holds the series' write lock); a record
    under the old name is removed once the new one is written."""
    path = Path(series_dir) / OUTAGES_FILE
    doc = {"version": FORMAT_VERSION, "outages": entries}
    out = write_text_atomic(path, json.dumps(doc, indent=1) + "\n")
    (Path(series_dir) / LEGACY_OUTAGES_FILE).unlink(missing_ok=True)
    return out


def missing_runs(start_ns: int, end_ns: int, bar_ns: int,
                 present_ns: np.ndarray) -> list[tuple[int, int]]:
    """The runs of bars of [start_ns, end_ns) (a hole on the bar grid) that are not in
    ``present_ns`` (open times, int64 ns): half-open (start, end) pairs in ns."""
    grid = np.arange(start_ns, end_ns, bar_ns, dtype=np.int64)
    if not len(grid):
        return []
    missing = ~np.isin(grid, present_ns)
    if not missing.any():
        return []
    edges = np.flatnonzero(np.diff(np.r_[0, missing.astype(np.int8), 0]))
    return [(int(grid[a]), int(grid[b - 1] + bar_ns)) for a, b in zip(edges[::2], edges[1::2],
                                                                       strict=True)]
