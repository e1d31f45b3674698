"""P recurrent networks of one architecture as stacked weights and batched matmuls.

:class:`StackedNet` holds the parameters of P :class:`strategies.networks.RecurrentNet`
objects (same :class:`~strategies.networks.NetConfig`, same output size) stacked along a
leading population axis, and computes what each of them computes, all P at once:

* one step: ``x`` (P, B, F), ``pos`` (P, B, Q), state (h, c) each (P, B, H);
* a sequence: ``x`` (P, T, B, F), ``pos`` (P, T, B, Q), ``starts`` (P, T, B) bool.

Member p sees exactly the shapes a network alone sees (the slice ``[p]``), so the
reference functions of the tree (:func:`strategies.ppo_loss.ppo_loss`,
:func:`strategies.contractive.contractive_norms`) run per member under ``torch.func.vmap``.

Each linear layer is one ``torch.baddbmm`` over the population (member p's inputs times
member p's weights); the LSTM's input projection is one baddbmm over all T steps and its
recurrence one baddbmm per step, with PyTorch's gate order (i, f, g, o) and state reset
where ``starts`` is True, as ``nn.LSTM`` does. Autograd derives the backward. The numbers
equal the members' own networks' to float32 rounding (tests/test_population.py).

Dropout masks are drawn per member from member p's numpy generator, in the order and shape
a network alone draws them (:class:`strategies.networks.SeededDropout`), so a member's
masks are the ones it would have drawn trained alone.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from data_pipeline.errors import ConfigError
from strategies.networks import ACTIVATIONS, LSTMState, RecurrentNet

# The parameters of a RecurrentNet in its state_dict order (= its parameters() order).
LSTM_KEYS = ("lstm.weight_ih_l0", "lstm.weight_hh_l0", "lstm.bias_ih_l0", "lstm.bias_hh_l0")
POS_KEYS = ("pos_encoder.weight", "pos_encoder.bias")
MLP_KEYS = ("mlp.0.weight", "mlp.0.bias")
HEAD_KEYS = ("head.1.weight", "head.1.bias")


def _linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """Member p's ``x[p] @ weight[p].T + bias[p]`` for all p: x (P, ..., I), weight (P, O, I),
    bias (P, O) -> (P, ..., O), one baddbmm."""
    lead = x.shape[:-1]
    flat = x.reshape(x.shape[0], -1, x.shape[-1])
    out = torch.baddbmm(bias[:, None, :], flat, weight.transpose(1, 2))
    return out.view(*lead, weight.shape[1])


class StackedNet:
    """P :class:`RecurrentNet` of one architecture as one batched network (see the module
    docstring).

    Args:
        nets: the members, each a plain :class:`RecurrentNet` (not a subclass: a subclass
            may compute something else) with the same config and output size.
        device: where the stacked weights live ('cpu', 'cuda', a torch.device).
    """

    def __init__(self, nets: Sequence[RecurrentNet], device: str | torch.device = "cpu"):
        if not nets:
            raise ValueError("a population needs at least one member")
        first = nets[0]
        for net in nets:
            if type(net) is not RecurrentNet and not _is_native_net(net):
                raise ConfigError(f"population training runs the stock network only; "
                                  f"{type(net).__name__} is a subclass of RecurrentNet "
                                  "(train it with --no-population)")
            if net.config != first.config or net.out_dim != first.out_dim:
                raise ConfigError("population members must share one network shape: "
                                  f"{net.config} (out {net.out_dim}) vs {first.config} "
                                  f"(out {first.out_dim})")
        self.config, self.out_dim, self.size = first.config, first.out_dim, len(nets)
        self.keys = tuple(first.state_dict())
        states = [net.state_dict() for net in nets]
        self.params: dict[str, torch.Tensor] = {
            k: torch.stack([s[k].detach() for s in states]).to(device).requires_grad_()
            for k in self.keys}
        self.activation = ACTIVATIONS[self.config.activation]()
        self.training = False
        self.dropout_rngs: list[np.random.Generator] | None = None

    # ------------------------------------------------------------ bookkeeping
    @property
    def device(self) -> torch.device:
        return self.params[self.keys[0]].device

    @property
    def hidden_size(self) -> int:
        return self.config.lstm_hidden

    def parameters(self) -> list[torch.Tensor]:
        """The stacked parameters (P, ...) in a member's ``parameters()`` order."""
        return [self.params[k] for k in self.keys]

    def train(self, mode: bool = True) -> StackedNet:
        self.training = mode
        return self

    def eval(self) -> StackedNet:
        return self.train(False)

    def member_state_dict(self, p: int) -> dict[str, torch.Tensor]:
        """Member p's ``state_dict`` (CPU copies, the keys of :class:`RecurrentNet`)."""
        return {k: self.params[k][p].detach().cpu().clone() for k in self.keys}

    def copy_from(self, nets: Sequence[RecurrentNet]) -> None:
        """Set every member's weights from its network (the networks' updates are the
        truth, e.g. when each member's own backend runs its update)."""
        with torch.no_grad():
            for k in self.keys:
                self.params[k].copy_(torch.stack([net.state_dict()[k] for net in nets]))

    def load_member_state_dict(self, p: int, state: dict[str, torch.Tensor]) -> None:
        """Set member p's weights from a :class:`RecurrentNet` ``state_dict``."""
        with torch.no_grad():
            for k in self.keys:
                self.params[k][p].copy_(state[k])

    def member(self, p: int) -> RecurrentNet:
        """Member p as a :class:`RecurrentNet` of its own (a copy of its weights)."""
        net = RecurrentNet(self.config, self.out_dim)
        net.load_state_dict(self.member_state_dict(p))
        return net

    def initial_state(self, batch: int) -> LSTMState:
        """Zero LSTM state (h, c), each (P, batch, H)."""
        z = torch.zeros(self.size, batch, self.config.lstm_hidden, device=self.device)
        return z, z.clone()

    # ------------------------------------------------------------ the three parts
    def lstm_step(self, x: torch.Tensor, state: LSTMState, start: torch.Tensor | None
                  ) -> LSTMState:
        """New (h, c) each (P, B, H) after one step of ``x`` (P, B, F); ``start`` (P, B) bool
        zeroes the state first where True (None: no starts)."""
        w = self.params
        h, c = state
        if start is not None:
            keep = (~start).to(h.dtype)[..., None]
            h, c = h * keep, c * keep
        gates = _linear(x, w[LSTM_KEYS[0]], w[LSTM_KEYS[2]] + w[LSTM_KEYS[3]])
        return _cell(torch.baddbmm(gates, h, w[LSTM_KEYS[1]].transpose(1, 2)), c)

    def lstm_sequence(self, x: torch.Tensor, state: LSTMState, starts: torch.Tensor
                      ) -> torch.Tensor:
        """Outputs z (P, T, B, H) over ``x`` (P, T, B, F) from ``state`` (h0, c0) each
        (P, B, H), the state zeroed before step t where ``starts[:, t]`` is True: the input
        projection of all steps in one baddbmm, then one baddbmm per step."""
        w = self.params
        h, c = state
        t_len = x.shape[1]
        projected = _linear(x, w[LSTM_KEYS[0]], w[LSTM_KEYS[2]] + w[LSTM_KEYS[3]])
        w_hh = w[LSTM_KEYS[1]].transpose(1, 2)
        keep = (~starts).to(x.dtype)[..., None]          # (P, T, B, 1)
        resets = starts.any(dim=2).any(dim=0).tolist()   # (T,) any reset before step t
        # unbind, not projected[:, t]: the backward of T slices would add T full-size
        # gradients; that of one unbind stacks the T step gradients once.
        steps = projected.unbind(1)
        outs = []
        for t in range(t_len):
            if resets[t]:
                h, c = h * keep[:, t], c * keep[:, t]
            h, c = _cell(torch.baddbmm(steps[t], h, w_hh), c)
            outs.append(h)
        return torch.stack(outs, dim=1)

    def head_out(self, z: torch.Tensor, pos: torch.Tensor | None) -> torch.Tensor:
        """Head output (P, ..., out) for LSTM outputs ``z`` (P, ..., H) and the position
        one-hot ``pos`` (P, ..., Q) (None when the network has no position input)."""
        w = self.params
        if self.config.pos_dim > 0:
            if pos is None:
                raise ValueError("this network needs the position one-hot input")
            z = torch.cat([z, _linear(pos, w[POS_KEYS[0]], w[POS_KEYS[1]])], dim=-1)
        hidden = self.activation(_linear(z, w[MLP_KEYS[0]], w[MLP_KEYS[1]]))
        hidden = self._dropout(hidden, self.config.mlp_dropout)
        hidden = self._dropout(hidden, self.config.head_dropout)
        return _linear(hidden, w[HEAD_KEYS[0]], w[HEAD_KEYS[1]])

    def _dropout(self, x: torch.Tensor, p: float) -> torch.Tensor:
        """Dropout with member p's mask from member p's generator, of the shape a member
        alone draws (``x[p]``'s); torch's RNG when no generators are attached."""
        if not self.training or p == 0.0:
            return x
        if self.dropout_rngs is None:
            return torch.nn.functional.dropout(x, p, training=True)
        shape = tuple(x.shape[1:])
        keep = np.stack([rng.random(shape, dtype=np.float32) >= p
                         for rng in self.dropout_rngs])
        mask = torch.from_numpy(keep).to(device=x.device, dtype=x.dtype)
        return x * mask * (1.0 / (1.0 - p))

    # ------------------------------------------------------------ the two paths
    def forward_step(self, x: torch.Tensor, pos: torch.Tensor | None, state: LSTMState,
                     start: torch.Tensor | None = None
                     ) -> tuple[torch.Tensor, torch.Tensor, LSTMState]:
        """One step of every member: head output (P, B, out), z (P, B, H), new state."""
        h, c = self.lstm_step(x, state, start)
        return self.head_out(h, pos), h, (h, c)

    def forward_sequence(self, x: torch.Tensor, pos: torch.Tensor | None, state: LSTMState,
                         starts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Replay sequences: head output (P, T, B, out) and z (P, T, B, H)."""
        z = self.lstm_sequence(x, state, starts)
        return self.head_out(z, pos), z


def _cell(gates: torch.Tensor, c: torch.Tensor) -> LSTMState:
    """The LSTM cell update from the gates' pre-activations (..., 4H) in PyTorch's order
    (i, f, g, o) and the previous cell state c: c' = f c + i g, h' = o tanh(c')."""
    i, f, g, o = gates.chunk(4, dim=-1)
    c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
    return torch.sigmoid(o) * torch.tanh(c), c


def _is_native_net(net) -> bool:
    """The native backend's network class: the same parameters and numbers as
    :class:`RecurrentNet` (only faster kernels), so its members stack as well."""
    try:
        from strategies.accel.native import NativeRecurrentNet
    except ImportError:
        return False
    return type(net) is NativeRecurrentNet
