"""`tradelab cartpole`: the paper's CartPole grid (Table II), resumable, on all cores."""

from __future__ import annotations

from pathlib import Path

import typer

from tradelab.commands._common import (
    console,
    parse_lambdas,
    parse_seeds,
    parse_sets,
    print_backend,
    progress,
    result_console,
    set_option,
)
from tradelab.commands.options import population_option, workers_option

# Keys the grid sets per run, and the options that set them.
FIXED = {"ppo.lam": "--lambdas", "ppo.seed": "--seeds", "ppo.epochs": "run.timesteps"}


def _check_size(protocol: str, noises: list, lams: list, seeds: str, sb3_seeds: str,
                lambdas: str, yes: bool, n_regs: int = 1) -> None:
    """The grid's size from the range bounds, before a list of a typo's 10**8 seeds
    (``n_regs`` regularizers: each lambda > 0 once per regularizer)."""
    from tradelab.sizes import check_grid, count_seeds

    n_protos = len([p for p in protocol.split(",") if p.strip()])
    n_seeds, n_sb3 = count_seeds(seeds), count_seeds(sb3_seeds) if sb3_seeds.strip() else 0
    n_lams = sum(1 if lam == 0 else max(1, n_regs) for lam in lams)
    if n_seeds is not None and n_sb3 is not None:
        check_grid(len(noises) * (n_protos * n_lams * n_seeds + n_sb3),
                   f"--seeds {seeds!r}" + (f" and --sb3-seeds {sb3_seeds!r}" if n_sb3 else "")
                   + f" x --lambdas {lambdas!r} x --protocol {protocol!r}", yes)


def split_regularizers(text: str) -> list[str]:
    """``'weight_decay,contractive(target=z,norm=squared)'`` -> the two items: commas
    inside brackets belong to their item."""
    from tradelab.errors import ConfigError

    items, depth, start = [], 0, 0
    for i, ch in enumerate(text):
        depth += {"(": 1, ")": -1}.get(ch, 0)
        if depth < 0:
            break
        if ch == "," and depth == 0:
            items.append(text[start:i].strip())
            start = i + 1
    items.append(text[start:].strip())
    if depth != 0 or not all(items):
        raise ConfigError(f"--regularizers {text!r}: give comma-separated kinds or labels, "
                          "e.g. --regularizers contractive,weight_decay,"
                          "'contractive(optimizer=sgd)' (brackets balanced, no empty item)")
    return items


def parse_regularizer(item: str, changes: dict | None = None):
    """One ``--regularizers`` item, a kind (``weight_decay``) or a label as the tables
    print it (``contractive(target=z,norm=squared)``, ``sa_ppo(sigma=0.2,pgd_steps=3)``),
    with ``changes`` (the ``--set ppo.regularizer.KEY=VALUE`` keys) on top: a
    :class:`strategies.config.RegularizerConfig`."""
    import dataclasses
    import tomllib

    from strategies.config import RegularizerConfig
    from tradelab.errors import ConfigError

    def literal(text: str):  # a TOML literal, else the bare word (as --set reads VALUE)
        try:
            return tomllib.loads(f"v = {text}")["v"]
        except tomllib.TOMLDecodeError:
            return text

    kind, bracket, rest = item.partition("(")
    table: dict = {"kind": kind.strip()}
    if bracket:
        if not rest.endswith(")"):
            raise ConfigError(f"--regularizers item {item!r}: use KIND or KIND(KEY=VALUE,...)")
        body = rest[:-1].strip()
        for pair in filter(None, (p.strip() for p in body.split(","))):
            key, eq, value = pair.partition("=")
            if not eq or not key.strip():
                raise ConfigError(f"--regularizers item {item!r}: {pair!r} is not KEY=VALUE")
            table[key.strip()] = literal(value.strip())
    if "coef" in table:
        raise ConfigError(f"--regularizers item {item!r}: coef is ppo.lam, set by --lambdas")
    try:
        reg = RegularizerConfig.from_table(table, "--regularizers")
        return dataclasses.replace(reg, **(changes or {})) if changes else reg
    except (ConfigError, TypeError) as exc:
        raise ConfigError(f"--regularizers item {item!r}: {exc}") from None


