"""The synthetic market written into a candle store (``tradelab data synth``): every pair's
1-minute candles labelled synthetic in the store's marker (recorded before the candles, so
a killed run leaves them labelled), the generator's holes recorded as outages, and a
series made with another recipe (preset, seed, signal) replaced whole, never merged.
Exchange data in the store is never touched: a pair that holds it is refused. See
docs/market-data.md."""

from __future__ import annotations

import shutil
import uuid
from collections.abc import Callable
from collections.abc import Set as AbstractSet
from dataclasses import dataclass

import pandas as pd

from data_pipeline.errors import DataError
from data_pipeline.marker import marker_key, read_marker, write_marker


@dataclass(frozen=True)
class WrittenPair:
    """One pair written: its candle count, the rows new to the store, first and last
    open time."""

    rows: int
    added: int
    first: pd.Timestamp
    last: pd.Timestamp


def recipe(cfg, seed: int) -> dict:
    """What makes a synthetic series: the preset, the seed and the signal strength."""
    return {"preset": cfg.name, "seed": int(seed), "signal": float(cfg.signal)}


def pairs_to_replace(candles, cfg, seed: int, overwrite: bool = False) -> set[str]:
    """The pairs of ``cfg`` whose stored synthetic 1m series was made with another recipe
    (rewritten whole with ``overwrite``); refused before anything is written (the store
    never ends up half old, half new): a pair holding exchange candles, or another
    recipe without ``overwrite``."""
    marker = read_marker(candles.root)["series"]
    want = recipe(cfg, seed)
    replace = set()
    for pair in cfg.pairs:
        key = marker_key(pair, "1m")
        if "1m" not in candles.timeframes(pair):
            continue
        if key not in marker:
            raise DataError(f"the store at {candles.root} already holds 1m candles for "
                            f"{pair} that are not synthetic; use another --store for the "
                            "synthetic market")
        old = {k: marker[key].get(k) for k in want}
        if old != want and not overwrite:
            raise DataError(f"the store at {candles.root} holds synthetic {pair} made "
                            f"with {old}, not {want}; pass --overwrite to replace it "
                            "or use another --store")
        if old != want:
            replace.add(pair)
    return replace


def write_synthetic(candles, cfg, seed: int, replace: AbstractSet[str] = frozenset(),
                    on_pair: Callable[[str], None] | None = None) -> dict[str, WrittenPair]:
    """Generate and write every pair of the synthetic market ``cfg`` (seed ``seed``) into
    the store ``candles``; the pairs of ``replace`` (:func:`pairs_to_replace`) are swapped
    whole. ``on_pair(pair)`` is called after each pair is written."""
    from data_pipeline.synthetic import iter_minutes

    want = recipe(cfg, seed)
    split = str(pd.Timestamp(cfg.train_end))[:16]
    written = {}
    for pair, df in iter_minutes(cfg, seed):
        first, last = df["timestamp"].iloc[0], df["timestamp"].iloc[-1]
        # Recorded before the candles: a killed run leaves them labelled synthetic.
        write_marker(candles.root, {marker_key(pair, "1m"): {
            **want, "train_end": split, "first": str(first), "last": str(last),
            "rows": len(df)}})
        if pair in replace:
            added = replace_series(candles, pair, "1m", df)
        else:
            added = candles.write(pair, "1m", df, synthetic=True)
        # The generator's holes are its outages: `data info` shows them as such.
        candles.record_outages(pair, "1m", candles.series_info(pair, "1m").gaps, "synthetic")
        written[pair] = WrittenPair(len(df), added, first, last)
        if on_pair is not None:
            on_pair(pair)
    return written


def replace_series(candles, pair: str, timeframe: str, df) -> int:
    """Swap a synthetic series for ``df`` whole: merging would keep old rows wherever the
    new data has a hole. The new series is written and validated in a scratch store inside
    the root first, then moved in with renames; the old one is deleted last. Returns the
    rows written."""
    from data_pipeline.store import CandleStore

    tag = uuid.uuid4().hex[:8]
    scratch = CandleStore(candles.root / f".synth-new-{tag}")  # not a timeframe: never listed
    trash = candles.root / f".synth-old-{tag}"
    try:
        added = scratch.write(pair, timeframe, df, synthetic=True)
        dst = candles.series_dir(pair, timeframe)
        with candles.lock(pair, timeframe):  # no writer of the series mid-swap
            if dst.exists():
                trash.mkdir(parents=True)
                dst.rename(trash / dst.name)
            dst.parent.mkdir(parents=True, exist_ok=True)
            scratch.series_dir(pair, timeframe).rename(dst)
    finally:
        shutil.rmtree(scratch.root, ignore_errors=True)
        shutil.rmtree(trash, ignore_errors=True)
    return added
