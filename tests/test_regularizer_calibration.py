"""Calibrated strength (issue 24, item 2): the gradient norms every update logs
(strategies/regularizers/calibration.py), the penalty on an optimizer of its own
(strategies/regularizers/split_step.py) and the Adam-mechanism experiment
(tradelab/experiments/trading/adam_mechanism.py).

Oracles: the norms against autograd of the PPO loss written out here and of Eq. 4 from
per-step autograd Jacobians of an ``nn.LSTMCell`` (float64); the split step against the
PPO-only step followed by the penalty's SGD / Adam step computed by hand; the training
against the same training without the measurement, bit for bit.
"""

from __future__ import annotations

import csv
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from gymnasium import spaces

from data_pipeline.synthetic import synthetic_panel
from strategies import regularizers
from strategies.config import PPOConfig, RegularizerConfig
from strategies.networks import NetConfig, RecurrentNet
from strategies.ppo import RecurrentPPO
from strategies.regularizers import Regularizer, calibration
from strategies.regularizers.split_step import SplitStep
from strategies.update import AutogradStep, Minibatch
from tradelab.envs.trading import EnvConfig, TradingVectorEnv

F, H = 3, 5
NET = NetConfig(lstm_hidden=H, mlp_hidden=4, pos_hidden=2)  # dropout 0.2: the trading net's
SPACES = (spaces.Dict({"features": spaces.Box(-np.inf, np.inf, (F,), np.float32),
                       "position": spaces.Box(0.0, 1.0, (3,), np.float32)}),
          spaces.Discrete(3))
ENV = EnvConfig(episode_length=16, split="train")
SMALL = PPOConfig(n_envs=4, minibatch_envs=2, rollout_len=16, ppo_passes=2, epochs=3,
                  lr=1e-3, lam=0.3)


@pytest.fixture(scope="module")
def panel():
    return synthetic_panel("tiny", seed=0)


def _model(cfg: PPOConfig, net: NetConfig = NET) -> RecurrentPPO:
    return RecurrentPPO(None, cfg, net, _spaces=SPACES)


def _minibatch(seed: int = 0, t_len: int = 6, b: int = 3, hidden: int = H) -> Minibatch:
    """Random sequences with a reset inside, stored states away from 0 and old
    log-probabilities away from the current ones (some ratios clip)."""
    g = torch.Generator().manual_seed(seed)
    starts = torch.zeros(t_len, b, dtype=torch.bool)
    starts[0, 0] = starts[3, 1] = True
    state = (0.5 * torch.randn(b, hidden, generator=g), 0.5 * torch.randn(b, hidden, generator=g))
    critic_state = (0.5 * torch.randn(b, hidden, generator=g),
                    0.5 * torch.randn(b, hidden, generator=g))
    return Minibatch(
        x=torch.randn(t_len, b, F, generator=g),
        pos=torch.eye(3)[torch.randint(0, 3, (t_len, b), generator=g)],
        starts=starts, actor_state=state, critic_state=critic_state,
        actions=torch.randint(0, 3, (t_len, b), generator=g),
        logp=math.log(1 / 3) + 0.4 * torch.randn(t_len, b, generator=g),
        advantages=torch.randn(t_len, b, generator=g),
        returns=torch.randn(t_len, b, generator=g), clip_eps=0.2)


# ------------------------------------------------------------------ the oracle
def _cell_of(lstm: torch.nn.LSTM):
    """An nn.LSTMCell step whose weights ARE the LSTM's (gradients reach them)."""
    cell = torch.nn.LSTMCell(lstm.input_size, lstm.hidden_size).double()
    weights = {"weight_ih": lstm.weight_ih_l0, "weight_hh": lstm.weight_hh_l0,
               "bias_ih": lstm.bias_ih_l0, "bias_hh": lstm.bias_hh_l0}
    return lambda x, hc: torch.func.functional_call(cell, weights, (x, hc))


