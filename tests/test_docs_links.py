"""The docs name only what a clone has: every relative link in docs/*.md and README.md
resolves to a file (and a heading, where it names one), and every repository path or dotted
module name in the docs, the README, the docstrings and comments of the five packages,
tests/ and benchmarks/, the TOML configs and .ci/run exists. The checker is tested on
made-up files first, so a pass means something."""

from __future__ import annotations

import ast
import io
import itertools
import re
import tokenize
from functools import cache
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("data_pipeline", "strategies", "backtests", "dashboards", "tradelab")
# Top-level entries a rooted path may start with.
ROOTS = (*PACKAGES, "tests", "benchmarks", "docs", ".ci")
SKIP_DIRS = {".git", "__pycache__", "build", ".venv", ".eggs", ".ruff_cache",
             ".pytest_cache", ".mypy_cache"}
# Extensions of files a doc names as part of the repository. Output files (summary.md,
# final.pt, *.parquet in a run folder) are not checked unless rooted at a repo folder.
REPO_EXT = r"(?:py|md|toml|c|h|png|txt|cfg|in)"
SOURCE_EXT = ("py", "c", "h")

_LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
_ROOT_ALT = "|".join(re.escape(r) for r in ROOTS)
_ROOTED = re.compile(r"(?<![\w./~-])((?:" + _ROOT_ALT + r")/[\w.{},*+-]*(?:/[\w.{},*+-]+)*\."
                     + REPO_EXT + r")(?:::(\w+))?(?![\w/])")
_UNROOTED = re.compile(r"(?<![\w./~-])((?:[A-Za-z_][\w{},*-]*/)+[\w{},*-]+\.(?:"
                       + "|".join(SOURCE_EXT) + r"))(?![\w/.])")
_BARE = re.compile(r"(?<![\w./~{},-])([\w*{},-]+\.py)(?![\w/])")
_DOTTED = re.compile(r"(?<![\w./-])((?:" + "|".join(PACKAGES)
                     + r")(?:\.(?:[A-Za-z_]|\{[\w,]+\})(?:\w|\{[\w,]+\})*)+)")


def repo_files(root: Path) -> set[str]:
    """Every file under ``root`` as a posix path relative to it (build folders skipped)."""
    out = set()
    for path in root.rglob("*"):
        rel = path.relative_to(root)
        if any(part in SKIP_DIRS or part.endswith(".egg-info") for part in rel.parts):
            continue
        if path.is_file():
            out.add(rel.as_posix())
    return out


def expand_braces(text: str) -> list[str]:
    """``cartpole_{paper,zoo}.toml`` -> ``cartpole_paper.toml``, ``cartpole_zoo.toml`` (shell
    brace expansion, no nesting)."""
    parts = re.split(r"\{([^{}]*)\}", text)
    if len(parts) == 1:
        return [text]
    choices = [[p] if i % 2 == 0 else p.split(",") for i, p in enumerate(parts)]
    return ["".join(c) for c in itertools.product(*choices)]


def _glob_re(pattern: str, *, suffix: bool) -> re.Pattern:
    body = "".join("[^/]*" if ch == "*" else re.escape(ch) for ch in pattern)
    return re.compile(("(?:^|.*/)" if suffix else "") + body + r"(?:/.*)?\Z")


