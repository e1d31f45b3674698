"""`tradelab train`: recurrent PPO with the contractive loss on the trading env."""

from __future__ import annotations

from pathlib import Path

import typer

from tradelab.commands._common import (
    console,
    parse_sets,
    print_backend,
    progress,
    set_option,
    train_config,
)
from tradelab.commands.checks import finite
from tradelab.commands.checks import seed as seed_option
from tradelab.commands.hints import print_next
from tradelab.commands.options import epochs_option, features_option

# Keys that have their own option: --set may not change them (ppo.lam only when --lambda
# is given: without it, --set ppo.regularizer.coef=X, the table's name of ppo.lam, sets it).
OWN_OPTIONS = {"ppo.lam": "--lambda", "ppo.seed": "--seed", "ppo.epochs": "--epochs"}


def train_command(
    config: Path | None = typer.Option(None, "--config", help="TOML config (default: the "
                                       "shipped paper config tradelab/configs/ppo_trading.toml)."),
    lam: float | None = typer.Option(None, "--lambda", callback=finite,
                                     help="Contractive-loss weight (paper: 0.3; 0 = baseline "
                                     "PPO). Overrides the config."),
    seed: int | None = typer.Option(None, "--seed", callback=seed_option,
                                    help="Seed of torch, numpy and the envs."),
    epochs: int | None = epochs_option("Total epochs (default: the config's, 150; the paper: "
                                       "2000). With --resume: the run's new total, to "
                                       "extend it."),
    out: Path | None = typer.Option(None, "--out", help="Run folder (default: "
                                    "runs/train/lambda<L>_seed<S>)."),
    resume: Path | None = typer.Option(None, "--resume", help="Continue the run in this "
                                       "folder from its last checkpoint."),
    features: Path | None = features_option(),
    sets: list[str] | None = set_option(),
) -> None:
    """Train the paper's agent; metrics to CSV + TensorBoard, checkpoints in the run folder."""
    import torch

    from data_pipeline.panel import load_panel, panel_path
    from tradelab.config import TrainConfig
    from tradelab.errors import ConfigError
    from tradelab.paths import default_features, default_runs
    from tradelab.training import TrainingRun

    torch.set_num_threads(1)  # tiny LSTMs: one thread is fastest and deterministic
    own = OWN_OPTIONS if lam is not None else {
        k: v for k, v in OWN_OPTIONS.items() if k != "ppo.lam"}
    if resume is not None:
        if config is not None:
            raise ConfigError("--resume continues a run with its saved config; drop --config")
        # what the command line asks must be what the run was trained with
        asked = {k: (f"--set {k}", v) for k, v in _flat(parse_sets(sets, TrainConfig(),
                                                                   own))}
        asked.update({k: (option, v) for k, option, v in (
            ("ppo.lam", "--lambda", lam), ("ppo.seed", "--seed", seed)) if v is not None})
        cfg = TrainingRun.resume_config(resume, asked)
        saved_total = cfg.ppo.epochs
        cfg = cfg if epochs is None else cfg.replace(epochs=epochs)
        out_dir = resume
    else:
        cfg = train_config(config, sets, own)
        changes = {k: v for k, v in (("lam", lam), ("seed", seed), ("epochs", epochs))
                   if v is not None}
        cfg = cfg.replace(**changes) if changes else cfg
        out_dir = out if out is not None else (
            default_runs() / "train" / f"lambda{cfg.ppo.lam:g}_seed{cfg.ppo.seed}")
        saved_total = None

    feat_dir = features if features is not None else default_features()
    ppath = panel_path(feat_dir, cfg.run.timeframe, cfg.run.shift_minutes)
    panel = load_panel(feat_dir, cfg.run.timeframe, cfg.run.shift_minutes)
    from tradelab.experiments.trading.data import check_episode_fits, require_available
    from tradelab.sizes import check_train_memory

    require_available(panel, "train", ppath, fix="rebuild it")  # before the run folder
    source = resume / "config.json" if resume is not None else config
    from data_pipeline.features import check_panel_features

    check_panel_features(panel, cfg.features, ppath, f"{source}" if source else
                         "the shipped paper config")
    check_episode_fits(cfg.env.episode_length, panel, f"{source}: " if source else "")

    # before the env, the networks or a file of the run: absurd sizes exit 2 naming the key
    check_train_memory(cfg, panel.features.shape[2], panel.n_pairs, panel.n_bars,
                       source=str(resume / "config.json" if resume is not None
                                  else config or ""))
    info: dict = {"path": str(ppath)}
    try:
        from data_pipeline.features import stats_path

        spath = stats_path(ppath)
        if spath.exists():
            info["feature_stats_json"] = spath.read_text()
    except ImportError:
        pass

    from tradelab.cleanup import removed_on_failure
    from tradelab.folder_lock import claim_folder

    # A fresh run that fails before its first checkpoint (a config that diverges at the
    # first update, Ctrl-C) leaves no folder with a config.json of a run that never was;
    # the claim stops a second process training into the same folder.
    with removed_on_failure(None if resume is not None else out_dir), \
            claim_folder(out_dir, "a training run"):
        _train(out_dir, cfg, panel, ppath, info, resume, features, saved_total)


