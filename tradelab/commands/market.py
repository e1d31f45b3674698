"""`tradelab data synth` (synthetic candles into the store) and `tradelab data build`
(store -> shifted bars -> z-scored feature panels)."""

from __future__ import annotations

from pathlib import Path

import typer

from tradelab.commands.checks import finite, int_range
from tradelab.commands.checks import seed as seed_option
from tradelab.commands.checks import timeframe as timeframe_option
from tradelab.commands.choices import Preset
from tradelab.commands.hints import next_command, print_next

_STORE_HELP = "Candle store folder (default: $TRADELAB_DATA/store, i.e. ./data/store)."


def _console():
    from rich.console import Console

    out = Console()
    return out if out.is_terminal else Console(width=200)


def _progress():
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from tradelab.logs import console

    return Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TimeElapsedColumn(), console=console, transient=True)


def _store(store: Path | None):
    from data_pipeline.store import CandleStore
    from tradelab.paths import default_store

    return CandleStore(store if store is not None else default_store())


def synth_command(
    preset: Preset = typer.Option(Preset.DEMO, "--preset",
                               help="tiny (4 pairs, 60 days), small (6 pairs, 6 months, late "
                               "listings and an outage), demo (6 pairs, Sep 2020 - Jun 2021), "
                               "full (14 pairs, 2017-08-17 .. 2022-02-12)."),
    seed: int = typer.Option(0, "--seed", callback=seed_option,
                             help="Random seed: same seed, same market."),
    signal: float | None = typer.Option(None, "--signal", callback=finite,
                                        help="Planted hourly momentum strength (default "
                                        "0.1; tiny 0.15); 0 = pure noise."),
    store: Path | None = typer.Option(None, "--store", help=_STORE_HELP),
    overwrite: bool = typer.Option(False, "--overwrite",
                                   help="Replace synthetic series made with another preset, "
                                   "seed or signal: each is rewritten whole (exchange data is "
                                   "never touched)."),
) -> None:
    """Generate the SYNTHETIC market (1-minute candles) and write it to the store."""
    import time

    import pandas as pd

    from data_pipeline.synthetic import (
        iter_minutes,
        marker_key,
        preset_config,
        read_marker,
        write_marker,
    )
    from tradelab.errors import DataError

    cfg = preset_config(str(preset), signal=signal)
    candles = _store(store)
    if store is not None:  # a file or a read-only folder: one line, before the banner
        from tradelab.paths import check_writable_folder

        check_writable_folder(store, "--store")
    marker = read_marker(candles.root)["series"]
    recipe = {"preset": cfg.name, "seed": int(seed), "signal": float(cfg.signal)}
    split = str(pd.Timestamp(cfg.train_end))[:16]
    # Refuse before writing anything: the store never ends up half old, half new.
    replace = set()
    for pair in cfg.pairs:
        key = marker_key(pair, "1m")
        if "1m" in candles.timeframes(pair):
            if key not in marker:
                raise DataError(f"the store at {candles.root} already holds 1m candles for "
                                f"{pair} that are not synthetic; use another --store for the "
                                "synthetic market")
            old = {k: marker[key].get(k) for k in recipe}
            if old != recipe and not overwrite:
                raise DataError(f"the store at {candles.root} holds synthetic {pair} made "
                                f"with {old}, not {recipe}; pass --overwrite to replace it "
                                "or use another --store")
            if old != recipe:
                replace.add(pair)
    out = _console()
    out.print(f"[bold yellow]SYNTHETIC[/] market '{cfg.name}' (seed {seed}, signal "
              f"{cfg.signal:g}): {len(cfg.pairs)} pairs, {cfg.start} .. {cfg.end} UTC")
    t0 = time.perf_counter()
    rows = {}
    with _progress() as bar:
        task = bar.add_task("synthesising", total=len(cfg.pairs))
        for pair, df in iter_minutes(cfg, seed):
            bar.update(task, description=f"synthesising {pair}")
            first, last = df["timestamp"].iloc[0], df["timestamp"].iloc[-1]
            # Recorded before the candles: a killed run leaves them labelled synthetic.
            write_marker(candles.root, {marker_key(pair, "1m"): {
                **recipe, "train_end": split, "first": str(first), "last": str(last),
                "rows": len(df)}})
            if pair in replace:
                added = _replace_series(candles, pair, "1m", df)
            else:
                added = candles.write(pair, "1m", df, synthetic=True)
            # The generator's holes are its outages: `data info` shows them as such.
            candles.record_outages(pair, "1m", candles.series_info(pair, "1m").gaps,
                                   "synthetic")
            rows[pair] = (len(df), added, first, last)
            bar.advance(task)
    from rich.table import Table

    table = Table(title=f"SYNTHETIC 1m candles in {candles.root}")
    for name in ("pair", "first (UTC)", "last (UTC)", "rows", "new rows"):
        table.add_column(name, justify="right" if "rows" in name else "left")
    for pair, (n, added, first, last) in rows.items():
        table.add_row(pair, first.strftime("%Y-%m-%d %H:%M"), last.strftime("%Y-%m-%d %H:%M"),
                      f"{n:,}", f"{added:,}")
    out.print(table)
    out.print(f"wrote {sum(r[1] for r in rows.values()):,} new candles in "
              f"{time.perf_counter() - t0:.1f} s (synthetic: labelled in "
              f"{candles.root / 'SYNTHETIC.json'}, split date {split} UTC)")
    print_next(out, next_command("data", "build", store=store))


