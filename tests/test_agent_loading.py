"""One env config and one agent loader.

The ``[env]`` table of a TOML config is read into :class:`tradelab.envs.trading.EnvConfig`
(whose defaults are the shipped config's values), and every evaluation of a checkpoint
(the shift sweep, the robustness suite, ``tradelab backtest``, the experiment grid) runs
its agent in the env config the checkpoint saved, through
:func:`tradelab.policies.load_agent`. The checkpoint used trained with commission 1e-4,
gaps "flat" and 16-bar episodes (tests/data/checkpoint_formats/README.md)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from backtests.costs import CostModel
from data_pipeline.errors import ConfigError
from tradelab.envs.trading import EnvConfig

TRAIN_V2 = Path(__file__).parent / "data" / "checkpoint_formats" / "train_v2.pt"
SAVED_ENV = EnvConfig(episode_length=16, cost_model=CostModel(commission=1e-4, gaps="flat"))


def test_the_shipped_env_table_is_the_env_configs_default():
    from tradelab.config import TrainConfig, load_train_config

    assert load_train_config().env == EnvConfig() == TrainConfig().env
    assert EnvConfig().episode_length == 256


def test_env_table_round_trip_and_errors():
    cfg = EnvConfig(episode_length=64, hold_keeps_position=True,
                    cost_model=CostModel(commission=1e-3, returns="simple", gaps="flat",
                                         half_spread_bp=2.0))
    table = cfg.to_table()
    assert table == {"episode_length": 64, "commission": 1e-3, "returns": "simple",
                     "gaps": "flat", "half_spread_bp": 2.0, "hold_keeps_position": True}
    assert EnvConfig.from_table(table) == cfg
    # The default config's table is what config.json always held: four keys.
    assert EnvConfig().to_table() == {"episode_length": 256, "commission": 2e-5,
                                      "returns": "log", "gaps": "carry"}
    with pytest.raises(ConfigError, match=r"f.toml \[env\]: unknown key\(s\) \['lenght'\]"):
        EnvConfig.from_table({"lenght": 3}, "f.toml")
    with pytest.raises(ConfigError, match="f.toml: env.episode_length must be >= 2, got 1"):
        EnvConfig.from_table({"episode_length": 1}, "f.toml")
    with pytest.raises(ConfigError, match="env.short_rate must be >= 0, got -1"):
        EnvConfig.from_table({"short_rate": -1.0})
    with pytest.raises(ConfigError, match="env.hold_keeps_position must be true or false"):
        EnvConfig.from_table({"hold_keeps_position": 1})
    assert cfg.with_table({"returns": "log"}).cost_model.returns == "log"


def test_shift_sweep_robustness_and_backtest_load_the_same_env(tmp_path, monkeypatch):
    """The shift sweep passed only the commission to the env (so a run trained with gaps
    "flat" was evaluated carrying positions through gaps), the suite the whole table: both
    now get the checkpoint's whole [env] table."""
    from data_pipeline.synthetic import synthetic_panel
    from tradelab import policies
    from tradelab.experiments.trading import robustness, shift_sweep
    from tradelab.experiments.trading.backtest import saved_costs

    run = tmp_path / "run"
    run.mkdir()
    shutil.copy(TRAIN_V2, run / "final.pt")
    seen: dict[str, EnvConfig] = {}
    real = policies.agent_positions

    def spy(name):
        def positions(agent, panel, env=None):
            seen[name] = env
            return real(agent, panel, env)
        return positions

    panel = synthetic_panel("tiny", seed=0).split("test")
    out = {}
    for name, load in (("shift", shift_sweep._agent_fn), ("robust", robustness._agent)):
        monkeypatch.setattr(policies, "agent_positions", spy(name))
        fn, costs = load(run)
        out[name] = fn(panel)
        assert costs == SAVED_ENV.cost_model, name
    assert seen["shift"] == seen["robust"] == SAVED_ENV
    np.testing.assert_array_equal(out["shift"], out["robust"])
    assert saved_costs(str(run / "final.pt")) == SAVED_ENV.cost_model
    agent, env = policies.load_agent(run)
    assert env == SAVED_ENV and agent.actor.config.lstm_hidden == 8
