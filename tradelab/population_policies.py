"""The deterministic positions of P agents of one network shape over one panel at once:
one evaluation env per member (each member's positions feed its own next observation) and
one network call per bar for all members (:meth:`strategies.stacked.StackedNet.forward_step`).

What :func:`tradelab.policies.agent_positions` gives for each member alone (the argmax
policy over every bar of the panel, all pairs as one batch, LSTM states reset at each
pair's first available bar), for P agents in the time of about one: the per-bar cost of a
tiny LSTM is the call, not the arithmetic. The logits equal each member's own network's
to float32 rounding, so the positions are the same unless two actions tie to within that
rounding (tests/test_population_grid.py compares them with the members alone).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import numpy as np
import torch

from tradelab.envs.trading import EnvConfig, TradingVectorEnv


@torch.no_grad()
def members_positions(actors: Sequence, adapter, panel, env: EnvConfig | None = None
                      ) -> list[np.ndarray]:
    """Each member's positions (T, n_pairs) int8 (float64 with fractional
    ``position_levels``) over all bars of ``panel``, in the env of ``env``.

    Args:
        actors: the members' actor networks (:class:`strategies.networks.RecurrentNet`,
            one config), or one :class:`strategies.stacked.StackedNet` of them.
        adapter: the members' :class:`strategies.rollout.ObsAdapter` (its keys of the
            trading env's observation).
        panel: a :class:`~data_pipeline.panel.MarketPanel` (a split of one, for a split).
    """
    from strategies.stacked import StackedNet

    stacked = actors if isinstance(actors, StackedNet) else StackedNet(list(actors))
    stacked.eval()
    if panel.features.shape[2] != stacked.config.obs_dim:
        raise ValueError(f"the panel has {panel.features.shape[2]} features per bar but the "
                         f"networks expect {stacked.config.obs_dim}")
    config = replace(env or EnvConfig(), split="all")
    envs = [TradingVectorEnv.evaluation(panel, split="all", config=config)
            for _ in range(stacked.size)]
    m = envs[0].market
    dtype = np.float64 if config.fractional else np.int8
    positions = [np.zeros((m.n_bars, m.n_pairs), dtype) for _ in envs]
    steps = [env.reset() for env in envs]
    state = stacked.initial_state(m.n_pairs)
    dev = stacked.device
    fkey, pkey = adapter.features_key, adapter.position_key  # the trading env's dict obs
    for _ in range(m.n_bars):
        x = _stacked([obs[fkey] for obs, _ in steps]).to(dev)
        pos = _stacked([obs[pkey] for obs, _ in steps]).to(dev) if pkey is not None else None
        start = torch.from_numpy(np.stack([np.asarray(info["episode_start"], bool)
                                           for _, info in steps])).to(dev)
        logits, _, state = stacked.forward_step(x, pos, state, start)
        actions = logits.argmax(-1).cpu().numpy()
        done = True
        for p, member_env in enumerate(envs):
            obs, _, _, trunc, info = member_env.step(actions[p])
            positions[p][info["bar"] - m.offset, info["pair"]] = info["position"]
            steps[p] = (obs, info)
            done &= bool(trunc.all())
        if done:
            break
    return positions


def _stacked(arrays: list[np.ndarray]) -> torch.Tensor:
    """P arrays (N, ...) as one float32 tensor (P, N, ...), as the adapter reads each."""
    t = torch.from_numpy(np.stack(arrays))
    return t if t.dtype == torch.float32 else t.float()


__all__ = ["members_positions"]