def oracle_norms(actor: RecurrentNet, mb: Minibatch, cfg: PPOConfig) -> tuple[float, float]:
    """||d L_PPO / d theta|| and ||lam d Eq.4 / d theta|| on the actor's parameters, in
    float64, written out: an LSTMCell stepped with the resets, the head with dropout off,
    the PPO loss by its formula, Eq. 4 from autograd Jacobians of each step in x_t with
    the replayed past (nan for lam 0)."""
    net = RecurrentNet(actor.config, actor.out_dim).double().eval()
    net.load_state_dict(actor.state_dict())
    params = list(net.parameters())
    cell = _cell_of(net.lstm)
    x, pos = mb.x.double(), mb.pos.double()
    h, c = mb.actor_state[0].double(), mb.actor_state[1].double()
    past, zs = [], []
    for t in range(x.shape[0]):
        keep = (~mb.starts[t]).double()[:, None]
        h, c = h * keep, c * keep
        past.append((h, c))
        h, c = cell(x[t], (h, c))
        zs.append(h)
    z = torch.stack(zs)
    logits = net.head(net.mlp(torch.cat([z, net.pos_encoder(pos)], -1)))
    log_probs = torch.log_softmax(logits, -1)
    logp = log_probs.gather(-1, mb.actions[..., None])[..., 0]
    ratio = torch.exp(logp - mb.logp.double())
    adv = mb.advantages.double()
    surrogate = torch.minimum(ratio * adv, ratio.clamp(1 - mb.clip_eps, 1 + mb.clip_eps) * adv)
    entropy = -(log_probs.exp() * log_probs).sum(-1).mean()
    # the critic is another network: its value loss has no gradient here
    loss = -surrogate.mean() - cfg.c2 * entropy
    g_ppo = torch.autograd.grad(loss, params, retain_graph=True, allow_unused=True)
    ppo = math.sqrt(sum(float(g.square().sum()) for g in g_ppo if g is not None))
    if cfg.lam == 0:
        return ppo, math.nan
    norms = []
    for t, (h_prev, c_prev) in enumerate(past):
        xt = x[t].detach().clone().requires_grad_(True)
        zt = cell(xt, (h_prev, c_prev))[0]
        target = zt * zt
        rows = [torch.autograd.grad(target[:, k].sum(), xt, create_graph=True)[0]
                for k in range(target.shape[1])]                      # each (B, F)
        norms.append(torch.stack(rows, 1).square().sum((1, 2)).sqrt())
    penalty = cfg.lam * torch.stack(norms).mean()
    g_pen = torch.autograd.grad(penalty, params, allow_unused=True)
    return ppo, math.sqrt(sum(float(g.square().sum()) for g in g_pen if g is not None))


def _check_against_oracle(model: RecurrentPPO, mb: Minibatch) -> None:
    before = [p.detach().clone() for p in model.actor.parameters()]
    grads = [None if p.grad is None else p.grad.clone() for p in model.actor.parameters()]
    model.actor.train()
    got = model.gradient_norms(mb)
    want = oracle_norms(model.actor, mb, model.config)
    assert got.ppo == pytest.approx(want[0], rel=1e-5)
    if model.config.lam == 0:
        assert math.isnan(got.penalty) and math.isnan(got.ratio)
    else:
        assert got.penalty == pytest.approx(want[1], rel=1e-5)
        assert got.ratio == pytest.approx(want[1] / want[0], rel=1e-5)
        assert got.as_dict() == {"ppo_grad_norm": got.ppo, "penalty_grad_norm": got.penalty,
                                 "grad_ratio": got.ratio}
    # nothing of the run changed: weights, their gradients, the mode
    assert model.actor.training
    for p, b, g in zip(model.actor.parameters(), before, grads, strict=True):
        assert torch.equal(p.detach(), b)
        assert (p.grad is None and g is None) or torch.equal(p.grad, g)


@pytest.mark.parametrize("lam", [0.0, 0.3])
@pytest.mark.parametrize("regularizer", [RegularizerConfig(),
                                         RegularizerConfig(optimizer="sgd")],
                         ids=["paper-in-J", "paper-own-sgd"])
