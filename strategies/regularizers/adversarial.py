"""An SA-PPO-style smoothness penalty (Zhang et al. 2020, "Robust Deep Reinforcement
Learning against Adversarial Perturbations on State Observations"): the KL divergence
between the policy on the minibatch's inputs and on inputs moved within an l_inf ball
(kind 'sa_ppo'). docs/regularizers.md states the formula, its cost, and where it differs
from the SA-PPO paper.

The perturbation delta (T, B, F) covers the whole minibatch: it starts uniform in the
ball of radius sigma (``ppo.regularizer.sigma``, feature units), drawn from the
regularizer's own generator, and takes ``ppo.regularizer.pgd_steps`` projected
signed-gradient ascent steps on the minibatch's mean KL, each of size
:data:`STEP_SCALE` * sigma / pgd_steps. Both sides run with dropout off
(:func:`strategies.regularizers.dropout_off`): the deterministic policy, so that delta = 0
gives KL = 0.
"""

from __future__ import annotations

import torch

from strategies.networks import RecurrentNet
from strategies.regularizers import Outputs, Regularizer, deterministic_replay
from strategies.regularizers.step_local import log_policy

# The PGD step is STEP_SCALE * sigma / pgd_steps (Madry et al. 2018's rule): the steps
# together can cross the ball 1.25 times, so the search reaches any corner from any
# random start, and can come back from a step that overshot.
STEP_SCALE = 2.5


def kl(logp: torch.Tensor, logq: torch.Tensor) -> torch.Tensor:
    """KL(p || q) = sum_a p_a (log p_a - log q_a) of log-probabilities (..., A);
    returns (...)."""
    return (logp.exp() * (logp - logq)).sum(-1)


class SmoothPolicyKL(Regularizer):
    """L_reg = mean over the minibatch's (t, b) of KL(pi(.|x_t) || pi(.|x_t + delta_t)),
    delta from :meth:`perturbation` and then held fixed (detached): the gradient of
    L_reg flows through both distributions, the clean one and the perturbed one.
    In nats."""

    def penalty(self, actor: RecurrentNet, mb, out: Outputs) -> torch.Tensor:
        delta = self.perturbation(actor, mb, out)
        return self.divergence(actor, mb, out, delta)

    def divergence(self, actor: RecurrentNet, mb, out: Outputs, delta: torch.Tensor
                   ) -> torch.Tensor:
        """The mean KL(pi(x) || pi(x + delta)) at a given ``delta`` (T, B, F),
        differentiable in the actor's weights."""
        logp = log_policy(actor, out.z, mb.pos)
        logits, _ = deterministic_replay(actor, mb.x + delta, mb)
        return kl(logp, torch.log_softmax(logits, -1)).mean()

    def perturbation(self, actor: RecurrentNet, mb, out: Outputs) -> torch.Tensor:
        """delta (T, B, F), detached, with |delta|_inf <= sigma: a uniform draw from the
        ball, then ``pgd_steps`` steps delta <- clip(delta + step * sign(d KL / d delta),
        -sigma, sigma). The search differentiates in delta only (the actor's ``.grad``
        is not touched)."""
        sigma, steps = self.config.sigma, self.config.pgd_steps
        delta = (2 * torch.rand(mb.x.shape, generator=self.generator, dtype=mb.x.dtype)
                 - 1) * sigma
        if steps == 0:
            return delta
        step = STEP_SCALE * sigma / steps
        with torch.no_grad():
            logp = log_policy(actor, out.z, mb.pos)
        for _ in range(steps):
            delta.requires_grad_(True)
            logits, _ = deterministic_replay(actor, mb.x.detach() + delta, mb)
            value = kl(logp, torch.log_softmax(logits, -1)).mean()
            (grad,) = torch.autograd.grad(value, delta)
            delta = (delta.detach() + step * grad.sign()).clamp(-sigma, sigma)
        return delta.detach()
