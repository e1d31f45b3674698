"""The native backend's parts: the networks, the PPO loss and the contractive loss on the
compiled kernels, each falling back to the reference where a kernel does not apply.
(Its gradient step is :class:`strategies.accel.flat.FlatStep`.)

:class:`NativeRecurrentNet` is a :class:`strategies.networks.RecurrentNet` with the same
modules, parameters and ``state_dict`` (checkpoints move freely between backends); it
replaces only the three overridable parts:

* :meth:`lstm_step` (rollout, no gradient): the C step, its transposed weights cached on
  the module between steps (:func:`strategies.accel.lstm.lstm_step`);
* :meth:`lstm_sequence` (update): the fused C forward/backward over the whole sequence,
  which keeps the gates for the contractive loss (:func:`strategies.accel.lstm.lstm_run`);
* :meth:`head_out`: one C forward/backward for Linear -> activation -> Linear
  (:func:`strategies.accel.mlp_head.fused_head`) when that is all the head does: no
  position encoder and no active dropout.

Wherever a kernel does not apply (another LSTM layout, a dtype or device the kernels do
not take, a head with more in it) the reference module runs: same numbers up to float
rounding, only slower.

See docs/accel.md.
"""

from __future__ import annotations

import torch

from strategies import accel
from strategies import contractive as reference_contractive
from strategies import ppo_loss as reference_loss
from strategies.accel import contractive as accel_contractive
from strategies.accel import lstm as accel_lstm
from strategies.accel import ppo_loss as accel_loss
from strategies.accel.mlp_head import fused_head, fused_head_params, head_parts
from strategies.networks import LSTMState, NetConfig, RecurrentNet


def lstm_supported(lstm: torch.nn.LSTM) -> bool:
    """Whether the fused LSTM kernels take ``lstm`` (single layer, unidirectional,
    time-major, no projections)."""
    return (lstm.num_layers == 1 and not lstm.bidirectional and not lstm.batch_first
            and not lstm.proj_size)


class NativeRecurrentNet(RecurrentNet):
    """:class:`RecurrentNet` on the compiled kernels (see the module docstring)."""

    def __init__(self, config: NetConfig, out_dim: int):
        super().__init__(config, out_dim)
        self._head_parts = head_parts(self)  # a tuple: not registered again as submodules
        self._lstm_ok = lstm_supported(self.lstm)

    def fused_head_params(self) -> tuple | None:
        """See :func:`strategies.accel.mlp_head.fused_head_params`."""
        return fused_head_params(self, self._head_parts) if self._head_parts else None

    def lstm_step(self, x: torch.Tensor, state: LSTMState, start: torch.Tensor | None
                  ) -> LSTMState:
        if self._lstm_ok and not torch.is_grad_enabled() and accel.supports(x, *state):
            return accel_lstm.lstm_step(self.lstm, x, state, start)
        return super().lstm_step(x, state, start)

    def lstm_sequence(self, x: torch.Tensor, state: LSTMState, starts: torch.Tensor
                      ) -> torch.Tensor:
        if self._lstm_ok and accel.supports(x, *state):
            return accel_lstm.lstm_run(self.lstm, x, state, starts)
        return super().lstm_sequence(x, state, starts)

    def head_out(self, z: torch.Tensor, pos: torch.Tensor | None) -> torch.Tensor:
        params = self.fused_head_params()
        if params is not None and accel.supports(z):
            return fused_head(z, *params)
        return super().head_out(z, pos)


def ppo_loss(logits: torch.Tensor, values: torch.Tensor, actions: torch.Tensor,
             logp_old: torch.Tensor, advantages: torch.Tensor, returns: torch.Tensor,
             clip_eps: float, c1: float, c2: float) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`strategies.ppo_loss.ppo_loss` by the one-pass C kernel (loss and gradient
    together) where it takes the tensors, else the reference."""
    if accel.supports(logits, values, logp_old, advantages, returns) \
            and actions.dtype == torch.int64 and len({logits.dtype, values.dtype}) == 1:
        return accel_loss.ppo_loss(logits, values, actions, logp_old, advantages, returns,
                                   clip_eps, c1, c2)
    return reference_loss.ppo_loss(logits, values, actions, logp_old, advantages, returns,
                                   clip_eps, c1, c2)


def contractive_norms(lstm: torch.nn.LSTM, x: torch.Tensor, z: torch.Tensor,
                      state: LSTMState, starts: torch.Tensor) -> torch.Tensor:
    """:func:`strategies.contractive.contractive_norms` by the C kernel, which reuses the
    gates the fused LSTM kept when ``z`` is that LSTM's output on these inputs; else the
    reference (which recomputes them)."""
    run = getattr(z, accel_lstm.RUN_ATTR, None)
    if run is not None and run.matches(lstm, x, state, starts):
        return accel_contractive.contractive_norms(lstm, x, z, state, starts)
    return reference_contractive.contractive_norms(lstm, x, z, state, starts)
