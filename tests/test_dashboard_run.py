"""The run dashboard: built from the result files of a real (tiny) experiment and of a real
(tiny) CartPole grid, opened in headless Chromium (no JavaScript errors, every figure
rendered), screenshot saved into the run folder."""

from __future__ import annotations

import json
import re
from dataclasses import asdict

import pytest

from dashboards.browser import check_page, dump_dom, screenshot
from dashboards.run_page import SCREENSHOT_NAME, build_dashboard
from tradelab.experiments.trading.data import DataSpec
from tradelab.experiments.trading.grid import ExperimentSpec, run_experiment
from tradelab.experiments.trading.shift_sweep import run_shift_sweep


@pytest.fixture(scope="module")
def experiment(tmp_path_factory):
    from tests._train import tiny_config

    root = tmp_path_factory.mktemp("dash") / "exp"
    spec = ExperimentSpec(config=tiny_config(), lambdas=[0.0, 0.3], seeds=[0, 1], epochs=2,
                          data=asdict(DataSpec(kind="synthetic", preset="tiny")))
    run_experiment(spec, root, workers=1)
    run_shift_sweep(root, [-10, -5, 0, 5, 10])
    return root


def _figure_json(html: str) -> list[dict]:
    start = html.index("var figs = ") + len("var figs = ")
    end = html.index(";\n  var done")
    return json.loads(html[start:end])


@pytest.mark.slow
@pytest.mark.tool("chromium")
def test_experiment_dashboard_renders_in_chromium(experiment):
    page = build_dashboard(experiment)
    assert page == experiment / "dashboard.html"
    html = page.read_text()
    assert "<script src=" not in html  # self-contained, offline
    assert "SYNTHETIC data" in html
    figs = _figure_json(html)
    titles = re.findall(r"<h2>([^<]+)</h2>", html)
    # + the per-pair table, the shift stability table, Table I and the policy diagnostics
    # (HTML tables, no figure)
    assert len(figs) == 6 and len(titles) == 10
    assert titles[-1] == "Policy diagnostics (test split)"
    assert titles[:3] == ["PnL and drawdown", "Metrics per pair", "Price and positions"]
    assert titles[3].startswith("Trades, ")
    assert "Temporal-shift robustness (Fig. 1)" in titles and "Training curves" in titles
    # The price/positions dropdown lists every pair; the table shows the result files' values.
    menu = figs[1]["fig"]["layout"]["updatemenus"][0]["buttons"]
    assert [b["label"] for b in menu] == ["BTC/USDT", "ETH/USDT", "XRP/USDT", "ADA/USDT"]
    table = json.loads((experiment / "table1.json").read_text())
    m = table["methods"][1]["test_pnl"]
    one = html[html.index('id="table-one"'):]
    one = one[:one.index("</table>")]
    assert f"{m['mean']:.3f} ± {m['std']:.3f}" in one
    # Every row of Table I is on the page (no fixed-height box hides the references).
    n_rows = len(table["methods"]) + len(table.get("references", []))
    assert one.count("<tr>") == n_rows + 1 and n_rows > len(table["methods"])
    check = check_page(page)
    assert check.ok, check
    assert check.figures == 6
    dom = dump_dom(page)
    assert dom.count('data-title="Download plot as a PNG"') == 6  # modebars are drawn...
    assert 'data-title="Share chart' not in dom  # ...without the upload-to-Cloud button
    png = screenshot(page, experiment / SCREENSHOT_NAME, height=3600)
    assert png.parent == experiment and png.stat().st_size > 50_000


# Run in a fresh interpreter where the packages that wrote the results cannot be imported:
# the dashboard must come from the files alone.
_BUILD_WITHOUT_WRITERS = """
import sys
class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in ("tradelab", "strategies", "backtests", "torch"):
            raise ImportError("blocked: " + name)
sys.meta_path.insert(0, Block())
from dashboards.run_page import build_dashboard
print(build_dashboard(sys.argv[1]))
"""


