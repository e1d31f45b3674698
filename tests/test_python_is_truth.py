"""The Python is the truth: an edit of a reference file the kernels mirror always runs.

The code the kernels mirror is recorded in strategies/accel/mirrors.py, and the build
records the C sources it compiled; where a mirrored file holds other code, or the kernels
are older than their sources, backend 'auto' runs the reference and says why, and 'native'
is an error naming the file and the fix. The edit test
does what a newcomer does: a copy of the tree, one changed line in
``strategies/ppo_loss.py``, installed editable, then ``tradelab train``. Every run records
the backend that ran. (Subclasses and other losses: tests/test_network_edit.py.)"""

from __future__ import annotations

import csv
import json
import logging
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from data_pipeline.errors import ConfigError
from data_pipeline.panel import panel_path
from data_pipeline.synthetic import synthetic_panel
from strategies import backend as backends
from strategies.accel import mirrors

ROOT = Path(__file__).resolve().parents[1]
STOCK_LINE = "- c2 * entropy"  # in ppo_loss(): loss = policy_loss + c1 * value_loss - c2 * H
EDITED_LINE = "- 50.0 * entropy"
SMALL = """
[ppo]
n_envs = 8
minibatch_envs = 4
rollout_len = 48
ppo_passes = 2
lr = 1e-3
[env]
episode_length = 48
[run]
checkpoint_every = 2
eval_every = 0
"""


def _edit_loss(root: Path) -> None:
    path = root / "strategies" / "ppo_loss.py"
    text = path.read_text()
    assert text.count(STOCK_LINE) == 1, f"{path}: the entropy term moved; update this test"
    path.write_text(text.replace(STOCK_LINE, EDITED_LINE))