def test_norms_equal_autograd_of_the_ppo_loss_and_eq4_on_the_reference(lam, regularizer):
    model = _model(replace(SMALL, lam=lam, backend="reference", regularizer=regularizer))
    assert model.backend.name == "reference"
    _check_against_oracle(model, _minibatch(1))


def test_weight_decays_penalty_norm_is_2_lam_times_the_weights_norm():
    """Another kind's penalty (Regularizer.penalty): lam * sum w^2 over the actor's
    weight matrices has the gradient 2 lam w."""
    from strategies.regularizers.baselines import decayed_weights

    lam = 1e-3
    model = _model(replace(SMALL, lam=lam, regularizer=RegularizerConfig(kind="weight_decay")))
    got = model.gradient_norms(_minibatch(5))
    weights = math.sqrt(sum(float(p.detach().double().square().sum())
                            for _, p in decayed_weights(model.actor)))
    assert got.penalty == pytest.approx(2 * lam * weights, rel=1e-6)
    assert got.ppo == pytest.approx(oracle_norms(model.actor, _minibatch(5),
                                                 replace(model.config, lam=0.0))[0], rel=1e-5)


def test_norms_equal_autograd_on_the_native_backend(variant):
    """The compiled networks' weights, replayed by the reference parts."""
    model = _model(replace(SMALL, backend="native"))
    assert model.backend.name == "native"
    _check_against_oracle(model, _minibatch(2))


# ------------------------------------------------------------------ changes nothing
class DrawingPenalty(Regularizer):
    """A kind that draws from every stream a kind may use: its generator (augment and
    penalty) and torch's global RNG (penalty)."""

    def augment(self, mb):
        noise = 0.1 * torch.randn(mb.x.shape, generator=self.generator)
        return replace(mb, x=mb.x + noise)

    def penalty(self, actor, mb, out):
        w = torch.rand(out.z.shape[-1], generator=self.generator) + torch.rand(())
        return (out.z.square() * w).mean()


def _train(panel, cfg: PPOConfig, epochs: int = 2) -> tuple[RecurrentPPO, list]:
    model = RecurrentPPO(TradingVectorEnv(panel, num_envs=cfg.n_envs, config=ENV,
                                          seed=cfg.seed), cfg, NET)
    return model, [model.train_epoch() for _ in range(epochs)]


def _state_equal(a: dict, b: dict) -> bool:
    if a.keys() != b.keys():
        return False
    for k in a:
        x, y = a[k], b[k]
        if isinstance(x, dict):
            if not (isinstance(y, dict) and _state_equal(x, y)):
                return False
        elif isinstance(x, list | tuple):
            if not _state_equal(dict(enumerate(x)), dict(enumerate(y))):
                return False
        elif torch.is_tensor(x):
            if not torch.equal(x, y):
                return False
        elif x != y:
            return False
    return True


UNMEASURED = {"ppo_grad_norm", "penalty_grad_norm", "grad_ratio", "rollout_seconds",
              "update_seconds"}


EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "custom_regularizer.py"
CASES = {
    "auto-paper": replace(SMALL, backend="auto"),  # the kernels where they are built
    "reference-paper": replace(SMALL, backend="reference"),
    "paper-own-sgd": replace(SMALL, regularizer=RegularizerConfig(optimizer="sgd", lr=1e-2)),
    "input-noise": replace(SMALL, lam=0.1, regularizer=RegularizerConfig(kind="input_noise")),
    "weight-decay": replace(SMALL, lam=1e-3,
                            regularizer=RegularizerConfig(kind="weight_decay")),
    "weight-decay-own-adam": replace(SMALL, lam=1e-3, regularizer=RegularizerConfig(
        kind="weight_decay", optimizer="adam")),
    "spectral-norm": replace(SMALL, lam=0.5,
                             regularizer=RegularizerConfig(kind="spectral_norm")),
    "custom": replace(SMALL, lam=0.1, regularizer=RegularizerConfig(
        kind="custom", function=f"{EXAMPLE}:expected_turnover")),
    "reading-logpi-history": replace(SMALL, regularizer=RegularizerConfig(
        target="logpi", jacobian="history", optimizer="sgd")),
    **{kind: replace(SMALL, lam=0.1, regularizer=RegularizerConfig(kind=kind, **table))
       for kind, table in (("normalized_jacobian", {}), ("policy_sensitivity", {}),
                           ("caps_temporal", {}), ("caps_spatial", {}),
                           ("sa_ppo", {"pgd_steps": 1}))},
    # a kind of this file's that draws from its generator and torch's global RNG
    "drawing-kind": replace(SMALL, regularizer=RegularizerConfig(kind="weight_decay")),
}
NO_PENALTY = ("input-noise", "spectral-norm")


