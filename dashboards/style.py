"""The look every dashboard figure shares: its Plotly layout, colours with transparency, and
float32 arrays (what the page stores of a curve)."""

from __future__ import annotations

import numpy as np
import plotly.graph_objects as go


def rgba(hex_color: str, alpha: float) -> str:
    """``"#1f77b4", 0.5 -> "rgba(31,119,180,0.5)"``."""
    h = hex_color.lstrip("#")
    r, g, b = (int(h[i:i + 2], 16) for i in (0, 2, 4))
    return f"rgba({r},{g},{b},{alpha})"


def f32(a) -> np.ndarray:
    """``a`` as float32: half the page bytes of float64, ample for a plotted value."""
    return np.asarray(a, dtype=np.float32)


def apply_layout(fig: go.Figure, height: int, legend_y: float = -0.22, **kw) -> go.Figure:
    """The shared layout (white template, unified x hover, a horizontal legend under the
    plot, ``legend_y`` in paper units below its bottom, which clears the x-axis title),
    ``height`` pixels tall; ``kw`` overrides or adds layout keys. Returns ``fig``."""
    layout = {"template": "plotly_white", "height": height, "hovermode": "x unified",
              "margin": {"l": 60, "r": 20, "t": 40, "b": 40},
              "legend": {"orientation": "h", "y": legend_y, "yanchor": "top"}}
    fig.update_layout(**{**layout, **kw})
    return fig
