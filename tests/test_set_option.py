"""``--set SECTION.KEY=VALUE``: the one way to change a key of a TOML config from the
command line (train, experiment, walkforward, cartpole, data download/repair), checked
against the typed config dataclasses; the flags it replaced give a hint line."""

from __future__ import annotations

import json

import pytest

from tests.test_bad_input import one_red_line
from tradelab.commands._common import apply_sets, parse_sets, train_config
from tradelab.config import TrainConfig
from tradelab.errors import ConfigError


def test_values_are_toml_literals_and_bare_words_are_strings():
    sets = parse_sets(["ppo.lr=1e-4", "env.returns=simple", "ppo.normalize_advantages=false",
                       "run.eval_every=0", 'env.gaps="flat"'], TrainConfig())
    assert sets == {"ppo": {"lr": 1e-4, "normalize_advantages": False},
                    "env": {"returns": "simple", "gaps": "flat"}, "run": {"eval_every": 0}}
    cfg = apply_sets(TrainConfig(), sets)
    costs = cfg.env.cost_model
    assert (cfg.ppo.lr, cfg.ppo.normalize_advantages, costs.returns, costs.gaps,
            cfg.run.eval_every) == (1e-4, False, "simple", "flat", 0)
    assert cfg.ppo.lam == TrainConfig().ppo.lam  # the rest untouched


@pytest.mark.parametrize("item,msg", [
    ("ppo.lrr=1", "--set 'ppo.lrr=1': [ppo] has no key 'lrr'; valid keys: n_envs, "),
    ("optim.lr=1", "--set 'optim.lr=1': no table [optim]; valid tables: ppo, network, env, "
                   "run"),
    ("lr=1e-4", "--set 'lr=1e-4': use SECTION.KEY=VALUE"),
    ("ppo.lr", "--set 'ppo.lr': use SECTION.KEY=VALUE"),
    ("ppo.lam=0.3", "ppo.lam is set by --lambdas"),
])
def test_unknown_tables_keys_and_fixed_keys_are_one_line(item, msg):
    with pytest.raises(ConfigError) as err:
        parse_sets([item], TrainConfig(), {"ppo.lam": "--lambdas"})
    assert str(err.value).startswith(msg) or msg in str(err.value)


@pytest.mark.parametrize("item,msg", [
    ("ppo.lr=abc", "--set ppo.lr='abc': ppo.lr must be a number, got 'abc'"),
    ("ppo.lr=nan", "ppo.lr must be a finite number"),
    ("env.episode_length=1", "env.episode_length must be >= 2"),
    ("network.lstm_hidden=1.5", "network.lstm_hidden"),
])
def test_wrong_types_and_values_name_the_item_and_the_key(item, msg):
    with pytest.raises(ConfigError, match=None) as err:
        train_config(None, [item])
    assert msg in str(err.value)


def test_the_cli_refuses_a_bad_set_before_any_file(cli, tmp_path):
    res = cli("experiment", "--synthetic", "tiny", "--set", "ppo.lrr=1", "--out",
              tmp_path / "x")
    assert res.exit_code == 2
    line = one_red_line(res)
    assert "[ppo] has no key 'lrr'; valid keys:" in line and "lr_schedule" in line
    res = cli("train", "--set", "env.returns=pct", "--out", tmp_path / "t")
    assert res.exit_code == 2 and one_red_line(res) == (
        "error: --set env.returns='pct': env.returns must be one of log, simple, got 'pct'")
    res = cli("data", "download", "--set", "exchange.timeout=5", "--store", tmp_path / "s")
    assert res.exit_code == 2
    assert "[exchange] has no key 'timeout'; valid keys: name, " in one_red_line(res)
    assert not any((tmp_path / n).exists() for n in ("x", "t", "s"))


@pytest.mark.parametrize("args,hint", [
    (("train", "--lr-schedule", "linear"), "--lr-schedule was removed: use --set "
                                           "ppo.lr_schedule=linear"),
    (("cartpole", "--timesteps=2000"), "--timesteps was removed: use --set run.timesteps=N"),
    (("cartpole", "--lambda", "0.3"), "--lambda was removed: use --lambdas 0.3"),
    (("data", "download", "--api-url", "http://x"), "use --set exchange.api_url=URL"),
])
def test_a_removed_flag_says_what_to_write_instead(cli, args, hint):
    res = cli(*args)
    assert res.exit_code == 2 and "No such option" in res.stderr
    assert hint in res.stderr


def test_train_keeps_its_own_lambda_flag(cli):
    res = cli("train", "--lambda", "nan")
    assert res.exit_code == 2 and "was removed" not in res.stderr


def test_resume_refuses_a_change_naming_the_option(tmp_path):
    from tradelab.training import TrainingRun

    cfg = TrainConfig()
    (tmp_path / "config.json").write_text(json.dumps(cfg.to_dict()))
    assert TrainingRun.resume_config(tmp_path) == cfg
    same = {"ppo.lam": ("--lambda", cfg.ppo.lam), "ppo.lr": ("--set ppo.lr", cfg.ppo.lr)}
    assert TrainingRun.resume_config(tmp_path, same, epochs=7).ppo.epochs == 7
    with pytest.raises(ConfigError, match=r"--set ppo.lr cannot change on --resume \(the run "
                                          r"was trained with ppo.lr = 5e-05\)"):
        TrainingRun.resume_config(tmp_path, {"ppo.lr": ("--set ppo.lr", 1e-3)})
    with pytest.raises(FileNotFoundError, match="is .* a `tradelab train` run folder"):
        TrainingRun.resume_config(tmp_path / "nothing")


def test_the_keys_of_one_table_are_checked_together():
    """ppo.minibatch_envs must divide ppo.n_envs: setting both at once works whatever
    their order, one of them alone is refused naming both keys."""
    cfg = train_config(None, ["ppo.n_envs=8", "ppo.minibatch_envs=4"])
    assert (cfg.ppo.n_envs, cfg.ppo.minibatch_envs) == (8, 4)
    with pytest.raises(ConfigError, match=r"--set ppo.n_envs=8: ppo.minibatch_envs \(32\) "
                                          r"must divide ppo.n_envs \(8\)"):
        train_config(None, ["ppo.n_envs=8"])
