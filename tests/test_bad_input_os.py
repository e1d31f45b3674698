"""Absurd sizes and operating-system errors end in one red line, exit 2, nothing written
(issue 20, items 7 and 8).

Sizes: a training config or a grid whose memory estimate exceeds what the machine has is
refused naming the option before any allocation or file; a grid of more than 1,000 runs
needs --yes, and its size is counted from the range bounds (no list of 10**8 seeds).

OS errors: a read-only folder, a full disk, a file where a folder should be and permission
denied name the path, the option (or TRADELAB_DATA) and the fix. The read-only and
full-disk rows mount a tmpfs (read-only, or 64 kB): they run as root in a sandbox and skip
with the reason where mounting is not permitted; the rows of :func:`os_error_line` itself
run everywhere.
"""

from __future__ import annotations

import errno
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

from tests._cli import one_red_line, snapshot
from tradelab.config import load_train_config
from tradelab.errors import ConfigError, os_error_line
from tradelab.sizes import (
    GRID_CONFIRM,
    available_memory,
    check_grid,
    check_parts,
    count_range,
    count_seeds,
    fmt_bytes,
    train_parts,
)

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def work(tmp_path, monkeypatch):
    """An empty working folder (relative defaults land here) and a TRADELAB_DATA in it."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("TRADELAB_DATA", str(tmp_path / "data"))
    return tmp_path


@pytest.fixture(scope="module")
def candles_csv(tmp_path_factory) -> Path:
    """A CSV of 50,000 one-minute candles (tradelab data import's format; its Parquet
    month files need more than the 64 kB tmpfs of the full-disk rows)."""
    import numpy as np

    path = tmp_path_factory.mktemp("csv") / "btc.csv"
    ts = pd.date_range("2021-01-01", periods=50_000, freq="1min", tz="UTC")
    c = 100 + np.cumsum(np.random.default_rng(0).normal(0, 0.1, len(ts)))
    pd.DataFrame({"timestamp": ts.asi8 // 10**6, "open": c, "high": c + 0.1,
                  "low": c - 0.1, "close": c, "volume": 1.0}).to_csv(path, index=False)
    return path


def config_with(tmp_path: Path, table: str, key: str, value: int) -> Path:
    """The shipped paper config with ``[table] key = value``."""
    text = (ROOT / "tradelab" / "configs" / "ppo_trading.toml").read_text()
    lines, section = [], None
    for line in text.splitlines():
        s = line.strip()
        if s.startswith("["):
            section = s[1:s.index("]")]
        if section == table and s.split("=")[0].strip() == key:
            line = f"{key} = {value}"
        lines.append(line)
    path = tmp_path / f"{table}_{key}.toml"
    path.write_text("\n".join(lines) + "\n")
    assert f"{key} = {value}" in path.read_text()
    return path


# ------------------------------------------------------------------ sizes
def test_the_estimate_of_the_paper_config_fits_and_absurd_ones_do_not():
    cfg = load_train_config()
    total = sum(p.nbytes for p in train_parts(cfg.ppo, cfg.network, 20, 14, 40_000))
    assert 1e6 < total < 1e9  # the paper's 128 envs x 256 steps: tens of MB, never refused
    check_parts(train_parts(cfg.ppo, cfg.network, 20), available=int(1e9))
    with pytest.raises(ConfigError, match=r"\[ppo\] n_envs = 1000000000000 .*rollout buffer"
                       r".*this machine has 8.0 GB available; lower \[ppo\] n_envs"):
        check_parts(train_parts(cfg.replace(n_envs=10**12).ppo, cfg.network),
                    available=int(8e9))


def test_fmt_bytes_and_the_machine_memory():
    assert fmt_bytes(3.2e12) == "3.2 TB" and fmt_bytes(22e9) == "22 GB"
    assert fmt_bytes(512) == "512 B" and fmt_bytes(1.5e6) == "1.5 MB"
    meminfo = Path("/proc/meminfo")
    if meminfo.exists():
        total = int(next(ln for ln in meminfo.read_text().splitlines()
                         if ln.startswith("MemTotal:")).split()[1]) * 1024
        assert 0 < available_memory() <= total


def test_grid_counts_come_from_the_range_bounds():
    t0 = time.perf_counter()
    assert count_seeds("0-4000000000") == 4 * 10**9 + 1  # never a list: instant
    assert count_seeds("0-4294967296") is None  # past 2**32-1: the parser names the range
    assert count_range("-1000000000000..1000000000000:2") == 10**12 + 1
    assert time.perf_counter() - t0 < 0.1
    assert count_seeds("0-4") == 5 and count_seeds("0,2,5") == 3 and count_seeds("3") == 1
    assert count_seeds("0-x") is None and count_seeds("5-3") is None
    assert count_range("-15..15:5") == 7 and count_range("0,5,-5") == 3
    check_grid(GRID_CONFIRM, "--seeds '0-999'", yes=False)  # exactly 1,000: no --yes needed
    with pytest.raises(ConfigError, match="pass --yes"):
        check_grid(GRID_CONFIRM + 1, "--seeds '0-1000'", yes=False)
    check_grid(GRID_CONFIRM + 1, "--seeds '0-1000'", yes=True)


@pytest.mark.parametrize("table,key,value,named", [
    ("ppo", "n_envs", 10**12, r"\[ppo\] n_envs = 1000000000000"),
    ("network", "lstm_hidden", 10**8, r"\[network\] lstm_hidden = 100000000"),
    ("ppo", "rollout_len", 10**11, r"\[ppo\] rollout_len = 100000000000"),
])
def test_train_refuses_a_config_too_big_for_the_machine(cli, work, tiny_features, table, key,
                                                          value, named):
    import re

    cfg = config_with(work, table, key, value)
    before = snapshot(work)
    res = cli("train", "--config", cfg, "--features", tiny_features, "--out", work / "run")
    assert res.exit_code == 2, res.stderr
    line = one_red_line(res)
    assert re.search(named, line), line
    assert "this machine has" in line and f"[{table}] {key}" in line.split("; lower ")[1]
    assert snapshot(work) == before  # no run folder, no config.json


@pytest.mark.slow
def test_experiment_with_10_to_the_8_seeds_is_refused_at_once(work):
    """The issue's case, as a process of its own: it printed nothing and reached 8 GB RSS
    in 30 s; now one line in about the time Python needs to start."""
    t0 = time.perf_counter()
    res = subprocess.run([sys.executable, "-c", "from tradelab.cli import main; main()",
                          "experiment", "--seeds", "0-100000000", "--epochs", "1",
                          "--synthetic", "tiny"], capture_output=True, text=True,
                         cwd=work, env={**os.environ, "PYTHONPATH": str(ROOT)}, timeout=120)
    wall = time.perf_counter() - t0
    assert res.returncode == 2, res.stderr
    line = one_red_line(res)
    assert "--seeds '0-100000000'" in line and "200,000,002 runs" in line, line
    assert wall < 60
    assert sorted(p.name for p in work.iterdir()) == []  # no runs/experiment


@pytest.mark.parametrize("args,named", [
    (["experiment", "--seeds", "0-1000", "--synthetic", "tiny"], "--seeds '0-1000'"),
    (["demo", "--seeds", "0-600"], "--seeds '0-600'"),
    (["cartpole", "--seeds", "0-300"], "--seeds '0-300'"),
    (["walkforward", "--synthetic", "tiny", "--seeds", "0-600"], "--seeds '0-600'"),
    (["shift", "--shifts", "-600..600"], "--shifts '-600..600'"),
    (["demo", "--shifts", "-600..600"], "--shifts '-600..600'"),
])
def test_a_grid_of_more_than_1000_runs_needs_yes(cli, work, args, named):
    res = cli(*args, "--out", work / "out")
    assert res.exit_code == 2, res.stderr
    line = one_red_line(res)
    assert named in line and "pass --yes" in line, line
    assert list(work.iterdir()) == []


def test_robustness_with_a_huge_shift_range_needs_yes(cli, work):
    res = cli("robustness", work / "run", "--shifts", "-100000..100000")
    assert res.exit_code == 2 and "--shifts '-100000..100000'" in one_red_line(res)
    assert "pass --yes" in res.stderr
    assert list(work.iterdir()) == []


def test_yes_lets_a_big_grid_past_the_count(cli, work):
    """With --yes the count is accepted; the next check (here: --out is a file) decides."""
    (work / "afile").write_text("keep")
    res = cli("experiment", "--seeds", "0-1000", "--synthetic", "tiny", "--yes",
              "--out", work / "afile")
    assert res.exit_code == 2
    assert "--out" in one_red_line(res) and "is not a folder" in res.stderr
    assert (work / "afile").read_text() == "keep"


def test_a_grid_whose_runs_at_once_do_not_fit_names_workers(cli, work):
    cfg = config_with(work, "ppo", "n_envs", 2**16)  # ~18 GB a run: 1,000 at once never fit
    res = cli("experiment", "--config", cfg, "--synthetic", "tiny", "--seeds", "0-999",
              "--lambdas", "0", "--workers", "1000", "--out", work / "out")
    assert res.exit_code == 2
    line = one_red_line(res)
    assert "[ppo] n_envs = 65536" in line and "1000 runs at once, --workers 1000" in line
    assert line.endswith("or --workers"), line
    assert not (work / "out").exists()


# ------------------------------------------------------------------ TRADELAB_DATA
@pytest.mark.parametrize("args", [["data", "info"], ["data", "build"],
                                  ["data", "synth", "--preset", "tiny"],
                                  ["train", "--epochs", "1"], ["backtest", "-s", "buy_and_hold"],
                                  ["walkforward", "--seeds", "0"],
                                  # commands that never read it refuse it too
                                  ["experiment", "--synthetic", "tiny", "--epochs", "1"],
                                  ["dashboard", "RUN"], ["shift", "--run", "RUN"],
                                  ["robustness", "RUN"], ["cartpole", "--seeds", "0"]])
@pytest.mark.parametrize("value", ["FILE", "FILE/below", ""])
def test_tradelab_data_that_is_not_a_folder_is_an_error_everywhere(cli, tmp_path,
                                                                   monkeypatch, args, value):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "FILE").write_text("not a folder")
    monkeypatch.setenv("TRADELAB_DATA", value)
    res = cli(*args)
    assert res.exit_code == 2, (args, res.stdout, res.stderr)
    line = one_red_line(res)
    assert "TRADELAB_DATA" in line, line
    assert ("is set but empty" in line) if value == "" else ("is not a folder" in line)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["FILE"]  # no ./store, no ./data
    assert (tmp_path / "FILE").read_text() == "not a folder"


def test_help_still_works_with_a_bad_tradelab_data(cli, tmp_path, monkeypatch):
    (tmp_path / "FILE").write_text("not a folder")
    monkeypatch.setenv("TRADELAB_DATA", str(tmp_path / "FILE"))
    res = cli("train", "--help")
    assert res.exit_code == 0 and "--epochs" in res.stdout


# ------------------------------------------------------------------ a file in the way
@pytest.mark.slow
def test_store_or_out_pointing_at_a_file(cli, work, tiny_features, candles_csv):
    afile = work / "afile"
    afile.write_text("keep")
    rows = [
        (["data", "import", candles_csv, "--pair", "BTC/USDT", "--store", afile], "--store"),
        (["data", "synth", "--preset", "tiny", "--store", afile], "--store"),
        (["data", "info", "--store", afile], "--store"),
        (["data", "synth", "--preset", "tiny", "--store", afile / "below"], "--store"),
        (["backtest", "-s", "buy_and_hold", "--features", tiny_features, "--out", afile], "--out"),
        (["experiment", "--synthetic", "tiny", "--seeds", "0", "--lambdas", "0", "--epochs",
          "1", "--out", afile], "--out"),
        (["experiment", "--synthetic", "tiny", "--seeds", "0", "--lambdas", "0", "--epochs",
          "1", "--out", afile / "below"], "--out"),
        (["cartpole", "--seeds", "0", "--out", afile], "--out"),
        (["walkforward", "--synthetic", "tiny", "--seeds", "0", "--out", afile], "--out"),
    ]
    for args, option in rows:
        res = cli(*args)
        assert res.exit_code == 2, (args, res.stderr)
        line = one_red_line(res)
        assert str(afile) in line, (args, line)
        if option:
            assert option in line, (args, line)
        assert sorted(p.name for p in work.iterdir()) == ["afile"], args
        assert afile.read_text() == "keep"


def test_build_out_pointing_at_a_file(cli, work):
    """`data build --out FILE` from a real store (the row above fails on the empty store)."""
    assert cli("data", "synth", "--preset", "tiny", "--store", work / "store").exit_code == 0
    (work / "afile").write_text("keep")
    before = snapshot(work)
    res = cli("data", "build", "--store", work / "store", "--out", work / "afile")
    assert res.exit_code == 2
    line = one_red_line(res)
    assert f"--out {work / 'afile'} is not a folder" in line, line
    assert snapshot(work) == before


# ------------------------------------------------------------------ permission denied
def test_permission_denied_names_the_path(cli, work):
    """/sys refuses new entries even to root (sysfs): a permission error without mounts."""
    target = Path("/sys/tradelab-test-store")
    if not Path("/sys").is_dir():
        pytest.skip("no /sys on this system")
    try:
        target.mkdir()
    except PermissionError:
        pass
    except OSError as exc:
        pytest.skip(f"/sys does not answer with permission denied here: {exc}")
    else:
        target.rmdir()
        pytest.skip("/sys is writable here")
    res = cli("data", "synth", "--preset", "tiny", "--store", target)
    assert res.exit_code == 2
    line = one_red_line(res)
    assert f"--store {target}" in line and "permission denied" in line, line
    assert not target.exists()


# ------------------------------------------------------------------ mounts
def _mount(where: Path, options: str) -> None:
    where.mkdir(parents=True, exist_ok=True)
    if shutil.which("mount") is None:
        pytest.skip("no mount command: read-only and full-disk rows need a tmpfs")
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(where)],
                         capture_output=True, text=True)
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root in a sandbox): "
                    f"{res.stderr.strip()}")


@pytest.fixture
def mounts():
    made: list[Path] = []

    def mount(where: Path, options: str) -> Path:
        _mount(where, options)
        made.append(where)
        return where

    yield mount
    for where in reversed(made):
        subprocess.run(["umount", str(where)], capture_output=True)


def test_read_only_store_and_outputs(cli, work, tiny_features, candles_csv, mounts):
    ro = mounts(work / "ro", "ro,size=1m")
    assert not os.access(ro, os.W_OK)
    rows = [
        (["data", "import", candles_csv, "--pair", "BTC/USDT", "--store", ro / "store"],
         f"--store {ro / 'store'}"),
        (["data", "synth", "--preset", "tiny", "--store", ro / "store"],
         f"--store {ro / 'store'}"),
        (["backtest", "-s", "buy_and_hold", "--features", tiny_features, "--out", ro / "bt"],
         f"--out {ro / 'bt'}"),
        (["experiment", "--synthetic", "tiny", "--seeds", "0", "--lambdas", "0",
          "--epochs", "1", "--out", ro / "exp"], f"--out {ro / 'exp'}"),
    ]
    for args, named in rows:
        res = cli(*args)
        assert res.exit_code == 2, (args, res.stderr)
        line = one_red_line(res)
        assert named in line and "read-only file system" in line, (args, line)
        assert list(ro.iterdir()) == []


def test_read_only_features_folder_for_build(cli, work, mounts):
    assert cli("data", "synth", "--preset", "tiny", "--store", work / "store").exit_code == 0
    ro = mounts(work / "ro", "ro,size=1m")
    res = cli("data", "build", "--store", work / "store", "--out", ro / "feat")
    assert res.exit_code == 2
    line = one_red_line(res)
    assert f"--out {ro / 'feat'}" in line and "read-only" in line, line
    os.environ["TRADELAB_DATA"] = str(ro)  # the `work` fixture's monkeypatch restores it
    res = cli("data", "synth", "--preset", "tiny")
    assert res.exit_code == 2, res.stderr
    line = one_red_line(res)
    assert f"TRADELAB_DATA={ro}" in line and "read-only" in line, line
    assert list(ro.iterdir()) == []


def test_read_only_store_for_download(cli, work, mounts):
    sys.path.insert(0, str(ROOT / "tests"))
    from binance_server import FakeBinance, PairSpec, ms

    ro = mounts(work / "ro", "ro,size=1m")
    with FakeBinance([PairSpec("BTC", "USDT", ms("2021-01-01"))],
                     now_ms=ms("2021-01-03")) as srv:
        cfg = work / "dl.toml"
        cfg.write_text(f'[exchange]\napi_url = "{srv.url}"\nrate_limit_ms = 1\n')
        res = cli("data", "download", "--pairs", "BTC/USDT", "--since", "2021-01-01",
                  "--until", "2021-01-02", "--store", ro / "store", "--config", cfg,
                  "--no-progress")
    assert res.exit_code == 2, res.stderr
    line = one_red_line(res)
    assert f"--store {ro / 'store'}" in line and "read-only" in line, line


def test_full_disk_leaves_no_half_written_file(cli, work, candles_csv, mounts):
    full = mounts(work / "full", "size=64k")
    for args in (["data", "import", candles_csv, "--pair", "BTC/USDT", "--store",
                  full / "store"],
                 ["data", "synth", "--preset", "tiny", "--store", full / "store"]):
        res = cli(*args)
        assert res.exit_code == 2, (args, res.stderr)
        line = one_red_line(res)
        assert f"--store {full / 'store'}" in line and "no space left" in line, line
        assert "free some space" in line
        files = [p for p in full.rglob("*") if p.is_file()]
        assert not [p for p in files if p.suffix in (".tmp", ".parquet")], files


def test_full_disk_while_building_panels_leaves_no_temp_file(cli, work, mounts):
    """`data build` writes panels through data_pipeline.atomic: on ENOSPC its temp file is
    removed and the line names the panel it was writing."""
    assert cli("data", "synth", "--preset", "tiny", "--store", work / "store").exit_code == 0
    full = mounts(work / "full", "size=64k")
    res = cli("data", "build", "--store", work / "store", "--out", full / "feat")
    assert res.exit_code == 2, res.stderr
    line = one_red_line(res)
    assert f"--out {full / 'feat'}: no space left on the device writing " \
           f"{full / 'feat' / '1h_shift+0.npz'}" in line, line
    assert [p for p in full.rglob("*") if p.is_file()] == []


# ------------------------------------------------------------------ the one line itself
@pytest.mark.parametrize("code,filename,argv,expect", [
    (errno.EROFS, "/mnt/ro/store/.locks", ["data", "synth", "--store", "/mnt/ro/store"],
     "--store /mnt/ro/store: /mnt/ro/store/.locks is on a read-only file system: point "
     "--store at a writable folder"),
    (errno.EROFS, "/mnt/ro/store", ["data", "import", "x.csv", "--store=/mnt/ro/store"],
     "--store /mnt/ro/store is on a read-only file system: point --store at"),
    (errno.ENOSPC, "/big/out/a.parquet", ["backtest", "--out", "/big/out"],
     "--out /big/out: no space left on the device writing /big/out/a.parquet: free some "
     "space (df -h) or point --out at another disk"),
    (errno.EACCES, "/srv/x/runs", ["experiment", "--out", "/srv/x"],
     "--out /srv/x: permission denied for /srv/x/runs: point --out at a folder you can "
     "write to"),
    (errno.EPERM, "/elsewhere/f", [], "permission denied for /elsewhere/f: point the "
     "option that names it (--store, --out, --features) or TRADELAB_DATA at"),
])
def test_os_error_line(code, filename, argv, expect):
    line = os_error_line(OSError(code, os.strerror(code), filename), argv, environ={})
    assert line is not None and line.startswith(expect), line


def test_os_error_line_names_tradelab_data_and_the_file_in_the_way(tmp_path):
    (tmp_path / "f").write_text("")
    exc = NotADirectoryError(errno.ENOTDIR, "Not a directory", str(tmp_path / "f" / "store"))
    line = os_error_line(exc, [], environ={"TRADELAB_DATA": str(tmp_path / "f")})
    assert line.startswith(f"TRADELAB_DATA={tmp_path / 'f'}: {tmp_path / 'f'} is a file, "
                           "not a folder"), line
    assert "point TRADELAB_DATA at a folder" in line
    # pyarrow's bare OSError carries the errno in its text only
    assert "no space left" in os_error_line(OSError("write failed: [Errno 28] No space "
                                                    "left on device"), [], environ={})
    assert os_error_line(OSError(errno.ECONNRESET, "reset"), [], environ={}) is None


def test_cartpole_protocol_too_big_for_the_machine(cli, work):
    proto = work / "big.toml"
    proto.write_text('[protocol]\nname = "big"\n[ppo]\nn_envs = 1000000000\n'
                     "minibatch_envs = 1000000000\n")
    before = snapshot(work)
    res = cli("cartpole", "--protocol", proto, "--seeds", "0", "--out", work / "out")
    assert res.exit_code == 2, res.stderr
    line = one_red_line(res)
    assert line.startswith("error: --protocol big: [ppo] minibatch_envs = 1000000000"), line
    assert "this machine has" in line and "lower [ppo] minibatch_envs" in line
    assert snapshot(work) == before


def test_walkforward_counts_its_folds_before_building_them(cli, work):
    """--test 1h --step 1h over the tiny market's 60 days: 1,320 folds x 1 x 1 runs,
    counted from the preset's period before a fold panel is built."""
    res = cli("walkforward", "--synthetic", "tiny", "--train", "5D", "--test", "1h",
              "--step", "1h", "--seeds", "0", "--lambdas", "0", "--out", work / "wf")
    assert res.exit_code == 2, res.stderr
    line = one_red_line(res)
    assert "x 1320 folds (--train/--test/--step) is 1,320 runs" in line, line
    assert "pass --yes" in line and "--folds N" in line
    assert list(work.iterdir()) == []
