"""A regularizer of your own (docs/regularizers.md, "Baselines and your own regularizer"):
the policy's expected turnover, the mean over the minibatch's steps of

    E_{a ~ pi(. | x_t, delta_{t-1})} |levels[a] - delta_{t-1}|,

how far the policy expects to move the position at each bar. Costs are paid on every
change, and agents trained at the paper's commission trade on most bars; this penalty
asks for fewer changes without saying which. It is differentiable in the logits, so in
the actor's weights.

Train with it (kind 'custom', ``ppo.lam`` its weight), on the shipped config and your
features folder::

    python -m tradelab.cli train --features FEATURES --out runs/turnover \
        --set ppo.regularizer.kind=custom \
        --set ppo.regularizer.function=examples/custom_regularizer.py:expected_turnover \
        --set ppo.regularizer.coef=0.1

or in the run's TOML::

    [ppo.regularizer]
    kind = "custom"
    function = "examples/custom_regularizer.py:expected_turnover"
    coef = 0.1

The function is called on every minibatch of the update as
``expected_turnover(actor, minibatch, outputs)``: the actor network, the minibatch
(``minibatch.pos`` (T, B, 3) the one-hot of the position held before each step) and the
replay's outputs (``outputs.logits`` (T, B, 3), ``outputs.z``, ``outputs.values``). It
returns a 0-d tensor. The paper's env only: three actions, targets (short, flat, long).
"""

from __future__ import annotations

import torch

# action a -> its target position (the default position levels of the env)
LEVELS = (-1.0, 0.0, 1.0)
# the position one-hot's entries -> the position they stand for (flat, long, short)
ONE_HOT = (0.0, 1.0, -1.0)


def expected_turnover(actor, minibatch, outputs) -> torch.Tensor:
    """Mean expected |position change| per step under the policy (0-d tensor)."""
    logits = outputs.logits
    if minibatch.pos is None or logits.shape[-1] != len(LEVELS):
        raise ValueError("expected_turnover needs the paper's env: three actions and the "
                         "position one-hot")
    probs = torch.softmax(logits, dim=-1)                              # (T, B, 3)
    held = minibatch.pos @ torch.tensor(ONE_HOT, dtype=logits.dtype)   # (T, B)
    change = (torch.tensor(LEVELS, dtype=logits.dtype) - held[..., None]).abs()
    return (probs * change).sum(dim=-1).mean()
