"""P recurrent networks of one architecture as stacked weights and batched matmuls.

:class:`StackedNet` holds the parameters of P :class:`strategies.networks.RecurrentNet`
objects (same :class:`~strategies.networks.NetConfig`, same output size) stacked along a
leading population axis, and computes what each of them computes, all P at once:

* one step: ``x`` (P, B, F), ``pos`` (P, B, Q), state (h, c) each (P, B, H);
* a sequence: ``x`` (P, T, B, F), ``pos`` (P, T, B, Q), ``starts`` (P, T, B) bool.

Member p sees exactly the shapes a network alone sees (the slice ``[p]``), so the
reference functions of the tree (:func:`strategies.ppo_loss.ppo_loss`,
:func:`strategies.contractive.cell_norms`) run per member under ``torch.func.vmap``.

Each linear layer is one ``torch.baddbmm`` over the population (member p's inputs times
member p's weights); the LSTM's input projection is one baddbmm over all T steps and its
recurrence one baddbmm per step, with PyTorch's gate order (i, f, g, o) and state reset
where ``starts`` is True, as ``nn.LSTM`` does (:meth:`StackedNet.lstm_sequence`, the
definition; autograd derives its backward). The update replays sequences through
:meth:`StackedNet.lstm_replay` instead: the same recurrence as one autograd Function with
its backward through time written out (:class:`LSTMRecurrence`), which also hands back
the gates and cell states it ran through, so the contractive loss does not recompute
them. The numbers equal the members' own networks' to float32 rounding
(tests/test_population.py, and tests/test_stacked.py for the hand-written backward
against autograd through the plain loop).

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
    bias (P, O) -> (P, ..., O), one baddbmm (:class:`BatchedLinear`)."""
    lead = x.shape[:-1]
    flat = x.reshape(x.shape[0], -1, x.shape[-1])
    if torch.is_grad_enabled():
        out = BatchedLinear.apply(flat, weight, bias)
    else:  # the rollout: the same baddbmm without the Function's per-call overhead
        out = torch.baddbmm(bias[:, None, :], flat, weight.transpose(1, 2))
    return out.view(*lead, weight.shape[1])


