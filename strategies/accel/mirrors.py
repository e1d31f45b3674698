"""Which reference code each part of the compiled backend mirrors, and the record of it that
the build writes (docs/accel.md, "When the compiled path runs").

The kernels compute what the Python reference in :mod:`strategies` computes only while
that Python is the code they were written against. :data:`MIRRORS` names, for each part of
the native backend, the reference files it mirrors; ``pip install`` (setup.py) writes the
sha256 of each of those files into :data:`RECORD` next to the built libraries, and
:func:`stale` compares them with the files in the tree at run time: an edited file means
the kernels no longer mirror it, and :func:`strategies.backend.select` runs the reference.

:func:`replaced` catches the other way the running reference can differ from its files:
a function or method of a mirrored module replaced at run time (a monkeypatch).

Standard library only: setup.py runs this file by path (``runpy``) before the package is
importable.
"""

from __future__ import annotations

import ast
import hashlib
import importlib
import inspect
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


def module_name(rel: str) -> str:
    """``strategies/networks.py`` -> ``strategies.networks``."""
    return rel.removesuffix(".py").replace("/", ".")


def defined_in(fn, path: Path) -> bool:
    """Whether ``fn`` (a function, or a wrapper around one) is code from the file ``path``."""
    fn = inspect.unwrap(getattr(fn, "__func__", fn))
    code = getattr(fn, "__code__", None)
    return code is not None and Path(code.co_filename).resolve() == path.resolve()


def _function(value):
    """The function behind a class attribute (method, static/class method, property)."""
    if isinstance(value, property):
        value = value.fget
    value = getattr(value, "__func__", value)
    return value if inspect.isfunction(value) else None


def replaced(modules: tuple[str, ...] | None = None) -> str | None:
    """The first function, class or method of the mirrored modules (default: those of
    :func:`reference_files`) that is not the code in its file, as a dotted name; None when
    each is. The methods ``@dataclass`` generates are not checked."""
    for name in modules or tuple(module_name(f) for f in reference_files()):
        module = importlib.import_module(name)
        path = Path(module.__file__)
        for node in ast.parse(path.read_text()).body:
            live = getattr(module, getattr(node, "name", ""), None)
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                if not defined_in(live, path):
                    return f"{name}.{node.name}"
            elif isinstance(node, ast.ClassDef):
                if not (isinstance(live, type) and live.__module__ == name
                        and live.__qualname__ == node.name):
                    return f"{name}.{node.name}"
                methods = {n.name for n in node.body
                           if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))}
                for attr in methods - set(vars(live)):
                    return f"{name}.{node.name}.{attr}"  # deleted
                dataclass = "__dataclass_fields__" in vars(live)
                for attr, value in vars(live).items():
                    fn = _function(value)
                    if fn is None or (dataclass and attr not in methods
                                      and attr.startswith("__")):
                        continue  # not code, or a method @dataclass wrote
                    if attr not in methods or not defined_in(fn, path):
                        return f"{name}.{node.name}.{attr}"
    return None
