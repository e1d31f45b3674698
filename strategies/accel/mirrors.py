"""Which reference code each part of the compiled backend mirrors, and the checks that the
code in the tree is still that code (docs/accel.md, "When the compiled path runs").

The kernels compute what the Python reference in :mod:`strategies` computes only while
that Python is the code they were written and tested against. Two records say what that is:

* :data:`VERIFIED` (in this file, committed): for each reference file some part mirrors
  (:data:`MIRRORS`), the digest of its code (:func:`code_digest`: comments, docstrings,
  type annotations and layout do not count) when the kernels were last checked equal to it
  (tests/test_accel_*.py). An edit of that code, before or after any build, makes
  :func:`changed_reference` name the file, and backend 'auto' runs the reference.
* :data:`RECORD` (written by ``pip install``, setup.py, next to the built libraries; not in
  git): the sha256 of the C sources they were compiled from. C sources changed since the
  build (an editable install not rebuilt) make :func:`stale_build` say so.

:func:`replaced` catches the third way the running reference can differ from its files:
a function or method of a mirrored module replaced at run time (a monkeypatch).

After changing a mirrored file on purpose AND porting the change to the kernels (or
checking it changes nothing they compute), ``python -m strategies.accel.mirrors`` prints
the new :data:`VERIFIED` table to paste here.

Standard library only: setup.py runs this file by path (``runpy``) before the package is
importable.
"""

from __future__ import annotations

import ast
import functools
import hashlib
import importlib
import inspect
import json
import os
from pathlib import Path

# part of the native backend -> the reference code it mirrors: files relative to the source
# root, or one definition of a file as "file::Qualified.name"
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
    # minibatch loss (minibatch_terms, which RecurrentPPO's method hands its terms) and the
    # total loss J (total_loss) by hand
    "gradient_step": ("strategies/update.py",
                      "strategies/ppo.py::RecurrentPPO.minibatch_terms"),
}

# reference code (as in MIRRORS) -> code_digest() of the code the kernels are verified to
# mirror
VERIFIED: dict[str, str] = {
    "strategies/contractive.py":
        "code:ce571f1dc77a8f80c26e12f65f8fa90a7604390c7eeb2862fe65207e56017153",
    "strategies/networks.py":
        "code:7acae484b2984c1d14ada04e8c043c3567e79470e55966ae5d23cad8d4b7dba1",
    "strategies/ppo.py::RecurrentPPO.minibatch_terms":
        "code:76a54fadee7355a2726407552e9b68c25a37942fd58c49014d83f8b09783d031",
    "strategies/ppo_loss.py":
        "code:b064771fa62e08090c84fca36204bbe1fbc37e7be314d055f89bb5f23e24d8b0",
    "strategies/update.py":
        "code:4df76a0ad2e1d0c6ddcc8e570596498cc1eb1b5089de0aff7f2433dbfee316ce",
}

C_SOURCES = "strategies/accel/src"  # what the build compiles (*.c, *.h)
RECORD = "_built_from.json"  # written next to the kernels by setup.py; not in git
FORMAT = "tradelab-accel-built-from-v2"


def reference_code() -> tuple[str, ...]:
    """Every file or definition some part mirrors (as in :data:`MIRRORS`), sorted."""
    return tuple(sorted({f for files in MIRRORS.values() for f in files}))


def reference_files() -> tuple[str, ...]:
    """The files of :func:`reference_code`, sorted."""
    return tuple(sorted({entry.partition("::")[0] for entry in reference_code()}))


def _canonical(node) -> object:
    """An AST as nested tuples, without positions, contexts and empty fields (so that
    the same code reads the same on every Python version this project supports)."""
    if isinstance(node, ast.AST):
        return (type(node).__name__, tuple(
            (k, _canonical(v)) for k, v in ast.iter_fields(node)
            if k != "ctx" and v is not None and v != []))
    if isinstance(node, list):
        return tuple(_canonical(v) for v in node)
    return repr(node)


_DIGESTS: dict[tuple, str] = {}  # (path, mtime, size) -> digest: select() runs often