class BatchedLinear(torch.autograd.Function):
    """``apply(x, weight, bias)``: x (P, N, I), weight (P, O, I), bias (P, O) -> (P, N, O),
    ``baddbmm(bias, x, weight^T)``, with the backward's products chosen for these shapes.

    Autograd's backward of that baddbmm computes the weight's gradient as x^T (P, I, N)
    times dY (P, N, O), which for the head's O = 1 or 3 is ~10x slower on the CPU than the
    same sums as dY^T x; and the input's gradient dY W for O = 1 (a rank-1 product, no
    sums) is ~6x faster as a broadcast multiply than as a bmm. The numbers are the same
    products and sums (tests/test_stacked.py checks the gradients against autograd)."""

    @staticmethod
    def forward(ctx, x, weight, bias):
        ctx.save_for_backward(x, weight)
        return torch.baddbmm(bias[:, None, :], x, weight.transpose(1, 2))

    @staticmethod
    def backward(ctx, grad):
        x, weight = ctx.saved_tensors
        grad = grad.contiguous()
        dx = None
        if ctx.needs_input_grad[0]:
            dx = grad * weight[:, 0][:, None, :] if weight.shape[1] == 1 else \
                torch.bmm(grad, weight)
        dw = torch.bmm(grad.transpose(1, 2), x) if ctx.needs_input_grad[1] else None
        db = grad.sum(1) if ctx.needs_input_grad[2] else None
        return dx, dw, db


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

    def part(self, members: slice) -> StackedNet:
        """The members ``members`` as a StackedNet of their own whose parameters are views
        of this one's (autograd takes their gradients to this one's stacked parameters)
        and whose dropout masks come from their generators."""
        part = object.__new__(StackedNet)
        part.__dict__.update(self.__dict__)
        part.params = {k: v[members] for k, v in self.params.items()}
        part.size = len(range(self.size)[members])
        if self.dropout_rngs is not None:
            part.dropout_rngs = self.dropout_rngs[members]
        return part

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
        if start is not None and bool(start.any()):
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

    def lstm_replay(self, x: torch.Tensor, state: LSTMState, starts: torch.Tensor,
                    members: Sequence[int] | None = None
                    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """What :meth:`lstm_sequence` computes, with a hand-written backward through time
        (:class:`LSTMRecurrence`), and the cells it ran through.

        Args: as :meth:`lstm_sequence`; ``members``: whose cells to return (indices into
            the population; None: all, [] : none).
        Returns: z (P, T, B, H) and the cells of those members, each (P', T, B, H) and
            differentiable: ``i, f, g, o`` (gate activations), ``c`` (cell state c_t) and
            ``c_prev`` (c_{t-1} after any reset), the dict that
            :func:`strategies.contractive.lstm_gates` recomputes from z, and ``z`` (their
            outputs, in the cells' memory layout).
        """
        w = self.params
        h0, c0 = state
        keep = (~starts).transpose(0, 1).to(x.dtype)[..., None]      # (T, P, B, 1)
        resets = tuple(starts.any(dim=2).any(dim=0).tolist())
        z, *gates, c = LSTMRecurrence.apply(x, *(w[k] for k in LSTM_KEYS), h0, c0, keep,
                                            resets)       # time-major (T, P, B, H)
        if members is not None and len(members) == 0:
            return z.transpose(0, 1), {}
        z_cells = z
        if members is not None and len(members) < self.size:
            index = torch.as_tensor(members, device=x.device)
            *gates, c, z_cells = [a.index_select(1, index) for a in (*gates, c, z)]
            c0, keep = c0.index_select(0, index), keep.index_select(1, index)
        c_prev = torch.cat([c0[None], c[:-1]]) * keep
        cells = dict(zip("ifgo", gates, strict=True)) | {"c": c, "c_prev": c_prev,
                                                         "z": z_cells}
        # member-major views of time-major storage: elementwise ops between them keep
        # one layout (mixing it with a member-major z is several times slower)
        return z.transpose(0, 1), {k: v.transpose(0, 1) for k, v in cells.items()}

    def head_out(self, z: torch.Tensor, pos: torch.Tensor | None) -> torch.Tensor:
        """Head output (P, ..., out) for LSTM outputs ``z`` (P, ..., H) and the position
        one-hot ``pos`` (P, ..., Q) (None when the network has no position input)."""
        w = self.params
        if self.config.pos_dim > 0:
            if pos is None:
                raise ValueError("this network needs the position one-hot input")
            z = torch.cat([z, _linear(pos, w[POS_KEYS[0]], w[POS_KEYS[1]])], dim=-1)
        hidden = self.activation(_linear(z, w[MLP_KEYS[0]], w[MLP_KEYS[1]]))
        hidden = self._dropout(hidden, self.config.mlp_dropout, self.config.head_dropout)
        return _linear(hidden, w[HEAD_KEYS[0]], w[HEAD_KEYS[1]])

    def _dropout(self, x: torch.Tensor, *rates: float) -> torch.Tensor:
        """Dropout at each of ``rates`` in turn, with member p's masks from member p's
        generator, of the shape a member alone draws (``x[p]``'s), in its order; torch's
        RNG when no generators are attached."""
        rates = tuple(p for p in rates if p != 0.0) if self.training else ()
        if not rates:
            return x
        if self.dropout_rngs is None:
            for p in rates:
                x = torch.nn.functional.dropout(x, p, training=True)
            return x
        shape = tuple(x.shape[1:])
        uniform = np.empty((len(self.dropout_rngs), *shape), dtype=np.float32)
        mask = None
        for p in rates:
            for rng, out in zip(self.dropout_rngs, uniform, strict=True):
                rng.random(shape, dtype=np.float32, out=out)
            keep = (uniform >= p) * np.float32(1.0 / (1.0 - p))
            mask = keep if mask is None else np.multiply(mask, keep, out=mask)
        # one product with the masks' product (a member alone multiplies by each mask and
        # scale in turn: the same numbers to float32 rounding, a quarter of the big ops)
        return x * torch.from_numpy(mask).to(device=x.device, dtype=x.dtype)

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
        z, _ = self.lstm_replay(x, state, starts, members=())
        return self.head_out(z, pos), z


class LSTMRecurrence(torch.autograd.Function):
    """The LSTM of :meth:`StackedNet.lstm_sequence` over T steps, with its backward
    through time written out (autograd's, through the step loop, records ~10 nodes per
    step and materialises a full-size gradient per node).

    ``apply(x, w_ih, w_hh, b_ih, b_hh, h0, c0, keep, resets)``: ``x`` (P, T, B, F);
    ``w_ih`` (P, 4H, F), ``w_hh`` (P, 4H, H), ``b_ih``, ``b_hh`` (P, 4H); ``h0``, ``c0``
    (P, B, H); ``keep`` (T, P, B, 1) float, 0 where the state is zeroed before step t;
    ``resets`` (T,) bools, whether step t has any zero in ``keep`` (the other steps skip
    the masking). Returns z and the cells of every step, each (T, P, B, H) (time-major:
    one step's slice is contiguous, which makes the per-step elementwise ops about 3x
    cheaper than on a member-major slice) and differentiable: z, the gate activations
    i, f, g, o (PyTorch's gate order) and the cell states c.

    Forward, per step: the gates' pre-activations [x_t, h_{t-1}, 1] [W_ih, W_hh, b]^T in
    one bmm (the rows [x_t, h_{t-1}, 1] of all steps are one buffer, which the backward
    reads again), the activations (tanh as 2 sigmoid(2 a) - 1, see the forward),
    c_t = f c_{t-1} + i g, z_t = o tanh(c_t). Backward,
    per step in reverse: the pre-activations' gradient dG_t from dz_t, dc_t, the gates'
    own gradients and the carried dh, dc (elementwise); then [dx_t, dh_{t-1}, -] =
    dG_t [W_ih, W_hh, b] (one bmm) and the weights' gradient += dG_t^T [x_t, h_{t-1}, 1]
    (one baddbmm). No buffer is larger than (T, P, B, H + F + 1). tests/test_population.py
    checks every gradient against autograd through :meth:`StackedNet.lstm_sequence`.
    """

    @staticmethod
    def forward(ctx, x, w_ih, w_hh, b_ih, b_hh, h0, c0, keep, resets):
        p, t_len, b, n_in = x.shape
        hid = h0.shape[-1]
        # [W_ih, W_hh, b] (P, 4H, F + H + 1) and the rows [x_t, h_{t-1}, 1] of every step
        weight = torch.cat([w_ih, w_hh, (b_ih + b_hh)[..., None]], dim=-1)
        # tanh(a) = 2 sigmoid(2 a) - 1: torch.tanh costs ~3x a sigmoid on this CPU; the g
        # rows doubled (exact in float) give 2 a, and the result is tanh to ~2e-7
        # (the sigmoid's rounding, doubled)
        doubled = torch.ones(4 * hid, 1, dtype=x.dtype, device=x.device)
        doubled[2 * hid:3 * hid] = 2.0
        w_t = (weight * doubled).transpose(1, 2)
        rows = x.new_empty(t_len, p, b, n_in + hid + 1)
        rows[..., :n_in] = x.transpose(0, 1)
        rows[..., -1] = 1.0
        rows[0, :, :, n_in:n_in + hid] = h0
        cells = [x.new_empty(t_len, p, b, hid) for _ in range(7)]
        steps = [a.unbind(0) for a in (rows, keep, *cells)]
        c = c0
        for t, (row, k, i, f, g, o, c_new, tc, z) in enumerate(zip(*steps, strict=True)):
            if resets[t]:
                row[..., n_in:n_in + hid].mul_(k)
                c = c * k
            gi, gf, gg, go = torch.bmm(row, w_t).chunk(4, dim=-1)   # (P, B, H) each
            torch.sigmoid(gi, out=i)
            torch.sigmoid(gf, out=f)
            torch.sigmoid(gg, out=g)
            g.mul_(2.0).sub_(1.0)                                      # tanh
            torch.sigmoid(go, out=o)
            torch.mul(f, c, out=c_new)
            c_new.addcmul_(i, g)
            torch.sigmoid(torch.mul(c_new, 2.0, out=tc), out=tc)
            tc.mul_(2.0).sub_(1.0)                                     # tanh(c_t)
            torch.mul(o, tc, out=z)
            if t + 1 < t_len:
                steps[0][t + 1][..., n_in:n_in + hid] = z
            c = c_new
        ctx.save_for_backward(weight, c0, keep, rows, *cells[:6])
        ctx.resets, ctx.n_in = resets, n_in
        ctx.set_materialize_grads(False)  # an output nobody used has no gradient to add
        z_all, i_all, f_all, g_all, o_all, c_all = cells[6], *cells[:5]
        return z_all, i_all, f_all, g_all, o_all, c_all

    @staticmethod
    def backward(ctx, dz, di_in, df_in, dg_in, do_in, dc_in):
        weight, c0, keep, rows, *cells = ctx.saved_tensors
        resets, n_in = ctx.resets, ctx.n_in
        t_len, p, b, hid = cells[0].shape
        none = (None,) * t_len
        steps = [a.unbind(0) if a is not None else none
                 for a in (rows, keep, *cells, dz, di_in, df_in, dg_in, do_in, dc_in)]
        c_prevs = (c0, *steps[6][:-1])                  # c_{t-1} before any reset
        dweight = torch.zeros_like(weight)
        dx = rows.new_empty(t_len, p, b, n_in)
        dx_steps = dx.unbind(0)
        dgates = rows.new_empty(p, b, 4 * hid)
        d_i, d_f, d_g, d_o = dgates.chunk(4, dim=-1)
        deriv = rows.new_empty(p, b, 4 * hid)            # the activations' derivatives
        v_i, v_f, v_g, v_o = deriv.chunk(4, dim=-1)
        one = rows.new_ones(p, b, hid)
        dh_next = torch.zeros_like(c0)
        dc_next = torch.zeros_like(c0)
        for t in range(t_len - 1, -1, -1):
            (row, k, i, f, g, o, _, tc, dz_t, di_t, df_t, dg_t, do_t, dc_t) = (
                s[t] for s in steps)
            dh = dh_next if dz_t is None else dz_t + dh_next
            # dc_t: carried from c_{t+1}, its own gradient, and through z_t = o tanh(c_t)
            dc = torch.addcmul(one, tc, tc, value=-1.0).mul_(o).mul_(dh).add_(dc_next)
            if dc_t is not None:
                dc.add_(dc_t)
            c_prev = c_prevs[t] * k if resets[t] else c_prevs[t]
            torch.mul(dc, g, out=d_i)
            torch.mul(dc, c_prev, out=d_f)
            torch.mul(dc, i, out=d_g)
            torch.mul(dh, tc, out=d_o)
            for d, dd in ((d_i, di_t), (d_f, df_t), (d_g, dg_t), (d_o, do_t)):
                if dd is not None:
                    d.add_(dd)
            # sigmoid' = s (1 - s) for i, f, o; tanh' = 1 - g^2 for g
            for s, v in ((i, v_i), (f, v_f), (o, v_o)):
                torch.addcmul(s, s, s, value=-1.0, out=v)
            torch.addcmul(one, g, g, value=-1.0, out=v_g)
            dgates.mul_(deriv)
            drows = torch.bmm(dgates, weight)                # (P, B, F + H + 1)
            dweight.baddbmm_(dgates.transpose(1, 2), row)
            if ctx.needs_input_grad[0]:
                dx_steps[t].copy_(drows[..., :n_in])
            dh_next = drows[..., n_in:n_in + hid]
            dc_next = dc.mul_(f)
            if resets[t]:
                dh_next, dc_next = dh_next * k, dc_next * k
        dw_ih, dw_hh, db = dweight.split([n_in, hid, 1], dim=-1)
        db = db[..., 0]
        dx_out = dx.transpose(0, 1) if ctx.needs_input_grad[0] else None
        return dx_out, dw_ih, dw_hh, db, db, dh_next, dc_next, None, None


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
