"""What the evaluators share when they take strategies (``--strategy SPEC``, any object of
:mod:`strategies.protocol`) instead of an experiment's trained agents: loading several
specs with one ``--param`` set, their names and cost models, a strategy's positions over
every bar of one panel, the panels of a candle store without an agent's statistics, and
the strategies' record in provenance.json.

How each evaluator runs a strategy: docs/strategies.md ("Through every evaluator").
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from tradelab.errors import ConfigError

if TYPE_CHECKING:
    from backtests.costs import CostModel
    from data_pipeline.panel import MarketPanel
    from strategies.protocol import Strategy

log = logging.getLogger(__name__)



def check_no_grid(params: dict, command: str) -> None:
    """A comma list in ``--param`` is a grid axis, which ``command`` does not run: one
    line naming the parameter and what to do instead."""
    from strategies.protocol import grid_axes

    axes = grid_axes(params)
    if axes:
        k = axes[0]
        raise ConfigError(f"--param {k}={','.join(map(str, params[k]))}: tradelab {command} "
                          "evaluates one parameter set per strategy, not a grid: give one "
                          f"value (--param {k}={params[k][0]}); grids run in tradelab "
                          "backtest")


def takes_params(spec: str) -> bool:
    """Whether ``--param`` can apply to ``spec``: a PATH:NAME or MODULE:NAME strategy, not
    a built-in baseline or a checkpoint."""
    from strategies.baselines import BASELINES

    text = str(spec).strip()
    return text.lower().replace("-", "_") not in BASELINES and not Path(text).exists()


def parameter_names(strategy: Strategy) -> set[str] | None:
    """The parameters ``strategy`` takes, read from its signature: a signal function's
    keyword arguments, a class's constructor arguments, a model's ``get_params()``
    (sklearn's); None where it takes any (``**kwargs``); none for a baseline, a
    checkpoint, an sb3 model or a torch policy."""
    import inspect

    kind = (getattr(strategy, "source", None) or {}).get("kind")
    if kind in ("baseline", "checkpoint", "sb3", "torch"):
        return set()
    fn = getattr(strategy, "fn", None)
    obj = getattr(strategy, "obj", None)          # a model object the protocol wrapped
    if fn is None and obj is not None and callable(getattr(obj, "get_params", None)):
        try:
            return set(obj.get_params())
        except Exception:  # a get_params that needs arguments: read the constructor
            pass
    target = fn if fn is not None else type(obj if obj is not None else strategy).__init__
    try:
        sig = inspect.signature(target)
    except (TypeError, ValueError):
        return None
    names = list(sig.parameters.values())[1:]     # the frame(s), or self
    if any(p.kind is p.VAR_KEYWORD for p in names):
        return None
    return {p.name for p in names if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}


def load_strategies(specs: list[str], params: dict | None, command: str, *, seed: int = 0,
                    allow_other_panel: bool = False, panel_stats: dict | None = None
                    ) -> list[Strategy]:
    """The strategies of ``--strategy`` (each :func:`tradelab.strategy_loading.load_strategy`).
    Each ``--param`` goes to every PATH:NAME / MODULE:NAME strategy that takes it by its
    signature (:func:`parameter_names`), one value each (:func:`check_no_grid`); a
    parameter no strategy takes is an error naming what they take. ``seed`` is the random
    baseline's."""
    from tradelab.strategy_loading import load_strategy

    params = dict(params or {})
    check_no_grid(params, command)
    if not specs:
        raise ConfigError(f"tradelab {command}: give --strategy SPEC (a baseline, a "
                          "checkpoint, PATH.py:NAME or MODULE:NAME)")

    def load(spec: str, given: dict | None) -> Strategy:
        return load_strategy(spec, given, seed=seed, allow_other_panel=allow_other_panel,
                             panel_stats=panel_stats)

    out, used, takes = [], set(), {}
    for spec in specs:
        if not params or not takes_params(spec):
            out.append(load(spec, None))
            continue
        try:
            plain = load(spec, None)
        except ConfigError:   # e.g. a class whose constructor needs its parameters
            out.append(load(spec, params))
            used |= set(params)
            continue
        names = parameter_names(plain)
        mine = params if names is None else {k: v for k, v in params.items() if k in names}
        takes[spec] = "any" if names is None else ", ".join(sorted(names)) or "none"
        out.append(load(spec, mine) if mine else plain)
        used |= set(mine)
    unused = [k for k in params if k not in used]
    if unused:
        what = "; ".join(f"{s} takes {t}" for s, t in takes.items()) or (
            "a baseline or a checkpoint takes none")
        raise ConfigError(f"--param {unused[0]}: no --strategy takes a parameter "
                          f"{unused[0]!r} ({what})")
    return out


def method_names(strategies: list[Strategy]) -> list[str]:
    """One display name per strategy (its ``name``; a repeated name gets `` (2)``, ...)."""
    out: list[str] = []
    for s in strategies:
        name, k = str(s.name), 2
        while name in out:
            name, k = f"{s.name} ({k})", k + 1
        out.append(name)
    return out


def cost_models(strategies: list[Strategy]) -> list[CostModel]:
    """Each strategy's cost model (:func:`tradelab.experiments.trading.backtest.strategy_costs`:
    a checkpoint's own, else the paper's commission), all on the first one's reading of
    the return, so that their PnL is in one unit."""
    import dataclasses

    from tradelab.experiments.trading.backtest import strategy_costs

    models = [strategy_costs(s) for s in strategies]
    reading = models[0].returns
    for s, m in zip(strategies, models, strict=True):
        if m.returns != reading:
            log.warning("%s is backtested on %s returns like %s (its own: %s)", s.name,
                        reading, strategies[0].name, m.returns)
    return [dataclasses.replace(m, returns=reading) for m in models]


def fit_once(strategy: Strategy, panel: MarketPanel) -> None:
    """Fit ``strategy`` on the training bars of the unperturbed ``panel`` (once: every
    variant is then evaluated without refitting)."""
    train = panel.split("train")
    if train.n_bars:
        strategy.fit(train)


def panel_positions(strategy: Strategy, panel: MarketPanel,
                    splits: tuple[str, ...] = ("train", "test")) -> np.ndarray:
    """(T, P) ``strategy``'s positions over every bar of ``panel``: each split's rows from
    :func:`strategies.protocol.split_positions` of that split (a history strategy decides
    on the test split with the training bars before it; nothing after a split's end is
    seen), int8 when all are -1, 0 or 1. A split not in ``splits`` is not decided on
    (its rows stay 0): a suite whose period holds none of its bars skips its rollout."""
    from backtests.perturb import as_positions
    from strategies.protocol import split_positions

    out = np.zeros((panel.n_bars, panel.n_pairs), np.float64)
    train = panel.train_mask
    for split, rows in (("train", train), ("test", ~train)):
        if split in splits and rows.any():
            out[rows] = split_positions(strategy, panel, split)
    return as_positions(out)


def splits_with_bars(bars: np.ndarray, splits: tuple[str, ...]) -> tuple[str, ...]:
    """The names in ``splits`` whose rows of ``bars`` (a stacked batch's bar mask, its
    first axis the splits in that order) hold a bar: a split without a bar in the period is
    never backtested, so no strategy needs to decide on it."""
    return tuple(s for i, s in enumerate(splits) if bars[i].any())


def candle_coverage(built: MarketPanel, data: dict | None, period=None,
                    what: str = "robustness suite") -> dict | None:
    """How much of ``data``'s own panel (a features folder or the synthetic market) the
    unshifted panel ``built`` from a candle store covers, per split, inside ``period``
    ((start, end) or None): ``{split: {"data_bars", "built_bars", "share", "first",
    "last"}}`` in (bar, pair) cells, ``first``/``last`` the built bars' span there. A finer
    timeframe stored only for a window (5m or 15m candles for two months) leaves the other
    bars missing, which a suite evaluates as outages; that is logged as a warning naming
    the window. None without ``data``."""
    from tradelab.experiments.trading.data import experiment_panel

    if data is None:
        return None
    ref = experiment_panel(data)
    col = {p: j for j, p in enumerate(built.pairs)}
    out = {}
    for split in ("train", "test"):
        r, b = ref.split(split), built    # matched by open time: the splits may differ
        keep = np.ones(r.n_bars, bool) if period is None else (
            (r.timestamps >= period[0]) & (r.timestamps < period[1]))
        ts = r.timestamps[keep]
        pairs = [j for j, p in enumerate(r.pairs) if p in col]
        want = r.available[keep][:, pairs]
        row = np.searchsorted(b.timestamps, ts)
        same = row < b.n_bars
        same[same] = b.timestamps[row[same]] == ts[same]
        have = np.zeros_like(want)
        have[same] = b.available[row[same]][:, [col[r.pairs[j]] for j in pairs]]
        both = want & have
        rows = np.flatnonzero(both.any(axis=1))
        n = int(want.sum())
        out[split] = {"data_bars": n, "built_bars": int(both.sum()),
                      "share": float(both.sum() / n) if n else None,
                      "first": str(ts[rows[0]]) if len(rows) else None,
                      "last": str(ts[rows[-1]]) if len(rows) else None}
        if n and both.sum() < 0.99 * n:
            log.warning("%s: the candle store holds bars for %.0f %% of the %s split's "
                        "(bar, pair) cells the data has%s (built %s .. %s); the others are "
                        "evaluated as missing bars: choose a --period inside that span",
                        what, 100 * both.sum() / n, split,
                        "" if period is None else " in --period", out[split]["first"],
                        out[split]["last"])
    return out


def fitted_candle_panels(store_dir: str | Path, shifts, timeframe: str = "1h"
                         ) -> tuple[dict[int, MarketPanel], dict]:
    """``{k: panel}`` at shift 0 and every shift of ``shifts``, built from a candle store's
    candles (each pair from its coarsest stored timeframe that tiles every shift, as
    ``tradelab shift --candles``), normalised with statistics fitted on the unshifted
    training bars; the split date is the one ``tradelab data build`` would choose (the
    synthetic market's, else the default). Pairs the store cannot build are left out and
    reported; the source description second."""
    from data_pipeline.build import default_split
    from data_pipeline.errors import DataError
    from data_pipeline.marker import marker_key, read_marker
    from data_pipeline.panels import PanelRecipe, ShiftedPanels, coarsest_source
    from data_pipeline.store import CandleStore

    store = CandleStore(store_dir)
    ks = sorted({0, *(int(k) for k in shifts)})
    sources, skipped = {}, {}
    for pair in store.pairs():
        stored = store.timeframes(pair)
        tf = coarsest_source(stored, timeframe, ks)
        if tf is None:
            skipped[pair] = (f"no stored candles ({', '.join(stored) or 'none'}) tile "
                             f"{timeframe} bars at shifts {ks[0]:+d}..{ks[-1]:+d}")
        else:
            sources[pair] = tf
    if not sources:
        raise DataError(f"the store at {store.root} cannot build {timeframe} bars at shifts "
                        f"{ks} for any pair: import 1m (or 5m, for shifts in steps of 5) "
                        "candles")
    marker = read_marker(store.root)["series"]
    synthetic = [marker_key(p, tf) for p, tf in sources.items() if marker_key(p, tf) in marker]
    split, why = default_split(marker, synthetic)
    recipe = PanelRecipe(timeframe, split, synthetic=bool(synthetic),
                         meta={"source": "synthetic" if synthetic else "store",
                               "store": str(store.root), "source_timeframes": sources,
                               "stats": f"fitted on the bars before {why}"})
    built = ShiftedPanels.from_candles(((p, store.read(p, tf), tf) for p, tf in
                                        sources.items()), ks, recipe)
    for pair, reason in skipped.items():
        log.warning("%s left out: %s", pair, reason)
    return built.panels(ks), {"candles": str(store_dir), "source_timeframes": sources,
                              "skipped_pairs": skipped, "split": str(split),
                              "split_from": why}


def strategies_provenance(panel: MarketPanel | None, strategies: list[Strategy]) -> dict:
    """provenance.json of an evaluation of ``strategies``: versions, commit, the data's
    fingerprint and each strategy's record (spec, kind, source file, its SHA-256,
    parameters: :func:`tradelab.strategy_loading.strategy_record`)."""
    from tradelab.provenance import provenance
    from tradelab.strategy_loading import strategy_record

    return {**provenance(panel, "auto"),
            "strategies": [strategy_record(s) for s in strategies]}


def identities(records: list[dict]) -> list[str]:
    """What a result folder is the evaluation of: per strategy its spec, source digest and
    parameters, as text."""
    return [json.dumps({k: r.get(k) for k in ("spec", "source_sha256", "params")},
                       sort_keys=True) for r in records]


def refuse_other_strategies(out: Path, records: list[dict]) -> None:
    """A folder holding the evaluation of other strategies (its provenance.json) is not
    overwritten; the same strategies again are (a rerun)."""
    path = out / "provenance.json"
    if not path.exists():
        return
    try:
        held = json.loads(path.read_text()).get("strategies")
    except (OSError, ValueError):
        held = None
    if held is not None and identities(held) != identities(records):
        names = ", ".join(str(r.get("spec")) for r in held)
        raise ConfigError(f"{out} already holds the evaluation of {names} (other strategies "
                          "or parameters); pass --out DIR to keep this one elsewhere")


def default_out(command: str, names: list[str]) -> Path:
    """``runs/<command>/<first strategy>[+N]`` under :func:`tradelab.paths.default_runs`."""
    from tradelab.paths import default_runs

    stem = "".join(c if c.isalnum() or c in "-_." else "_" for c in names[0])
    more = f"+{len(names) - 1}" if len(names) > 1 else ""
    return default_runs() / command / f"{stem}{more}"


def data_of(features: Path | None, synthetic: str | None, synthetic_seed: int = 0) -> dict:
    """The data a strategy is evaluated on, as a DataSpec dict
    (:func:`tradelab.experiments.trading.inputs.experiment_data`): the panels in
    ``features`` (default ``$TRADELAB_DATA/features``) or the synthetic market."""
    from tradelab.experiments.trading.inputs import experiment_data

    return experiment_data(features, synthetic, synthetic_seed)


def describe(data: dict | None, extra: dict[str, Any] | None = None) -> dict:
    """The ``source`` entry of a summary: the data dict and what else built the panels."""
    return {**({"data": data} if data is not None else {}), **(extra or {})}
