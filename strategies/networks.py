"""Recurrent actor and critic networks (paper section II-B, III-A-2, III-B-2).

One configurable builder makes both the trading networks and the CartPole networks:

* trading: LSTM(F features -> 32) and a linear position encoder (3-way one-hot -> 10),
  concatenated -> Linear(42 -> 32) -> SiLU -> Dropout(0.2) -> Dropout(0.2) -> Linear(32 -> out).
  The paper's "base MLP with 0.2 dropout, followed by the final linear heads with dropout
  0.2" is read literally: one dropout after the MLP activation and one on the head's input.
* CartPole: LSTM(4 -> 64) -> Linear(64 -> 64) -> ReLU -> Linear(64 -> out), no dropout.

``out`` is the number of actions (actor: logits) or 1 (critic: value). Actor and critic are
two separate :class:`RecurrentNet` objects: no shared weights. The input size F comes from
the env's observation space (:meth:`NetConfig.for_inputs`).

Dropout is active only in ``train()`` mode: the PPO update runs the networks in train mode,
rollouts and evaluation in ``eval()`` mode (deterministic forward passes).

Shapes: sequences are time-major, ``x`` (T, B, F), ``pos`` (T, B, P), LSTM states (B, H).

This module is the reference: plain ``nn.LSTM`` and ``nn.Linear``, autograd for the
gradients. :mod:`strategies.accel` subclasses :class:`RecurrentNet` to run the same
parameters through compiled kernels (same numbers up to float rounding).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import numpy as np
import torch
from torch import nn

from data_pipeline.errors import ConfigError, check_at_least, check_field_types
from strategies.sizes import check_network

LSTMState = tuple[torch.Tensor, torch.Tensor]

ACTIVATIONS = {"silu": nn.SiLU, "relu": nn.ReLU, "tanh": nn.Tanh}


@dataclass(frozen=True)
class NetConfig:
    """Architecture of one recurrent network (actor or critic).

    Attributes:
        obs_dim: size of the feature vector fed to the LSTM; None (the default): taken
            from the env's observation space when the networks are built.
        lstm_hidden: LSTM units (32 trading, 64 CartPole).
        pos_dim: size of the position one-hot (3), 0 for no position input.
        pos_hidden: units of the linear position encoder (10), unused when ``pos_dim == 0``.
        mlp_hidden: units of the base MLP layer.
        activation: 'silu', 'relu' or 'tanh'.
        mlp_dropout: dropout after the MLP activation.
        head_dropout: dropout on the head's input.
    """

    obs_dim: int | None = None
    lstm_hidden: int = 32
    pos_dim: int = 3
    pos_hidden: int = 10
    mlp_hidden: int = 32
    activation: str = "silu"
    mlp_dropout: float = 0.2
    head_dropout: float = 0.2

    def __post_init__(self) -> None:
        check_field_types(self, "network")  # wrong types and NaN/inf name the key
        if self.activation not in ACTIVATIONS:
            raise ConfigError(f"network activation {self.activation!r} unknown: use "
                              f"{', '.join(ACTIVATIONS)}")
        check_at_least(self, "network", 1, "obs_dim", "lstm_hidden", "mlp_hidden")
        check_at_least(self, "network", 0, "pos_dim", "pos_hidden")
        for name in ("mlp_dropout", "head_dropout"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ConfigError(f"network {name} must be in [0, 1), got "
                                  f"{getattr(self, name)}")

    @classmethod
    def trading(cls) -> NetConfig:
        """The paper's trading network (III-A-2)."""
        return cls()

    @classmethod
    def cartpole(cls, obs_dim: int | None = None) -> NetConfig:
        """The paper's CartPole network (III-B-2)."""
        return cls(obs_dim=obs_dim, lstm_hidden=64, pos_dim=0, pos_hidden=0, mlp_hidden=64,
                   activation="relu", mlp_dropout=0.0, head_dropout=0.0)

    def for_inputs(self, obs_dim: int, pos_dim: int) -> NetConfig:
        """This config with the input sizes of an env (``obs_dim`` features, a position
        one-hot of ``pos_dim``, 0 for none); an explicit ``obs_dim`` must agree."""
        if self.obs_dim is not None and self.obs_dim != obs_dim:
            raise ConfigError(f"network.obs_dim = {self.obs_dim} but the env's observations "
                              f"have {obs_dim} features (leave obs_dim out to take it from "
                              "the env)")
        pos_hidden = self.pos_hidden if pos_dim > 0 else 0
        return replace(self, obs_dim=obs_dim, pos_dim=pos_dim, pos_hidden=pos_hidden)

    def to_dict(self) -> dict:
        return asdict(self)


