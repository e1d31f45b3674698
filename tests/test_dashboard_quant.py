"""The dashboard a quant reads first, on real result folders written by the real CLI: a
backtest folder and a train run folder (its checkpoint backtested by `tradelab dashboard`).
Every drawn number is checked against the result files it comes from (PnL, drawdown,
buy-and-hold reference, heat strip buckets, trade markers, the per-pair table), and the
page is opened in headless Chromium (figures rendered, no JavaScript error, the table sorts
when its header is clicked)."""

from __future__ import annotations

import base64
import json
import re

import numpy as np
import pandas as pd
import pytest

from dashboards.browser import dump_dom
from dashboards.quant_figures import MARKER_TRADES
from dashboards.result_files import read_result
from tests._train import write_small_toml


@pytest.fixture(scope="module")
def backtest_folder(tiny_features, tmp_path_factory):
    from typer.testing import CliRunner

    from tradelab.cli import app

    out = tmp_path_factory.mktemp("bt") / "random"
    res = CliRunner().invoke(app, ["backtest", "--strategy", "random", "--seed", "3",
                                   "--features", str(tiny_features), "--out", str(out)])
    assert res.exit_code == 0, res.output
    return out


def _figs(html: str) -> list[dict]:
    start = html.index("var figs = ") + len("var figs = ")
    return json.loads(html[start:html.index(";\n  var done")])


def _arr(v) -> np.ndarray:
    """A trace array from the page's JSON (plotly's typed-array encoding or a list)."""
    if isinstance(v, dict):
        out = np.frombuffer(base64.b64decode(v["bdata"]), dtype=np.dtype(v["dtype"]))
        return out.reshape([int(n) for n in v["shape"].split(",")]) if "shape" in v else out
    return np.asarray(v)


def _trace(fig: dict, name: str, n: int = 0) -> dict:
    return [t for t in fig["data"] if t.get("name") == name][n]


@pytest.mark.slow
@pytest.mark.tool("chromium")
def test_backtest_folder_page_draws_the_result_files(cli, backtest_folder):
    out = backtest_folder
    r = cli("dashboard", out, "--check", "--window", "2021-02-20..2021-02-24")
    assert r.exit_code == 0, r.stdout + r.stderr
    assert "3 figures rendered, no JavaScript errors" in r.stdout.replace("\n", " ")
    html = (out / "dashboard.html").read_text()
    titles = re.findall(r"<h2>([^<]+)</h2>", html)
    assert titles == ["PnL and drawdown", "Metrics per pair", "Price and positions",
                      "Trades, 2021-02-20T00:00 .. 2021-02-23T23:00 UTC"]
    assert "SYNTHETIC data" in html
    pnl, heat, trades = _figs(html)
    res = read_result(out)
    pairs = res.meta["pairs"]
    cum = res.portfolio["cum_pnl"].to_numpy()
    # PnL and its drawdown (min/max envelopes keep the extremes exactly, in float32).
    total = _arr(_trace(pnl["fig"], "random: all pairs")["y"])
    assert total.max() == np.float32(cum.max()) and total.min() == np.float32(cum.min())
    dd = _arr(_trace(pnl["fig"], "random: drawdown")["y"])
    by_hand = cum - np.maximum.accumulate(np.maximum(cum, 0))
    assert (dd <= 0).all() and dd.min() == np.float32(by_hand.min())
    # Buy-and-hold: the reference folder's own numbers, drawn dashed.
    bh = read_result(out / "reference" / "buy_and_hold" / "test").portfolio["cum_pnl"]
    line = _trace(pnl["fig"], "buy and hold")
    assert line["line"]["dash"] == "dash"
    assert _arr(line["y"]).max() == np.float32(bh.max())
    pf = _trace(pnl["fig"], "perfect foresight (look-ahead bound)")
    assert pf["visible"] == "legendonly"
    # The heat strip of the first pair: net position in percent per bucket of bars.
    strip = next(t for t in heat["fig"]["data"] if t["type"] == "heatmap")
    z = _arr(strip["z"])
    pos = res.wide("position")[pairs[0]].to_numpy().astype(float)
    size = int(np.ceil(len(pos) / 400))
    pad = np.r_[pos, np.full(-len(pos) % size, np.nan)].reshape(-1, size)
    np.testing.assert_array_equal(z[0], np.round(100 * np.nanmean(pad, axis=1)))
    assert z.dtype == np.int8 and strip["y"] == ["random · seed 3"]
    # The random baseline trades on most bars: more than MARKER_TRADES trips of the first
    # pair in the window, so they are drawn as a band shaded by the position held, which
    # is the result file's position on each bar of the window (trades.parquet's trips).
    tr = res.trades
    lo, hi = pd.Timestamp("2021-02-20", tz="UTC"), pd.Timestamp("2021-02-23 23:00", tz="UTC")
    mine = tr[(tr["pair"] == pairs[0]) & (tr["exit_time"] >= lo) & (tr["entry_time"] <= hi)]
    assert len(mine) > MARKER_TRADES
    band = next(t for t in trades["fig"]["data"] if t.get("name", "").startswith(
        "random seed 3: position held (band"))
    assert not any(t.get("name") == "random seed 3: long entry" for t in trades["fig"]["data"])
    held = res.wide("position")[pairs[0]]
    held = held[(held.index >= lo) & (held.index <= hi)].to_numpy()
    assert len(held) == 96
    np.testing.assert_array_equal(_arr(band["y"]), np.abs(held).astype(np.float32))
    colors = np.asarray(band["marker"]["color"])
    assert (colors[held > 0] == "#2ca02c").all() and (colors[held < 0] == "#d62728").all()
    candles = next(t for t in trades["fig"]["data"] if t["type"] == "candlestick")
    assert len(_arr(candles["open"])) == 96 and candles["name"].startswith("1h candles")
    # The per-pair table: one row per (split, method, pair or ALL), values from metrics.json.
    body = html[html.index('id="pair-metrics"'):]
    rows = re.findall(r"<tr>(.*?)</tr>", body[body.index("<tbody>"):body.index("</tbody>")])
    assert len(rows) == 3 * (len(pairs) + 1)         # random, buy and hold, perfect foresight
    first = re.findall(r'data-v="([^"]*)"', rows[0])
    assert first[:3] == ["test", pairs[0], "random"]
    assert float(first[4]) == pytest.approx(res.metrics["per_pair"][pairs[0]]["total_pnl"],
                                            rel=1e-6)