def code_digest(path: str | Path, name: str = "") -> str:
    """``code:<sha256>`` of a Python file's code, or of its definition ``name`` (a
    qualified name such as ``RecurrentPPO.minibatch_terms``): the syntax tree without
    docstrings and type annotations, so comments, docstrings, annotations, blank lines and
    line wrapping do not change it.
    Raises KeyError where the file has no such definition."""
    st = Path(path).stat()
    key = (str(Path(path).resolve()), name, st.st_mtime_ns, st.st_size)
    if key not in _DIGESTS:
        _DIGESTS[key] = _code_digest(Path(path), name)
    return _DIGESTS[key]


def _code_digest(path: Path, name: str) -> str:
    tree: ast.AST = ast.parse(path.read_text())
    for part in filter(None, name.split(".")):
        found = next((n for n in getattr(tree, "body", ()) if getattr(n, "name", None) == part),
                     None)
        if found is None:
            raise KeyError(f"{path} has no definition {name}")
        tree = found
    tree = _Unannotated().visit(tree)
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef,
                              ast.AsyncFunctionDef)) and body
                and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant)
                and isinstance(body[0].value.value, str)):
            node.body = body[1:]
    return "code:" + hashlib.sha256(repr(_canonical(tree)).encode()).hexdigest()


class _Unannotated(ast.NodeTransformer):
    """Drops type annotations, which change no number: ``x: T = v`` reads as ``x = v``."""

    def visit_AnnAssign(self, node: ast.AnnAssign) -> ast.AST | None:
        if node.value is None:
            return None
        return ast.Assign(targets=[node.target], value=self.visit(node.value))

    def visit_arg(self, node: ast.arg) -> ast.arg:
        node.annotation = None
        return node

    def visit_FunctionDef(self, node: ast.FunctionDef) -> ast.AST:
        node.returns = None
        return self.generic_visit(node)

    visit_AsyncFunctionDef = visit_FunctionDef  # type: ignore[assignment]  # same fields


def verified_table(root: str | Path) -> dict[str, str]:
    """:data:`VERIFIED` as the files under ``root`` are now."""
    return {entry: _entry_digest(root, entry) for entry in reference_code()}


def _entry_digest(root: str | Path, entry: str) -> str:
    rel, _, name = entry.partition("::")
    return code_digest(Path(root) / rel, name)


def changed_reference(root: str | Path, verified: dict[str, str] | None = None
                      ) -> str | None:
    """Which mirrored files under ``root`` hold other code than the kernels mirror
    (``verified``, default :data:`VERIFIED`), in one line; None when none does."""
    verified = VERIFIED if verified is None else verified
    changed = []
    for entry in reference_code():
        try:
            now = _entry_digest(root, entry)
        except (OSError, SyntaxError, KeyError):
            now = None
        if verified.get(entry) != now:
            parts = [k for k, files in MIRRORS.items() if entry in files]
            what = entry.replace("::", " ") if "::" in entry else entry
            changed.append(f"{what} is not the code the compiled {', '.join(parts)} "
                           f"{'mirrors' if len(parts) == 1 else 'mirror'}")
    return "; ".join(changed) if changed else None


def _sources(root: Path) -> list[Path]:
    src = root / C_SOURCES
    return sorted([*src.glob("*.c"), *src.glob("*.h")])


def record(root: str | Path) -> dict:
    """What the build records: the sha256 of each C source under ``root``."""
    root = Path(root)
    return {"format": FORMAT, "sources": {p.relative_to(root).as_posix(): _sha256(p)
                                          for p in _sources(root)}}


def _sha256(path: Path) -> str:
    st = path.stat()
    key = ("sha256", str(path), st.st_mtime_ns, st.st_size)
    if key not in _DIGESTS:
        _DIGESTS[key] = hashlib.sha256(path.read_bytes()).hexdigest()
    return _DIGESTS[key]


def write_record(root: str | Path, out_dir: str | Path) -> Path:
    """Write :data:`RECORD` for the C sources under ``root`` into ``out_dir``."""
    path = Path(out_dir) / RECORD
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record(root), indent=2) + "\n")
    return path


