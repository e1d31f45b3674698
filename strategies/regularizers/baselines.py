"""The baselines a reviewer asks for beside Eq. 4 (docs/regularizers.md, "Baselines and
your own regularizer"): Gaussian input noise during training, weight decay, and spectral
normalisation of the actor LSTM's input weights. ``ppo.lam`` is each one's strength, in
the unit its class names. Like every kind they act on the actor only: the critic's
parameters are neither penalised nor projected.
"""

from __future__ import annotations

from dataclasses import replace

import torch

from data_pipeline.errors import ConfigError
from strategies.networks import RecurrentNet
from strategies.regularizers import Outputs, Regularizer

__all__ = ["InputNoise", "SpectralNorm", "WeightDecay", "decayed_weights"]


def _no_penalty_optimizer(config, kind: str) -> None:
    """A kind without a penalty term has no gradient for an optimizer of its own."""
    if config.optimizer != "joint":
        raise ConfigError(f"ppo.regularizer.optimizer {config.optimizer!r}: kind {kind!r} "
                          "has no penalty term to give an optimizer of its own; leave "
                          "optimizer at 'joint'")


class InputNoise(Regularizer):
    """Gaussian input-noise augmentation: each minibatch the update replays has
    x + lam * N(0, 1) in place of its features x (T, B, F); lam is the noise's standard
    deviation in feature units (the trading features are z-scored on the training bars,
    so lam = 0.1 is a tenth of a feature's training standard deviation). No penalty
    term.

    The noise is drawn from the regularizer's own generator, a fresh draw for every
    minibatch of every PPO pass (so a resumed run, which restores the generator, draws the
    same noise). The rollouts stay clean: the agent that collects the data, and the one
    that is evaluated and traded, is the deterministic policy on the real features, and
    the rollout's log-probabilities (PPO's pi_old) are that clean policy's; the update
    asks the policy on noisy inputs to take the clean policy's advantageous actions, which
    is what makes it insensitive to the noise. The position one-hot is not perturbed (it
    is the agent's own state, not market data). The critic is replayed on the same noisy
    minibatch (:func:`strategies.update.minibatch_terms` replays both networks on it);
    its targets are the clean rollout's returns.
    """

    def __init__(self, config, seed: int, lam: float):
        super().__init__(config, seed, lam)
        _no_penalty_optimizer(config, "input_noise")

    def noise(self, shape: torch.Size, dtype: torch.dtype) -> torch.Tensor:
        """N(0, 1) of ``shape`` from the regularizer's generator (on the CPU)."""
        return torch.randn(shape, generator=self.generator, dtype=dtype)

    def augment(self, mb):
        noise = self.noise(mb.x.shape, mb.x.dtype).to(mb.x.device)
        return replace(mb, x=mb.x + self.lam * noise)


def decayed_weights(actor: RecurrentNet) -> list[tuple[str, torch.nn.Parameter]]:
    """The actor parameters weight decay penalises: every weight matrix (the LSTM's
    ``weight_ih_l0`` (4H, F) and ``weight_hh_l0`` (4H, H), the position encoder's, the
    MLP's and the head's ``weight``), as (name, parameter); no bias."""
    return [(name, p) for name, p in actor.named_parameters()
            if name.rpartition(".")[2].startswith("weight")]


class WeightDecay(Regularizer):
    """L2 weight decay of the actor: L_reg = sum of the squared entries of its weight
    matrices (:func:`decayed_weights`), so J gains lam * sum w^2 and each weight's gradient
    2 lam w.

    The biases are not decayed: a bias shifts a unit rather than scaling its response to
    the input, and decaying the head's biases would pull the action prior towards
    uniform whatever the market does. The term is in J, so Adam/RAdam normalise its
    gradient together with the PPO gradient (the L2 penalty, not AdamW's decoupled
    decay); ``ppo.regularizer.optimizer`` gives it an optimizer of its own.
    """

    def penalty(self, actor: RecurrentNet, mb, out: Outputs) -> torch.Tensor:
        return torch.stack([p.square().sum() for _, p in decayed_weights(actor)]).sum()


class SpectralNorm(Regularizer):
    """Spectral normalisation of the actor LSTM's input weights: after each optimizer
    step, ``weight_ih_l0`` W (4H, F), the four gates' input weights stacked, is rescaled
    to W * (1/lam) / sigma(W) when its largest singular value sigma(W) exceeds 1/lam
    (exact: ``torch.linalg.matrix_norm(W, ord=2)``); a W within the bound is left as it
    is. No penalty term; lam = 0 is no bound.

    The whole matrix, not each gate block: the step-local Jacobian of Eq. 4 is
    dz_t/dx_t = A_t W, with A_t (H, 4H) the gates' slopes at step t, so
    ||dz_t/dx_t||_2 <= ||A_t||_2 * sigma(W), a bound on the very sensitivity Eq. 4
    penalises; bounding each block by 1/lam would allow sigma(W) up to 2/lam. One scale
    keeps the gates' relative input weights (Miyato et al. 2018's rescaling, not a clip of
    each singular value). The recurrent weights ``weight_hh_l0`` are not bounded, and
    the initial weights are not projected before the first optimizer step.
    """

    def __init__(self, config, seed: int, lam: float):
        super().__init__(config, seed, lam)
        _no_penalty_optimizer(config, "spectral_norm")

    @property
    def bound(self) -> float:
        """The largest singular value allowed, 1 / lam (inf for lam = 0)."""
        return 1.0 / self.lam if self.lam > 0 else float("inf")

    @torch.no_grad()
    def after_step(self, actor: RecurrentNet) -> None:
        weight: torch.Tensor = actor.lstm.weight_ih_l0  # type: ignore[assignment]  # torch types nn.LSTM's weights Tensor | Module
        sigma = float(torch.linalg.matrix_norm(weight, ord=2))
        if sigma > self.bound:
            weight.mul_(self.bound / sigma)
