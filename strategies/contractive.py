"""The contractive loss on the actor LSTM's output (paper Eq. 4), in closed form.

Per time step t, with h_{t-1} and c_{t-1} held fixed, the penalty is the Frobenius norm of
the Jacobian of the squared LSTM output z_t * z_t with respect to the current input x_t;
the loss is its mean over batch and time. With PyTorch's gate order (i, f, g, o), the
gates' pre-activations P = W_ih x_t + W_hh h_{t-1} + b and c_t = f c_{t-1} + i g:

    dc/dx = diag(c_{t-1} f (1-f)) W_f + diag(g i (1-i)) W_i + diag(i (1-g^2)) W_g
    dz/dx = diag(tanh(c_t) o (1-o)) W_o + diag(o (1 - tanh^2 c_t)) dc/dx
    d(z*z)/dx = diag(2 z_t) dz/dx

so row h of the (H, F) Jacobian dz/dx is sum_k alpha_k[h] W_k[h, :] over the four gate
blocks W_k of ``weight_ih`` with per-unit coefficients alpha_k (T, B, H): no autograd
Jacobian is needed.

``nn.LSTM`` returns only the hidden outputs, so the gates are recomputed in one batched
matmul from the inputs and the previous outputs (h_{t-1} = z_{t-1}, or the stored state /
zero at a reset), and the cell states follow from the linear recurrence
c_t = f_t c_{t-1} + i_t g_t (:func:`cell_states`). Everything is plain tensor algebra:
autograd derives the backward, so gradients reach every LSTM parameter through the gates,
through h_{t-1} (into the LSTM call that produced z) and through c_0.
``tests/test_contractive.py`` checks the closed form against
``torch.autograd.functional.jacobian`` of an LSTM cell.

See docs/ppo.md.
"""

from __future__ import annotations

import torch
from torch import nn

LSTMState = tuple[torch.Tensor, torch.Tensor]


def cell_states(a: torch.Tensor, u: torch.Tensor, c0: torch.Tensor) -> torch.Tensor:
    """c_t = a_t * c_{t-1} + u_t for t = 0..T-1 from c_{-1} = c0; a, u (T, B, H), c0 (B, H).

    The linear recurrence solved by odd-even reduction, with no Python loop over time
    steps: composing each odd step with the even step before it gives the same recurrence
    over the odd steps at half the length; solve that, and each even step follows from the
    odd step before it. log2(T) levels of whole-tensor ops on halving tensors: O(T) work.
    """
    return _linear_scan(a, torch.cat([(a[0] * c0 + u[0])[None], u[1:]]))  # fold c_{-1}