def _train(out_dir: Path, cfg, panel, ppath: Path, info: dict, resume: Path | None,
           features: Path | None, saved_total: int | None) -> None:
    """Run (or resume) the training run and print its progress and next step."""
    from tradelab.training import TrainingRun

    run = TrainingRun(out_dir, cfg, panel, panel_info=info, resume=resume is not None)
    total = cfg.ppo.epochs
    hint = _backtest_hint(out_dir, features, cfg.run.shift_minutes, panel)
    if resume is not None:
        if total != saved_total:
            console.print(f"{'extending' if total > saved_total else 'changing'} {out_dir} "
                          f"from {saved_total} to {total} epochs in total (--epochs is the new "
                          f"total; trained so far: {run.ppo.epoch})")
        if run.finished:
            console.print(f"{out_dir} has already finished its {total} epochs: nothing to do, "
                          f"nothing rewritten (pass --epochs N > {total} to extend it)")
            print_next(console, hint, label="backtest it")
            return
    tag = " [yellow]SYNTHETIC data[/]" if panel.synthetic else ""
    console.print(f"training lambda={cfg.ppo.lam:g} seed={cfg.ppo.seed} on {ppath} "
                  f"({panel.n_pairs} pairs, {panel.n_bars:,} bars){tag} -> {out_dir}")
    print_backend(run.backend)
    with progress(eta=True) as bar:
        task = bar.add_task("train", total=total, completed=run.ppo.epoch, info="")

        def on_epoch(row: dict) -> None:
            stats = (f"pnl/ep {row['rollout_pnl']:+.4f} ent {row['entropy']:.3f} "
                     f"|z| {row['z_abs_mean']:.3f}")
            if row.get("test_pnl") == row.get("test_pnl"):  # not NaN
                stats += f" train {row['train_pnl']:+.3f} test {row['test_pnl']:+.3f}"
            bar.update(task, completed=row["epoch"], info=stats)

        result = run.run(total, on_epoch)
    last = result.last_metrics
    console.print(f"done: {result.epochs} epochs, final checkpoint {result.final_checkpoint}"
                  + (f"; last rollout PnL per env {last['rollout_pnl']:+.4f}" if last else ""))
    print_next(console, hint, label="backtest it")


def _flat(sets: dict[str, dict]):
    """``{'ppo': {'lr': 1e-4, 'regularizer': {'kind': 'z'}}}`` -> ``('ppo.lr', 1e-4)``,
    ``('ppo.regularizer.kind', 'z')``, ..."""
    for table, values in sets.items():
        for key, value in values.items():
            if isinstance(value, dict):  # the [ppo.regularizer] sub-table
                yield from ((f"{table}.{key}.{k}", v) for k, v in value.items())
            else:
                yield f"{table}.{key}", value


def _backtest_hint(out_dir: Path, features: Path | None, shift: int, panel) -> str:
    """The `tradelab backtest` command of this run's final checkpoint, on the same panel
    (its --features and --shift when they are not the defaults), on the test period when
    the panel has one."""
    from strategies.checkpoint import FINAL
    from tradelab.commands.hints import next_command

    split = "test" if panel.split("test").n_bars >= 2 else "train"
    return next_command("backtest", "--strategy", str(out_dir / FINAL), split=split,
                        features=features, shift=shift or None)


def register(app: typer.Typer) -> None:
    """Add ``tradelab train`` to the root app."""
    app.command("train")(train_command)