def path_exists(name: str, files: set[str], *, suffix: bool = False) -> bool:
    """True when every brace expansion of ``name`` is a repo file or folder (``*`` must
    match at least one file); ``suffix``: the name may sit inside any folder."""
    for one in expand_braces(name):
        pat = _glob_re(one.rstrip("/"), suffix=suffix)
        if not any(pat.match(f) for f in files):
            return False
    return True


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces -> '-'."""
    text = re.sub(r"`|\*\*|\[([^\]]*)\]\([^)]*\)", r"\1", heading.strip()).lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors(markdown: str) -> set[str]:
    out: set[str] = set()
    seen: dict[str, int] = {}
    in_fence = False
    for line in markdown.splitlines():
        if line.lstrip().startswith("```"):
            in_fence = not in_fence
            continue
        m = re.match(r"#{1,6}\s+(.*?)\s*#*\s*$", line)
        if m and not in_fence:
            base = slug(m.group(1))
            n = seen.get(base, 0)
            seen[base] = n + 1
            out.add(base if n == 0 else f"{base}-{n}")
    return out


@cache
def _module_names(path: Path) -> tuple[set[str], dict[str, set[str]]]:
    """Top-level names a module defines or imports, and each top-level class's names."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    names: set[str] = set()
    classes: dict[str, set[str]] = {}
    for node in tree.body:
        names |= _bound(node)
        if isinstance(node, ast.ClassDef):
            members: set[str] = set()
            for sub in node.body:
                members |= _bound(sub)
            for sub in ast.walk(node):   # attributes set in methods: self.x = ...
                if isinstance(sub, ast.Attribute) and isinstance(sub.ctx, ast.Store):
                    members.add(sub.attr)
            classes[node.name] = members
    return names, classes


def _bound(node: ast.stmt) -> set[str]:
    if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
        return {node.name}
    if isinstance(node, (ast.Import, ast.ImportFrom)):
        return {(a.asname or a.name).split(".")[0] for a in node.names}
    if isinstance(node, (ast.Assign, ast.AnnAssign, ast.AugAssign)):
        targets = node.targets if isinstance(node, ast.Assign) else [node.target]
        return {n.id for t in targets for n in ast.walk(t) if isinstance(n, ast.Name)}
    if isinstance(node, (ast.If, ast.Try)):
        out: set[str] = set()
        for sub in [*node.body, *getattr(node, "orelse", []), *getattr(node, "finalbody", []),
                    *[s for h in getattr(node, "handlers", []) for s in h.body]]:
            out |= _bound(sub)
        return out
    return set()


@cache
def extension_modules(root: Path) -> list[re.Pattern]:
    """The compiled modules setup.py declares (``Extension("pkg._mod", ...)``; an f-string
    part such as ``{isa}`` matches any word): named in docs, absent in a tree never built."""
    setup = root / "setup.py"
    if not setup.is_file():
        return []
    names = re.findall(r"Extension\(\s*f?[\"']([\w.{}]+)[\"']", setup.read_text("utf-8"))
    return [re.compile(re.sub(r"\\\{\w+\\\}", r"\\w+", re.escape(n)) + r"\Z") for n in names]


def dotted_exists(name: str, root: Path) -> bool:
    """Every brace expansion of ``name`` is a module, a name in one (:func:`_one_dotted_exists`)
    or a compiled module setup.py declares."""
    exts = extension_modules(root)
    for one in expand_braces(name):
        if any(p.match(one) for p in exts):
            continue
        if not _one_dotted_exists(one, root):
            return False
    return True


def _one_dotted_exists(name: str, root: Path) -> bool:
    """``pkg.mod[.name[.member]]``: the longest prefix that is a module or package under
    ``root``, then (if more follows) a name that module binds or a submodule, then (for a
    class) a name of its body. Deeper parts are not checked."""
    parts = name.split(".")
    i = 1
    while i < len(parts):
        base = root.joinpath(*parts[: i + 1])
        if (base.with_suffix(".py")).is_file() or (base / "__init__.py").is_file():
            i += 1
        else:
            break
    mod = root.joinpath(*parts[:i])
    if not (mod.with_suffix(".py").is_file() or (mod / "__init__.py").is_file()):
        return False
    if i == len(parts):
        return True
    if mod.with_suffix(".py").is_file():
        source = mod.with_suffix(".py")
    else:
        source = mod / "__init__.py"
    names, classes = _module_names(source.resolve())
    if parts[i] not in names:
        # a lazily exported name (module __getattr__ over a table of strings) counts too
        if not re.search("[\"']" + re.escape(parts[i]) + "[\"']", source.read_text("utf-8")):
            return False
    if i + 1 < len(parts) and parts[i] in classes:
        return parts[i + 1] in classes[parts[i]]
    return True


