"""`tradelab cartpole`: the paper's CartPole grid (Table II), resumable, on all cores."""

from __future__ import annotations

import os
from pathlib import Path

import typer

from tradelab.commands.checks import (
    MAX_SEEDS,
    MAX_STEPS,
    MAX_WORKERS,
    finite,
    finite_list,
    int_range,
    schedule,
)


def parse_seeds(text: str, option: str = "--seeds") -> list[int]:
    """'0-4' -> [0..4]; '0,2,5' -> [0, 2, 5]; '3' -> [3]; each in 0..2**32-1, distinct,
    no empty item."""
    from tradelab.errors import ConfigError
    from tradelab.items import SEED_MAX, bound_text, split_items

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
    if count > MAX_SEEDS:  # counted before the list is made: 0-4294967295 is 34 GB of ints
        raise ConfigError(f"{option} {text!r}: {count:,} seeds, at most {MAX_SEEDS:,} (each "
                          "is a training run)")
    seeds = [s for lo, hi in bounds for s in range(lo, hi + 1)]
    if len(set(seeds)) != len(seeds):
        raise ConfigError(f"{option} {text!r}: need distinct non-negative integers")
    return seeds


def parse_lambdas(text: str, option: str = "--lambdas") -> list[float]:
    from tradelab.errors import ConfigError
    from tradelab.items import split_items

    items = split_items(text, option, "0,0.3")
    try:
        lams = [float(p) for p in items]
    except ValueError:
        raise ConfigError(f"{option} {text!r}: use numbers like 0,0.3") from None
    finite_list(text, lams, option)
    if not lams or min(lams) < 0 or len(set(lams)) != len(lams):
        raise ConfigError(f"{option} {text!r}: need distinct non-negative numbers")
    return lams


def job_name(env_id: str, noise: bool, lam: float, seed: int, protocol: str = "paper") -> str:
    return f"{env_id}_{protocol}_{'noise' if noise else 'clean'}_lam{lam:g}_seed{seed}"


def sb3_job_name(env_id: str, noise: bool, seed: int, protocol: str = "zoo") -> str:
    return f"{env_id}_sb3-{protocol}_{'noise' if noise else 'clean'}_seed{seed}"


def parse_protocols(text: str, **overrides) -> list:
    """'paper,zoo' or TOML paths -> protocols with the command-line overrides applied;
    names must be distinct."""
    from tradelab.errors import ConfigError
    from tradelab.experiments.cartpole.protocol import load_protocol
    from tradelab.items import split_items

    specs = split_items(text, "--protocol", "paper,zoo") if text.strip() else []
    if not specs:
        raise ConfigError(f"--protocol {text!r}: name at least one of paper, zoo or a "
                          ".toml file")
    protos = [load_protocol(s).with_overrides(**overrides) for s in specs]
    names = [p.name for p in protos]
    if len(set(names)) != len(names):
        raise ConfigError(f"--protocol {text!r}: protocol names must be distinct, got "
                          f"{names}")
    return protos


def check_folder(root: Path, env_id: str, protocols: dict[str, dict]) -> dict:
    """The protocols recorded in ``root/config.json`` merged with ``protocols``; a
    protocol of the same name with other settings (or another env) is refused so that
    runs of different settings never mix in one table."""
    import json

    from tradelab.errors import ConfigError

    cfg_path = root / "config.json"
    if not cfg_path.exists():
        return dict(protocols)
    saved = json.loads(cfg_path.read_text())
    if saved.get("env", env_id) != env_id:
        raise ConfigError(f"{root} holds {saved['env']} runs (asked: {env_id}); use another "
                          "--out")
    known = saved.get("protocols", {})
    for name, proto in protocols.items():
        if name in known and known[name] != proto:
            diff = {f"{t}.{k}": (known[name].get(t, {}).get(k), v)
                    for t, table in proto.items() for k, v in table.items()
                    if known[name].get(t, {}).get(k) != v}
            raise ConfigError(f"{root} holds {name!r} runs made with other settings "
                              f"{ {k: v[0] for k, v in diff.items()} } (asked: "
                              f"{ {k: v[1] for k, v in diff.items()} }); use another --out "
                              "or the same settings to resume")
    return {**known, **protocols}