@pytest.mark.slow
@pytest.mark.tool("chromium")
def test_the_per_pair_table_sorts_in_chromium(backtest_folder, tmp_path):
    html = (backtest_folder / "dashboard.html").read_text()
    click = ("<script>var th = document.querySelectorAll('#pair-metrics th')[4];"
             "th.click(); th.click();</script></body>")          # PnL, descending
    page = tmp_path / "clicked.html"
    page.write_text(html.replace("</body>", click))
    dom = dump_dom(page)                                   # one Chromium run
    status = re.search(r'<div id="tradelab-status"([^>]*)>', dom).group(1)
    assert 'data-errors=""' in status and 'data-rendered="3"' in status, status
    table = dom[dom.index('id="pair-metrics"'):]
    table = table[:table.index("</table>")]
    pnl = [float(v) for v in re.findall(r'<tr><td[^>]*>[^<]*</td><td[^>]*>[^<]*</td>'
                                        r'<td[^>]*>[^<]*</td><td[^>]*>[^<]*</td>'
                                        r'<td[^>]*data-v="([^"]+)"', table)]
    assert len(pnl) == 15 and pnl == sorted(pnl, reverse=True)
    assert 'class="num desc"' in table


@pytest.mark.slow
@pytest.mark.tool("chromium")
def test_train_run_page_backtests_its_checkpoint(cli, tiny_features, tmp_path):
    cfg = write_small_toml(tmp_path / "small.toml", epochs=2, checkpoint_every=2)
    run = tmp_path / "run"
    assert cli("train", "--config", cfg, "--features", tiny_features, "--out", run,
               "--seed", "2").exit_code == 0
    r = cli("dashboard", run, "--check")
    assert r.exit_code == 0, r.stdout + r.stderr
    assert "backtesting the checkpoint" in r.stdout
    assert "4 figures rendered" in r.stdout.replace("\n", " ")
    titles = re.findall(r"<h2>([^<]+)</h2>", (run / "dashboard.html").read_text())
    assert titles[:3] == ["PnL and drawdown", "Metrics per pair", "Price and positions"]
    assert titles[-1] == "Training curves"
    # The page's backtest is the checkpoint's own: the same numbers as `tradelab backtest`.
    bt = tmp_path / "bt"
    assert cli("backtest", "--strategy", run / "final.pt", "--features", tiny_features,
               "--split", "test", "--out", bt).exit_code == 0
    assert read_result(run / "eval" / "test").metrics["overall"]["total_pnl"] == pytest.approx(
        read_result(bt).metrics["overall"]["total_pnl"], abs=1e-12)
    assert (run / "reference" / "buy_and_hold" / "train" / "metrics.json").exists()
    # A second dashboard reuses the backtests of the same checkpoint.
    stamp = (run / "eval" / "test" / "metrics.json").stat().st_mtime_ns
    assert cli("dashboard", run).exit_code == 0
    assert (run / "eval" / "test" / "metrics.json").stat().st_mtime_ns == stamp