def grid_regularizers(regularizers: str, changes: dict, protocols) -> list:
    """The grid's regularizers: the ``--regularizers`` items, or, with only
    ``--set ppo.regularizer.KEY=VALUE`` (``changes``), the protocols' own regularizer
    with those keys changed; neither: [] (each protocol's own)."""
    import dataclasses

    from tradelab.errors import ConfigError

    if regularizers.strip():
        return [parse_regularizer(item, changes) for item in split_regularizers(regularizers)]
    if not changes:
        return []
    own = {p.ppo.regularizer for p in protocols}
    if len(own) > 1:
        raise ConfigError("--set ppo.regularizer.*: the protocols have different "
                          "[ppo.regularizer] tables; name the regularizers with "
                          "--regularizers")
    try:
        return [dataclasses.replace(own.pop(), **changes)]
    except (ConfigError, TypeError) as exc:
        raise ConfigError(f"--set ppo.regularizer: {exc}") from None


def _grid(protocol: str, noise: bool | None, lambdas: str, seeds: str, sb3_seeds: str,
          sets: list[str] | None, no_velocity: bool, workers: int | None, out: Path | None,
          yes: bool, population: bool = True, regularizers: str = ""):
    """The checked :class:`~tradelab.experiments.cartpole.experiment.CartPoleGrid` of
    the options."""
    from tradelab.errors import ConfigError
    from tradelab.experiments.cartpole import sb3_reference
    from tradelab.experiments.cartpole.experiment import CartPoleGrid, load_protocols
    from tradelab.experiments.cartpole.protocol import load_protocol
    from tradelab.items import split_items
    from tradelab.paths import default_runs

    noises = [False, True] if noise is None else [noise]
    lams = parse_lambdas(lambdas)
    n_regs = len(split_regularizers(regularizers)) if regularizers.strip() else 1
    _check_size(protocol, noises, lams, seeds, sb3_seeds, lambdas, yes, n_regs)
    seed_list = parse_seeds(seeds)
    sb3_list = parse_seeds(sb3_seeds, "--sb3-seeds") if sb3_seeds.strip() else []
    specs = split_items(protocol, "--protocol", "paper,zoo") if protocol.strip() else []
    if not specs:
        raise ConfigError(f"--protocol {protocol!r}: name at least one of paper, zoo or a "
                          ".toml file")
    changes = parse_sets(sets, load_protocol("paper"), FIXED)
    # the regularizer is a setting of each run (like lambda), not of the protocol: the
    # protocol's record, and so the folder's, stays what it was
    reg_changes = changes.get("ppo", {}).pop("regularizer", {})
    if "ppo" in changes and not changes["ppo"]:
        del changes["ppo"]

    def change(proto):
        try:
            return proto.with_settings(changes)
        except ConfigError as exc:
            raise ConfigError(f"--set {exc}") from None

    sb3 = None
    if sb3_list:
        sb3 = change(load_protocol("zoo"))
        sb3_reference.require_sb3()
        sb3_reference.sb3_settings(sb3)
    root = out if out is not None else default_runs() / (
        "cartpole_novel" if no_velocity else "cartpole")
    protos = load_protocols(specs, change)
    return CartPoleGrid(root, protos, noises, lams, seed_list, sb3_list, sb3, no_velocity,
                        workers, population,
                        grid_regularizers(regularizers, reg_changes, protos))


