"""Input-sensitivity penalties that shrinking the LSTM output z cannot meet: the step
Jacobian of z normalised by |z| (kind 'normalized_jacobian') and the squared Jacobian of
the policy's log-probabilities (kind 'policy_sensitivity'). docs/regularizers.md states
both formulas and their cost.

Both take step Jacobians: z_t and log pi(.|x_t) as functions of the current input x_t,
the past state h_{t-1}, c_{t-1} at its replayed value. The past is not detached, so the
penalty's gradient reaches the LSTM weights through the gates and through h_{t-1} into the
replay, and the head's weights through log pi. dz_t/dx_t is the closed form of
:mod:`strategies.contractive` (four gate blocks of the input weights with per-unit
coefficients; :func:`step_jacobian`), which costs a few elementwise products where
autograd needs one backward pass per LSTM unit; d log pi/dx_t takes one backward pass per
action of the step-local recomputation (:func:`strategies.regularizers.step_local.step_local`).
The head runs with dropout off (:func:`strategies.regularizers.step_local.log_policy`):
the penalty measures the deterministic policy the rollouts run.
"""

from __future__ import annotations

import torch

from strategies.contractive import lstm_gates
from strategies.networks import RecurrentNet
from strategies.regularizers import Outputs, Regularizer
from strategies.regularizers.step_local import input_jacobian_columns, log_policy, step_local

# The guard of ||z_t|| in the denominator, sqrt(||z_t||^2 + EPS^2): z_t = o * tanh(c_t)
# with o > 0, so ||z_t|| = 0 needs every c_t unit exactly 0 (measure zero); EPS keeps the
# ratio finite there (at most ||J||_F / EPS) and its gradient defined, and at the sizes z
# has in training (||z_t|| of order 0.1-1 over 32 units) changes the ratio by a relative
# EPS^2 / (2 ||z_t||^2), far below float32 resolution.
EPS = 1e-6


class NormalizedJacobian(Regularizer):
    """L_reg = mean over the minibatch's (t, b) of ||dz_t/dx_t||_F / ||z_t||: the step
    Jacobian (H x F) of the actor LSTM's output per unit of output size. Scaling z down
    scales the Jacobian with it, so shrinking z does not lower this penalty (it raises
    it where the Jacobian shrinks slower than z). Units: 1 / feature unit."""

    def penalty(self, actor: RecurrentNet, mb, out: Outputs) -> torch.Tensor:
        jac = step_jacobian(actor, mb, out.z)                       # (T, B, H, F)
        return (frobenius(jac) / (out.z.square().sum(-1) + EPS ** 2).sqrt()).mean()


class PolicySensitivity(Regularizer):
    """L_reg = mean over the minibatch's (t, b) of ||d log pi(.|x_t) / dx_t||_F^2: the
    squared step Jacobian (A x F) of the log-probability vector. It is a property of the
    policy, not of z: a small z with a large head weight pays as much as a large z with a
    small one. Units: 1 / feature unit^2 (log-probabilities are dimensionless)."""

    def penalty(self, actor: RecurrentNet, mb, out: Outputs) -> torch.Tensor:
        local = step_local(actor, mb, out.z)
        logp = log_policy(actor, local.z, mb.pos)                   # (T, B, A)
        jac = input_jacobian_columns(logp, local.x)                 # (T, B, A, F)
        return jac.square().sum((-2, -1)).mean()


def step_jacobian(actor: RecurrentNet, mb, z: torch.Tensor) -> torch.Tensor:
    """dz_t/dx_t, (T, B, H, F), of the actor LSTM on the minibatch ``mb`` whose replay gave
    the outputs ``z`` (T, B, H), the past state at its replayed value: with the gates
    recomputed (:func:`strategies.contractive.lstm_gates`), row h is
    sum_k alpha_k[h] W_k[h, :] over the gate blocks W_k (i, f, g, o) of ``weight_ih``
    (the derivation is in :mod:`strategies.contractive`). Differentiable in the actor's
    weights and, through ``z``, in the replay."""
    p = lstm_gates(actor.lstm, mb.x, z, mb.actor_state, mb.starts)
    i, f, g, o, c_prev = p["i"], p["f"], p["g"], p["o"], p["c_prev"]
    tc = torch.tanh(p["c"])
    dz_dc = o * (1.0 - tc * tc)
    alpha = torch.stack((dz_dc * g * i * (1.0 - i),       # W_i's rows
                         dz_dc * c_prev * f * (1.0 - f),  # W_f
                         dz_dc * i * (1.0 - g * g),       # W_g
                         tc * o * (1.0 - o)), -1)         # W_o; (T, B, H, 4)
    weight = actor.lstm.weight_ih_l0.view(4, z.shape[-1], -1)  # type: ignore[operator]  # torch types nn.LSTM's weights Tensor | Module
    return torch.einsum("tbhk,khf->tbhf", alpha, weight)


def frobenius(jac: torch.Tensor) -> torch.Tensor:
    """||J||_F over the last two dims of ``jac`` (..., K, F); the clamp keeps the sqrt's
    gradient finite where a Jacobian is exactly zero."""
    return jac.square().sum((-2, -1)).clamp_min(1e-20).sqrt()
