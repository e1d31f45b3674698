"""The sb3-like surface of RecurrentPPO (env spaces -> networks, learn / predict / save /
load), the backend switch, determinism and resume on one backend."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
import torch

from data_pipeline.errors import ConfigError
from strategies import backend as backends
from strategies.config import PPOConfig
from strategies.networks import NetConfig
from strategies.ppo import RecurrentPPO
from tradelab.experiments.cartpole.env import BatchedCartPole

SMALL = PPOConfig(n_envs=4, rollout_len=16, epochs=3, ppo_passes=2, minibatch_envs=2,
                  lr=1e-3, optimizer="adam", gamma=0.98, gae_lambda=0.8, c1=0.5, c2=0.0,
                  lam=0.3, reset_each_epoch=False, reward_scale=1.0, seed=0)


def _weights(model: RecurrentPPO) -> list[torch.Tensor]:
    return [p.detach().clone() for net in model.networks for p in net.parameters()]


def test_spaces_decide_inputs_and_actions_for_a_plain_gymnasium_env():
    env = gymnasium.make("CartPole-v1")
    model = RecurrentPPO(env, SMALL, NetConfig.cartpole())
    assert model.env.num_envs == SMALL.n_envs  # copies made from the spec
    assert model.net_config.obs_dim == 4 and model.net_config.pos_dim == 0
    assert model.n_actions == 2 and model.actor.pos_encoder is None
    model.learn(2 * SMALL.n_envs * SMALL.rollout_len, progress_bar=False)
    assert model.epoch == 2 and model.env_steps == 128
    obs, _ = gymnasium.make("CartPole-v1").reset(seed=0)
    action, state = model.predict(obs, deterministic=True)  # a single observation
    assert int(action) in (0, 1) and state[0].shape == (1, 64)


def test_a_five_feature_box_env_builds_five_input_networks():
    class FiveFeatures(gymnasium.Env):
        observation_space = gymnasium.spaces.Box(-1.0, 1.0, (5,), np.float32)
        action_space = gymnasium.spaces.Discrete(3)

        def reset(self, *, seed=None, options=None):
            super().reset(seed=seed)
            return self.observation_space.sample(), {}

        def step(self, action):
            return self.observation_space.sample(), float(action == 1), False, False, {}

    cfg = PPOConfig(n_envs=1, rollout_len=8, ppo_passes=1, minibatch_envs=1, seed=0)
    model = RecurrentPPO(FiveFeatures(), cfg)
    assert model.actor.lstm.input_size == 5 and model.n_actions == 3
    model.learn(8, progress_bar=False)
    with pytest.raises(ConfigError, match="obs_dim = 3 but the env's observations have 5"):
        RecurrentPPO(FiveFeatures(), cfg, NetConfig(obs_dim=3))


def test_wrong_env_count_and_autoreset_mode_are_clear_errors():
    with pytest.raises(ConfigError, match="n_envs"):
        RecurrentPPO(BatchedCartPole(8, seed=0), SMALL, NetConfig.cartpole())
    vec = gymnasium.make_vec("CartPole-v1", num_envs=4, vectorization_mode="sync")
    with pytest.raises(ConfigError, match="SAME_STEP"):
        RecurrentPPO(vec, SMALL, NetConfig.cartpole())
    with pytest.raises(ConfigError, match="Discrete"):
        RecurrentPPO(gymnasium.make("Pendulum-v1"), PPOConfig(n_envs=1, minibatch_envs=1))


def test_learn_callback_can_stop_and_sees_every_epoch():
    model = RecurrentPPO(BatchedCartPole(4, seed=0), SMALL, NetConfig.cartpole())
    seen = []
    model.learn(10 * 64, callback=lambda m: seen.append(m.epoch) or len(seen) < 3,
                progress_bar=False)
    assert seen == [1, 2, 3] and model.epoch == 3


def test_same_seed_same_weights_and_save_load_continues_bit_identically(tmp_path):
    a = RecurrentPPO(BatchedCartPole(4, seed=0), SMALL, NetConfig.cartpole())
    b = RecurrentPPO(BatchedCartPole(4, seed=0), SMALL, NetConfig.cartpole())
    a.learn(2 * 64, progress_bar=False)
    b.learn(2 * 64, progress_bar=False)
    for x, y in zip(_weights(a), _weights(b), strict=True):
        assert torch.equal(x, y)
    path = a.save(tmp_path / "model.pt")
    a.learn(64, progress_bar=False)
    # reset_each_epoch = False: the env must be carried too, so the resumed model gets a
    # fresh env whose state the checkpoint restores.
    c = RecurrentPPO.load(path, env=BatchedCartPole(4, seed=99))
    assert c.epoch == 2 and c.backend.label == a.backend.label
    c.learn(64, progress_bar=False)
    for x, y in zip(_weights(a), _weights(c), strict=True):
        assert torch.equal(x, y)
    # Loaded without an env: predicts, refuses to train.
    d = RecurrentPPO.load(path)
    obs = np.zeros((3, 4), np.float32)
    assert d.predict(obs, deterministic=True)[0].shape == (3,)
    with pytest.raises(ConfigError, match="no env"):
        d.learn(64, progress_bar=False)


def test_backend_switch(monkeypatch):
    monkeypatch.setenv(backends.ENV_VAR, "reference")
    assert backends.select("native").name == "reference"  # the variable wins
    model = RecurrentPPO(BatchedCartPole(4, seed=0), SMALL, NetConfig.cartpole())
    assert model.backend.name == "reference" and type(model.actor).__name__ == "RecurrentNet"
    monkeypatch.setenv(backends.ENV_VAR, "fast")
    with pytest.raises(ConfigError, match="TRADELAB_BACKEND = 'fast' unknown"):
        backends.select()
    monkeypatch.delenv(backends.ENV_VAR)
    with pytest.raises(ConfigError, match="ppo.backend"):
        PPOConfig(backend="gpu")
    chosen = backends.select("auto")
    assert chosen.name == ("native" if backends.native() is not None else "reference")


@pytest.mark.parametrize("field", ["lam", "lr", "gamma", "clip_eps", "max_grad_norm"])
def test_non_finite_hyperparameters_are_rejected(field):
    with pytest.raises(ConfigError, match=f"ppo.{field} must be a finite number"):
        PPOConfig(**{field: float("nan")})
    with pytest.raises(ConfigError, match=f"ppo.{field}"):
        PPOConfig(**{field: float("inf")})


def test_auto_runs_the_reference_where_nothing_is_compiled():
    """A tree without built kernels (.ci/run's last stage sets TRADELAB_EXPECT_NO_KERNELS):
    backend 'auto' falls back to the reference, 'native' is a clear error, training works."""
    import os

    from strategies import accel

    if not os.environ.get("TRADELAB_EXPECT_NO_KERNELS"):
        pytest.skip("only meaningful in a tree without compiled kernels (.ci/run)")
    assert not accel.available() and accel.unavailable_reason()
    assert backends.select("auto").name == "reference"
    with pytest.raises(ConfigError, match="backend 'native' requested"):
        backends.select("native")
    model = RecurrentPPO(BatchedCartPole(4, seed=0), SMALL, NetConfig.cartpole())
    model.learn(64, progress_bar=False)
    assert model.backend.name == "reference" and model.epoch == 1


def test_linear_schedules_follow_sb3_progress_remaining():
    """sb3: progress_remaining = 1 - num_timesteps / total_timesteps, updated after each
    rollout is collected, and a linear schedule is value * progress_remaining (RL Zoo's
    lin_0.001). 4 epochs of 4 envs x 16 steps: 1 - 64 k / 256 after epoch k."""
    import dataclasses

    cfg = dataclasses.replace(SMALL, epochs=4, lr=1e-3, clip_eps=0.2, lr_schedule="linear",
                              clip_schedule="linear")
    model = RecurrentPPO(BatchedCartPole(4, seed=0), cfg, NetConfig.cartpole())
    seen_lr = []

    class Spy:  # records what each gradient step runs with, then runs it
        def __init__(self, inner):
            self.inner, self.optimizer = inner, inner.optimizer

        def __call__(self, mb, epoch):
            seen_lr.append((self.optimizer.param_groups[0]["lr"], mb.clip_eps))
            return self.inner(mb, epoch)

    model.step = Spy(model.step)
    metrics = []
    model.learn(4 * 64, callback=metrics.append, progress_bar=False)
    want = [1.0 - 64 * k / 256 for k in (1, 2, 3, 4)]
    assert [m.lr for m in metrics] == pytest.approx([1e-3 * w for w in want])
    assert [m.clip_eps for m in metrics] == pytest.approx([0.2 * w for w in want])
    per_update = cfg.ppo_passes * (cfg.n_envs // cfg.minibatch_envs)
    assert [lr for lr, _ in seen_lr] == pytest.approx(
        [1e-3 * w for w in want for _ in range(per_update)])
    assert [c for _, c in seen_lr][-1] == 0.0  # the last update: progress 0, as in sb3
    const = RecurrentPPO(BatchedCartPole(4, seed=0), dataclasses.replace(cfg, epochs=4,
                         lr_schedule="constant", clip_schedule="constant"),
                         NetConfig.cartpole())
    m = []
    const.learn(128, callback=m.append, progress_bar=False)
    assert [x.lr for x in m] == [1e-3, 1e-3] and [x.clip_eps for x in m] == [0.2, 0.2]
    with pytest.raises(ConfigError, match="ppo.lr_schedule 'cosine' unknown"):
        PPOConfig(lr_schedule="cosine")