def stale_build(root: str | Path, kernels_dir: str | Path) -> str | None:
    """Why the kernels in ``kernels_dir`` may not be built from the C sources under
    ``root`` (one line); None when they are, or where the tree has no C sources (an
    installed wheel)."""
    root = Path(root)
    if not _sources(root):
        return None
    path = Path(kernels_dir) / RECORD
    try:
        built = json.loads(path.read_text())["sources"]
    except FileNotFoundError:
        return (f"the compiled kernels carry no record of the sources they were built from "
                f"({path.name} missing: built by an older setup.py)")
    except (OSError, ValueError, KeyError, TypeError) as exc:
        return f"{path} is unreadable ({exc})"
    now = record(root)["sources"]
    changed = sorted(k for k in now.keys() | built.keys() if now.get(k) != built.get(k))
    return (f"{', '.join(changed)} changed since the kernels were built" if changed
            else None)


def module_name(rel: str) -> str:
    """``strategies/networks.py`` -> ``strategies.networks``."""
    return rel.removesuffix(".py").replace("/", ".")


@functools.lru_cache(maxsize=256)
def _real(path: str) -> str:
    return os.path.realpath(path)


def defined_in(fn, path: Path) -> bool:
    """Whether ``fn`` (a function, or a wrapper around one) is code from the file ``path``."""
    fn = inspect.unwrap(getattr(fn, "__func__", fn))
    code = getattr(fn, "__code__", None)
    return code is not None and _real(code.co_filename) == _real(str(path))


def _function(value):
    """The function behind a class attribute (method, static/class method, property)."""
    if isinstance(value, property):
        value = value.fget
    value = getattr(value, "__func__", value)
    return value if inspect.isfunction(value) else None


_DEFINED: dict[tuple, tuple] = {}  # (path, mtime, size) -> _definitions


def _definitions(path: Path) -> tuple:
    """The top-level functions of a file as (name, None) and its classes as (name, the
    names of the methods in the class body)."""
    st = path.stat()
    key = (str(path.resolve()), st.st_mtime_ns, st.st_size)
    if key not in _DEFINED:
        defs: list[tuple[str, frozenset[str] | None]] = []
        for node in ast.parse(path.read_text()).body:
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                defs.append((node.name, None))
            elif isinstance(node, ast.ClassDef):
                defs.append((node.name, frozenset(
                    n.name for n in node.body
                    if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)))))
        _DEFINED[key] = tuple(defs)
    return _DEFINED[key]


def replaced(modules: tuple[str, ...] | None = None) -> str | None:
    """The first function, class or method of the mirrored modules (default: those of
    the whole files of :func:`reference_code`) that is not the code in its file, as a
    dotted name; None when each is. The methods ``@dataclass`` generates are not checked.
    (A single mirrored definition, such as ``RecurrentPPO.minibatch_terms``, is checked by
    the caller: :func:`strategies.backend.not_stock`.)"""
    whole = tuple(module_name(f) for f in reference_code() if "::" not in f)
    for name in modules or whole:
        module = importlib.import_module(name)
        path = Path(str(module.__file__))
        for def_name, methods in _definitions(path):
            live = getattr(module, def_name, None)
            if methods is None:
                if not defined_in(live, path):
                    return f"{name}.{def_name}"
                continue
            if not (isinstance(live, type) and live.__module__ == name
                    and live.__qualname__ == def_name):
                return f"{name}.{def_name}"
            for attr in methods - set(vars(live)):
                return f"{name}.{def_name}.{attr}"  # deleted
            dataclass = "__dataclass_fields__" in vars(live)
            for attr, value in vars(live).items():
                fn = _function(value)
                if fn is None or (dataclass and attr not in methods
                                  and attr.startswith("__")):
                    continue  # not code, or a method @dataclass wrote
                if attr not in methods or not defined_in(fn, path):
                    return f"{name}.{def_name}.{attr}"
    return None


if __name__ == "__main__":  # print VERIFIED for the files as they are now
    _root = Path(__file__).resolve().parents[2]
    print("VERIFIED: dict[str, str] = {")
    for _rel, _digest in verified_table(_root).items():
        print(f'    "{_rel}":\n        "{_digest}",')
    print("}")
