"""Self-contained HTML pages of Plotly figures: plotly.js embedded once, no remote scripts.

Pages stay light: curves are decimated with :func:`downsample` (min/max per bucket, so
spikes and drawdowns survive) and drawn as WebGL ``scattergl`` traces; numeric arrays are
stored as typed (base64) arrays and time axes as epoch milliseconds.

A small script on the page records JavaScript errors and marks each figure once Plotly has
drawn it (``data-rendered="1"``), so a headless browser can check the page (see
:func:`dashboards.browser.check_page`).

See docs/experiments.md.
"""

from __future__ import annotations

import html
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import plotly.graph_objects as go

from data_pipeline.atomic import write_text_atomic


@dataclass(frozen=True)
class Section:
    """One part of a page: a heading, a short explanation, and a Plotly ``figure`` or
    ready ``html`` (e.g. :func:`dashboards.html_table.sortable_table`)."""

    title: str
    figure: go.Figure | None = None
    note: str = ""
    html: str = ""


def downsample(x: np.ndarray, y: np.ndarray, max_points: int = 2000) -> tuple[np.ndarray,
                                                                                np.ndarray]:
    """Min/max decimation of a curve to at most ~``max_points`` points.

    Each of ``max_points // 2`` buckets keeps its minimum and maximum (in time order), so
    the drawn envelope is the true one. Returns (x, y) unchanged when already short.
    """
    n = len(y)
    if n <= max_points:
        return np.asarray(x), np.asarray(y)
    buckets = max(max_points // 2, 1)
    size = int(np.ceil(n / buckets))
    pad = buckets * size - n
    yy = np.concatenate([y, np.full(pad, np.nan)]).reshape(buckets, size)
    filled = np.where(np.isnan(yy), np.inf, yy)
    lo = np.argmin(filled, axis=1)
    hi = np.argmax(np.where(np.isnan(yy), -np.inf, yy), axis=1)
    first, second = np.minimum(lo, hi), np.maximum(lo, hi)
    base = np.arange(buckets) * size
    idx = np.stack([base + first, base + second], axis=1).ravel()
    idx = np.unique(np.clip(idx, 0, n - 1))
    return np.asarray(x)[idx], np.asarray(y)[idx]


def envelope(y: np.ndarray, max_points: int = 2000) -> tuple[np.ndarray, int]:
    """Min/max decimation onto a *uniform* grid: buckets of ``size`` samples each give
    their min and max in time order, drawn at offsets 0 and size/2 of the bucket.

    Returns ``(values, size)``: sample j of ``values`` sits at input position
    ``j * size / 2`` (``size == 1``: the input itself). Because the output is evenly spaced,
    a Plotly trace needs only ``y`` plus ``x0``/``dx`` and no x array, which halves to
    thirds the bytes of a time series; the envelope (every spike and drawdown) is kept,
    each point at most half a bucket away from its true time.
    """
    y = np.asarray(y)
    n = len(y)
    if n <= max_points:
        return y, 1
    buckets = max(max_points // 2, 1)
    size = int(np.ceil(n / buckets))
    size += size % 2  # even, so that size / 2 is a whole number of samples
    buckets = int(np.ceil(n / size))
    pad = buckets * size - n
    yy = np.concatenate([y.astype(np.float64), np.full(pad, np.nan)]).reshape(buckets, size)
    lo = np.argmin(np.where(np.isnan(yy), np.inf, yy), axis=1)
    hi = np.argmax(np.where(np.isnan(yy), -np.inf, yy), axis=1)
    first, second = np.minimum(lo, hi), np.maximum(lo, hi)
    rows = np.arange(buckets)
    out = np.stack([yy[rows, first], yy[rows, second]], axis=1).ravel()
    return out.astype(y.dtype, copy=False), size


def uniform_xy(x: np.ndarray, y: np.ndarray, max_points: int = 2000) -> dict:
    """Trace arguments for a curve on an evenly spaced x (e.g. hourly bars as epoch ms):
    ``{"x0", "dx", "y"}`` decimated with :func:`envelope`; falls back to ``{"x", "y"}``
    via :func:`downsample` when x is not evenly spaced."""
    x = np.asarray(x, np.float64)
    y = np.asarray(y)
    if len(x) < 2:
        return {"x": x, "y": y}
    step = np.diff(x)
    if not np.allclose(step, step[0], rtol=0, atol=1e-9 * max(1.0, abs(step[0]))):
        xs, ys = downsample(x, y, max_points)
        return {"x": xs, "y": ys}
    values, size = envelope(y, max_points)
    return {"x0": float(x[0]), "dx": float(step[0]) * size / 2 if size > 1 else float(step[0]),
            "y": values}


def epoch_ms(timestamps) -> np.ndarray:
    """Timestamps (naive = UTC, or UTC-aware) -> float64 epoch milliseconds (Plotly date
    axes accept these)."""
    aware = getattr(timestamps, "tz", None) is not None or getattr(
        getattr(timestamps, "dt", None), "tz", None) is not None   # DatetimeIndex / Series
    if aware or (not hasattr(timestamps, "dtype") and len(timestamps)
                 and hasattr(timestamps[0], "tzinfo")):            # a list of Timestamps
        from data_pipeline.utc import naive_utc

        timestamps = naive_utc(timestamps)
    ts = np.asarray(timestamps)
    if np.issubdtype(ts.dtype, np.datetime64):
        return ts.astype("datetime64[ms]").astype("int64").astype(np.float64)
    return ts.astype(np.float64)


_PAGE = """<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8">
<title>{title}</title>
<script>
window.tradelabErrors = [];
function tradelabError(msg) {{
  window.tradelabErrors.push(String(msg));
  var s = document.getElementById('tradelab-status');
  if (s) {{ s.setAttribute('data-errors', window.tradelabErrors.join(' | ')); }}
}}
window.addEventListener('error', function (e) {{ tradelabError(e.message); }});
</script>
<script>{plotlyjs}</script>
<style>
body {{ font-family: system-ui, sans-serif; margin: 1.5em auto; max-width: 1400px; color: #222; }}
h1 {{ font-size: 1.5em; }} h2 {{ font-size: 1.15em; margin-top: 2em; }}
.note {{ color: #555; font-size: 0.9em; }} .banner {{ background: #fff3cd; padding: .5em 1em; }}
table.sortable {{ border-collapse: collapse; font-size: 0.85em; }}
table.sortable th, table.sortable td {{ padding: 3px 8px; border-bottom: 1px solid #ddd;
  text-align: right; }}
table.sortable th {{ cursor: pointer; background: #f3f3f3; position: sticky; top: 0;
  white-space: normal; max-width: 9em; vertical-align: bottom; }}
table.sortable th.asc::after {{ content: " \\25B2"; }}
table.sortable th.desc::after {{ content: " \\25BC"; }}
table.sortable td.text, table.sortable th.text {{ text-align: left; }}
.tablewrap {{ display: inline-block; max-width: 100%; overflow-x: auto; }}
</style></head>
<body>
<h1>{title}</h1>
{banner}
{body}
<div id="tradelab-status" data-figures="{n}" data-rendered="0" data-errors=""></div>
<script>
(function () {{
  // Sortable tables: click a header to sort by it (numbers by value, text by text).
  document.querySelectorAll('table.sortable').forEach(function (table) {{
    var heads = table.querySelectorAll('th');
    heads.forEach(function (th, col) {{
      th.addEventListener('click', function () {{
        var asc = !th.classList.contains('asc');
        heads.forEach(function (h) {{ h.classList.remove('asc', 'desc'); }});
        th.classList.add(asc ? 'asc' : 'desc');
        var body = table.tBodies[0], rows = Array.prototype.slice.call(body.rows);
        rows.sort(function (a, b) {{
          var x = a.cells[col].getAttribute('data-v'), y = b.cells[col].getAttribute('data-v');
          var nx = parseFloat(x), ny = parseFloat(y);
          var d = (isNaN(nx) || isNaN(ny)) ? String(x).localeCompare(String(y)) : nx - ny;
          return asc ? d : -d;
        }});
        rows.forEach(function (r) {{ body.appendChild(r); }});
      }});
    }});
  }});
}})();
(function () {{
  // Offline page: no "Share chart" (uploads to Plotly Cloud), no server URL, no logo.
  var PLOT_CONFIG = {{responsive: true, displaylogo: false, showSendToCloud: false,
                     plotlyServerURL: "", modeBarButtonsToRemove: ["sendChartToCloud"]}};
  var figs = {figures};
  var done = 0, status = document.getElementById('tradelab-status');
  figs.forEach(function (f) {{
    var el = document.getElementById(f.id);
    Plotly.newPlot(el, f.fig.data, f.fig.layout, PLOT_CONFIG)
      .then(function () {{ el.setAttribute('data-rendered', '1'); done += 1;
                           status.setAttribute('data-rendered', String(done)); }})
      .catch(function (e) {{ tradelabError(e); }});
  }});
  if (window.tradelabErrors.length) {{ tradelabError('(errors before render)'); }}
}})();
</script>
</body></html>
"""


def render_page(sections: list[Section], title: str, banner: str = "") -> str:
    """The HTML text of a page with ``sections`` in order."""
    import plotly.offline

    parts, figures = [], []
    for i, section in enumerate(sections):
        fid = f"fig{i}"
        parts.append(f"<h2>{html.escape(section.title)}</h2>")
        if section.note:
            parts.append(f'<p class="note">{html.escape(section.note)}</p>')
        if section.html:
            parts.append(section.html)
        if section.figure is not None:
            parts.append(f'<div id="{fid}" class="figure" data-rendered="0"></div>')
            figures.append(f'{{"id": "{fid}", "fig": {section.figure.to_json()}}}')
    return _PAGE.format(
        title=html.escape(title),
        plotlyjs=plotly.offline.get_plotlyjs(),
        banner=f'<p class="banner">{html.escape(banner)}</p>' if banner else "",
        body="\n".join(parts),
        n=len(figures),
        figures="[" + ",\n".join(figures) + "]",
    )


def write_page(sections: list[Section], path: str | Path, title: str, banner: str = "") -> Path:
    """Write the page atomically (temp file + rename); returns its path."""
    return write_text_atomic(path, render_page(sections, title, banner))


def table_figure(rows: list[dict], title: str = "") -> go.Figure:
    """A Plotly table of ``rows`` (dicts with the same keys); floats shown to 4 digits."""
    if not rows:
        return go.Figure(layout={"title": title or "no rows"})
    keys = list(rows[0])

    def fmt(v):
        if v is None:
            return "-"
        if isinstance(v, float):
            return f"{v:.4g}"
        return v if isinstance(v, str) else json.dumps(v)

    cells = [[fmt(r.get(k)) for r in rows] for k in keys]
    fig = go.Figure(go.Table(header={"values": keys}, cells={"values": cells}))
    fig.update_layout(title=title, height=80 + 28 * len(rows), margin={"t": 40, "b": 10})
    return fig
