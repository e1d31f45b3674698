"""Where an experiment's market panels come from: the synthetic market (regenerated from
its recipe, no files needed) or panels built by ``tradelab data build``.

:class:`DataSpec` is JSON-able: it is sent to every job of a grid and recorded in the
experiment folder, so a later sweep (or a rerun) loads exactly the same data.

See docs/experiments.md.
"""

from __future__ import annotations

import copy
import functools
import json
from collections.abc import Iterable
from dataclasses import asdict, dataclass, replace

from data_pipeline.feature_spec import FeatureSpec, spec_of_table
from data_pipeline.features import FeatureStats, check_panel_features
from data_pipeline.panel import MarketPanel


@dataclass(frozen=True)
class DataSpec:
    """Where an experiment's market panel comes from.

    Attributes:
        kind: 'synthetic' (generated from ``preset``/``seed``/``signal``, no files needed)
            or 'features' (panels built by ``tradelab data build`` in ``features``).
        preset, seed, signal: synthetic market recipe (signal None = the preset's).
        features: folder of ``1h_shift+K.npz`` panels (kind 'features').
        timeframe: bar size of the panels.
        feature_spec: the ``[features]`` table of the panels' features (a
            :class:`~data_pipeline.feature_spec.FeatureSpec`; None: the paper's three).
            The synthetic market is built with it; a features folder's panels must have
            been built with it (`tradelab data build --config`).
    """

    kind: str = "synthetic"
    preset: str = "tiny"
    seed: int = 0
    signal: float | None = None
    features: str | None = None
    timeframe: str = "1h"
    feature_spec: dict | None = None

    def __post_init__(self) -> None:
        if self.kind not in ("synthetic", "features"):
            raise ValueError(f"DataSpec.kind must be synthetic or features, got {self.kind!r}")
        if self.kind == "features" and not self.features:
            raise ValueError("DataSpec(kind='features') needs the features folder")

    @classmethod
    def from_dict(cls, d: dict) -> DataSpec:
        return cls(**d)

    def to_dict(self) -> dict:
        """The spec as a dict (what experiment.json records); ``feature_spec`` only when
        it is not the paper's, so a paper experiment's record is as before it existed."""
        d = asdict(self)
        if not d["feature_spec"]:
            del d["feature_spec"]
        return d

    @property
    def spec(self) -> FeatureSpec:
        """The :class:`~data_pipeline.feature_spec.FeatureSpec` of the panels."""
        return spec_of_table(self.feature_spec)

    def with_features(self, spec: FeatureSpec) -> DataSpec:
        """This data with the panels' features ``spec``."""
        return replace(self, feature_spec=None if spec.is_paper else spec.to_table())

    def describe(self) -> str:
        if self.kind == "synthetic":
            sig = "" if self.signal is None else f", signal {self.signal:g}"
            return f"SYNTHETIC market '{self.preset}' (seed {self.seed}{sig})"
        return f"panels in {self.features}"


def require_available(panel, split: str, source: object,
                       fix: str = "pick another --split, or rebuild it") -> None:
    """Raise :class:`~tradelab.errors.DataError` when ``panel`` has no available bar (no
    pair with a bar and its successor) in ``split``: a backtest of it is all zeros, a
    training run has nothing to learn from. ``source`` names the panel (its file);
    ``fix`` starts the remedy (a command without --split says "rebuild it")."""
    from tradelab.errors import DataError

    part = panel.split(split)
    if part.n_bars and part.available.any():
        return
    why = ("no bars" if part.n_bars == 0 else
           f"{part.n_bars:,} bars but none available (every pair is missing or in an outage "
           "there)")
    raise DataError(f"the panel {source} has {why} in the {split!r} split of "
                    f"{', '.join(panel.pairs)}; {fix} (tradelab "
                    "data build --split-date / --pair) over data that has candles there")


def check_episode_fits(episode_length: int, panel, where: str = "") -> None:
    """Refuse, naming the config key, an ``[env] episode_length`` longer than the panel's
    training period (``where``: e.g. 'FILE: '); the env would refuse it later, by its
    Python name (EnvConfig.episode_length)."""
    from tradelab.errors import ConfigError

    n_train = panel.split("train").n_bars
    if int(episode_length) > n_train:
        raise ConfigError(f"{where}[env] episode_length = {episode_length} is longer than "
                          f"the panel's training period ({n_train:,} {panel.timeframe} bars): "
                          "lower [env] episode_length, or build a panel with a longer "
                          "training period (tradelab data build --split-date)")


def _spec(data: DataSpec | dict) -> DataSpec:
    return data if isinstance(data, DataSpec) else DataSpec.from_dict(data)


@functools.lru_cache(maxsize=2)
def _synthetic_market(spec_json: str, shift_minutes: int):
    """The synthetic market of a spec (its JSON) at one shift, generated once per process:
    a grid's parent and each of its workers ask for the panel and its statistics several
    times, and the 'full' preset takes about half a minute to generate."""
    from data_pipeline.synthetic import preset_config, synthetic_shifted_panels

    spec = DataSpec.from_dict(json.loads(spec_json))
    cfg = preset_config(spec.preset, signal=spec.signal)
    return synthetic_shifted_panels(cfg, spec.seed, [shift_minutes], spec.timeframe,
                                    spec.spec)


def _synthetic(spec: DataSpec, shift_minutes: int):
    return _synthetic_market(json.dumps(spec.to_dict(), sort_keys=True), int(shift_minutes))


