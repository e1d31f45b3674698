"""What the commands share: the console, the progress bars (one grid bar with its poller
thread), and the parsers of the list options (``--seeds``, ``--lambdas``, ``--shifts``,
the robustness suite's lists).

Two streams, each made here once: :data:`console` (stderr: progress bars, status lines,
log records and error lines, the one :mod:`tradelab.logs` hands to logging) and
:func:`result_console` (stdout: result tables and ``next:`` lines, so ``tradelab ... > table.txt``
keeps the results).

:class:`EpochCounter` counts the epochs done across every run of an experiment, read from
the runs' folders while the workers train (each writes one ``metrics.csv`` row per epoch),
so the grid bar moves every epoch instead of once per finished run, whatever process or
Ray worker trains it. The count of a run is its ``metrics.csv`` rows, or its full epoch
budget once ``done.json`` is there (a Ray worker on another machine writes neither here
until the run is done: its progress shows at the end). Files are read incrementally (only
the bytes added since the last poll); a file that shrank (a resumed run truncates epochs
logged past its last checkpoint) is counted again from the start.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from tradelab.commands.checks import MAX_SEEDS
from tradelab.errors import ConfigError
from tradelab.items import SEED_MAX, bound_text, split_items
from tradelab.logs import console
from tradelab.runner import DONE

__all__ = ["EpochCounter", "GridProgress", "console", "grid_progress", "result_console",
           "parse_floats", "parse_lambdas", "parse_range", "parse_seeds", "progress"]


METRICS = "metrics.csv"


@dataclass
class _FileCount:
    offset: int = 0
    lines: int = 0


@dataclass
class EpochCounter:
    """Counts the epochs done by the runs ``names`` under ``runs_dir``.

    Attributes:
        runs_dir: the experiment's ``runs/`` folder.
        names: the run folder names (``lambda0.3_seed2``, ...).
        epochs: the epoch budget of every run (the bar's total is ``len(names) * epochs``).
    """

    runs_dir: Path
    names: list[str]
    epochs: int
    _files: dict[str, _FileCount] = field(default_factory=dict)

    @property
    def total(self) -> int:
        return len(self.names) * self.epochs

    def done(self) -> int:
        """Epochs done so far, summed over the runs (each capped at ``epochs``)."""
        return sum(self.run_epochs(name) for name in self.names)

    def run_epochs(self, name: str) -> int:
        folder = Path(self.runs_dir) / name
        if (folder / DONE).exists():
            return self.epochs
        return min(self.epochs, self._rows(folder / METRICS, name))

    def _rows(self, path: Path, key: str) -> int:
        """Data rows of a CSV file (lines after the header), read incrementally."""
        state = self._files.setdefault(key, _FileCount())
        try:
            size = path.stat().st_size
        except FileNotFoundError:
            self._files[key] = _FileCount()
            return 0
        if size < state.offset:
            state = self._files[key] = _FileCount()
        if size > state.offset:
            with open(path, "rb") as fh:
                fh.seek(state.offset)
                chunk = fh.read(size - state.offset)
            # Count only complete lines; a half-written last line is read next time.
            end = chunk.rfind(b"\n") + 1
            state.lines += chunk.count(b"\n", 0, end)
            state.offset += end
        return max(0, state.lines - 1)


def result_console():
    """The stdout console of result tables and ``next:`` lines: the terminal's width, or
    200 columns when piped or captured (a table never wraps into a file)."""
    from rich.console import Console

    term = Console()
    return term if term.is_terminal else Console(width=200)


def print_backend(backend="auto") -> None:
    """The ``backend native (avx2): <reason>`` line at the start of a training run, on
    :data:`console`; ``backend``: a record (:func:`tradelab.provenance.backend_record`), a
    :class:`strategies.backend.Backend` or a config value ('auto', 'reference', 'native')."""
    from tradelab.provenance import backend_line, backend_record

    record = backend if isinstance(backend, dict) else backend_record(backend)
    console.print(backend_line(record), markup=False, highlight=False)


def progress(eta: bool = False, transient: bool = False, disable: bool = False):
    """The progress bar of every command (on :data:`console`): description, bar, done/total,
    an ``info`` field, elapsed time and, with ``eta``, the time remaining. A task is added
    with ``bar.add_task(text, total=..., info="")``."""
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    columns = [TextColumn("{task.description}"), BarColumn(bar_width=24 if eta else 40),
               MofNCompleteColumn(), TextColumn("{task.fields[info]}"), TimeElapsedColumn()]
    if eta:
        columns += [TextColumn("ETA"), TimeRemainingColumn(elapsed_when_finished=False)]
    return Progress(*columns, console=console, transient=transient, disable=disable)


class GridProgress:
    """The epochs bar of a grid of training runs (Table I, walk-forward): epochs done across
    every run (:class:`EpochCounter`), runs finished and the last one's test PnL.

    Made by :func:`grid_progress`; :meth:`start` once the runs are known, :meth:`on_done`
    as the runner's callback (it runs in the runner's thread, the poller in its own: both
    refresh under one lock)."""

    def __init__(self, bar, task, runs_dir: Path, epochs: int):
        self._bar, self._task = bar, task
        self.runs_dir, self.epochs = Path(runs_dir), int(epochs)
        self.counter: EpochCounter | None = None
        self.n_runs = self.finished = 0
        self.last = ""
        self._lock = threading.Lock()

    def start(self, names: list[str], finished: int = 0) -> None:
        """Count the runs ``names`` (``finished`` of them done before this start)."""
        self.counter = EpochCounter(self.runs_dir, list(names), self.epochs)
        self.n_runs, self.finished = len(names), int(finished)
        self.refresh()

    def on_done(self, job, result: dict) -> None:
        r = result["result"]
        self.finished += 1
        self.last = (f"· {job.name} test {r['test_pnl']:+.3f}"
                     if r.get("test_pnl") is not None else f"· {job.name}")
        self.refresh()

    def refresh(self) -> None:
        if self.counter is None:
            return
        with self._lock:
            self._bar.update(self._task, total=self.counter.total,
                             completed=self.counter.done(),
                             info=f"{self.finished}/{self.n_runs} runs {self.last}".rstrip())


@contextmanager
def grid_progress(runs_dir: Path, epochs: int, every_s: float = 1.0
                  ) -> Iterator[GridProgress]:
    """A :class:`GridProgress` on screen, polled every ``every_s`` seconds by a daemon
    thread while the block runs (the workers write the rows it counts)."""
    with progress(eta=True) as bar:
        grid = GridProgress(bar, bar.add_task("epochs", total=None, info=""), runs_dir,
                            epochs)
        stop = threading.Event()

        def poll() -> None:
            while not stop.wait(every_s):
                grid.refresh()

        poller = threading.Thread(target=poll, name="epoch-progress", daemon=True)
        poller.start()
        try:
            yield grid
        finally:
            stop.set()
            poller.join()
            grid.refresh()


def parse_seeds(text: str, option: str = "--seeds") -> list[int]:
    """'0-4' -> [0..4]; '0,2,5' -> [0, 2, 5]; '3' -> [3]; each in 0..2**32-1, distinct,
    no empty item, at most :data:`MAX_SEEDS` (counted before the list is made)."""
    items = split_items(text, option, "0-4 or 0,1,2")
    bounds: list[tuple[int, int]] = []
    try:
        for part in items:
            if "-" in part[1:]:  # a range (a leading '-' is a negative number)
                lo, hi = (int(p) for p in part.split("-", 1))
                if hi < lo:
                    raise ValueError
                bounds.append((lo, hi))
            else:
                bounds.append((int(part), int(part)))
    except ValueError:
        raise ConfigError(f"{option} {text!r}: use a range like 0-4 or a list like 0,1,2 "
                          "of non-negative integers") from None
    if min(lo for lo, _ in bounds) < 0 or max(hi for _, hi in bounds) > SEED_MAX:
        raise ConfigError(f"{option} {text!r}: every seed must be an integer in "
                          f"0..{bound_text(SEED_MAX)}")
    count = sum(hi - lo + 1 for lo, hi in bounds)
    if count > MAX_SEEDS:  # 0-4294967295 would be 34 GB of ints
        raise ConfigError(f"{option} {text!r}: {count:,} seeds, at most {MAX_SEEDS:,} (each "
                          "is a training run)")
    seeds = [s for lo, hi in bounds for s in range(lo, hi + 1)]
    if len(set(seeds)) != len(seeds):
        raise ConfigError(f"{option} {text!r}: need distinct non-negative integers")
    return seeds


def parse_lambdas(text: str, option: str = "--lambdas") -> list[float]:
    """'0,0.3' -> [0.0, 0.3]: distinct finite numbers >= 0, no empty item."""
    values = parse_floats(text, option, example="0,0.3", none_ok=False)
    if min(values) < 0 or len(set(values)) != len(values):
        raise ConfigError(f"{option} {text!r}: need distinct non-negative numbers")
    return list(values)


def parse_floats(text: str, option: str, example: str = "0.1,0.5 (or none)",
                 none_ok: bool = True) -> tuple[float, ...]:
    """'0.1,0.5' -> (0.1, 0.5); with ``none_ok`` '' or 'none' -> (); finite numbers only,
    no empty item (:class:`ConfigError` naming ``option``)."""
    import math

    text = str(text).strip()
    if none_ok and text.lower() in ("", "none"):
        return ()
    items = split_items(text, option, example)
    try:
        values = tuple(float(x) for x in items)
    except ValueError:
        raise ConfigError(f"{option} {text!r}: use numbers like {example}") from None
    bad = [v for v in values if not math.isfinite(v)]
    if bad:
        raise ConfigError(f"{option} {text!r}: every value must be a finite number, got "
                          f"{bad[0]}")
    return values


def parse_range(text: str, option: str = "--shifts") -> list[int]:
    """'-15..15' -> [-15, ..., 15]; '-15..15:5' steps by 5; '0,5,-5' lists (sorted, no
    empty item); :class:`ConfigError` naming ``option``."""
    text = str(text).strip()
    items = None if ".." in text else split_items(text, option, "-15..15 or 0,5,-5")
    try:
        if items is None:
            lo, _, rest = text.partition("..")
            hi, _, step = rest.partition(":")
            lo_i, hi_i, st = int(lo), int(hi), int(step or 1)
            if st < 1 or hi_i < lo_i:
                raise ValueError
            return list(range(lo_i, hi_i + 1, st))
        return sorted({int(x) for x in items})
    except ValueError:
        raise ConfigError(f"{option} {text!r}: use LOW..HIGH (e.g. -15..15), LOW..HIGH:STEP "
                          "or a comma list of integers") from None


# Keys a grid sets per run (its options): --set may not change them.
GRID_KEYS = {"ppo.lam": "--lambdas", "ppo.seed": "--seeds", "ppo.epochs": "--epochs"}
SET_HELP = ("Set a key of the TOML config, SECTION.KEY=VALUE (repeatable), e.g. "
            "--set ppo.lr=1e-4 --set env.returns=simple; VALUE is a TOML literal (a bare "
            "word is a string).")

# Flags that became --set keys (or another option): typer's "No such option" error gets
# one more line saying what to write instead (tradelab.cli.main prints it).
REMOVED_FLAGS = {
    "--lr-schedule": "--set ppo.lr_schedule=linear", "--clip-schedule":
    "--set ppo.clip_schedule=linear", "--returns": "--set env.returns=simple",
    "--timesteps": "--set run.timesteps=N", "--eval-every": "--set run.eval_every=N",
    "--eval-episodes": "--set run.eval_episodes=N", "--lambda": "--lambdas 0.3",
    "--both": "no option (both is the default; --noise/--no-noise picks one)",
    "--api-url": "--set exchange.api_url=URL", "--sandbox": "--set exchange.sandbox=true",
    "--no-sandbox": "--set exchange.sandbox=false",
    "--timeout-ms": "--set exchange.timeout_ms=N", "--proxy": "--set exchange.proxy=URL",
    "--rate-limit-ms": "--set exchange.rate_limit_ms=N",
    "--concurrency": "--set download.concurrency=N",
    "--max-retries": "--set download.max_retries=N",
    "--archive-url": "--set download.archive_url=URL",
    "--write-every-rows": "--set download.write_every_rows=N"}


def set_option(help: str = SET_HELP):
    """The ``--set SECTION.KEY=VALUE`` option (repeatable) of every command that reads a
    TOML config."""
    import typer

    return typer.Option(None, "--set", metavar="SECTION.KEY=VALUE", help=help)


def _literal(text: str):
    """A TOML literal (``1e-4``, ``true``, ``"linear"``, ``[1, 2]``); anything else is the
    text itself (``--set ppo.lr_schedule=linear`` needs no quotes)."""
    import tomllib

    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


PARAM_HELP = ("A parameter of the strategy, KEY=VALUE (repeatable); VALUE is a TOML literal "
              "(a bare word is a string); a comma list, KEY=5,10,20, is a grid axis: "
              "every combination is evaluated.")


EVALUATOR_PARAM_HELP = ("A parameter, KEY=VALUE (repeatable), of every PATH:NAME / "
                        "MODULE:NAME --strategy whose signature takes KEY; one value each "
                        "(grids run in tradelab backtest).")


def param_option(help: str = PARAM_HELP):
    """The ``--param KEY=VALUE`` option (repeatable) of every command that takes a
    ``--strategy``."""
    import typer

    return typer.Option(None, "--param", "-p", metavar="KEY=VALUE", help=help)


def parse_params(items: list[str] | None, option: str = "--param") -> dict:
    """``['fast=5,10,20', 'slow=100', 'kind=ema']`` -> ``{'fast': [5, 10, 20], 'slow': 100,
    'kind': 'ema'}``: each VALUE a TOML literal (a bare word a string), a top-level comma
    list (or a TOML array) a list of values, the axis of a grid. A malformed item or a key
    given twice is one line naming it."""
    found: dict = {}
    for item in items or ():
        key, eq, text = str(item).partition("=")
        key, text = key.strip(), text.strip()
        if not eq or not key.isidentifier() or not text:
            raise ConfigError(f"{option} {item!r}: use KEY=VALUE with KEY a Python name, e.g. "
                              f"{option} fast=10 or {option} fast=5,10,20")
        if key in found:
            raise ConfigError(f"{option} {key} is given twice: give one comma list, e.g. "
                              f"{option} {key}=5,10,20")
        if text.startswith("["):
            value = _literal(text)
            if not isinstance(value, list):
                raise ConfigError(f"{option} {item!r}: {text} is not a TOML array")
        elif "," in text and not text.startswith(('"', "'")):
            value = [_literal(v.strip()) for v in text.split(",")]
            if any(v == "" for v in value):
                raise ConfigError(f"{option} {item!r}: an empty value in the list")
        else:
            value = _literal(text)
        found[key] = value
    return found


def parse_sets(items: list[str] | None, config, fixed: dict[str, str] | None = None,
               option: str = "--set") -> dict[str, dict]:
    """``['ppo.lr=1e-4', 'env.returns=simple']`` -> ``{'ppo': {'lr': 1e-4}, 'env':
    {'returns': 'simple'}}``, checked against the typed config ``config``: a dataclass
    whose dataclass fields are its TOML tables, or a dict of table name -> dataclass. An
    unknown table or key is one line naming it and listing the valid ones. ``fixed`` maps
    keys the command sets itself (``'ppo.lam'``) to the option that sets them
    (``'--lambdas'``)."""
    from dataclasses import fields, is_dataclass

    sections = dict(config) if isinstance(config, dict) else {
        f.name: getattr(config, f.name) for f in fields(config)
        if is_dataclass(getattr(config, f.name))}
    found: dict[str, dict] = {}
    for item in items or ():
        name, eq, text = str(item).partition("=")
        section, dot, key = name.strip().partition(".")
        if not eq or not dot or not key:
            raise ConfigError(f"{option} {item!r}: use SECTION.KEY=VALUE, e.g. {option} "
                              "ppo.lr=1e-4")
        if section not in sections:
            raise ConfigError(f"{option} {item!r}: no table [{section}]; valid tables: "
                              f"{', '.join(sections)}")
        keys = _table_keys(sections[section])
        head, sub_dot, sub_key = key.partition(".")
        if sub_dot and head == "regularizer" and "regularizer" in keys:
            from strategies.config import RegularizerConfig

            sub_keys = [f.name for f in fields(RegularizerConfig)] + ["coef"]
            if sub_key not in sub_keys:
                raise ConfigError(f"{option} {item!r}: [ppo.regularizer] has no key "
                                  f"{sub_key!r}; valid keys: {', '.join(sub_keys)}")
            value = _literal(text.strip())
            if sub_key == "coef":  # the name of ppo.lam in [ppo.regularizer]
                key, sub_key = "lam", ""
            if fixed and f"{section}.{key}" in fixed:
                raise ConfigError(f"{option} {item!r}: {section}.{key} is set by "
                                  f"{fixed[f'{section}.{key}']}")
            if sub_key:
                found.setdefault(section, {}).setdefault("regularizer", {})[sub_key] = value
            else:
                found.setdefault(section, {})[key] = value
            continue
        if key not in keys:
            raise ConfigError(f"{option} {item!r}: [{section}] has no key {key!r}; valid "
                              f"keys: {', '.join(keys)}")
        if fixed and f"{section}.{key}" in fixed:
            raise ConfigError(f"{option} {item!r}: {section}.{key} is set by "
                              f"{fixed[f'{section}.{key}']}")
        found.setdefault(section, {})[key] = _literal(text.strip())
    return found


def _table_keys(part) -> list[str]:
    """The keys of a config table: the ``[env]`` table's own (its cost model's fields are
    keys of ``[env]`` itself), else the dataclass's fields."""
    from dataclasses import fields

    from tradelab.envs.trading import TABLE_KEYS, EnvConfig

    return list(TABLE_KEYS) if isinstance(part, EnvConfig) else [f.name for f in fields(part)]