def _replace_series(candles, pair: str, timeframe: str, df) -> int:
    """Swap a synthetic series for ``df`` whole: merging would keep old rows wherever the new
    data has a hole. The new series is written and validated in a scratch store inside the
    root first, then moved in with renames; the old one is deleted last."""
    import shutil
    import uuid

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


def _source_timeframe(candles, pair: str, timeframe: str, shifts: list[int]) -> str:
    """The coarsest stored timeframe of ``pair`` that tiles ``timeframe`` bars at every shift
    (1m always works; 5m for multiples of 5; the timeframe itself for shift 0 only)."""
    from data_pipeline.resample import check_shift
    from data_pipeline.timeframes import timeframe_minutes
    from tradelab.errors import DataError

    stored = candles.timeframes(pair)
    if not stored:
        have = ", ".join(candles.pairs()) or "nothing"
        raise DataError(f"the store at {candles.root} has no candles for {pair} (it has: "
                        f"{have}); download, import or synthesise them first")
    usable = []
    for tf in stored:
        try:
            for k in shifts:
                check_shift(timeframe_minutes(tf), timeframe, k)
        except ValueError:
            continue
        usable.append(tf)
    if not usable:
        need = [k for k in shifts if k]
        raise DataError(
            f"{pair}: no stored timeframe can build {timeframe} bars with shift(s) "
            f"{need or [0]} (stored: {', '.join(stored) or 'none'}); a shift of k minutes "
            "needs candles whose size divides k: download or import 1m candles")
    return max(usable, key=timeframe_minutes)