def cartpole_command(
    protocol: str = typer.Option("paper,zoo", "--protocol", "--protocols",
                                 help="Training protocol(s), comma-separated: 'paper' (the "
                                 "paper's settings, constant lr and clip), 'zoo' (RL "
                                 "Baselines3 Zoo's ppo_lstm CartPoleNoVel-v1 entry: linear "
                                 "decay, VecNormalize) or a protocol .toml file."),
    lr_schedule: str | None = typer.Option(None, "--lr-schedule", callback=schedule,
                                           help="Override every protocol's learning-rate "
                                           "schedule: constant or linear (renames the "
                                           "protocol, e.g. paper-lrlinear)."),
    clip_schedule: str | None = typer.Option(None, "--clip-schedule", callback=schedule,
                                             help="Override every "
                                             "protocol's clip-range schedule: constant or "
                                             "linear."),
    noise: bool | None = typer.Option(None, "--noise/--no-noise", help="Only noisy or only "
                                      "clean training observations (default: both). Noisy "
                                      "runs are evaluated on the noisy and the clean env."),
    both: bool = typer.Option(False, "--both", help="Both noisy and clean (the default)."),
    lam: float | None = typer.Option(None, "--lambda", callback=finite,
                                     help="Run one lambda only (0 = "
                                     "baseline PPO, 0.3 = the paper's contractive PPO)."),
    lambdas: str = typer.Option("0,0.3", "--lambdas", help="Comma-separated lambdas."),
    seeds: str = typer.Option("0-9", "--seeds", help="Seeds: a range 0-9 or a list 0,1,2."),
    sb3_seeds: str = typer.Option("", "--sb3-seeds", help="Seeds of the sb3-contrib "
                                  "RecurrentPPO reference runs with the zoo protocol "
                                  "(e.g. 0-4; default: none; needs sb3-contrib)."),
    timesteps: int | None = typer.Option(None, "--timesteps", callback=int_range(1, MAX_STEPS),
                                         help="Env steps per run "
                                         "(default: the protocol's, 100000)."),
    eval_every: int | None = typer.Option(None, "--eval-every", callback=int_range(1, MAX_STEPS),
                                          help="Env steps between "
                                          "deterministic evaluations (default: 10000)."),
    eval_episodes: int | None = typer.Option(None, "--eval-episodes", callback=int_range(1, 10**6),
                                             help="Episodes per "
                                             "evaluation (default: 10)."),
    no_velocity: bool = typer.Option(False, "--no-velocity", help="CartPoleNoVel: observe "
                                     "only cart position and pole angle."),
    workers: int | None = typer.Option(None, "--workers", callback=int_range(1, MAX_WORKERS),
                                       help="Parallel processes "
                                       "(default: the CPU count)."),
    out: Path | None = typer.Option(None, "--out", help="Result folder (default: "
                                    "runs/cartpole or runs/cartpole_novel)."),
    yes: bool = typer.Option(False, "--yes", help="Run a grid of more than 1,000 runs (a "
                             "guard against a typo such as --seeds 0-100000)."),
) -> None:
    """Baseline vs contractive recurrent PPO on CartPole (paper Table II) under each
    protocol, with sb3-contrib as an optional reference: per-evaluation scores, the table
    (Markdown + JSON) with the share of seeds at 475 and a bootstrap interval of the
    contractive-minus-baseline difference, config and provenance in the result folder.
    Rerunning with the same --out skips finished runs."""
    import time

    from rich.table import Table

    from tradelab.errors import ConfigError
    from tradelab.experiments.cartpole import sb3_reference as cartpole_sb3
    from tradelab.experiments.cartpole.grid import JOB_TARGET
    from tradelab.experiments.cartpole.protocol import load_protocol
    from tradelab.experiments.cartpole.table_two import write_summary
    from tradelab.logs import console
    from tradelab.paths import default_runs
    from tradelab.runner import Job

    if both and noise is not None:
        raise ConfigError("--both conflicts with --noise/--no-noise: pick one")
    noises = [False, True] if noise is None else [noise]
    lams = [lam] if lam is not None else parse_lambdas(lambdas)
    if lam is not None and lam < 0:
        raise ConfigError(f"--lambda must be >= 0, got {lam}")
    from tradelab.sizes import check_grid, count_seeds

    # the grid's size from the range bounds, before a list of a typo's 10**8 seeds exists
    n_protos = len([p for p in protocol.split(",") if p.strip()])
    n_seeds, n_sb3 = count_seeds(seeds), count_seeds(sb3_seeds) if sb3_seeds.strip() else 0
    if n_seeds is not None and n_sb3 is not None:
        check_grid(len(noises) * (n_protos * len(lams) * n_seeds + n_sb3),
                   f"--seeds {seeds!r}" + (f" and --sb3-seeds {sb3_seeds!r}" if n_sb3 else "")
                   + f" x --lambdas {lambdas!r} x --protocol {protocol!r}", yes)
    seed_list = parse_seeds(seeds)
    sb3_list = parse_seeds(sb3_seeds, "--sb3-seeds") if sb3_seeds.strip() else []
    for name, val in (("--timesteps", timesteps), ("--eval-every", eval_every),
                      ("--eval-episodes", eval_episodes)):
        if val is not None and val < 1:
            raise ConfigError(f"{name} must be >= 1, got {val}")
    if workers is not None and workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {workers}")
    run_overrides = {"timesteps": timesteps, "eval_every": eval_every,
                     "eval_episodes": eval_episodes}
    protos = parse_protocols(protocol, lr_schedule=lr_schedule, clip_schedule=clip_schedule,
                             **run_overrides)
    from tradelab.sizes import check_parts, train_parts

    n_workers_at_once = max(1, min(workers or os.cpu_count() or 1,
                                   len(protos) * len(noises) * len(lams) * len(seed_list)))
    for p in protos:  # CartPole's 4 observations; before any folder or process
        check_parts(train_parts(p.ppo, p.network, n_features=4), n_workers_at_once,
                    f"--workers {workers}" if workers else
                    f"--workers default: all {n_workers_at_once} cores",
                    source=f"--protocol {p.name}")
    sb3_proto = load_protocol("zoo").with_overrides(**run_overrides) if sb3_list else None  # type: ignore[arg-type]  # the run's int options
    if sb3_list:
        cartpole_sb3.require_sb3()
        cartpole_sb3.sb3_settings(sb3_proto)
    env_id = "CartPoleNoVel" if no_velocity else "CartPole-v1"
    root = out if out is not None else default_runs() / (
        "cartpole_novel" if no_velocity else "cartpole")

    asked = {p.name: p.to_dict() for p in protos}
    if sb3_proto is not None:
        asked[f"sb3-{sb3_proto.name}"] = sb3_proto.to_dict()
    from tradelab.paths import check_writable_folder

    check_writable_folder(root, "--out")
    known = check_folder(root, env_id, asked)
    # sb3-contrib runs take ~10x ours: first, so that they do not trail at the end.
    jobs = [Job(sb3_job_name(env_id, nz, s, sb3_proto.name), cartpole_sb3.JOB_TARGET,  # type: ignore[union-attr]  # set where sb3_list is
                {"seed": s, "noise": nz, "no_velocity": no_velocity,
                 "protocol": sb3_proto.to_dict()})  # type: ignore[union-attr]  # as above
            for nz in noises for s in sb3_list]
    jobs += [Job(job_name(env_id, nz, lm, s, p.name), JOB_TARGET,
                 {"lam": lm, "seed": s, "noise": nz, "no_velocity": no_velocity,
                  "protocol": p.to_dict()})
             for p in protos for nz in noises for lm in lams for s in seed_list]
    from tradelab.commands.cleanup import removed_on_failure

    start = time.perf_counter()
    with removed_on_failure(root):  # nothing trained yet on failure: no folder left
        results = _run_cartpole(root, jobs, known, env_id, noises, lams, seed_list, sb3_list,
                                sb3_seeds, protos, workers)
    wall = time.perf_counter() - start
    rows, comparisons = write_summary(root, [results[j.name]["result"] for j in jobs])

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
    from rich.console import Console

    probe = Console()  # a terminal: its width; a pipe or file: wide enough for the table
    out_console = Console(soft_wrap=True, width=None if probe.is_terminal else 160)
    typer.echo("")
    out_console.print(table)
    if comparisons:
        diff = Table(title="contractive − baseline (final scores): bootstrap interval and "
                     "Welch's t-test over seeds")
        for col in ("Protocol", "Train noise", "Eval env", "λ", "Difference", "95% interval",
                    "p (Welch)"):
            diff.add_column(col)
        for c in comparisons:
            ci = "-" if c.low is None else f"[{c.low:+.0f}, {c.high:+.0f}]"
            diff.add_row(c.protocol, "yes" if c.noise else "no", c.eval_env, f"{c.lam:g}",
                         f"{c.diff:+.0f}", ci,
                         "-" if c.p_value is None else f"{c.p_value:.3f}")
        out_console.print(diff)
    console.print(f"grid wall time {wall:.0f} s; results in {root} (summary.md, "
                  "summary.json, comparisons.json, evals.csv, evals.json, config.json, "
                  "provenance.json)")