def apply_sets(config, sets: dict[str, dict], option: str = "--set"):
    """``config`` (see :func:`parse_sets`) with the checked ``sets`` applied, a table at a
    time (its keys together: ``ppo.n_envs`` and ``ppo.minibatch_envs`` are checked against
    each other), so that a wrong type or value is one line naming the ``--set`` items and
    the key (the table's own checks: ``ppo.lr must be a number, got 'abc'``)."""
    import dataclasses

    from data_pipeline.feature_spec import FeatureSpec
    from tradelab.envs.trading import EnvConfig

    for section, table in sets.items():
        current = getattr(config, section)
        try:
            part: object
            if isinstance(current, FeatureSpec):  # --set features.kinds=[...]: a new list
                part = FeatureSpec.from_table(table, option)
            elif isinstance(table.get("regularizer"), dict):  # merged into the current one
                sub = {**dataclasses.asdict(current.regularizer), **table["regularizer"]}
                part = dataclasses.replace(current, **{**table, "regularizer": sub})
            else:
                part = (current.with_table(table, "") if isinstance(current, EnvConfig)
                        else dataclasses.replace(current, **table))
        except (ConfigError, TypeError, ValueError) as exc:
            given = " ".join(f"{section}.{k}={v!r}" for k, v in table.items())
            raise ConfigError(f"{option} {given}: {exc}") from None
        config = dataclasses.replace(config, **{section: part})
    return config


