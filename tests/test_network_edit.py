"""The Python is the truth: anything but the stock network, loss and regularizer runs on the
reference backend with no setting, and asking for the native backend then is a clear error.

The edits are what a newcomer might try: a deeper MLP base (two layers, tanh then SiLU)
patched into ``RecurrentNet.__init__``, a subclass of :class:`RecurrentNet`, their own PPO
loss or regularizer, a :class:`RecurrentPPO` subclass with its own minibatch loss. (An edit
of the files themselves: tests/test_python_is_truth.py.)"""

from __future__ import annotations

import pytest
import torch
from torch import nn

from data_pipeline.errors import ConfigError
from strategies import backend as backends
from strategies import networks
from strategies.config import PPOConfig
from strategies.contractive import contractive_norms as stock_norms
from strategies.networks import NetConfig, RecurrentNet, SeededDropout
from strategies.ppo import RecurrentPPO
from strategies.ppo_loss import ppo_loss as stock_loss
from tradelab.experiments.cartpole.env import BatchedCartPole

_original_init = RecurrentNet.__init__
CFG = dict(n_envs=4, rollout_len=16, epochs=2, ppo_passes=3, minibatch_envs=4, lr=3e-3,
           optimizer="adam", lam=0.3, seed=0)


def _deeper_base(self, config: NetConfig, out_dim: int) -> None:
    _original_init(self, config, out_dim)
    width = self.mlp[0].in_features
    self.mlp = nn.Sequential(nn.Linear(width, config.mlp_hidden), nn.Tanh(),
                             nn.Linear(config.mlp_hidden, config.mlp_hidden), nn.SiLU(),
                             SeededDropout(config.mlp_dropout))


def _model(backend: str = "auto", cls=RecurrentPPO, **parts) -> RecurrentPPO:
    return cls(BatchedCartPole(4, seed=0), PPOConfig(**CFG, backend=backend),
               NetConfig.cartpole(), **parts)


def _train(model: RecurrentPPO) -> list[torch.Tensor]:
    for _ in range(CFG["epochs"]):
        model.train_epoch()
    return [p.detach().clone() for p in model.actor.parameters()]


def _native_here() -> bool:
    return backends.requested("auto") == "auto" and backends.native() is not None


def test_an_edited_network_runs_on_the_reference_with_no_setting(monkeypatch):
    monkeypatch.setattr(networks.RecurrentNet, "__init__", _deeper_base)
    auto = _model("auto")
    assert auto.backend.name == "reference" and type(auto.actor) is RecurrentNet
    assert len(auto.actor.mlp) == 5  # the edit is what runs
    if _native_here():
        assert "RecurrentNet.__init__ is not the code in its file" in auto.backend.reason
    ref = _model("reference")
    for a, b in zip(_train(auto), _train(ref), strict=True):
        assert torch.equal(a, b)  # the reference itself, not a look-alike
    if _native_here():
        with pytest.raises(ConfigError, match=r"'native' requested but strategies\.networks"
                                              r"\.RecurrentNet\.__init__ .*'auto' or"):
            _model("native")


class WiderHead(RecurrentNet):
    """A subclass with one more layer on the head."""

    def __init__(self, config: NetConfig, out_dim: int):
        super().__init__(config, out_dim)
        self.head = nn.Sequential(nn.Linear(config.mlp_hidden, config.mlp_hidden), nn.ReLU(),
                                  nn.Linear(config.mlp_hidden, out_dim))


class OwnTerms(RecurrentPPO):
    """A trainer with its own minibatch loss (here: the stock one, counted)."""

    calls = 0

    def minibatch_terms(self, mb):
        OwnTerms.calls += 1
        return super().minibatch_terms(mb)


def test_a_subclass_or_another_loss_or_regularizer_runs_on_the_reference():
    calls = {"loss": 0, "norms": 0}

    def loss(*args):
        calls["loss"] += 1
        return stock_loss(*args)

    def norms(*args):
        calls["norms"] += 1
        return stock_norms(*args)

    cases = {"net_class": ({"net_class": WiderHead}, "the network "),
             "ppo_loss": ({"ppo_loss": loss}, "the ppo_loss "),
             "contractive_norms": ({"contractive_norms": norms}, "the contractive_norms "),
             "minibatch_terms": ({"cls": OwnTerms}, "the minibatch loss ")}
    for kwargs, why in cases.values():
        model = _model("auto", **kwargs)
        assert model.backend.name == "reference", kwargs
        if _native_here():
            assert model.backend.reason.startswith(why), model.backend.reason
            with pytest.raises(ConfigError, match=f"'native' requested but {why}"):
                _model("native", **kwargs)
        model.train_epoch()
        if "net_class" in kwargs:
            assert type(model.actor) is WiderHead and len(model.actor.head) == 3
    assert calls["loss"] > 0 and calls["norms"] > 0 and OwnTerms.calls > 0
    # the stock parts, passed explicitly, are still the stock parts
    stock = _model("auto", net_class=RecurrentNet, ppo_loss=stock_loss,
                   contractive_norms=stock_norms)
    assert stock.backend.name == backends.select("auto").name
