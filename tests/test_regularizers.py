"""The regularizer family's plumbing: the [ppo.regularizer] table, --set, the backend it
runs on, checkpoints. Each kind's oracle test is in its own file
(the test_regularizer files beside this one)."""

from __future__ import annotations

import pytest

from data_pipeline.errors import ConfigError
from strategies.config import PPOConfig, RegularizerConfig
from tradelab.config import TrainConfig


def test_default_is_the_papers_reading_and_is_not_written():
    cfg = TrainConfig()
    assert cfg.ppo.regularizer.is_paper
    assert "regularizer" not in cfg.to_dict()["ppo"]


def test_table_round_trips_and_coef_is_lam():
    cfg = TrainConfig.from_dict({"ppo": {"regularizer": {"kind": "input_noise",
                                                         "coef": 0.05}}})
    assert cfg.ppo.lam == 0.05 and cfg.ppo.regularizer.kind == "input_noise"
    again = TrainConfig.from_dict(cfg.to_dict())
    assert again == cfg
    assert PPOConfig(**cfg.to_dict()["ppo"]) == cfg.ppo  # as a checkpoint loads it


@pytest.mark.parametrize("table, words", [
    ({"kind": "nope"}, "ppo.regularizer.kind 'nope' unknown"),
    ({"kindd": "contractive"}, "unknown key(s) ['kindd']"),
    ({"kind": "weight_decay", "target": "z"}, "applies to kind 'contractive' only"),
    ({"kind": "custom"}, "ppo.regularizer.function"),
    ({"sigma": 0}, "sigma must be > 0"),
    ({"coef": 0.1, "kind": "contractive"}, "same setting"),
])
def test_bad_tables_name_the_key(table, words):
    with pytest.raises(ConfigError, match=None) as err:
        TrainConfig.from_dict({"ppo": {"lam": 0.3, "regularizer": table}})
    assert words in str(err.value)


def test_labels_name_what_differs():
    assert RegularizerConfig().label == "contractive"
    assert RegularizerConfig(target="z", norm="squared").label == \
        "contractive(target=z,norm=squared)"


def test_set_option_merges_into_the_table():
    from tradelab.commands._common import apply_sets, parse_sets

    cfg = TrainConfig.from_dict({"ppo": {"regularizer": {"kind": "sa_ppo", "sigma": 0.2}}})
    out = apply_sets(cfg, parse_sets(["ppo.regularizer.pgd_steps=2",
                                      "ppo.regularizer.coef=0.4"], cfg))
    assert out.ppo.regularizer == RegularizerConfig(kind="sa_ppo", sigma=0.2, pgd_steps=2)
    assert out.ppo.lam == 0.4
    with pytest.raises(ConfigError, match="has no key 'bogus'"):
        parse_sets(["ppo.regularizer.bogus=1"], cfg)
    with pytest.raises(ConfigError, match="set by --lambdas"):
        parse_sets(["ppo.regularizer.coef=1"], cfg, {"ppo.lam": "--lambdas"})


def test_other_kinds_run_on_the_reference_with_the_reason():
    from strategies import backend

    why = backend.not_stock(backend.Parts(regularizer=RegularizerConfig(kind="weight_decay")))
    assert why is not None and "weight_decay" in why
    assert backend.not_stock(backend.Parts(regularizer=RegularizerConfig())) is None
