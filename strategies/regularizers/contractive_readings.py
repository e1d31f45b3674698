"""Eq. 4 and its readings (kind 'contractive'): the Jacobian of a target (z * z, z or
log pi) with respect to the input, its norm, how the norms of a minibatch are reduced and
which Jacobian is taken. docs/regularizers.md lists them.

The paper's reading (z * z, Frobenius, mean of per-step norms, current step with the past
state fixed) is the backend's ``contractive_norms`` (:mod:`strategies.contractive`, and
its kernel on the native backend): :func:`strategies.update.minibatch_terms` computes it
there, so this class is called for the paper's reading only when its optimizer is its own
(``ppo.regularizer.optimizer`` 'sgd' or 'adam').
"""

from __future__ import annotations

import torch

from data_pipeline.errors import ConfigError
from strategies.regularizers import Outputs, Regularizer


class ContractiveReading(Regularizer):
    """Eq. 4 in the reading ``config`` names."""

    def __init__(self, config, seed: int, lam: float):
        super().__init__(config, seed, lam)
        if not config.is_paper and config.optimizer == "joint":
            raise ConfigError(f"the reading {config.label} is not built yet")

    def penalty(self, actor, mb, out: Outputs) -> torch.Tensor | None:
        from strategies.contractive import contractive_norms

        return contractive_norms(actor.lstm, mb.x, out.z, mb.actor_state, mb.starts).mean()
