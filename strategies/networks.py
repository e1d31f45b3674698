"""Recurrent actor and critic networks (paper section II-B, III-A-2, III-B-2).

One configurable builder makes both the trading networks and the CartPole networks:

* trading: LSTM(3 features -> 32) and a linear position encoder (3-way one-hot -> 10),
  concatenated -> Linear(42 -> 32) -> SiLU -> Dropout(0.2) -> Dropout(0.2) -> Linear(32 -> out).
  The paper's "base MLP with 0.2 dropout, followed by the final linear heads with dropout
  0.2" is read literally: one dropout after the MLP activation and one on the head's input.
* CartPole: LSTM(4 -> 64) -> Linear(64 -> 64) -> ReLU -> Linear(64 -> out), no dropout.

``out`` is the number of actions (actor: logits) or 1 (critic: value). Actor and critic are
two separate :class:`RecurrentNet` objects: no shared weights.

Dropout is active only in ``train()`` mode: the PPO update runs the networks in train mode,
rollouts and evaluation in ``eval()`` mode (deterministic forward passes).

Shapes: sequences are time-major, ``x`` (T, B, F), ``pos`` (T, B, P), LSTM states (B, H).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn
from torch.nn.utils.rnn import pack_padded_sequence, pad_packed_sequence

from strategies import lstm_kernel
from strategies.mlp_head import ACTIVATIONS as _FUSED_ACTIVATIONS
from strategies.mlp_head import fused_head


@dataclass(frozen=True)
class NetConfig:
    """Architecture of one recurrent network (actor or critic).

    Attributes:
        obs_dim: size of the feature vector fed to the LSTM (3 trading features, 4 CartPole).
        lstm_hidden: LSTM units (32 trading, 64 CartPole).
        pos_dim: size of the position one-hot (3), 0 for no position input.
        pos_hidden: units of the linear position encoder (10), unused when ``pos_dim == 0``.
        mlp_hidden: units of the base MLP layer.
        activation: 'silu' or 'relu'.
        mlp_dropout: dropout after the MLP activation.
        head_dropout: dropout on the head's input.
    """

    obs_dim: int = 3
    lstm_hidden: int = 32
    pos_dim: int = 3
    pos_hidden: int = 10
    mlp_hidden: int = 32
    activation: str = "silu"
    mlp_dropout: float = 0.2
    head_dropout: float = 0.2

    def __post_init__(self) -> None:
        if self.activation not in _ACTIVATIONS:
            raise ValueError(f"network activation {self.activation!r} unknown: use "
                             f"{', '.join(_ACTIVATIONS)}")
        for name in ("obs_dim", "lstm_hidden", "mlp_hidden"):
            if getattr(self, name) < 1:
                raise ValueError(f"network {name} must be >= 1, got {getattr(self, name)}")
        for name in ("mlp_dropout", "head_dropout"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ValueError(f"network {name} must be in [0, 1), got {getattr(self, name)}")

    @classmethod
    def trading(cls) -> NetConfig:
        """The paper's trading network (III-A-2)."""
        return cls()

    @classmethod
    def cartpole(cls, obs_dim: int = 4) -> NetConfig:
        """The paper's CartPole network (III-B-2)."""
        return cls(obs_dim=obs_dim, lstm_hidden=64, pos_dim=0, pos_hidden=0, mlp_hidden=64,
                   activation="relu", mlp_dropout=0.0, head_dropout=0.0)

    def to_dict(self) -> dict:
        return asdict(self)


_ACTIVATIONS = {"silu": nn.SiLU, "relu": nn.ReLU, "tanh": nn.Tanh}


class SeededDropout(nn.Dropout):
    """Dropout whose masks come from a numpy ``Generator`` when one is attached
    (``module.rng = np.random.default_rng(...)``, done by the PPO trainer), else from
    torch's global RNG like ``nn.Dropout``.

    Why: on a CPU, torch's ``bernoulli_`` is the single most expensive op of a PPO update
    (measured ~25% of it); numpy's PCG64 draws the same-distribution masks ~4x faster, and
    its state is one small dict to checkpoint. Keep probability is exactly 1 - p.
    """

    rng = None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.p == 0.0:
            return x
        if self.rng is None:
            return super().forward(x)
        keep = self.rng.random(tuple(x.shape), dtype=np.float32) >= self.p
        return x * torch.from_numpy(keep).to(x.dtype) * (1.0 / (1.0 - self.p))

LSTMState = tuple[torch.Tensor, torch.Tensor]


