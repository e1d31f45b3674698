"""JSON documents of results: NaN and infinities become ``null`` (JSON has neither),
numpy scalars become Python numbers, and files are written atomically (temp file +
rename), so a reader never sees half a file.

See docs/result-files.md."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from data_pipeline.atomic import write_text_atomic


def json_safe(obj):
    """A copy of ``obj`` (nested dicts, lists, tuples) that ``json.dumps(...,
    allow_nan=False)`` accepts: NaN/inf -> None, numpy scalars -> Python, datetime64 ->
    its ISO text, dict keys -> str."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.datetime64):
        return str(obj)
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def write_json(path: str | Path, doc) -> Path:
    """Write ``json_safe(doc)`` indented, atomically; returns the path."""
    path = Path(path)
    write_text_atomic(path, json.dumps(json_safe(doc), indent=2, default=str,
                                       allow_nan=False))
    return path