def _copy(dest: Path, files) -> Path:
    """``files`` (relative to this checkout) copied under ``dest``."""
    for rel in files:
        (dest / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(ROOT / rel, dest / rel)
    return dest


def test_the_tree_holds_the_code_the_kernels_mirror(tmp_path):
    """Fails after an edit of a mirrored reference file: then either port the edit to the
    kernels (strategies/accel/src) or leave it to the reference, check tests/test_accel_*
    still pass, and paste ``python -m strategies.accel.mirrors``'s table into
    strategies/accel/mirrors.py."""
    assert {"strategies/networks.py", "strategies/ppo_loss.py", "strategies/contractive.py",
            "strategies/update.py"} <= set(mirrors.reference_files())
    assert mirrors.changed_reference(ROOT) is None, (
        "a mirrored reference file changed: see this test's docstring")
    # what counts is the code: a comment or a docstring is no edit, a changed term is
    tree = _copy(tmp_path, mirrors.reference_files())
    loss = tree / "strategies" / "ppo_loss.py"
    loss.write_text(loss.read_text().replace('"""The loss J', '"""The PPO loss J')
                    .replace("    log_probs = ", "    log_probs: torch.Tensor = ") + "# x\n")
    assert mirrors.changed_reference(tree) is None  # a docstring, an annotation, a comment
    _edit_loss(tree)
    assert mirrors.changed_reference(tree) == (
        "strategies/ppo_loss.py is not the code the compiled ppo_loss mirrors")
    # of strategies/ppo.py only the minibatch loss's hand-over counts
    ppo = tree / "strategies" / "ppo.py"
    text = ppo.read_text()
    ppo.write_text(text.replace("progress_bar: bool = True", "progress_bar: bool = False"))
    assert "ppo.py" not in mirrors.changed_reference(tree)
    call = "return minibatch_terms(self.actor, self.critic, mb, self.config,"
    assert text.count(call) == 1
    ppo.write_text(text.replace(call, call.replace("self.config,",
                                                   "replace(self.config, c2=0.0),")))
    assert "strategies/ppo.py RecurrentPPO.minibatch_terms is not the code the compiled " \
           "gradient_step mirrors" in mirrors.changed_reference(tree)


def test_the_build_records_its_c_sources_and_git_ignores_the_record(tmp_path):
    sources = sorted(p.relative_to(ROOT).as_posix()
                     for p in (ROOT / mirrors.C_SOURCES).glob("*.[ch]"))
    tree, kernels = _copy(tmp_path / "tree", sources), tmp_path / "kernels"
    assert "strategies/accel/src/ppo_loss_body.h" in sources
    assert "no record" in mirrors.stale_build(tree, kernels)
    doc = json.loads(mirrors.write_record(tree, kernels).read_text())
    assert sorted(doc["sources"]) == sources and mirrors.stale_build(tree, kernels) is None
    body = tree / "strategies/accel/src/ppo_loss_body.h"
    body.write_text(body.read_text() + "\n")
    assert mirrors.stale_build(tree, kernels) == (
        "strategies/accel/src/ppo_loss_body.h changed since the kernels were built")
    assert mirrors.stale_build(tmp_path / "wheel", kernels) is None  # no sources: nothing to do
    if not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    ignored = subprocess.run(["git", "check-ignore", "-q", f"strategies/accel/{mirrors.RECORD}"],
                             cwd=ROOT, check=False)
    assert ignored.returncode == 0, "the build record must be git-ignored"


def _native_here() -> bool:
    return backends.requested("auto") == "auto" and backends.native() is not None


def test_auto_runs_the_reference_where_a_mirrored_file_changed(tmp_path, monkeypatch,
                                                               caplog):
    if not _native_here():
        pytest.skip(f"'auto' runs the {backends.select('auto').label} backend here")
    tree = _copy(tmp_path, mirrors.reference_files())
    _edit_loss(tree)
    monkeypatch.setattr(backends, "changed_reference", lambda: mirrors.changed_reference(tree))
    monkeypatch.setattr(backends, "_warned", set())
    with caplog.at_level(logging.WARNING, logger="strategies.backend"):
        chosen = backends.select("auto")
        backends.select("auto")  # one line per process, not per model
    assert chosen.name == "reference" and "strategies/ppo_loss.py" in chosen.reason
    (line,) = [r.getMessage() for r in caplog.records]
    assert line.startswith("strategies/ppo_loss.py is not the code the compiled ppo_loss")
    with pytest.raises(ConfigError, match=r"'native' requested but strategies/ppo_loss\.py .*"
                                          r"port it to strategies/accel/src"):
        backends.select("native")


def test_auto_runs_the_reference_where_the_kernels_are_older_than_their_sources(
        tmp_path, monkeypatch, caplog):
    if not _native_here():
        pytest.skip(f"'auto' runs the {backends.select('auto').label} backend here")
    monkeypatch.setattr(backends, "stale_build",
                        lambda: mirrors.stale_build(ROOT, tmp_path))  # no record there
    monkeypatch.setattr(backends, "_warned", set())
    with caplog.at_level(logging.WARNING, logger="strategies.backend"):
        assert backends.select("auto").name == "reference"
    assert "pip install -e . --no-deps" in caplog.records[0].getMessage()
    with pytest.raises(ConfigError, match=r"no record .*pip install -e \. --no-deps"):
        backends.select("native")


@pytest.mark.slow
def test_a_train_run_prints_and_records_its_backend(cli, tmp_path):
    features = tmp_path / "features"
    synthetic_panel("tiny", seed=0).save(panel_path(features, "1h", 0))
    config = tmp_path / "small.toml"
    config.write_text(SMALL)
    out = tmp_path / "run"
    res = cli("train", "--config", config, "--features", features, "--out", out,
              "--epochs", "1", "--lambda", "0")
    assert res.exit_code == 0, res.stderr
    want = backends.select("auto").record()
    assert json.loads((out / "provenance.json").read_text())["backend"] == want
    assert json.loads((out / "config.json").read_text())["backend"] == want
    label = want["name"] + (f" ({want['variant']})" if want["variant"] else "")
    assert f"backend {label}: {want['reason']}" in res.stderr
    # the record beside the config does not stop the run from resuming
    res = cli("train", "--resume", out, "--features", features, "--epochs", "2")
    assert res.exit_code == 0, res.stderr
    resumed = json.loads((out / "provenance.json").read_text())["resumed"]
    assert resumed == [{"epoch": 1, "backend": want}]


# ------------------------------------------------------------------ the edit test
def _train(python: str, features: Path, config: Path, out: Path, **env) -> tuple[float, dict]:
    """``tradelab train --epochs 3 --lambda 0`` in a fresh process; the last epoch's loss
    and the backend its provenance.json names."""
    clean = {k: v for k, v in os.environ.items()
             if k not in ("PYTHONPATH", backends.ENV_VAR, "TRADELAB_ISA")}
    res = subprocess.run([python, "-m", "tradelab.cli", "train", "--config", str(config),
                          "--features", str(features), "--out", str(out), "--epochs", "3",
                          "--lambda", "0"], env={**clean, **env}, cwd=out.parent,
                         capture_output=True, text=True, timeout=600, check=False)
    assert res.returncode == 0, res.stderr
    with open(out / "metrics.csv", newline="") as fh:
        loss = float(list(csv.DictReader(fh))[-1]["loss"])
    return loss, json.loads((out / "provenance.json").read_text())["backend"]


@pytest.mark.slow
def test_an_edit_to_the_loss_runs_under_the_default_backend(tmp_path):
    """A copy of the tree with the entropy weight of ppo_loss changed to 50, installed
    editable (its kernels built by pip) into a throwaway venv over this one's packages:
    the default backend trains the edited loss, and provenance.json says why."""
    if not (ROOT / ".git").exists():
        pytest.skip("needs a git checkout to copy")
    listed = subprocess.run(["git", "ls-files", "-z", "--cached", "--others",
                             "--exclude-standard"], cwd=ROOT, capture_output=True,
                            check=True).stdout.decode().split("\0")
    copy = tmp_path / "copy"
    for rel in filter(None, listed):
        if (ROOT / rel).is_file():
            (copy / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / rel, copy / rel)
    _edit_loss(copy)
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = str(venv / "bin" / "python")
    site = subprocess.run([python, "-c", "import site; print(site.getsitepackages()[0])"],
                          capture_output=True, text=True, check=True).stdout.strip()
    import site as here

    Path(site, "parent-packages.pth").write_text("\n".join(here.getsitepackages()) + "\n")
    # Only the portable kernels are built (a third of the build time): with the edit, no
    # variant may run, and the stock tree's run below uses this checkout's own build.
    subprocess.run([sys.executable, "-m", "pip", "--python", python, "install", "-q",
                    "--no-deps", "--no-build-isolation", "-e", str(copy)], check=True,
                   capture_output=True, timeout=900,
                   env={**os.environ, "TRADELAB_BUILD_ISAS": "baseline"})
    where = subprocess.run([python, "-c", "import strategies; print(strategies.__file__)"],
                           capture_output=True, text=True, check=True,
                           cwd=tmp_path, env={k: v for k, v in os.environ.items()
                                              if k != "PYTHONPATH"}).stdout.strip()
    assert Path(where).is_relative_to(copy)  # the editable install of the copy

    features = tmp_path / "features"
    synthetic_panel("tiny", seed=0).save(panel_path(features, "1h", 0))
    config = tmp_path / "small.toml"
    config.write_text(SMALL)
    stock, stock_backend = _train(sys.executable, features, config, tmp_path / "stock",
                                  PYTHONPATH=str(ROOT))
    edited, edited_backend = _train(python, features, config, tmp_path / "edited")
    forced, _ = _train(python, features, config, tmp_path / "forced",
                       **{backends.ENV_VAR: "reference"})
    assert edited != stock  # the edit changes what trains under the default backend
    assert edited == forced  # ... and what trains is the edited reference itself
    assert edited_backend["name"] == "reference"
    if (copy / "strategies" / "accel" / mirrors.RECORD).exists():  # the kernels built
        assert "strategies/ppo_loss.py" in edited_backend["reason"], edited_backend
    assert stock_backend == backends.select("auto").record()


def test_a_subset_of_kernel_builds_is_named_or_refused():
    """``TRADELAB_BUILD_ISAS`` picks the kernel libraries setup.py builds; a name it does
    not know stops the build with a line naming it and the choices."""
    def extensions(value: str) -> subprocess.CompletedProcess:
        code = ("import sys, runpy, setuptools; setuptools.setup = lambda **kw: print("
                "sorted(e.name for e in kw['ext_modules'])); runpy.run_path('setup.py')")
        return subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                              text=True, env={**os.environ, "TRADELAB_BUILD_ISAS": value})
    only = extensions("baseline")
    assert only.returncode == 0
    assert only.stdout.strip() == "['backtests._fused', 'strategies.accel._kernels_baseline']"
    bad = extensions("avx2,sse9")
    assert bad.returncode != 0 and "TRADELAB_BUILD_ISAS='avx2,sse9': unknown ['sse9']" in \
        bad.stderr