class RecurrentNet(nn.Module):
    """LSTM over the features (+ optional linear position encoder) -> MLP -> linear head.

    ``forward_step`` is the rollout path (one step, all envs; the C step of
    :mod:`strategies.lstm_kernel` without autograd, else ``nn.LSTM``); ``forward_sequence``
    replays whole sequences with episode-start resets in one LSTM call (the update path).
    """

    def __init__(self, config: NetConfig, out_dim: int):
        super().__init__()
        self.config = config
        self.out_dim = out_dim
        self.lstm = nn.LSTM(config.obs_dim, config.lstm_hidden)
        width = config.lstm_hidden
        if config.pos_dim > 0:
            self.pos_encoder = nn.Linear(config.pos_dim, config.pos_hidden)
            width += config.pos_hidden
        else:
            self.pos_encoder = None
        self.mlp = nn.Sequential(
            nn.Linear(width, config.mlp_hidden), _ACTIVATIONS[config.activation](),
            SeededDropout(config.mlp_dropout),
        )
        self.head = nn.Sequential(SeededDropout(config.head_dropout),
                                  nn.Linear(config.mlp_hidden, out_dim))
        # The fused head's parts (a tuple: not registered again as submodules), or None
        # where the head has more in it than Linear -> activation -> Linear.
        act = _FUSED_ACTIVATIONS.get(type(self.mlp[1]))
        self._fused = (None if self.pos_encoder is not None or act is None else
                       (self.mlp[0], act, self.mlp[2], self.head[0], self.head[1]))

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

    def fused_head_params(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor,
                                         torch.Tensor, str] | None:
        """(w1, b1, w2, b2, activation name) when the head is, in the current mode, just
        Linear -> activation -> Linear (no position encoder, both dropouts inactive, plain
        parameters): what :mod:`strategies.mlp_head` computes; else None."""
        fused = self._fused
        if fused is None:
            return None
        lin1, act, drop1, drop2, lin2 = fused
        if (drop1.training and drop1.p > 0) or (drop2.training and drop2.p > 0):
            return None
        # Straight from _parameters: Module.__getattr__ costs ~0.5 us a lookup, a fifth of
        # the rollout step's C head call (parametrized weights, which live elsewhere, take
        # the module path).
        p1, p2 = lin1._parameters, lin2._parameters
        w1, b1, w2, b2 = p1.get("weight"), p1.get("bias"), p2.get("weight"), p2.get("bias")
        if w1 is None or b1 is None or w2 is None or b2 is None:
            return None
        return w1, b1, w2, b2, act

    def _head(self, z: torch.Tensor, pos: torch.Tensor | None) -> torch.Tensor:
        """Head output (..., out) for LSTM outputs ``z`` (..., H) and ``pos`` (..., P).

        One fused autograd node (:mod:`strategies.mlp_head`) when the head is just
        Linear -> activation -> Linear (no position encoder, both dropouts inactive), else
        the modules."""
        fused = self.fused_head_params()
        if fused is not None:
            return fused_head(z, *fused)
        if self.pos_encoder is not None:
            if pos is None:
                raise ValueError("this network needs the position one-hot input")
            z = torch.cat([z, self.pos_encoder(pos)], dim=-1)
        return self.head(self.mlp(z))

    def forward_step(self, x: torch.Tensor, pos: torch.Tensor | None, state: LSTMState,
                     start: torch.Tensor | None = None
                     ) -> tuple[torch.Tensor, torch.Tensor, LSTMState]:
        """One step for a batch of envs.

        Args:
            x: (B, F) features; pos: (B, P) position one-hot or None.
            state: (h, c) each (B, H), the state after the previous step.
            start: (B,) bool, True where ``x`` is an episode's first observation (the state
                is zeroed there first).
        Returns: head output (B, out), LSTM output z (B, H), new state.
        """
        h, c = state
        if not torch.is_grad_enabled() and lstm_kernel.available(x):
            # The rollout path: the C step costs about half of nn.LSTM's for one step.
            z, c = lstm_kernel.lstm_step(self.lstm, x, (h, c), start)
            return self._head(z, pos), z, (z, c)
        if start is not None:
            keep = (~start).to(h.dtype)[:, None]
            h, c = h * keep, c * keep
        z, (h, c) = self.lstm(x[None], (h[None], c[None]))
        z = z[0]
        return self._head(z, pos), z, (h[0], c[0])

    def forward_sequence(self, x: torch.Tensor, pos: torch.Tensor | None, state: LSTMState,
                         starts: torch.Tensor, segments: Segments | None = None
                         ) -> tuple[torch.Tensor, torch.Tensor]:
        """Replay sequences through the LSTM from their stored starting states.

        Runs the fused fixed-shape C LSTM (:func:`strategies.lstm_kernel.lstm_run`: one
        pass over time each way, resets as a mask, its gates kept for the contractive loss)
        when it is available, else ``nn.LSTM`` over packed segments (:func:`lstm_sequence`);
        the same numbers up to float rounding.

        Args:
            x: (T, B, F); pos: (T, B, P) or None; state: (h0, c0) each (B, H), the state
                before step 0; starts: (T, B) bool, state reset to zero before step t.
            segments: precomputed :func:`segment_plan` of ``starts`` for the ``nn.LSTM``
                path (saves the index work); the fused path needs none.
        Returns: head output (T, B, out) and LSTM outputs z (T, B, H).
        """
        if lstm_kernel.available(x):
            z = lstm_kernel.lstm_run(self.lstm, x, state, starts)
        else:
            z = lstm_sequence(self.lstm, x, state, starts, segments)
        return self._head(z, pos), z


