"""The trading env with gymnasium's and sb3's tooling: NEXT_STEP auto-reset under
gymnasium's vector wrappers, partial resets, no silent synthetic data, honest render modes
(sb3's make_vec_env without warnings, an rgb_array picture)."""

from __future__ import annotations

import logging
import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from gymnasium.vector import AutoresetMode
from gymnasium.wrappers.vector import FlattenObservation, NormalizeReward

from tests._panels import random_panel
from tradelab.envs.render import POSITION_COLORS, draw_episode
from tradelab.envs.trading import EnvConfig, TradingEnv, TradingVectorEnv, autoreset_mode_of


@pytest.fixture(scope="module")
def panel():
    return random_panel(n_bars=400, n_pairs=3, seed=2)


def test_same_step_is_refused_by_gymnasium_vector_wrappers_and_next_step_works(panel):
    with pytest.raises(ValueError, match="autoreset_mode"):
        FlattenObservation(TradingVectorEnv(panel, 4, EnvConfig(episode_length=5)))
    env = FlattenObservation(TradingVectorEnv(panel, 4, EnvConfig(episode_length=5), seed=3,
                                              autoreset_mode=AutoresetMode.NEXT_STEP))
    obs, _ = env.reset(seed=3)
    assert obs.shape == (4, 6) and obs.dtype == np.float32
    NormalizeReward(TradingVectorEnv(panel, 2, EnvConfig(episode_length=5),
                                     autoreset_mode="next_step")).reset(seed=0)
    for _ in range(13):
        obs, *_ = env.step(np.full(4, 2))
        assert obs.shape == (4, 6)


def test_next_step_gives_the_same_episodes_as_same_step(panel):
    """Same seed, same actions: NEXT_STEP is SAME_STEP with one extra reset step per
    episode (reward 0, action ignored), and its done step returns the last observation."""
    cfg = EnvConfig(episode_length=7)
    same = TradingVectorEnv(panel, 5, cfg, seed=9)
    nxt = TradingVectorEnv(panel, 5, cfg, seed=9, autoreset_mode="NextStep")
    assert nxt.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    assert same.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    o_same, _ = same.reset()
    o_next, _ = nxt.reset()
    rng = np.random.default_rng(0)
    for _ in range(30):
        a = rng.integers(0, 3, 5)
        o_same, r_same, _, tr_same, i_same = same.step(a)
        o_next, r_next, _, tr_next, i_next = nxt.step(a)
        np.testing.assert_array_equal(r_same, r_next)
        np.testing.assert_array_equal(tr_same, tr_next)
        np.testing.assert_array_equal(i_same["bar"], i_next["bar"])
        assert not i_next["autoreset"].any()
        if tr_next.any():
            for k in o_next:  # the done step returns the episode's last observation
                np.testing.assert_array_equal(o_next[k], i_same["final_obs"][k])
            ignored = rng.integers(0, 3, 5)
            o_next, r_next, _, tr_next, i_next = nxt.step(ignored)
            assert i_next["autoreset"].all() and (r_next == 0).all() and not tr_next.any()
            assert (i_next["bar"] == -1).all() and i_next["episode_start"].all()
            for k in o_next:  # ... and the reset step the new episode's first
                np.testing.assert_array_equal(o_next[k], o_same[k])


def test_reset_mask_restarts_only_the_masked_envs(panel):
    env = TradingVectorEnv(panel, 4, EnvConfig(episode_length=50), seed=1)
    env.reset()
    for _ in range(3):
        _, _, _, _, info = env.step(np.full(4, 2))
    mask = np.array([True, False, True, False])
    obs, info2 = env.reset(options={"reset_mask": mask})
    np.testing.assert_array_equal(info2["episode_start"], mask)
    np.testing.assert_array_equal(info2["position"], [0, 1, 0, 1])
    np.testing.assert_array_equal(info2["bar"][~mask], info["bar"][~mask] + 1)
    np.testing.assert_array_equal(obs["position"][mask], [[1, 0, 0]] * 2)
    with pytest.raises(RuntimeError, match="reset\\(\\) once"):
        TradingVectorEnv(panel, 4, EnvConfig(episode_length=50)).reset(
            options={"reset_mask": mask})


def test_autoreset_mode_names(panel):
    assert autoreset_mode_of("same_step") == AutoresetMode.SAME_STEP
    assert autoreset_mode_of("NEXT_STEP") == AutoresetMode.NEXT_STEP
    assert autoreset_mode_of(AutoresetMode.NEXT_STEP.value) == AutoresetMode.NEXT_STEP
    for bad in ("disabled", AutoresetMode.DISABLED, "sometimes"):
        with pytest.raises(ValueError, match="SAME_STEP or NEXT_STEP"):
            autoreset_mode_of(bad)


def test_make_without_a_panel_refuses_unless_synthetic_is_asked_for(caplog):
    import tradelab.envs.trading  # noqa: F401  (registers the id)

    with pytest.raises(ValueError, match="synthetic=True"):
        gymnasium.make("tradelab/Trading-v0")
    with pytest.raises(ValueError, match="synthetic=True"):
        TradingVectorEnv(num_envs=2)
    with caplog.at_level(logging.WARNING, logger="tradelab.envs.trading"):
        env = gymnasium.make("tradelab/Trading-v0", synthetic=True, episode_length=32)
    assert "SYNTHETIC" in caplog.text
    assert env.unwrapped._vec.panel.synthetic
    with pytest.raises(ValueError, match="not both"):
        TradingEnv(random_panel(50, 1), synthetic=True)


def test_make_vec_env_prints_no_warning_and_renders(panel):
    pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.env_util import make_vec_env

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        venv = make_vec_env("tradelab/Trading-v0", n_envs=3,
                            env_kwargs={"panel": panel, "episode_length": 32})
        venv.reset()
        for _ in range(20):
            venv.step(np.full(3, 2))                   # long
        images = venv.get_images()
    assert venv.render_mode == "rgb_array"
    assert all(img.shape == (160, 480, 3) and img.dtype == np.uint8 for img in images)
    # Long all along: the background (a row away from the price line) is the long colour.
    img = images[0]
    background = img[:, -1][(img[:, -1] != [40, 40, 40]).any(axis=1)]
    assert (background == POSITION_COLORS[2]).all()


def test_check_env_with_rendering(panel):
    env = gymnasium.make("tradelab/Trading-v0", panel=panel, episode_length=32,
                         render_mode="rgb_array")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped)                       # the render check included
    with pytest.raises(ValueError, match="render_mode"):
        TradingEnv(panel, render_mode="human")
    assert TradingEnv(panel, episode_length=32).render() is None


def test_draw_episode_colours_positions_and_draws_the_price():
    close = np.linspace(100, 110, 40)
    pos = np.r_[np.ones(20), -np.ones(20)].astype(np.int8)
    img = draw_episode(close, pos, width=80, height=50)
    line = (img == [40, 40, 40]).all(axis=2)
    assert line.any(axis=0).all()                      # the line crosses every column
    # Rising price: the line is low on the left, high on the right.
    assert np.flatnonzero(line[:, 0]).mean() > np.flatnonzero(line[:, -1]).mean()
    assert (img[~line[:, 10], 10] == POSITION_COLORS[2]).all()    # long
    assert (img[~line[:, 70], 70] == POSITION_COLORS[0]).all()    # short
    with pytest.raises(ValueError, match="1-D"):
        draw_episode(close, pos[:5])