def experiment_panel(data: DataSpec | dict, shift_minutes: int = 0) -> MarketPanel:
    """The experiment's :class:`~data_pipeline.panel.MarketPanel` (unshifted by default):
    the synthetic market it names, built with its feature spec (a copy of this process's
    one generation of it), or its features folder's panel
    (:func:`data_pipeline.panel.load_panel`), checked to carry that spec."""
    from data_pipeline.panel import load_panel, panel_path

    spec = _spec(data)
    if spec.kind == "synthetic":
        return copy.deepcopy(_synthetic(spec, shift_minutes).panel(shift_minutes))
    panel = load_panel(spec.features, spec.timeframe, shift_minutes)  # type: ignore[arg-type]  # kind 'features' has its folder (DataSpec)
    check_panel_features(panel, spec.spec, panel_path(spec.features,  # type: ignore[arg-type]  # as above
                                                      spec.timeframe, shift_minutes),
                         "the experiment's config")
    return panel


def shifted_panels(data: DataSpec | dict, shifts: Iterable[int]) -> dict[int, MarketPanel]:
    """``{k: MarketPanel}`` of the experiment's data at every shift k (sorted), all
    normalised with the unshifted training statistics.

    Synthetic data is regenerated (1-minute candles, all shifts from one resampling pass per
    pair: :func:`data_pipeline.synthetic.synthetic_shifted_panels`); a features folder must
    hold every ``1h_shift+K.npz`` (``tradelab data build --all-shifts``), each normalised
    with the unshifted statistics."""
    spec = _spec(data)
    shifts = sorted({int(k) for k in shifts})
    bad = [k for k in shifts if not -59 <= k <= 59]
    if bad:
        raise ValueError(f"shifts {bad} out of range: a shift is a minute offset within the "
                         "hour, e.g. -15..15")
    if spec.kind == "features":
        panels = {k: experiment_panel(spec, k) for k in shifts}
        for k, p in panels.items():
            if int(p.meta.get("stats_shift_minutes", 0)) != 0:
                raise ValueError(f"the shift {k:+d} panel in {spec.features} was normalised "
                                 "with shifted statistics; rebuild with `tradelab data build "
                                 "--all-shifts`")
        return panels
    from data_pipeline.synthetic import preset_config, synthetic_shifted_panels

    cfg = preset_config(spec.preset, signal=spec.signal)
    return synthetic_shifted_panels(cfg, spec.seed, shifts, spec.timeframe,
                                    spec.spec).panels(shifts)


def data_stats(data: DataSpec | dict) -> FeatureStats | None:
    """The unshifted training statistics of an experiment's data: the ``.stats.json`` next
    to a features folder's unshifted panel (None if it has none), or the synthetic
    market's, regenerated."""
    from data_pipeline.features import stats_path
    from data_pipeline.panel import panel_path

    spec = _spec(data)
    if spec.kind == "features":
        path = stats_path(panel_path(spec.features, spec.timeframe, 0))  # type: ignore[arg-type]  # as in load_panel
        return FeatureStats.load(path) if path.exists() else None
    return copy.deepcopy(_synthetic(spec, 0).stats)


@dataclass(frozen=True)
class CandleSource:
    """Where a shift sweep's bars come from when they are built for it from a candle store
    (``tradelab shift --candles STORE``), normalised with the trained agents' statistics.

    Attributes:
        pairs: the pairs built, each with the stored timeframe it was built from.
        skipped: pairs of the agents' statistics the store cannot build at every shift
            (no candles, or only coarser ones), with why.
    """

    pairs: dict[str, str]
    skipped: dict[str, str]


def candle_shifted_panels(store_dir, stats: FeatureStats, shifts: Iterable[int],
                          timeframe: str = "1h") -> tuple[dict[int, MarketPanel], CandleSource]:
    """``{k: MarketPanel}`` at every shift of ``shifts`` built from the candles of a store,
    every one normalised with ``stats`` (the trained agents'; never refitted on the
    candles, which may be a short window), split at ``stats.train_end``, with the features
    the statistics were fitted for (``stats.feature_spec``).

    Each pair of ``stats`` is built from the coarsest stored timeframe that tiles every
    shift (1m for all 31, 5m for steps of 5); pairs the store cannot build are skipped and
    reported (a DataError if none is left)."""
    from data_pipeline.errors import DataError
    from data_pipeline.marker import marker_key, read_marker
    from data_pipeline.panels import PanelRecipe, ShiftedPanels, coarsest_source
    from data_pipeline.store import CandleStore

    store = CandleStore(store_dir)
    shifts = sorted({int(k) for k in shifts})
    sources, skipped = {}, {}
    for pair in stats.pairs:
        stored = store.timeframes(pair)
        tf = coarsest_source(stored, timeframe, shifts)
        if tf is None:
            skipped[pair] = (f"no stored candles ({', '.join(stored) or 'none'}) tile "
                             f"{timeframe} bars at shifts {shifts[0]:+d}..{shifts[-1]:+d}")
        else:
            sources[pair] = tf
    if not sources:
        raise DataError(f"the store at {store.root} cannot build {timeframe} bars at shifts "
                        f"{shifts} for any of the agents' pairs ({', '.join(stats.pairs)}): "
                        "import 1m (or 5m, for shifts in steps of 5) candles")
    candles = ((pair, store.read(pair, tf), tf) for pair, tf in sources.items())
    # Synthetic series are labelled so (as `tradelab data build` does): a checkpoint's
    # panel check compares the kind of data it trained on with this.
    marker = read_marker(store.root)["series"]
    synthetic = [p for p, tf in sources.items() if marker_key(p, tf) in marker]
    recipe = PanelRecipe(timeframe, stats.train_end, synthetic=bool(synthetic),
                         meta={"source": "synthetic" if synthetic else "store",
                               "store": str(store.root), "synthetic_pairs": synthetic,
                               "source_timeframes": sources,
                               "stats": "the trained agents'"})
    built = ShiftedPanels.from_candles(candles, shifts, recipe, stats)
    return built.panels(shifts), CandleSource(sources, skipped)
