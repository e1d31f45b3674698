"""Blocked scans along the bars axis: cumulative sums, products and running maxima that
do not run one dependent chain per pair (numpy's ``accumulate`` is latency-bound: ~3.5 ns
a bar whatever the vector width). Used by the backtester (:mod:`backtests.engine`) and
the metrics (:mod:`backtests.metrics`); results equal the sequential scans up to rounding.

See docs/env-and-backtest.md.
"""

from __future__ import annotations

import numpy as np

# The cumulative sum is a matrix product per block of _SCAN_BLOCK bars (an upper
# triangular matrix of ones); each product call covers at most _GEMM_ROWS blocks, which
# keeps OpenBLAS on one thread (it threads only above 2**18 multiply-adds a call) and the
# operands in cache.
_SCAN_BLOCK = 16
_GEMM_ROWS = 1024
_TRIU = np.triu(np.ones((_SCAN_BLOCK, _SCAN_BLOCK)))
_TRIU.flags.writeable = False


def cumsum_pm(x: np.ndarray, out: np.ndarray) -> np.ndarray:
    """Inclusive cumulative sum of pair-major (P, T) ``x`` along its rows (axis 1, which
    must have unit stride) into ``out`` (same shape, unit stride along axis 1, not ``x``);
    returns ``out``. Equals ``np.cumsum(x, axis=1)`` up to rounding (another summation
    order: within blocks of 16 bars, then the block totals).

    ``np.cumsum`` is one dependent chain per row (about 3.5 ns a bar here). Here the bars
    are cut into blocks of 16: each block's sums are one product with a 16 x 16 triangular
    matrix of ones (BLAS, a few calls for all rows), and the total of the blocks before is
    added to the first bar of each block first (so the product carries it to every bar of
    the block); the totals come from a product with a vector of ones and a recursive call
    on them (T/16 bars). ``x`` serves as scratch for the carried first bars and is
    restored exactly (its old values are put back, not recomputed).
    """
    p, t = x.shape
    nb = t // _SCAN_BLOCK
    if nb < 4 * _SCAN_BLOCK:
        return np.cumsum(x, axis=1, out=out)
    m = nb * _SCAN_BLOCK
    xb, ob = x[:, :m].view(), out[:, :m].view()
    xb.shape = ob.shape = (p, nb, _SCAN_BLOCK)     # views (never copies)
    totals = cumsum_pm(xb @ _TRIU[0], np.empty((p, nb)))  # sums up to each block's end
    first = xb[:, 1:, 0].copy()
    xb[:, 1:, 0] += totals[:, :-1]
    for a in range(0, nb, _GEMM_ROWS):
        np.matmul(xb[:, a:a + _GEMM_ROWS], _TRIU, out=ob[:, a:a + _GEMM_ROWS])
    xb[:, 1:, 0] = first
    if m < t:
        np.cumsum(x[:, m:], axis=1, out=out[:, m:])
        out[:, m:] += out[:, m - 1:m]
    return out


def scan_bars(op: np.ufunc, a: np.ndarray, block: int = 16,
              out: np.ndarray | None = None) -> np.ndarray:
    """Inclusive scan of ``a`` (T, ...) along axis 0 with the binary ufunc ``op`` (np.add:
    cumsum, np.multiply: cumprod, np.maximum: running max) into ``out`` (default: in place);
    returns ``out``.

    numpy's ``accumulate`` runs one dependent chain per column, latency-bound. Here bars are
    cut into blocks of ``block`` consecutive bars: ``block - 1`` vector ops (each over all
    blocks and columns at once) scan inside the blocks, one short accumulate carries the
    block totals, one vector op adds them: a fixed number of numpy calls whatever T is.
    Fastest when axis 0 has the smallest stride (a transposed pair-major array). Results
    equal the sequential scan up to rounding (different summation order). For sums of
    pair-major data :func:`cumsum_pm` is faster.
    """
    if out is None:
        out = a
    t = a.shape[0]
    m = t - t % block
    if m >= 2 * block:
        src, dst = a[:m].view(), out[:m].view()
        src.shape = dst.shape = (m // block, block) + a.shape[1:]  # views (never copies)
        if dst is not src:
            np.copyto(dst[:, 0], src[:, 0])
        for j in range(1, block):
            op(dst[:, j - 1], src[:, j], out=dst[:, j])
        carry = op.accumulate(dst[:, -1], axis=0)
        op(dst[1:], carry[:-1, None], out=dst[1:])
    elif m:
        op.accumulate(a[:m], axis=0, out=out[:m])
    if m < t:
        op.accumulate(a[m:], axis=0, out=out[m:])
        if m:
            op(out[m:], out[m - 1], out=out[m:])
    return out
