"""Which reference code each part of the compiled backend mirrors, and the record of it that
the build writes (docs/accel.md, "When the compiled path runs").

The kernels compute what the Python reference in :mod:`strategies` computes only while
that Python is the code they were written against. :data:`MIRRORS` names, for each part of
the native backend, the reference files it mirrors; ``pip install`` (setup.py) writes the
sha256 of each of those files into :data:`RECORD` next to the built libraries, and
:func:`stale` compares them with the files in the tree at run time: an edited file means
the kernels no longer mirror it, and :func:`strategies.backend.select` runs the reference.

Standard library only: setup.py runs this file by path (``runpy``) before the package is
importable.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

# part of the native backend -> the reference files (relative to the source root) it mirrors
MIRRORS: dict[str, tuple[str, ...]] = {
    # lstm.c: RecurrentNet.lstm_step / lstm_sequence (nn.LSTM with episode-start resets)
    "lstm": ("strategies/networks.py",),
    # mlp_head.c: RecurrentNet.head_out (Linear -> activation -> Linear, the head's layout)
    "mlp_head": ("strategies/networks.py",),
    # contractive.c: contractive_norms (Eq. 4 in closed form, the gates it recomputes)
    "contractive": ("strategies/contractive.py",),
    # ppo_loss.c: ppo_loss (clipped surrogate, value loss, entropy, diagnostics)
    "ppo_loss": ("strategies/ppo_loss.py",),
    # accel/flat.py FlatStep: AutogradStep (norm clip, optimizer); accel/direct.py: the
    # minibatch loss (minibatch_terms) and the total loss J (total_loss) by hand
    "gradient_step": ("strategies/update.py",),
}

RECORD = "_built_from.json"  # written next to the kernels by setup.py; not in git
FORMAT = "tradelab-accel-built-from-v1"


def reference_files() -> tuple[str, ...]:
    """Every file some part mirrors, sorted."""
    return tuple(sorted({f for files in MIRRORS.values() for f in files}))


def digest(path: str | Path) -> str:
    """``sha256:<hex>`` of a file's bytes."""
    return "sha256:" + hashlib.sha256(Path(path).read_bytes()).hexdigest()


def record(root: str | Path) -> dict:
    """What the build records: the digest of each mirrored file under ``root``."""
    root = Path(root)
    return {"format": FORMAT, "mirrors": {k: list(v) for k, v in MIRRORS.items()},
            "files": {rel: digest(root / rel) for rel in reference_files()}}


def write_record(root: str | Path, out_dir: str | Path) -> Path:
    """Write :data:`RECORD` for the sources under ``root`` into ``out_dir``."""
    path = Path(out_dir) / RECORD
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record(root), indent=2) + "\n")
    return path


def stale(root: str | Path, kernels_dir: str | Path) -> str | None:
    """Why the kernels in ``kernels_dir`` may not mirror the reference under ``root``
    (one line), or None when every mirrored file is the one they were built against."""
    path = Path(kernels_dir) / RECORD
    try:
        built = json.loads(path.read_text())["files"]
    except FileNotFoundError:
        return (f"the compiled kernels carry no record of the reference code they mirror "
                f"({path} is missing: built by an older setup.py)")
    except (OSError, ValueError, KeyError, TypeError) as exc:
        return f"{path} is unreadable ({exc})"
    root = Path(root)
    changed = []
    for rel in reference_files():
        try:
            now = digest(root / rel)
        except OSError:
            now = None
        if built.get(rel) != now:
            parts = ", ".join(k for k, files in MIRRORS.items() if rel in files)
            changed.append(f"{rel} (mirrored by {parts})")
    if not changed:
        return None
    return f"{'; '.join(changed)} changed since the kernels were built"