@pytest.mark.parametrize("case", list(CASES))
def test_training_is_bit_identical_without_the_measurement(panel, monkeypatch, case):
    cfg = CASES[case]
    if case == "drawing-kind":
        monkeypatch.setattr(regularizers, "build",
                            lambda c: DrawingPenalty(c.regularizer, c.seed, c.lam))
    measured, rows = _train(panel, cfg)
    with monkeypatch.context() as m:
        m.setattr(calibration, "gradient_norms", lambda *a, **k: calibration.NOT_MEASURED)
        plain, plain_rows = _train(panel, cfg)
    assert _state_equal(measured.state_dict(), plain.state_dict())
    for mine, theirs in zip(rows, plain_rows, strict=True):
        a, b = mine.as_dict(), theirs.as_dict()
        assert {k: v for k, v in a.items() if k not in UNMEASURED} == pytest.approx(
            {k: v for k, v in b.items() if k not in UNMEASURED}, rel=0, abs=0, nan_ok=True)
        assert math.isnan(b["ppo_grad_norm"]) and mine.ppo_grad_norm > 0
        if case in NO_PENALTY:
            assert math.isnan(mine.penalty_grad_norm) and math.isnan(mine.grad_ratio)
        else:
            assert mine.penalty_grad_norm > 0
            assert mine.grad_ratio == pytest.approx(mine.penalty_grad_norm
                                                    / mine.ppo_grad_norm, rel=1e-12)


def test_a_population_reports_each_members_norms_on_both_update_paths(panel):
    """Batched and members' updates give every member the norms of its run alone."""
    from strategies.population import PopulationPPO

    configs = [replace(SMALL, seed=0, lam=0.0), replace(SMALL, seed=1, lam=0.3)]
    alone = [_train(panel, c, epochs=1)[1][0] for c in configs]
    for update in ("batched", "members"):
        env = TradingVectorEnv(panel, num_envs=2 * SMALL.n_envs, config=ENV, members=2)
        rows = PopulationPPO(env, configs, NET, update=update).train_epoch()
        for row, own in zip(rows, alone, strict=True):
            assert row.ppo_grad_norm == pytest.approx(own.ppo_grad_norm, rel=1e-4)
            assert row.penalty_grad_norm == pytest.approx(own.penalty_grad_norm, rel=1e-4,
                                                          nan_ok=True)
        assert math.isnan(rows[0].grad_ratio) and rows[1].grad_ratio > 0


# ------------------------------------------------------------------ the split step
def _steps(model: RecurrentPPO, mb: Minibatch, n: int) -> None:
    model.actor.train()
    model.critic.train()
    for _ in range(n):
        model.step(mb, 1)


def test_split_step_without_a_penalty_is_the_autograd_step():
    cfg = replace(SMALL, lam=0.0, backend="reference")
    split = _model(replace(cfg, regularizer=RegularizerConfig(optimizer="adam")))
    joint = _model(cfg)
    assert isinstance(split.step, SplitStep) and isinstance(joint.step, AutogradStep)
    mb = _minibatch(3)
    _steps(split, mb, 3)
    _steps(joint, mb, 3)
    assert _state_equal(split.actor.state_dict(), joint.actor.state_dict())
    assert _state_equal(split.critic.state_dict(), joint.critic.state_dict())
    assert not split.step.penalty_optimizer.state  # never stepped


