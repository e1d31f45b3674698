"""sb3-style wrapper of a trained recurrent actor: ``predict``, ``save``, ``load``.

>>> agent = RecurrentAgent.load("runs/train/final.pt")
>>> state, start = None, np.ones(n, bool)
>>> actions, state = agent.predict(obs, state, episode_start=start, deterministic=True)

``obs`` is a batch (N envs) in the env's format (Dict ``{"features", "position"}`` for the
trading env, an (N, F) array for Box envs); a single unbatched observation also works.
``state`` is ``(h, c)``, two float32 arrays (N, H), or None for a zero state; it is zeroed
where ``episode_start`` is True. The networks run in eval mode: no dropout.

See docs/ppo.md.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from strategies.checkpoint import TRAINED_ON_KEY, load_checkpoint, save_checkpoint
from strategies.networks import NetConfig, RecurrentNet, build_actor_critic
from strategies.rollout import ObsAdapter


class RecurrentAgent:
    """A recurrent actor (and its critic, for values) ready for inference."""

    def __init__(self, actor: RecurrentNet, critic: RecurrentNet | None, adapter: ObsAdapter,
                 config: dict | None = None, seed: int = 0, trained_on: dict | None = None):
        self.actor = actor.eval()
        self.trained_on = trained_on  # what it trained on (strategies.checkpoint.trained_on)
        self.critic = critic.eval() if critic is not None else None
        self.adapter = adapter
        self.config = config or {}
        self._generator = torch.Generator().manual_seed(seed)

    @property
    def n_actions(self) -> int:
        return self.actor.out_dim

    def _batch(self, obs):
        if isinstance(obs, dict):
            key = self.adapter.features_key
            single = np.asarray(obs[key]).ndim == 1
            return ({k: np.asarray(v)[None] for k, v in obs.items()} if single else obs), single
        arr = np.asarray(obs)
        return (arr[None] if arr.ndim == 1 else arr), arr.ndim == 1

    @torch.inference_mode()
    def predict(self, obs, state: tuple[np.ndarray, np.ndarray] | None = None,
                episode_start: np.ndarray | None = None, deterministic: bool = False
                ) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
        """Actions (N,) int64 and the new LSTM state ``(h, c)`` (N, H) each.

        ``deterministic=True`` takes the argmax action, else samples from the policy (with
        the agent's own seeded generator)."""
        obs, single = self._batch(obs)
        x, pos = self.adapter(obs)
        n = x.shape[0]
        if state is None:
            h, c = self.actor.initial_state(n)
        else:
            h, c = (torch.as_tensor(np.asarray(s, dtype=np.float32)) for s in state)
            if h.shape != (n, self.actor.hidden_size):
                raise ValueError(f"state h has shape {tuple(h.shape)}, expected "
                                 f"({n}, {self.actor.hidden_size})")
        start = None
        if episode_start is not None:
            start = torch.as_tensor(np.asarray(episode_start, dtype=bool).reshape(n))
        logits, _, (h, c) = self.actor.forward_step(x, pos, (h, c), start)
        if deterministic:
            act = logits.argmax(-1)
        else:
            act = torch.multinomial(torch.softmax(logits, -1), 1, generator=self._generator)[:, 0]
        actions = act.numpy().astype(np.int64)
        return (actions[0] if single else actions), (h.numpy().copy(), c.numpy().copy())

    def save(self, path: str | Path) -> Path:
        """Write weights and config (a checkpoint without training state) atomically."""
        payload = {
            "format": "tradelab-ppo-agent-v1",
            "network": self.actor.config.to_dict(), "n_actions": self.n_actions,
            "adapter": [self.adapter.features_key, self.adapter.position_key],
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict() if self.critic is not None else {},
            "config_json": _json(self.config),
        }
        if self.trained_on is not None:
            payload[TRAINED_ON_KEY] = self.trained_on
        return save_checkpoint(path, payload)

    @classmethod
    def load(cls, path: str | Path, backend: str = "auto") -> RecurrentAgent:
        """Load an agent from :meth:`save` output, a ``RecurrentPPO.save()`` model or a
        training checkpoint (file or run folder); ``backend`` as ``PPOConfig.backend``."""
        return cls.from_payload(load_checkpoint(path), backend)

    @classmethod
    def from_payload(cls, payload: dict, backend: str = "auto") -> RecurrentAgent:
        """An agent from a loaded checkpoint (:func:`strategies.checkpoint.load_checkpoint`)."""
        net = NetConfig(**payload["network"])
        fkey, pkey = payload["adapter"]
        if "trainer" in payload:
            actor_sd, critic_sd = payload["trainer"]["actor"], payload["trainer"]["critic"]
        else:
            actor_sd, critic_sd = payload["actor"], payload["critic"]
        config = json.loads(payload.get("config_json", "{}"))
        agent = cls.from_networks(net, int(payload["n_actions"]), actor_sd, critic_sd,
                                  ObsAdapter(fkey, pkey), config, backend)
        agent.trained_on = payload.get(TRAINED_ON_KEY)
        return agent

    @classmethod
    def from_networks(cls, net: NetConfig, n_actions: int, actor_sd: dict, critic_sd: dict,
                      adapter: ObsAdapter, config: dict | None = None,
                      backend: str = "auto") -> RecurrentAgent:
        from strategies.backend import select

        actor, critic = build_actor_critic(net, n_actions, select(backend).net_class)
        actor.load_state_dict(actor_sd)
        if critic_sd:
            critic.load_state_dict(critic_sd)
        return cls(actor, critic if critic_sd else None, adapter, config)


def _json(obj) -> str:
    return json.dumps(obj, sort_keys=True)