def train_config(config: Path | None, sets: list[str] | None = None,
                 fixed: dict[str, str] | None = None):
    """The :class:`~tradelab.config.TrainConfig` of ``--config`` (default: the shipped
    paper config) with the ``--set`` items applied."""
    from tradelab.config import load_train_config

    cfg = load_train_config(config)
    return apply_sets(cfg, parse_sets(sets, cfg, fixed))


def grid_seeds(seeds: str, lambdas: list[float], lambdas_text: str, yes: bool,
               per_seed: int = 1, per_seed_name: str = "") -> list[int]:
    """The seeds of ``--seeds``, after the grid's size (``per_seed`` runs per seed and
    lambda, e.g. folds) is checked from the range bounds: a typo such as 0-100000000 is
    refused before a list of its seeds exists (:func:`tradelab.sizes.check_grid`)."""
    from tradelab.sizes import check_grid, count_seeds

    n = count_seeds(seeds)
    if n is not None:
        check_grid(n * len(lambdas) * per_seed,
                   f"--seeds {seeds!r} x --lambdas {lambdas_text!r}"
                   + (f" x {per_seed_name}" if per_seed_name else ""), yes,
                   lower="--seeds or the folds (--folds N, a longer --step)"
                   if per_seed_name else None)
    return parse_seeds(seeds)