def test_bad_windows_exit_2(cli, backtest_folder):
    r = cli("dashboard", backtest_folder, "--window", "2030-01-01..2030-02-01")
    assert r.exit_code == 2 and "window" in r.stderr and "0 bar(s)" in r.stderr
    r = cli("dashboard", backtest_folder, "--window", "last week")
    assert r.exit_code == 2 and "--window 'last week'" in r.stderr


def test_the_table_and_axes_state_their_units(backtest_folder, tmp_path):
    """Headers say the unit (PnL in log-return sums, compounded and equity drawdown in %,
    trades as round trips); the compounded return is shown as the CLI prints it (+x.xx%);
    every axis of the first figures has its unit."""
    from dashboards.run_page import build_dashboard

    html = build_dashboard(backtest_folder, tmp_path / "units.html").read_text()
    res = read_result(backtest_folder)
    body = html[html.index('id="pair-metrics"'):]
    heads = re.findall(r"<th[^>]*>([^<]*)</th>", body[:body.index("</thead>")])
    for want in ("PnL (sum of log returns)", "max DD (sum of log returns)",
                 "max DD (% of equity)", "compounded (%)", "trades (round trips)",
                 "position changes", "cost (sum of log returns)"):
        assert want in heads, heads
    rows = re.findall(r"<tr>(.*?)</tr>", body[body.index("<tbody>"):body.index("</tbody>")])
    all_row = next(r for r in rows if 'data-v="ALL"' in r and 'data-v="random"' in r)
    cells = re.findall(r"<td[^>]*>([^<]*)</td>", all_row)
    shown = dict(zip(heads, cells, strict=True))
    ov = res.metrics["overall"]
    assert shown["compounded (%)"] == f"{ov['compounded_return']:+,.2%}"
    assert shown["max DD (% of equity)"] == f"{ov['compounded_max_drawdown']:,.2%}"
    assert int(shown["trades (round trips)"].replace(",", "")) == len(res.trades)
    figs = _figs(html)
    pnl, heat, trades = figs[0]["fig"]["layout"], figs[1]["fig"]["layout"], figs[2]["fig"][
        "layout"]
    assert pnl["yaxis"]["title"]["text"].endswith("(sum of log returns)")
    assert pnl["yaxis2"]["title"]["text"] == "drawdown (sum of log returns)"
    assert pnl["xaxis2"]["title"]["text"] == "bar open time (UTC)"
    assert heat["yaxis"]["title"]["text"] in ("close (USDT)", "price index (1 at the first bar)")
    assert trades["yaxis"]["title"]["text"] == "price (USDT)"
    assert trades["xaxis"]["title"]["text"] == "bar open time (UTC)"
    # No fixed-height scroll box: every row of the tables is on the page.
    style = html[html.index("<style>\nbody"):html.index("</style></head>")]
    assert ".tablewrap" in style and "max-height" not in style


def test_few_trades_are_markers_and_an_open_trip_is_drawn_open():
    from dashboards.quant_figures import trades_window_figure

    t = np.datetime64("2021-03-01T00:00", "ns") + np.arange(10) * np.timedelta64(1, "h")
    close = np.linspace(100, 109, 10)[:, None]
    ts = pd.DatetimeIndex(t).tz_localize("UTC")
    end = ts[-1] + pd.Timedelta("1h")                       # an open trip's exit_time
    trips = pd.DataFrame({
        "pair": ["X/USDT"] * 2, "side": ["long", "short"],
        "entry_time": [ts[1], ts[6]], "exit_time": [ts[4], end],
        "entry_price": [101.0, 106.0], "exit_price": [104.0, 109.0], "is_open": [False, True]})
    fig = trades_window_figure(t, close, ["X/USDT"],
                               {"m": {"color": "#123456", "label": "m", "trades": trips}})
    by = {tr.name: tr for tr in fig.data}
    assert list(by["m: exit"].x) == [float(ts[4].value // 10**6)]     # the closed trip only
    opened = by["m: still open at the end"]
    assert list(opened.x) == [float(ts[-1].value // 10**6)]           # at the last bar
    assert opened.marker.symbol == "circle-open"
    assert not any(n.startswith("m: position held") for n in by)