def python_prose(source: str) -> str:
    """The docstrings and comments of a Python file, one per line (the text a reader is
    told to trust; string literals in code are data and are not checked)."""
    out: list[str] = []
    tree = ast.parse(source)
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            doc = ast.get_docstring(node, clean=False)
            if doc:
                out.append(doc)
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            out.append(tok.string)
    return "\n".join(out)


def broken_names(text: str, where: Path, root: Path, files: set[str], *,
                 markdown: bool) -> list[str]:
    """Every link (markdown only), path and dotted module name in ``text`` that does not
    exist under ``root``, as ``"<where>: <name>"``."""
    bad: list[str] = []
    rel_dir = where.parent.relative_to(root)
    if markdown:
        for m in _LINK.finditer(text):
            target = m.group(1)
            if re.match(r"[a-z][a-z0-9+.-]*:", target):      # http:, https:, mailto:
                continue
            file_part, _, anchor = target.partition("#")
            if file_part:
                resolved = (root / rel_dir / file_part).resolve()
                try:
                    key = resolved.relative_to(root).as_posix()
                except ValueError:
                    bad.append(f"{where.name}: link {target} (outside the repository)")
                    continue
                if not (key in files or any(f.startswith(key + "/") for f in files)):
                    bad.append(f"{where.name}: link {target}")
                    continue
            else:
                resolved = where
            if anchor and resolved.suffix == ".md" and resolved.is_file():
                if anchor not in anchors(resolved.read_text(encoding="utf-8")):
                    bad.append(f"{where.name}: link {target} (no such heading)")
    for m in _ROOTED.finditer(text):
        name, test = m.group(1), m.group(2)
        if not path_exists(name, files):
            bad.append(f"{where.name}: {name}")
        elif test and name.endswith(".py") and "*" not in name and "{" not in name:
            if not re.search(r"def " + re.escape(test) + r"\b", (root / name).read_text("utf-8")):
                bad.append(f"{where.name}: {name}::{test}")
    for m in _UNROOTED.finditer(text):
        name = m.group(1)
        if name.split("/")[0] in ROOTS or name.startswith(("http", "www")):
            continue
        if not path_exists(name, files, suffix=True):
            bad.append(f"{where.name}: {name}")
    for m in _BARE.finditer(text):      # a module named by its file name alone
        if not path_exists(m.group(1), files, suffix=True):
            bad.append(f"{where.name}: {m.group(1)}")
    for m in _DOTTED.finditer(text):
        name = m.group(1).rstrip(".")
        if re.match(r"\.(?:" + REPO_EXT + r")\b", text[m.end(): m.end() + 6]):
            continue
        if name.split(".")[-1] in ("py", "md", "toml", "json", "csv", "html", "npz"):
            continue
        if not dotted_exists(name, root):
            bad.append(f"{where.name}: {name}")
    return bad


@cache
def _sources() -> list[tuple[Path, str, bool]]:
    out = [(p, p.read_text(encoding="utf-8"), True)
           for p in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]]
    for folder in (*PACKAGES, "tests", "benchmarks"):
        for p in sorted((ROOT / folder).rglob("*.py")):
            out.append((p, python_prose(p.read_text(encoding="utf-8")), False))
    # the shipped and the documented configs, and the CI script: their comments name files too
    for p in [*sorted((ROOT / "tradelab" / "configs").glob("*.toml")),
              *sorted((ROOT / "docs").rglob("*.toml")), ROOT / ".ci" / "run"]:
        if p.is_file():
            out.append((p, p.read_text(encoding="utf-8"), False))
    return out


# ---- the checker on made-up files ------------------------------------------------------