def build_command(
    timeframe: str = typer.Option("1h", "--timeframe", callback=timeframe_option,
                                   help="Bar size of the panel."),
    shift: int = typer.Option(0, "--shift", callback=int_range(-15, 15),
                              help="Shift k of the bars in minutes: [HH:00+k, HH:00+k+60)."),
    all_shifts: bool = typer.Option(False, "--all-shifts",
                                    help="Build all 31 shifts -15..+15 in one pass."),
    store: Path | None = typer.Option(None, "--store", help=_STORE_HELP),
    out: Path | None = typer.Option(None, "--out",
                                    help="Output folder (default: $TRADELAB_DATA/features)."),
    split_date: str | None = typer.Option(
        None, "--split-date", help="Start of the test period (UTC); feature statistics are "
        "fitted on the bars before it. Default: the synthetic market's own split date when "
        "the pairs are synthetic (tiny 2021-02-15, small 2019-07-15, demo/full 2021-03-15), "
        "else 2021-03-15."),
    pairs: list[str] | None = typer.Option(None, "--pair",
                                           help="Only these pairs (repeatable); default all "
                                           "stored pairs."),
    clip: float = typer.Option(5.0, "--clip", callback=finite,
                               help="Bound of the z-scores (>= 0.1 standard deviations)."),
    stats_file: Path | None = typer.Option(
        None, "--stats", help="Normalise with these feature statistics (a .stats.json, e.g. "
        "the training panel's 1h_shift+0.stats.json) instead of fitting them on the stored "
        "bars: for shifted panels from a short window of 1m/5m candles that a trained agent "
        "is to see at its own scale. Its split date is the default --split-date."),
) -> None:
    """Build feature panels (MarketPanel .npz + statistics JSON) from the store."""
    import time

    from rich.table import Table

    from data_pipeline.pairs import check_pairs
    from data_pipeline.panel import panel_path
    from data_pipeline.panels import PanelRecipe, ShiftedPanels, resample_pairs
    from data_pipeline.synthetic import marker_key, read_marker
    from data_pipeline.timeframes import timeframe_minutes
    from tradelab.errors import DataError
    from tradelab.paths import default_features

    t0 = time.perf_counter()
    timeframe_minutes(timeframe)
    if pairs:
        check_pairs(pairs, "--pair")  # before any store is read
    if clip < 0.1:
        raise DataError(f"--clip must be >= 0.1 (standard deviations), got {clip:g}")
    split = None if split_date is None else _parse_split(split_date)
    given = None
    if stats_file is not None:
        from data_pipeline.features import FeatureStats

        given = FeatureStats.load(stats_file)
        if split is None:
            split = _parse_split(given.train_end)
            split_date = given.train_end
    candles = _store(store)
    out_dir = out if out is not None else default_features()
    from tradelab.paths import check_writable_folder

    check_writable_folder(out_dir, "--out")  # before the series' locks are taken
    names = list(check_pairs(pairs, "--pair")) if pairs else candles.pairs()
    if given is not None:
        missing = [p for p in names if p not in given.pairs]
        if pairs and missing:
            raise DataError(f"--stats {stats_file} has no statistics for {', '.join(missing)} "
                            f"(it has {', '.join(given.pairs)})")
        names = [p for p in names if p in given.pairs]
    if not names:
        raise DataError(f"the store at {candles.root} is empty: run `tradelab data synth` "
                        "(offline) or `tradelab data download` first")
    outputs = list(range(-15, 16)) if all_shifts else [shift]
    shifts = sorted({0, *outputs})  # statistics always come from the unshifted bars
    sources = {p: _source_timeframe(candles, p, timeframe, shifts) for p in names}
    marker = read_marker(candles.root)["series"]
    synthetic = [p for p in names if marker_key(p, sources[p]) in marker]
    if split is None:
        split, split_why = _default_split(marker, [marker_key(p, sources[p])
                                                   for p in synthetic])
    else:
        split_why = "--split-date" if given is None or split_date != given.train_end \
            else f"the split of --stats {stats_file}"

    meta = {"source": "synthetic" if synthetic else "store", "store": str(candles.root),
            "source_timeframes": sources, "synthetic_pairs": synthetic}
    recipe = PanelRecipe(timeframe, split, clip=clip, synthetic=bool(synthetic), meta=meta)
    # A download still writing one of these series would give a panel of a half-written
    # series: refused, naming it (exit 2). While the series are read their download locks
    # are held shared, so a download that starts now waits until the reading is done.
    with candles.reading([(p, sources[p]) for p in names]), _progress() as bar:
        task = bar.add_task("resampling", total=len(names))

        def stored_candles():
            for pair in names:
                bar.update(task, description=f"resampling {pair} ({sources[pair]})")
                yield pair, candles.read(pair, sources[pair]), sources[pair]
                bar.advance(task)

        bars = resample_pairs(stored_candles(), timeframe, shifts)
    _check_split(bars[0], split, timeframe, split_why,
                 need_train=given is None)  # before any panel is replaced
    built = ShiftedPanels(bars, recipe, given)
    table = Table(title=f"{'SYNTHETIC ' if synthetic else ''}feature panels in {out_dir}")
    for name in ("shift", "bars", "pairs", "first (UTC)", "train bars", "test bars",
                 "available", "file"):
        table.add_column(name)
    from tradelab.commands.cleanup import removed_on_failure

    with removed_on_failure(out_dir):
        for k in outputs:
            _save_panel(built, k, out_dir, timeframe, table)
    console = _console()
    if synthetic:
        console.print(f"[bold yellow]SYNTHETIC[/] data: {', '.join(synthetic)} come from the "
                      "synthetic market, not an exchange")
    console.print(table)
    console.print(f"built {len(outputs)} panel(s) of {len(names)} pairs in "
                  f"{time.perf_counter() - t0:.1f} s; test period from "
                  f"{str(split)[:16]} UTC ({split_why})")
    feats = out  # the folder only when it is not the default one
    shift_opt = outputs[0] if len(outputs) == 1 and outputs[0] else None
    steps = [next_command("backtest", "--strategy", "buy_and_hold", features=feats,
                          shift=shift_opt)]
    if panel_path(out_dir, timeframe, 0).exists():  # train reads the unshifted panel
        steps.append(next_command("train", features=feats))
    print_next(console, *steps)


