"""A config value below its bound is refused naming its key as the config file spells it
(``section.key``), by the one check every config dataclass shares
(:func:`data_pipeline.errors.check_at_least`)."""

from __future__ import annotations

import pytest

from data_pipeline.download import DownloadConfig
from data_pipeline.errors import ConfigError, check_at_least
from strategies.config import PPOConfig
from strategies.networks import NetConfig


@pytest.mark.parametrize("make, message", [
    (lambda: DownloadConfig.from_mapping({"limit": 0}), "download.limit must be >= 1, got 0"),
    (lambda: DownloadConfig.from_mapping({"max_retries": -1}),
     "download.max_retries must be >= 0, got -1"),
    (lambda: DownloadConfig.from_mapping({"backoff_max_s": -0.5}),
     "download.backoff_max_s must be >= 0, got -0.5"),
    (lambda: NetConfig(obs_dim=0), "network.obs_dim must be >= 1, got 0"),
    (lambda: NetConfig(pos_hidden=-2), "network.pos_hidden must be >= 0, got -2"),
    (lambda: PPOConfig(rollout_len=0), "ppo.rollout_len must be >= 1, got 0"),
    (lambda: PPOConfig(c2=-0.01), "ppo.c2 must be >= 0, got -0.01"),
])
def test_a_value_below_its_bound_names_the_key(make, message):
    with pytest.raises(ConfigError) as exc:
        make()
    assert str(exc.value) == message


def test_values_on_the_bound_and_unset_ones_pass():
    assert NetConfig(obs_dim=None, pos_dim=0, pos_hidden=0).obs_dim is None
    assert PPOConfig(c1=0.0, c2=0.0, lam=0.0, clip_eps=0.0).lam == 0.0
    assert DownloadConfig.from_mapping({"max_retries": 0, "limit": 1}).limit == 1


def test_the_first_field_below_the_bound_is_named():
    cfg = NetConfig(lstm_hidden=1, mlp_hidden=1)
    with pytest.raises(ConfigError, match=r"^network\.lstm_hidden must be >= 2, got 1$"):
        check_at_least(cfg, "network", 2, "lstm_hidden", "mlp_hidden")
