import numpy as np
import plotly.graph_objects as go
import pytest

from dashboards.browser import check_page, screenshot
from dashboards.page import Section, downsample, epoch_ms, table_figure, write_page


def test_downsample_keeps_extremes_and_order():
    rng = np.random.default_rng(0)
    y = np.cumsum(rng.normal(size=100_001))
    y[12_345] = 1e6  # a spike must survive decimation
    x = np.arange(len(y), dtype=float)
    xs, ys = downsample(x, y, max_points=1000)
    assert len(ys) <= 1000
    assert np.all(np.diff(xs) > 0)
    assert ys.max() == y.max() and ys.min() == y.min()
    np.testing.assert_array_equal(ys, y[xs.astype(int)])
    short_x, short_y = downsample(x[:10], y[:10], 1000)
    np.testing.assert_array_equal(short_y, y[:10])


def test_epoch_ms():
    ts = np.array(["2021-03-15T00:00"], dtype="datetime64[ns]")
    assert epoch_ms(ts)[0] == 1615766400000.0


def _page(tmp_path, broken=False):
    fig = go.Figure(go.Scattergl(x=epoch_ms(np.arange("2021-01-01", "2021-02-01",
                                                      dtype="datetime64[h]")),
                                 y=np.arange(744.0)))
    path = write_page([Section("curve", fig, "a note"),
                       Section("table", table_figure([{"a": 1.0, "b": "x"}]))],
                      tmp_path / "page.html", "Test page", banner="synthetic data")
    if broken:
        path.write_text(path.read_text().replace("Plotly.newPlot(el", "Plotly.nope(el"))
    return path


@pytest.mark.slow
@pytest.mark.tool("chromium")
def test_page_renders_in_headless_chromium(tmp_path):
    path = _page(tmp_path)
    html = path.read_text()
    assert "<script src=" not in html  # self-contained: no remote scripts
    check = check_page(path)
    assert check.ok, check
    assert check.figures == 2
    png = screenshot(path, tmp_path / "page.png", height=900)
    assert png.stat().st_size > 10_000


@pytest.mark.slow
@pytest.mark.tool("chromium")
def test_browser_check_catches_javascript_errors(tmp_path):
    check = check_page(_page(tmp_path, broken=True))
    assert not check.ok
    assert "nope" in check.errors