@pytest.mark.slow
def test_dashboard_builds_from_a_copied_result_folder_alone(experiment, tmp_path):
    """The result files only (no checkpoints, no TensorBoard logs, nothing of the code that
    wrote them): the page has every section the original folder's page has."""
    import shutil
    import subprocess
    import sys

    copy = tmp_path / "copied"
    shutil.copytree(experiment, copy, ignore=shutil.ignore_patterns("*.pt", "tb", "*.html",
                                                                    "*.png"))
    assert not list(copy.rglob("*.pt"))
    done = subprocess.run([sys.executable, "-c", _BUILD_WITHOUT_WRITERS, str(copy)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    html = (copy / "dashboard.html").read_text()
    want = re.findall(r"<h2>([^<]+)</h2>", build_dashboard(experiment,
                                                           tmp_path / "o.html").read_text())
    assert re.findall(r"<h2>([^<]+)</h2>", html) == want and len(want) == 10  # + diagnostics
    assert "SYNTHETIC data" in html


def test_dashboard_refuses_a_folder_that_is_not_a_result(tmp_path):
    with pytest.raises(FileNotFoundError, match="neither an experiment folder"):
        build_dashboard(tmp_path)
    with pytest.raises(FileNotFoundError, match="not found"):
        build_dashboard(tmp_path / "missing")


@pytest.mark.slow
@pytest.mark.tool("chromium")
def test_cartpole_dashboard(tmp_path):
    from tradelab.experiments.cartpole.grid import run_cartpole
    from tradelab.experiments.cartpole.table_two import write_summary

    results = [run_cartpole(tmp_path / f"r{i}", lam=lam, seed=0, noise=noise, timesteps=512,
                            eval_every=256, eval_episodes=2, ppo_passes=1)
               for i, (lam, noise) in enumerate([(0.0, False), (0.3, True)])]
    write_summary(tmp_path, results)
    page = build_dashboard(tmp_path, tmp_path / "cp.html")
    html = page.read_text()
    assert "Fig. 2" in html and "(b) noisy observations" in html
    check = check_page(page)
    assert check.ok and check.figures == 1, check          # Table II is an HTML table
    assert 'id="table-two"' in html


def test_uniform_envelope_keeps_extremes_and_time():
    import numpy as np

    from dashboards.page import envelope, uniform_xy

    rng = np.random.default_rng(1)
    y = np.cumsum(rng.normal(size=40_001)).astype(np.float32)
    y[12_345], y[30_001] = 1e4, -1e4  # spikes survive decimation
    vals, size = envelope(y, 1000)
    assert len(vals) <= 1002 and size % 2 == 0
    assert vals.max() == y.max() and vals.min() == y.min() and vals.dtype == np.float32
    # Sample j stands at input position j * size / 2 and comes from its own bucket.
    j = int(np.flatnonzero(vals == 1e4)[0])
    assert abs(j * size / 2 - 12_345) < size
    x = np.arange(len(y)) * 3_600_000.0 + 1.6e12  # hourly bars as epoch ms
    xy = uniform_xy(x, y, 1000)
    assert xy["x0"] == x[0] and xy["dx"] == 3_600_000.0 * size / 2
    short = uniform_xy(x[:10], y[:10], 1000)
    assert short["dx"] == 3_600_000.0 and np.array_equal(short["y"], y[:10])
    uneven = uniform_xy(np.r_[x[:5], x[6:11]], y[:10], 1000)
    assert "x" in uneven and "x0" not in uneven  # not evenly spaced: explicit x


def test_dashboard_out_may_be_an_existing_folder(experiment, tmp_path, cli):
    folder = tmp_path / "pages"
    folder.mkdir()
    res = cli("dashboard", experiment, "--out", folder)
    assert res.exit_code == 0, res.stderr
    page = folder / "dashboard.html"
    assert page.stat().st_size > 100_000 and str(page.resolve()) in res.stdout
    assert "Traceback" not in res.stderr
