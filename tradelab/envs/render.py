"""The ``rgb_array`` picture of a trading episode: the close price as a dark line over a
background coloured by the position held (green long, red short, white flat), drawn with
numpy only (no plotting library), so ``render()`` is cheap and works headless.

Used by :meth:`tradelab.envs.trading.TradingEnv.render` (``render_mode="rgb_array"``, what sb3's
``make_vec_env`` and gymnasium's video recorder ask for).

See docs/env-and-backtest.md.
"""

from __future__ import annotations

import numpy as np

# RGB uint8 colours of the background per position (-1 short, 0 flat, +1 long) and the line.
POSITION_COLORS = np.array([[250, 205, 205],    # short
                            [255, 255, 255],    # flat
                            [200, 240, 200]],   # long
                           dtype=np.uint8)
LINE_COLOR = np.array([40, 40, 40], dtype=np.uint8)


def draw_episode(close: np.ndarray, positions: np.ndarray, width: int = 480,
                 height: int = 160) -> np.ndarray:
    """A (height, width, 3) uint8 image of one episode.

    Args:
        close: (n,) float close prices of the bars seen so far (NaN where the pair had no
            bar: no line there).
        positions: (n,) int {-1, 0, 1}, the position held after each bar (the background of
            the bar's columns).
        width, height: image size in pixels; bars are spread evenly over the width (several
            bars per column when there are more bars than columns: the column shows the
            last bar's position and the line spans the bars' price range; fewer bars than
            columns: the price is interpolated linearly between bars).
    """
    close = np.asarray(close, np.float64)
    positions = np.asarray(positions)
    if close.shape != positions.shape or close.ndim != 1:
        raise ValueError(f"close and positions must be equal 1-D arrays, got {close.shape} "
                         f"and {positions.shape}")
    img = np.empty((height, width, 3), np.uint8)
    img[:] = POSITION_COLORS[1]
    n = len(close)
    if n == 0:
        return img
    # Background: every column takes the position of the last bar that falls into it
    # (fewer bars than columns: of the bar it lies in).
    if n >= width:
        col_of_bar = (np.arange(n) * width) // n                # (n,) column of each bar
        last_bar = np.zeros(width, np.int64)
        last_bar[col_of_bar] = np.arange(n)
    else:
        last_bar = (np.arange(width) * n) // width
        # The price linearly interpolated onto the columns (NaN next to a missing bar).
        close = np.interp(np.linspace(0, n - 1, width), np.arange(n), close)
        col_of_bar, n = np.arange(width), width
    pos = np.clip(positions[last_bar], -1, 1).astype(np.int64)
    img[:, :] = POSITION_COLORS[pos + 1][None, :, :]
    ok = np.isfinite(close)
    if not ok.any():
        return img
    lo, hi = float(close[ok].min()), float(close[ok].max())
    span = hi - lo if hi > lo else 1.0
    margin = 4
    y = np.where(ok, (height - 1 - margin) - (close - lo) / span * (height - 1 - 2 * margin),
                 np.nan)
    # Per column the pixel rows the line covers: the range of its bars' y and, to connect
    # the curve, the y of the previous bar.
    prev_y = np.concatenate([y[:1], y[:-1]])
    top = np.fmin(y, prev_y)
    bot = np.fmax(y, prev_y)
    col_top = np.full(width, np.inf)
    col_bot = np.full(width, -np.inf)
    good = np.isfinite(top)
    np.minimum.at(col_top, col_of_bar[good], top[good])
    np.maximum.at(col_bot, col_of_bar[good], bot[good])
    rows = np.arange(height)[:, None]
    mask = (rows >= np.floor(col_top)[None, :] - 0.5) & (rows <= np.ceil(col_bot)[None, :])
    img[mask] = LINE_COLOR
    return img