@dataclass
class Segments:
    """How (T, B) sequences split into episode segments, for one packed LSTM call.

    Attributes:
        n: number of segments S; lengths: (S,) int64 CPU tensor (sorted descending).
        src: (L, S) long index into the flattened (T*B) sequence grid (padding -> 0).
        dst: (T*B,) long index into the flattened (L*S) padded grid, inverse of ``src``.
        col: (S,) env column of each segment; first: (S,) bool, segment starts at t = 0
            without a reset (it continues from the stored state).
        trivial: no resets after t = 0, so one plain LSTM call on (T, B) suffices.
    """

    n: int
    lengths: torch.Tensor
    src: torch.Tensor
    dst: torch.Tensor
    col: torch.Tensor
    first: torch.Tensor
    trivial: bool


def segment_plan(starts: torch.Tensor) -> Segments:
    """Split each column of ``starts`` (T, B) at its True entries (t > 0) into segments."""
    t_len, b = starts.shape
    inner = starts.clone()
    inner[0] = True  # every column starts a segment at t = 0
    if not bool(starts[1:].any()):
        empty = torch.empty(0, dtype=torch.long)
        return Segments(b, torch.full((b,), t_len), empty, empty, torch.arange(b),
                        ~starts[0], True)
    # Segment ids in column-major order (column b, then time).
    flat = inner.T.reshape(-1)  # (B*T,) column-major
    seg_id = torch.cumsum(flat.long(), 0) - 1  # (B*T,)
    n = int(seg_id[-1]) + 1
    lengths = torch.bincount(seg_id, minlength=n)
    seg_start = torch.nonzero(flat).squeeze(1)  # position of each segment's first step
    offset = torch.arange(b * t_len) - seg_start[seg_id]  # step within segment
    col = seg_start // t_len
    first = (seg_start % t_len == 0) & ~starts[0][col]
    order = torch.argsort(lengths, descending=True, stable=True)
    rank = torch.empty_like(order)
    rank[order] = torch.arange(n)
    max_len = int(lengths.max())
    # Flattened (T, B) index of each column-major entry.
    tb_index = (torch.arange(b * t_len) % t_len) * b + torch.arange(b * t_len) // t_len
    padded_pos = offset * n + rank[seg_id]  # position in the (L, S) padded grid
    src = torch.zeros(max_len * n, dtype=torch.long)
    src[padded_pos] = tb_index
    dst = torch.empty(b * t_len, dtype=torch.long)
    dst[tb_index] = padded_pos
    return Segments(n, lengths[order], src.view(max_len, n), dst, col[order], first[order],
                    False)


def lstm_sequence(lstm: nn.LSTM, x: torch.Tensor, state: LSTMState, starts: torch.Tensor,
                  segments: Segments | None = None) -> torch.Tensor:
    """Outputs (T, B, H) of ``lstm`` over ``x`` (T, B, F) from ``state`` (h0, c0) with the
    state zeroed before every step where ``starts`` (T, B) is True.

    No Python loop over time: each episode segment becomes one sequence of a packed batch
    (its own initial state: the stored one for a column's first segment, zero for the
    others) and the whole minibatch is ONE ``nn.LSTM`` call; the outputs are scattered back
    to the fixed (T, B) grid.
    """
    h0, c0 = state
    t_len, b, f = x.shape
    seg = segments if segments is not None else segment_plan(starts)
    if seg.trivial:
        keep = (~starts[0]).to(h0.dtype)[:, None]
        z, _ = lstm(x, ((h0 * keep)[None], (c0 * keep)[None]))
        return z
    keep = seg.first.to(h0.dtype)[:, None]
    hs, cs = h0[seg.col] * keep, c0[seg.col] * keep
    xs = x.reshape(t_len * b, f)[seg.src]  # (L, S, F)
    packed = pack_padded_sequence(xs, seg.lengths, enforce_sorted=True)
    out, _ = lstm(packed, (hs[None], cs[None]))
    z, _ = pad_packed_sequence(out, total_length=seg.src.shape[0])
    hidden = z.shape[-1]
    return z.reshape(-1, hidden)[seg.dst].view(t_len, b, hidden)


def build_actor_critic(config: NetConfig, n_actions: int) -> tuple[RecurrentNet, RecurrentNet]:
    """Separate actor (``n_actions`` logits) and critic (1 value) with the same architecture."""
    return RecurrentNet(config, n_actions), RecurrentNet(config, 1)