def cartpole_command(
    protocol: str = typer.Option("paper,zoo", "--protocol", "--protocols",
                                 help="Training protocol(s), comma-separated: 'paper' (the "
                                 "paper's settings, constant lr and clip), 'zoo' (RL "
                                 "Baselines3 Zoo's ppo_lstm CartPoleNoVel-v1 entry: linear "
                                 "decay, VecNormalize) or a protocol .toml file."),
    sets: list[str] | None = set_option(),
    noise: bool | None = typer.Option(None, "--noise/--no-noise", help="Only noisy or only "
                                      "clean training observations (default: both). Noisy "
                                      "runs are evaluated on the noisy and the clean env."),
    lambdas: str = typer.Option("0,0.3", "--lambdas", help="Comma-separated lambdas (0 = "
                                "baseline PPO, 0.3 = the paper's contractive PPO): the "
                                "strength ppo.lam of the regularizer."),
    regularizers: str = typer.Option("", "--regularizers", help="What each lambda > 0 "
                                     "weighs, comma-separated, one run each: kinds "
                                     "(contractive, weight_decay, ...) or labels as the "
                                     "tables print them ('contractive(optimizer=sgd)'); "
                                     "default: each protocol's [ppo.regularizer] (the "
                                     "paper's Eq. 4), changed by --set "
                                     "ppo.regularizer.KEY=VALUE. Lambda 0 runs once, the "
                                     "baseline of all (docs/regularizers.md)."),
    seeds: str = typer.Option("0-9", "--seeds", help="Seeds: a range 0-9 or a list 0,1,2."),
    sb3_seeds: str = typer.Option("", "--sb3-seeds", help="Seeds of the sb3-contrib "
                                  "RecurrentPPO reference runs with the zoo protocol "
                                  "(e.g. 0-4; default: none; needs sb3-contrib)."),
    no_velocity: bool = typer.Option(False, "--no-velocity", help="CartPoleNoVel: observe "
                                     "only cart position and pole angle."),
    workers: int | None = workers_option(),
    population: bool = population_option(
        "Train our runs as populations (default): the runs of one protocol and train-noise "
        "setting, differing in seed and lambda, several per process (their envs stepped "
        "together), each run's folder and numbers those of the run alone, bit for bit; "
        "--no-population: one process per run. sb3-contrib runs are one process each "
        "(docs/cartpole.md)."),
    out: Path | None = typer.Option(None, "--out", help="Result folder (default: "
                                    "runs/cartpole or runs/cartpole_novel)."),
    yes: bool = typer.Option(False, "--yes", help="Run a grid of more than 1,000 runs (a "
                             "guard against a typo such as --seeds 0-100000)."),
) -> None:
    """Baseline vs contractive recurrent PPO on CartPole (paper Table II) under each
    protocol, with sb3-contrib as an optional reference: per-evaluation scores, the table
    (Markdown + JSON) with the share of seeds at 475 and a bootstrap interval of the
    contractive-minus-baseline difference, config and provenance in the result folder.
    --set changes every protocol (e.g. --set run.timesteps=20000 --set
    ppo.lr_schedule=linear; a changed schedule renames the protocol, paper-lrlinear);
    --regularizers (or --set ppo.regularizer.kind=...) chooses what lambda weighs.
    statistics.md: per arm final, best, mean of the last 3 evaluations and area under the
    learning curve over seeds, each against the baseline with P(better).
    Our runs train as populations (several per process, each run's numbers those of the
    run alone, bit for bit; --no-population: one process per run). Rerunning with the same --out
    skips finished runs."""
    import time

    from tradelab.cleanup import removed_on_failure
    from tradelab.experiments.cartpole.experiment import (
        check_grid_memory,
        merged_protocols,
        run_cartpole_grid,
    )
    from tradelab.paths import check_writable_folder

    grid = _grid(protocol, noise, lambdas, seeds, sb3_seeds, sets, no_velocity, workers,
                 out, yes, population, regularizers)
    check_grid_memory(grid)
    check_writable_folder(grid.root, "--out")
    merged_protocols(grid.root, grid.env_id, grid.asked())  # before any folder
    start = time.perf_counter()
    with removed_on_failure(grid.root), progress() as bar:  # nothing trained: no folder
        task = bar.add_task("runs", total=None, info="")

        def on_start(n_jobs: int, n_done: int, backend: dict) -> None:
            steps = sorted({p.run.timesteps for p in grid.protocols})
            console.print(f"cartpole {grid.env_id}: {n_jobs} runs ({n_done} already done; "
                          f"protocols {', '.join(p.name for p in grid.protocols)}"
                          f"{f', sb3-contrib seeds {sb3_seeds}' if grid.sb3_seeds else ''}) "
                          f"of {'/'.join(f'{s:,}' for s in steps)} steps on "
                          f"{min(grid.runs_at_once(), max(1, n_jobs - n_done))} worker(s) "
                          f"-> {grid.root}")
            print_backend(backend)
            _print_population(grid)
            bar.update(task, total=n_jobs, completed=n_done)

        def on_done(job, result) -> None:
            r = result["result"]
            bar.update(task, advance=1, info=f"{job.name}: {r['final_score']:.0f} in "
                       f"{r['train_seconds']:.0f}s")

        rows, comparisons, arm_comparisons = run_cartpole_grid(grid, on_start, on_done)
    _print_tables(grid.env_id, rows, comparisons)
    _print_statistics(arm_comparisons)
    console.print(f"grid wall time {time.perf_counter() - start:.0f} s; results in "
                  f"{grid.root} (summary.md, summary.json, comparisons.json, statistics.md, "
                  "statistics.json, evals.csv, evals.json, config.json, provenance.json)")