@pytest.mark.parametrize("optimizer", ["sgd", "adam"])
def test_split_step_is_the_ppo_step_then_the_penalty_step_by_hand(optimizer):
    """theta' = (RAdam step of the clipped PPO gradient) - lr_pen * (penalty step at
    theta): SGD's g, or Adam's first step g / (|g| + eps); the penalty's lr follows the
    run's lr (here half the base lr)."""
    lam, pen_lr = 0.3, 0.02
    cfg = replace(SMALL, lam=lam, backend="reference", max_grad_norm=0.05)
    split = _model(replace(cfg, regularizer=RegularizerConfig(optimizer=optimizer,
                                                              lr=pen_lr)))
    ppo_only = _model(replace(cfg, lam=0.0))
    mb = _minibatch(4)
    # the penalty's gradient at theta, by autograd of Eq. 4 through one LSTMCell per step
    net = RecurrentNet(split.actor.config, split.actor.out_dim).double()
    net.load_state_dict(split.actor.state_dict())
    params = list(net.parameters())
    with torch.enable_grad():
        penalty = _eq4(net, mb) * lam
    g = [torch.zeros_like(p) if d is None else d for p, d in
         zip(params, torch.autograd.grad(penalty, params, allow_unused=True), strict=True)]
    for model in (split, ppo_only):
        for group in model.step.optimizer.param_groups:
            group["lr"] = cfg.lr / 2
    _steps(split, mb, 1)
    _steps(ppo_only, mb, 1)
    assert split.step.penalty_optimizer.param_groups[0]["lr"] == pen_lr / 2
    moved = 0.0
    for mine, base, grad in zip(split.actor.parameters(), ppo_only.actor.parameters(), g,
                                strict=True):
        if optimizer == "sgd":
            move = grad
        else:
            move = grad / (grad.abs() + 1e-8)  # Adam's first step, bias-corrected
        want = base.detach().double() - pen_lr / 2 * move
        assert torch.allclose(mine.detach().double(), want, atol=2e-7, rtol=0)
        moved = max(moved, float((mine.detach() - base.detach()).abs().max()))
    assert moved > 1e-4  # the penalty's step is there, far above the tolerance
    assert _state_equal(split.critic.state_dict(), ppo_only.critic.state_dict())
    # the clip applied to the PPO gradient only: the critic moved as in the PPO-only step


def _eq4(net: RecurrentNet, mb: Minibatch) -> torch.Tensor:
    """Eq. 4 (mean over steps of ||d(z*z)/dx_t||_F, the past as replayed) by autograd
    Jacobians of an LSTMCell, float64."""
    cell = _cell_of(net.lstm)
    x = mb.x.double()
    h, c = mb.actor_state[0].double(), mb.actor_state[1].double()
    norms = []
    for t in range(x.shape[0]):
        keep = (~mb.starts[t]).double()[:, None]
        h, c = h * keep, c * keep
        xt = x[t].clone().requires_grad_(True)
        zt = cell(xt, (h, c))[0]
        rows = [torch.autograd.grad((zt * zt)[:, k].sum(), xt, create_graph=True)[0]
                for k in range(zt.shape[1])]
        norms.append(torch.stack(rows, 1).square().sum((1, 2)).sqrt())
        h, c = cell(x[t], (h, c))
    return torch.stack(norms).mean()


