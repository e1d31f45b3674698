"""A plain HTML table that sorts by any column when its header is clicked (the page's own
script, :mod:`dashboards.page`; Plotly's tables cannot sort). Every cell carries its raw
value in ``data-v`` (numbers unrounded, so sorting is by value, not by the shown text).

See docs/experiments.md."""

from __future__ import annotations

import html
import math
from collections.abc import Collection, Sequence


def _cell(value, digits: int, percent: bool = False, signed: bool = False
          ) -> tuple[str, str, bool]:
    """(shown text, sort value, is text) of one cell; ``percent``: a fraction shown as a
    percentage with ``digits`` decimals (0.1 -> 10.00%, ``signed``: +10.00%, the CLI's
    format of a return), sorted by the fraction."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-", "", False
    if percent and isinstance(value, (int, float)) and not isinstance(value, bool):
        return (f"{value:+,.{digits}%}" if signed else f"{value:,.{digits}%}"), \
            f"{value:.7g}", False
    if isinstance(value, bool):
        return str(value).lower(), str(int(value)), False
    if isinstance(value, int):
        return f"{value:,}", str(value), False
    if isinstance(value, float):
        return f"{value:.{digits}g}" if abs(value) >= 1e4 else f"{value:.{digits}f}", \
            f"{value:.7g}", False
    return str(value), str(value), True


def sortable_table(rows: Sequence[dict], digits: dict[str, int] | None = None,
                   table_id: str = "", percent: Collection[str] = (),
                   signed: Collection[str] = ()) -> str:
    """HTML of ``rows`` (dicts with the same keys, in column order). Floats are shown with
    ``digits[column]`` decimals (default 3), None/NaN as '-'; text columns left-aligned;
    the columns in ``percent`` hold fractions shown as percentages (0.1 -> 10.00%; those
    also in ``signed`` with a sign, +10.00%). The
    table is never put in a fixed-height box: every row is on the page (and in a print or
    a screenshot of it)."""
    if not rows:
        return '<p class="note">no rows</p>'
    keys = list(rows[0])
    digits = digits or {}
    text_cols = {k for k in keys if all(isinstance(r.get(k), str) for r in rows)}
    head = "".join(f'<th class="{"text" if k in text_cols else "num"}">{html.escape(k)}</th>'
                   for k in keys)
    body = []
    for r in rows:
        cells = []
        for k in keys:
            shown, v, is_text = _cell(r.get(k), digits.get(k, 2 if k in percent else 3),
                                      k in percent, k in signed)
            cls = ' class="text"' if is_text else ""
            cells.append(f'<td{cls} data-v="{html.escape(v, quote=True)}">'
                         f"{html.escape(shown)}</td>")
        body.append("<tr>" + "".join(cells) + "</tr>")
    ident = f' id="{html.escape(table_id, quote=True)}"' if table_id else ""
    return (f'<div class="tablewrap"><table class="sortable"{ident} data-rows="{len(rows)}">'
            f"<thead><tr>{head}</tr></thead><tbody>{''.join(body)}</tbody></table></div>")