def _tiny_repo(tmp_path: Path) -> Path:
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "a.md").write_text("# Title\n\n## Sizes, --yes and the check\n")
    (tmp_path / "strategies").mkdir()
    (tmp_path / "strategies" / "__init__.py").write_text("")
    (tmp_path / "strategies" / "ppo.py").write_text(
        "class RecurrentPPO:\n    def learn(self):\n        self.epoch = 0\n\n"
        "def helper():\n    pass\n")
    (tmp_path / "tests").mkdir()
    (tmp_path / "tests" / "test_ppo.py").write_text("def test_learns():\n    pass\n")
    return tmp_path


def _check(root: Path, text: str, *, markdown: bool = True) -> list[str]:
    where = root / "docs" / "b.md"
    return broken_names(text, where, root, repo_files(root), markdown=markdown)


def test_checker_accepts_what_exists(tmp_path):
    root = _tiny_repo(tmp_path)
    text = ("[a](a.md), [sizes](a.md#sizes---yes-and-the-check), [up](../strategies/ppo.py), "
            "[web](https://example.org/x.md), `strategies/ppo.py`, "
            "`tests/test_ppo.py::test_learns`, "
            "`tests/test_*.py`, `strategies/{ppo,__init__}.py`, `ppo.py` in prose, "
            "`strategies.ppo.RecurrentPPO.learn`, `strategies.ppo.RecurrentPPO.epoch`, "
            "strategies.ppo.helper, runs/x/summary.md, features/1h.npz")
    assert _check(root, text) == []


def test_checker_names_each_made_up_path(tmp_path):
    root = _tiny_repo(tmp_path)
    text = ("[gone](gone.md) [bad anchor](a.md#no-such-heading) [out](../../etc/passwd) "
            "`strategies/missing.py` `tests/test_ppo.py::test_missing` `strategies/{ppo,nope}.py` "
            "`tests/test_zzz_*.py` `accel/flat_gone.py` `strategies.missing` "
            "`strategies.ppo.no_such_function` `strategies.ppo.RecurrentPPO.fly` `lstm_kernel.py`")
    bad = _check(root, text)
    for name in ("gone.md", "no-such-heading", "passwd", "strategies/missing.py",
                 "test_missing", "strategies/{ppo,nope}.py", "tests/test_zzz_*.py",
                 "accel/flat_gone.py", "strategies.missing", "strategies.ppo.no_such_function",
                 "RecurrentPPO.fly", "lstm_kernel.py"):
        assert any(name in line for line in bad), (name, bad)
    assert len(bad) == 12, bad


def test_checker_reads_docstrings_and_comments_not_code(tmp_path):
    root = _tiny_repo(tmp_path)
    source = ('"""See docs/gone.md."""\nPATH = "docs/also_gone.md"  # and strategies/nope.py\n'
              'def f():\n    """Uses :mod:`strategies.vanished`."""\n')
    bad = _check(root, python_prose(source), markdown=False)
    assert sorted(b.split(": ", 1)[1] for b in bad) == [
        "docs/gone.md", "strategies.vanished", "strategies/nope.py"]


# ---- the repository ---------------------------------------------------------------------


def test_every_link_path_and_module_name_exists():
    files = repo_files(ROOT)
    bad: list[str] = []
    for path, text, markdown in _sources():
        for line in broken_names(text, path, ROOT, files, markdown=markdown):
            bad.append(f"{path.relative_to(ROOT).as_posix()}: {line.split(': ', 1)[1]}")
    assert not bad, "names that do not exist in the repository:\n" + "\n".join(sorted(set(bad)))


def test_docs_do_not_point_outside_the_repository():
    """No doc, README or docstring needs a file a clone lacks (a folder beside the
    repository, design notes or the paper's text kept there)."""
    pattern = re.compile(r"\.\./shared|DESIGN\.md|paper-contractive", re.IGNORECASE)
    bad = [f"{p.relative_to(ROOT).as_posix()}: {m.group(0)}"
           for p, text, _ in _sources() for m in pattern.finditer(text)]
    assert not bad, bad