def test_split_step_resume_equals_uninterrupted(panel, tmp_path):
    cfg = replace(SMALL, regularizer=RegularizerConfig(optimizer="adam", lr=1e-3))
    straight, _ = _train(panel, cfg, epochs=2)
    first, _ = _train(panel, cfg, epochs=1)
    first.save(tmp_path / "half.pt")
    resumed = RecurrentPPO.load(tmp_path / "half.pt", env=TradingVectorEnv(
        panel, num_envs=cfg.n_envs, config=ENV, seed=cfg.seed))
    assert isinstance(resumed.step, SplitStep)
    assert resumed.step.penalty_optimizer.state  # the saved Adam moments came back
    resumed.train_epoch()
    assert _state_equal(resumed.state_dict(), straight.state_dict())
    assert "penalty" in straight.state_dict()["optimizer"]


def test_split_step_refuses_a_joint_optimizer_state():
    model = _model(replace(SMALL, regularizer=RegularizerConfig(optimizer="sgd")))
    joint = _model(SMALL)
    with pytest.raises(ValueError, match="no penalty optimizer"):
        model.step.load_state_dict(joint.step.state_dict())


# ------------------------------------------------------------------ files
@pytest.mark.slow
def test_train_writes_the_columns_to_metrics_csv_and_tensorboard(cli, tiny_features,
                                                                 tmp_path):
    from tests._train import write_small_toml
    from tradelab.tensorboard import tag

    config = write_small_toml(tmp_path / "c.toml", epochs=2)
    res = cli("train", "--config", config, "--features", tiny_features, "--out",
              tmp_path / "run", "--lambda", "0.3")
    assert res.exit_code == 0, res.stderr + res.stdout
    with open(tmp_path / "run" / "metrics.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    for row in rows:
        ppo, pen, ratio = (float(row[k]) for k in calibration.COLUMNS)
        assert ppo > 0 and pen > 0 and ratio == pytest.approx(pen / ppo, rel=1e-6)
    assert [tag(k) for k in calibration.COLUMNS] == [f"train/{k}" for k in
                                                      calibration.COLUMNS]


# ------------------------------------------------------------------ the experiment
def test_the_adam_mechanism_experiment_on_tiny_sizes(panel):
    """Every arm runs the project's update; lam 0 and the penalty's own SGD at a small
    lr stay where the PPO noise leaves |z|, its own Adam at that lr shrinks it (each
    weight moves by about lr per step whatever the gradient's size)."""
    from tradelab.experiments.trading.adam_mechanism import MechanismConfig, format_table, run

    train = panel.split("train")
    cfg = MechanismConfig(lams=(0.0, 0.3), epochs=3, n_envs=4, rollout_len=24,
                          minibatch_envs=2, ppo_passes=2, lr=1e-4, penalty_lr=1e-2)
    arms = run(train.features, train.available, cfg)
    assert [(a.lam, a.optimizer) for a in arms] == [(0.0, "joint"), (0.3, "joint"),
                                                    (0.3, "sgd"), (0.3, "adam")]
    starts = [a.z_start for a in arms]  # one initialisation, the same windows
    assert max(starts) - min(starts) < 1e-6  # (the kernels and the reference round apart)
    base, joint, sgd, adam = arms
    assert math.isnan(base.grad_ratio) and base.ppo_grad_norm > 0
    for arm in (joint, sgd, adam):
        assert arm.penalty_grad_norm > 0 and arm.grad_ratio > 0
    assert adam.z_end < sgd.z_end - 0.005 and adam.z_end < base.z_end - 0.005
    assert abs(sgd.z_end - base.z_end) < 0.002
    table = format_table(arms)
    assert "its own Adam" in table and table.count("\n") == len(arms) + 1
    again = run(train.features, train.available, replace(cfg, lams=(0.3,),
                                                          optimizers=("adam",)))
    assert again[0].z_end == adam.z_end  # same seed and config: the same numbers


def test_the_experiments_command_line(capsys):
    from tradelab.experiments.trading.adam_mechanism import main

    with pytest.raises(SystemExit) as done:
        main(["--help"])
    assert done.value.code == 0
    assert "--penalty-lr" in capsys.readouterr().out
    assert main(["--optimizers", "joint,nope", "--epochs", "1"]) == 2
    assert "ppo.regularizer.optimizer 'nope' unknown" in capsys.readouterr().out