def _print_population(grid) -> None:
    """One line: how our runs train (populations, or one process per run and why)."""
    why = grid.population_unavailable()
    if grid.trains_populations():
        console.print("population training: the runs of each protocol and train-noise "
                      "setting in populations over the workers (--no-population: one "
                      "process per run)")
    elif why is not None:
        console.print(f"population training off, one process per run: {why}")
    else:
        console.print("one process per run (--no-population)")


def _print_tables(env_id: str, rows, comparisons) -> None:
    from rich.table import Table

    table = Table(title=f"{env_id}: final deterministic evaluation, mean ± std over seeds")
    for col in ("Protocol", "Train noise", "Eval env", "Method", "λ", "Episode reward",
                "Paper", "Final ≥475", "Reached 475", "Train s/run"):
        table.add_column(col, no_wrap=col in ("Method", "Protocol"))
    for r in rows:
        paper = f"{r.paper_mean:.0f} ± {r.paper_std:.0f}" if r.paper_mean is not None else "-"
        table.add_row(r.protocol, "yes" if r.noise else "no", r.eval_env, r.method,
                      f"{r.lam:g}", f"{r.mean:.0f} ± {r.std:.0f}", paper,
                      f"{r.final_475}/{r.seeds}", f"{r.reached}/{r.seeds}",
                      f"{r.train_seconds:.0f}")
    con = result_console()
    con.print("")
    con.print(table)
    if comparisons:
        diff = Table(title="method − baseline (final scores): bootstrap interval and "
                     "Welch's t-test over seeds")
        for col in ("Protocol", "Train noise", "Eval env", "Method", "λ", "Difference",
                    "95% interval", "p (Welch)"):
            diff.add_column(col)
        for c in comparisons:
            ci = "-" if c.low is None else f"[{c.low:+.0f}, {c.high:+.0f}]"
            diff.add_row(c.protocol, "yes" if c.noise else "no", c.eval_env, c.method,
                         f"{c.lam:g}",
                         f"{c.diff:+.0f}", ci,
                         "-" if c.p_value is None else f"{c.p_value:.3f}")
        con.print(diff)


def _print_statistics(arm_comparisons) -> None:
    """Each arm against its baseline: the four statistics' differences and P(better)."""
    if not arm_comparisons:
        return
    from rich.table import Table

    from tradelab.experiments.cartpole.statistics import STATISTICS

    table = Table(title="arm − baseline over seeds (episode reward): difference [95% "
                  "bootstrap], P(better), Welch p (statistics.md)")
    for col in ("Protocol", "Train noise", "Eval env", "Method", "λ", *STATISTICS.values()):
        table.add_column(col)
    for c in arm_comparisons:
        cells = []
        for name in STATISTICS:
            s = c.by_statistic[name]
            bs, p = s["bootstrap"], s["welch"]["p_value"]
            cells.append(f"{s['diff_of_means']:+.0f} [{bs['low']:+.0f}, {bs['high']:+.0f}] "
                         f"P {s['prob_improvement']:.2f} p "
                         f"{'-' if p is None else f'{p:.2f}'}")
        table.add_row(c.protocol, "yes" if c.noise else "no", c.eval_env, c.method,
                      f"{c.lam:g}", *cells)
    result_console().print(table)


def register(app: typer.Typer) -> None:
    """Add ``tradelab cartpole`` to the root app."""
    app.command("cartpole")(cartpole_command)