def _run_cartpole(root: Path, jobs: list, known: dict, env_id: str, noises, lams,
                  seed_list, sb3_list, sb3_seeds: str, protos, workers: int | None) -> dict:
    """Write the grid's config and provenance into ``root`` and run its jobs."""
    import json
    import os

    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
    )

    from data_pipeline.atomic import write_text_atomic
    from tradelab.logs import console
    from tradelab.provenance import backend_line, backend_record, provenance
    from tradelab.runner import is_done, run_grid

    wanted = {p.name: p.ppo.backend for p in protos}  # what each protocol's runs resolve
    ran = {name: backend_record(value) for name, value in wanted.items()}
    backend = next(iter(ran.values()), backend_record())
    root.mkdir(parents=True, exist_ok=True)

    config = {"env": env_id, "noises": noises, "lambdas": lams, "seeds": seed_list,
              "sb3_seeds": sb3_list, "protocol_names": [p.name for p in protos],
              "protocols": known, "backend": backend}
    prov = provenance(backend=next(iter(wanted.values()), "auto"))
    if len({json.dumps(r, sort_keys=True) for r in ran.values()}) > 1:
        config["backend_by_protocol"] = prov["backend_by_protocol"] = ran
    write_text_atomic(root / "config.json", json.dumps(config, indent=2))
    write_text_atomic(root / "provenance.json", json.dumps(prov, indent=2))

    n_workers = workers or os.cpu_count() or 1
    done_before = sum(is_done(root / "jobs", j) for j in jobs)
    steps = sorted({p.run.timesteps for p in protos})
    console.print(f"cartpole {env_id}: {len(jobs)} runs ({done_before} already done; "
                  f"protocols {', '.join(p.name for p in protos)}"
                  f"{f', sb3-contrib seeds {sb3_seeds}' if sb3_list else ''}) of "
                  f"{'/'.join(f'{s:,}' for s in steps)} steps on "
                  f"{min(n_workers, max(1, len(jobs) - done_before))} worker(s) -> {root}")
    console.print(backend_line(backend), markup=False, highlight=False)
    with Progress(TextColumn("[bold]runs"), BarColumn(), MofNCompleteColumn(),
                  TextColumn("{task.fields[last]}"), TimeElapsedColumn(), console=console,
                  transient=False) as bar:
        task = bar.add_task("runs", total=len(jobs), completed=done_before, last="")

        def on_done(job, result) -> None:
            r = result["result"]
            bar.update(task, advance=1,
                       last=f"{job.name}: {r['final_score']:.0f} in {r['train_seconds']:.0f}s")

        results = run_grid(jobs, root / "jobs", workers=n_workers, on_done=on_done)
    return results


def register(app: typer.Typer) -> None:
    """Add ``tradelab cartpole`` to the root app."""
    app.command("cartpole")(cartpole_command)