class SeededDropout(nn.Dropout):
    """Dropout whose masks come from a numpy ``Generator`` when one is attached
    (``module.rng = np.random.default_rng(...)``, done by the PPO trainer), else from
    torch's global RNG like ``nn.Dropout``.

    Why: the masks then have a seedable generator of their own (its state is one small
    dict to checkpoint, so a resumed run draws the same masks), and numpy's PCG64 draws
    them several times faster than torch's CPU ``bernoulli_``. Keep probability 1 - p.
    """

    rng = None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.p == 0.0:
            return x
        if self.rng is None:
            return super().forward(x)
        keep = self.rng.random(tuple(x.shape), dtype=np.float32) >= self.p
        return x * torch.from_numpy(keep).to(x.dtype) * (1.0 / (1.0 - self.p))


class RecurrentNet(nn.Module):
    """LSTM over the features (+ optional linear position encoder) -> MLP -> linear head.

    :meth:`forward_step` is the rollout path (one step, all envs); :meth:`forward_sequence`
    replays whole (T, B) sequences with episode-start resets in one LSTM call (the update
    path). Both go through three overridable parts, :meth:`lstm_step`,
    :meth:`lstm_sequence` and :meth:`head_out`, which is all an accelerated subclass replaces.
    """

    def __init__(self, config: NetConfig, out_dim: int):
        super().__init__()
        if config.obs_dim is None:
            raise ConfigError("NetConfig.obs_dim is unset: build the networks with "
                              "config.for_inputs(obs_dim, pos_dim) (RecurrentPPO does)")
        # lstm_hidden=10**8 is one line naming it, not an allocation traceback
        check_network(config, out_dim)
        self.config = config
        self.out_dim = out_dim
        self.lstm = nn.LSTM(config.obs_dim, config.lstm_hidden)
        width = config.lstm_hidden
        if config.pos_dim > 0:
            self.pos_encoder: nn.Linear | None = nn.Linear(config.pos_dim, config.pos_hidden)
            width += config.pos_hidden
        else:
            self.pos_encoder = None
        self.mlp = nn.Sequential(
            nn.Linear(width, config.mlp_hidden), ACTIVATIONS[config.activation](),
            SeededDropout(config.mlp_dropout),
        )
        self.head = nn.Sequential(SeededDropout(config.head_dropout),
                                  nn.Linear(config.mlp_hidden, out_dim))

    def set_dropout_rng(self, rng) -> None:
        """Draw this network's dropout masks from ``rng`` (a numpy Generator; None:
        torch's global RNG)."""
        for m in self.modules():
            if isinstance(m, SeededDropout):
                m.rng = rng

    @property
    def hidden_size(self) -> int:
        return self.config.lstm_hidden

    def initial_state(self, batch: int) -> LSTMState:
        """Zero LSTM state (h, c), each (batch, H)."""
        z = torch.zeros(batch, self.config.lstm_hidden)
        return z, z.clone()

    # ------------------------------------------------------------ the three parts
    def lstm_step(self, x: torch.Tensor, state: LSTMState, start: torch.Tensor | None
                  ) -> LSTMState:
        """The LSTM's new state (h, c) after one step; h is its output. See
        :func:`lstm_step`."""
        return lstm_step(self.lstm, x, state, start)

    def lstm_sequence(self, x: torch.Tensor, state: LSTMState, starts: torch.Tensor
                      ) -> torch.Tensor:
        """The LSTM's outputs z (T, B, H) over a sequence. See :func:`lstm_sequence`."""
        return lstm_sequence(self.lstm, x, state, starts)

    def head_out(self, z: torch.Tensor, pos: torch.Tensor | None) -> torch.Tensor:
        """Head output (..., out) for LSTM outputs ``z`` (..., H) and the position one-hot
        ``pos`` (..., P) (None when the network has no position input)."""
        if self.pos_encoder is not None:
            if pos is None:
                raise ValueError("this network needs the position one-hot input")
            z = torch.cat([z, self.pos_encoder(pos)], dim=-1)
        return self.head(self.mlp(z))

    # ------------------------------------------------------------ the two paths
    def forward_step(self, x: torch.Tensor, pos: torch.Tensor | None, state: LSTMState,
                     start: torch.Tensor | None = None
                     ) -> tuple[torch.Tensor, torch.Tensor, LSTMState]:
        """One step for a batch of envs.

        Args:
            x: (B, F) features; pos: (B, P) position one-hot or None.
            state: (h, c) each (B, H), the state after the previous step.
            start: (B,) bool, True where ``x`` is an episode's first observation (the state
                is zeroed there first); None: no starts.
        Returns: head output (B, out), LSTM output z (B, H), new state (h, c).
        """
        h, c = self.lstm_step(x, state, start)
        return self.head_out(h, pos), h, (h, c)

    def forward_sequence(self, x: torch.Tensor, pos: torch.Tensor | None, state: LSTMState,
                         starts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Replay sequences through the network from their stored starting states.

        Args:
            x: (T, B, F); pos: (T, B, P) or None; state: (h0, c0) each (B, H), the state
                before step 0; starts: (T, B) bool, state reset to zero before step t.
        Returns: head output (T, B, out) and LSTM outputs z (T, B, H).
        """
        z = self.lstm_sequence(x, state, starts)
        return self.head_out(z, pos), z


def lstm_step(lstm: nn.LSTM, x: torch.Tensor, state: LSTMState, start: torch.Tensor | None
              ) -> LSTMState:
    """One step of ``lstm`` for a batch: x (B, F), state (h, c) each (B, H), start (B,) bool
    (the state is zeroed first where True) or None. Returns the new (h, c)."""
    h, c = state
    if start is not None:
        keep = (~start).to(h.dtype)[:, None]
        h, c = h * keep, c * keep
    _, (h, c) = lstm(x[None], (h[None], c[None]))
    return h[0], c[0]


@dataclass
class Segments:
    """How the columns of a (T, B) sequence split into episode segments at their resets,
    laid out as the columns of a padded (L, S) grid (L the longest segment).

    Attributes:
        src: (L, S) long, the flat (T*B) index of each grid cell (padding -> 0).
        dst: (T*B,) long, the flat (L*S) grid index of each sequence cell.
        col: (S,) long, the env column of each segment.
        carry: (S,) bool, the segment is a column's first and starts without a reset, so
            it continues from the stored state (all others start from zero).
    """

    src: torch.Tensor
    dst: torch.Tensor
    col: torch.Tensor
    carry: torch.Tensor


def segment_plan(starts: torch.Tensor) -> Segments:
    """Split each column of ``starts`` (T, B) at its True entries (t > 0) into segments.

    Vectorised: segment ids are a cumulative sum over the column-major reset flags."""
    t_len, b = starts.shape
    first = starts.clone()
    first[0] = True                              # every column starts a segment at t = 0
    flat = first.T.reshape(-1)                   # (B*T,) column-major
    seg_id = torch.cumsum(flat.long(), 0) - 1    # (B*T,) segment of each cell
    seg_start = torch.nonzero(flat).squeeze(1)   # (S,) column-major cell of each segment start
    n = seg_start.numel()
    offset = torch.arange(b * t_len) - seg_start[seg_id]  # step within its segment
    longest = int(torch.bincount(seg_id, minlength=n).max())
    cell = torch.arange(b * t_len)
    tb_index = (cell % t_len) * b + cell // t_len  # column-major cell -> (T, B) flat index
    grid = offset * n + seg_id                   # its cell in the (L, S) grid
    src = torch.zeros(longest * n, dtype=torch.long)
    src[grid] = tb_index
    dst = torch.empty(b * t_len, dtype=torch.long)
    dst[tb_index] = grid
    col = seg_start // t_len
    carry = (seg_start % t_len == 0) & ~starts[0][col]
    return Segments(src.view(longest, n), dst, col, carry)


def lstm_sequence(lstm: nn.LSTM, x: torch.Tensor, state: LSTMState, starts: torch.Tensor
                  ) -> torch.Tensor:
    """Outputs (T, B, H) of ``lstm`` over ``x`` (T, B, F) from ``state`` (h0, c0) each
    (B, H), with the state zeroed before every step where ``starts`` (T, B) is True.

    No Python loop over time and no packed sequences (packing makes ``nn.LSTM`` on a CPU
    several times slower): without resets after t = 0 it is one plain call; otherwise
    every episode segment becomes one column of a padded (L, S) batch with its own initial
    state (the stored one for a column's first segment, zero for the others) and the whole
    batch is ONE ``nn.LSTM`` call. Padding sits after each segment's last step, so the
    LSTM being causal, it never reaches a real output; the outputs are gathered back to
    the (T, B) grid.
    """
    h0, c0 = state
    t_len, b, n_in = x.shape
    if not bool(starts[1:].any()):
        keep = (~starts[0]).to(x.dtype)[:, None]
        z, _ = lstm(x, ((h0 * keep)[None], (c0 * keep)[None]))
        return z
    seg = segment_plan(starts)
    keep = seg.carry.to(x.dtype)[:, None]
    xs = x.reshape(t_len * b, n_in)[seg.src]     # (L, S, F)
    z, _ = lstm(xs, ((h0[seg.col] * keep)[None], (c0[seg.col] * keep)[None]))
    hidden = z.shape[-1]
    return z.reshape(-1, hidden)[seg.dst].view(t_len, b, hidden)


def build_actor_critic(config: NetConfig, n_actions: int,
                       net_class: type[RecurrentNet] = RecurrentNet
                       ) -> tuple[RecurrentNet, RecurrentNet]:
    """Separate actor (``n_actions`` logits) and critic (1 value) with the same
    architecture; ``net_class`` is :class:`RecurrentNet` or an accelerated subclass."""
    return net_class(config, n_actions), net_class(config, 1)