def checked_shifts(shifts: str, yes: bool) -> list[int]:
    """The shifts of ``--shifts`` after their count is checked from the bounds (no list of
    a typo's 10**8 shifts)."""
    from tradelab.sizes import check_grid, count_range

    n_shifts = count_range(shifts)
    if n_shifts is not None:
        check_grid(n_shifts, f"--shifts {shifts!r}", yes, what="shifts")
    return parse_range(shifts)


def split_pairs(values: list[str] | None, option: str = "--pairs"
                 ) -> tuple[str, ...] | None:
    """``--pairs BTC/USDT,ETH/USDT`` (or repeated) -> the checked names; an empty item
    (``BTC/USDT,,ETH/USDT``) or a name that is not BASE/QUOTE is refused."""
    import re

    from data_pipeline.pairs import check_pairs

    if not values:
        return None
    return check_pairs([p for v in values for p in re.split(r"\s*,\s*|\s+", v.strip())],
                       option)


def exchange_tables() -> dict:
    """The tables of a download/repair config that ``--set`` may change."""
    from data_pipeline.download import DownloadConfig
    from data_pipeline.exchange import ExchangeConfig

    return {"exchange": ExchangeConfig, "download": DownloadConfig}


def with_sets(table: dict, sets: list[str] | None) -> dict:
    """A parsed TOML file ``table`` with the checked ``--set`` items of its [exchange] and
    [download] tables written over it."""
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in table.items()}
    for name, values in parse_sets(sets, exchange_tables()).items():
        out.setdefault(name, {}).update(values)
    return out


def exchange_config(table: dict, config: Path | None, **options):
    """The ``[exchange]`` table of a TOML file's TABLE with the options given on the command
    line (those not None) over it, checked (:class:`data_pipeline.exchange.ExchangeConfig`)."""
    from data_pipeline.exchange import ExchangeConfig

    ex_table = dict(table.get("exchange", {}))
    ex_table.update({key: value for key, value in options.items() if value is not None})
    return ExchangeConfig.from_mapping(ex_table, f"{config} [exchange]" if config
                                       else "[exchange]")