def _linear_scan(a: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """c_t = a_t * c_{t-1} + u_t along dim 0 from c_{-1} = 0."""
    t_len = u.shape[0]
    if t_len == 1:
        return u
    if t_len % 2:  # solve the even-length head, then one more step
        head = _linear_scan(a[:-1], u[:-1])
        return torch.cat([head, torch.addcmul(u[-1:], a[-1:], head[-1:])])
    pairs = (t_len // 2, 2, *u.shape[1:])
    a_even, a_odd = a.reshape(pairs).unbind(1)  # steps 0, 2, 4, ... and 1, 3, 5, ...
    u_even, u_odd = u.reshape(pairs).unbind(1)
    # c_{2k+1} = a_{2k+1} a_{2k} c_{2k-1} + (a_{2k+1} u_{2k} + u_{2k+1})
    c_odd = _linear_scan(a_odd * a_even, torch.addcmul(u_odd, a_odd, u_even))
    # c_{2k} = a_{2k} c_{2k-1} + u_{2k}, with c_{-1} = 0
    c_even = torch.cat([u_even[:1], torch.addcmul(u_even[1:], a_even[1:], c_odd[:-1])])
    return torch.stack([c_even, c_odd], 1).reshape(u.shape)


def gate_preactivations(lstm: nn.LSTM, x: torch.Tensor, h_prev: torch.Tensor
                        ) -> torch.Tensor:
    """W_ih x_t + W_hh h_{t-1} + b, (T, B, 4H) in PyTorch's gate order (i, f, g, o), for
    inputs ``x`` (T, B, F) and previous outputs ``h_prev`` (T, B, H): one matmul."""
    weight = torch.cat([lstm.weight_ih_l0, lstm.weight_hh_l0], 1)  # type: ignore[list-item]  # torch types nn.LSTM's weights Tensor | Module
    bias = lstm.bias_ih_l0 + lstm.bias_hh_l0 if lstm.bias else None  # type: ignore[operator]  # as above
    return nn.functional.linear(torch.cat([x, h_prev], -1), weight, bias)


def lstm_gates(lstm: nn.LSTM, x: torch.Tensor, z: torch.Tensor, state: LSTMState,
               starts: torch.Tensor) -> dict[str, torch.Tensor]:
    """Recompute the gates and cell states of a single-layer, time-major ``lstm`` run.

    Args:
        x: (T, B, F) inputs; z: (T, B, H) the LSTM's outputs on them.
        state: (h0, c0) each (B, H), the state before step 0.
        starts: (T, B) bool, the state was zeroed before step t.
    Returns: i, f, g, o (gate activations), c (cell state c_t) and c_prev (c_{t-1} after
        any reset), each (T, B, H).
    """
    if lstm.num_layers != 1 or lstm.bidirectional or lstm.batch_first or lstm.proj_size:
        raise ValueError("the closed-form contractive loss supports a single-layer, "
                         "unidirectional, time-major nn.LSTM without projections")
    h0, c0 = state
    keep = (~starts).to(x.dtype)[..., None]              # (T, B, 1): 0 where reset
    h_prev = torch.cat([h0[None], z[:-1]]) * keep
    i, f, g, o = gate_preactivations(lstm, x, h_prev).chunk(4, dim=-1)
    i, f, g, o = torch.sigmoid(i), torch.sigmoid(f), torch.tanh(g), torch.sigmoid(o)
    c = cell_states(f * keep, i * g, c0)                 # a reset zeroes c_{t-1}
    c_prev = torch.cat([c0[None], c[:-1]]) * keep
    return {"i": i, "f": f, "g": g, "o": o, "c": c, "c_prev": c_prev}


def contractive_norms(lstm: nn.LSTM, x: torch.Tensor, z: torch.Tensor, state: LSTMState,
                      starts: torch.Tensor) -> torch.Tensor:
    """Per-step Frobenius norms ||d(z_t * z_t)/dx_t||_F, shape (T, B) (Eq. 4).

    Arguments as :func:`lstm_gates`; ``z`` must be the LSTM's own output on ``x`` from
    ``state`` with ``starts`` resets (e.g. from :func:`strategies.networks.lstm_sequence`).
    """
    return cell_norms(lstm_gates(lstm, x, z, state, starts), z, lstm.weight_ih_l0)  # type: ignore[arg-type]  # torch types nn.LSTM's weights Tensor | Module


def cell_norms(p: dict[str, torch.Tensor], z: torch.Tensor, weight_ih: torch.Tensor
               ) -> torch.Tensor:
    """Per-step norms ||d(z_t * z_t)/dx_t||_F, shape (T, B), from the cells of the run:
    ``p`` as :func:`lstm_gates` returns it (i, f, g, o, c, c_prev, each (T, B, H)), ``z``
    (T, B, H) its outputs and ``weight_ih`` (4H, F) the LSTM's input weights.

    :func:`contractive_norms` is this on the recomputed cells; a caller that kept the
    cells of its own LSTM run (:meth:`strategies.stacked.StackedNet.lstm_replay`) passes
    them here instead of recomputing them.
    """
    i, f, g, o, c_prev = p["i"], p["f"], p["g"], p["o"], p["c_prev"]
    tc = torch.tanh(p["c"])
    dz_dc = o * (1.0 - tc * tc)                          # dz_t / dc_t
    alpha = (dz_dc * g * i * (1.0 - i),                  # coefficient of W_i's rows
             dz_dc * c_prev * f * (1.0 - f),             # W_f
             dz_dc * i * (1.0 - g * g),                  # W_g
             tc * o * (1.0 - o))                         # W_o; each (T, B, H)
    hidden = z.shape[-1]
    # w[j, k] = W_k[:, j], each a contiguous (H,) vector (fast to broadcast).
    w = weight_ih.view(4, hidden, -1).permute(2, 0, 1).contiguous()
    # Column j of dz_t/dx_t, one input feature at a time: F is small (3-5), and these
    # elementwise products beat a batched matmul of T*B*H (1 x 4) @ (4 x F) blocks.
    sq: torch.Tensor | float = 0.0
    for j in range(w.shape[0]):
        col: torch.Tensor = sum(a * w[j, k] for k, a in enumerate(alpha))  # type: ignore[assignment]  # a sum of 4 tensors, never its start 0
        sq = sq + col.square()
    # ||d(z*z)/dx||^2 = sum_h (2 z_h)^2 |row h|^2; the clamp keeps the sqrt's gradient
    # finite where the Jacobian is exactly zero.
    return (4.0 * z.square() * sq).sum(-1).clamp_min(1e-20).sqrt()


def contractive_loss(lstm: nn.LSTM, x: torch.Tensor, z: torch.Tensor, state: LSTMState,
                     starts: torch.Tensor) -> torch.Tensor:
    """Eq. 4 averaged over batch and time."""
    return contractive_norms(lstm, x, z, state, starts).mean()
