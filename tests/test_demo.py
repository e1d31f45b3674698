"""`tradelab demo` end to end on a small budget (real CLI, real training), and the CLI's
error paths for experiment / shift / dashboard."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest


@pytest.mark.slow
def test_demo_runs_the_whole_pipeline(cli, tmp_path):
    out = tmp_path / "demo"
    r = cli("demo", "--out", out, "--preset", "tiny", "--seeds", "0", "--epochs", "1",
            "--shifts", "-5..5:5", "--workers", "1")
    assert r.exit_code == 0, r.stdout + r.stderr
    assert "SYNTHETIC" in r.stdout and "nothing is downloaded" in r.stdout
    # The progress counts epochs across all workers (2 runs x 1 epoch) with an ETA.
    assert re.search(r"epochs\b.*\b2/2 .*2/2 runs.*ETA", r.stdout + r.stderr), r.stderr
    match = re.search(r"Open (\S+dashboard\.html)", r.stdout.replace("\n", ""))
    assert match, r.stdout
    page = Path(match.group(1))
    assert page.exists() and page.stat().st_size > 1_000_000  # plotly.js embedded
    # Features went through the panel files: the experiment reads them, not the generator.
    spec = json.loads((out / "experiment.json").read_text())["spec"]
    assert spec["data"]["kind"] == "features"
    assert sorted(p.name for p in (out / "features").glob("*.npz")) == [
        "1h_shift+0.npz", "1h_shift+5.npz", "1h_shift-5.npz"]
    assert [m["lam"] for m in json.loads((out / "table1.json").read_text())["methods"]] == [
        0.0, 0.3]
    assert "SYNTHETIC" in (out / "table1.md").read_text()  # labelled via the panels' flag
    sweep = json.loads((out / "shift" / "shift.json").read_text())
    assert sweep["shifts"] == [-5, 0, 5] and set(sweep["methods"]) == {"0.0", "0.3"}

    # Rerun: every run is finished, so nothing is retrained; features are reused.
    again = cli("demo", "--out", out, "--preset", "tiny", "--seeds", "0", "--epochs", "1",
                "--shifts", "-5..5:5", "--workers", "1")
    assert again.exit_code == 0 and "reusing" in again.stdout

    # A sub-period sweep through `tradelab shift`.
    s = cli("shift", "--run", out, "--shifts", "0,5", "--period", "2021-01-20..2021-02-10")
    assert s.exit_code == 0, s.stdout + s.stderr
    assert "nan" not in s.stdout  # one seed: no std is shown, not 'nan'
    sub = json.loads((out / "shift" / "shift.json").read_text())
    assert sub["period"] == "2021-01-20..2021-02-10" and sub["bars"]["train"][0] > 0
    assert sub["bars"]["test"] == [0, 0] and sub["methods"]["0.0"]["test"]["mean"] == [
        None, None]


def test_cli_errors_are_one_clear_line(cli, tmp_path):
    r = cli("experiment", "--features", tmp_path / "nowhere", "--out", tmp_path / "x")
    assert r.exit_code == 2 and "no market panel" in r.stderr and "--synthetic" in r.stderr
    r = cli("experiment", "--synthetic", "huge", "--out", tmp_path / "x")
    assert r.exit_code == 2 and "tiny" in r.stderr
    r = cli("experiment", "--synthetic", "tiny", "--seeds", "3-1", "--out", tmp_path / "x")
    assert r.exit_code == 2 and "--seeds" in r.stderr
    r = cli("shift", "--run", tmp_path, "--shifts", "0")
    assert r.exit_code == 2 and "not an experiment folder" in r.stderr
    r = cli("shift", "--run", tmp_path, "--shifts", "9..1")
    assert r.exit_code == 2 and "LOW..HIGH" in r.stderr
    r = cli("dashboard", tmp_path)
    assert r.exit_code == 2 and "neither an experiment folder" in r.stderr
    assert not (tmp_path / "x").exists()  # nothing written on bad input