def _save_panel(built, k: int, out_dir: Path, timeframe: str, table) -> None:
    """Write the panel of shift ``k`` and its statistics; add its row to ``table``."""
    import pandas as pd

    from data_pipeline.features import stats_path
    from data_pipeline.panel import panel_path

    panel = built.panel(k)
    path = panel.save(panel_path(out_dir, timeframe, k))
    built.stats.save(stats_path(path))
    n_train = int(panel.train_mask.sum())
    table.add_row(f"{k:+d}", f"{panel.n_bars:,}", str(panel.n_pairs),
                  str(pd.Timestamp(panel.timestamps[0]))[:16], f"{n_train:,}",
                  f"{panel.n_bars - n_train:,}", f"{100 * panel.available.mean():.1f}%",
                  str(path))


def _parse_split(text: str):
    import pandas as pd

    from tradelab.errors import ConfigError

    try:
        split = pd.Timestamp(text)
    except ValueError as exc:
        raise ConfigError(f"--split-date {text!r} is not a date such as 2021-03-15 "
                          f"({exc})") from None
    if split is pd.NaT:
        raise ConfigError(f"--split-date {text!r} is not a date such as 2021-03-15")
    return split.tz_convert("UTC").tz_localize(None) if split.tzinfo else split


def _default_split(marker: dict, keys: list[str]):
    """The split date when --split-date is not given, and where it comes from: the
    synthetic market's (recorded by `data synth`; older records: its preset's), else the
    paper's."""
    import pandas as pd

    from data_pipeline.features import DEFAULT_SPLIT
    from data_pipeline.synthetic import PRESETS
    from tradelab.errors import DataError

    if not keys:
        return pd.Timestamp(DEFAULT_SPLIT), "the default split date"
    found: dict[str, list[str]] = {}
    for key in keys:
        rec = marker[key]
        end = rec.get("train_end") or getattr(PRESETS.get(rec.get("preset")), "train_end",
                                              None)
        if end is None:
            raise DataError(f"the synthetic record of {key} names no split date; pass "
                            "--split-date")
        found.setdefault(str(pd.Timestamp(end))[:16], []).append(key.split()[0])
    if len(found) > 1:
        raise DataError(f"the synthetic pairs have different split dates {found}; pass "
                        "--split-date")
    (end, _), = found.items()
    presets = sorted({str(marker[k].get("preset")) for k in keys})
    return pd.Timestamp(end), f"the synthetic market {'/'.join(presets)}'s split date"


def _check_split(bars: dict, split, timeframe: str, why: str, need_train: bool = True
                 ) -> None:
    """The split must leave training bars before it and at least two test bars after it;
    else nothing is written (an existing panel is never replaced by a degenerate one).
    ``need_train`` False (statistics given): a window entirely after the split is fine."""
    import pandas as pd

    from data_pipeline.timeframes import timeframe_ms
    from tradelab.errors import DataError

    first = min(pd.Timestamp(b["timestamp"].iloc[0]) for b in bars.values())
    last = max(pd.Timestamp(b["timestamp"].iloc[-1]) for b in bars.values())
    first, last = (t.tz_convert(None) if t.tzinfo else t for t in (first, last))
    bar = pd.Timedelta(milliseconds=timeframe_ms(timeframe))
    if first < split <= last - bar or (not need_train and split <= last - bar):
        return
    span = f"the {timeframe} bars open {first:%Y-%m-%d %H:%M} .. {last:%Y-%m-%d %H:%M} UTC"
    side = "training" if split <= first else "test"
    hint = (first + (last - first) * 0.75).floor("D")
    raise DataError(f"split date {split:%Y-%m-%d %H:%M} ({why}) leaves no {side} period: "
                    f"{span}; pass a --split-date inside it, e.g. --split-date "
                    f"{hint:%Y-%m-%d}. Nothing was written")


def register(app: typer.Typer) -> None:
    """Add ``synth``, ``build`` and ``repair`` to the ``data`` sub-app."""
    from tradelab.commands import repair

    app.command("synth")(synth_command)
    app.command("build")(build_command)
    repair.register(app)
