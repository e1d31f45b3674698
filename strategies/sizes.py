"""Memory estimates of recurrent PPO and its networks, checked before they allocate.

``RecurrentNet(NetConfig(lstm_hidden=10**8), 3)``, ``RecurrentPPO(env,
PPOConfig(n_envs=10**12, ...))`` or ``RolloutWorker.collect(10**9, ...)`` would otherwise
allocate until the allocator gives up with a traceback (or the machine swaps). Their
constructors call :func:`check_network`, :func:`check_ppo` and :func:`check_rollout`
first: an estimate above the memory this machine has available
(:func:`data_pipeline.memory.available_memory`) is refused with one
:class:`~data_pipeline.errors.ConfigError` (a ``ValueError``) naming the parameter::

    PPOConfig.n_envs=1000000000000 x PPOConfig.rollout_len=256 needs about 290 PB for the
    rollout buffer (...), this machine has 21 GB available; lower PPOConfig.n_envs or
    PPOConfig.rollout_len

:func:`train_parts` is also what ``tradelab train`` / ``experiment`` check, spelled as the
config file's keys (``[ppo] n_envs = ...``, :data:`TOML`) instead of the Python API's
(:data:`PYTHON`). The estimates count the big arrays only and are 0.45-1.3x the measured
peak RSS of one epoch (tradelab/sizes.py's module docstring has the measurement).

See docs/experiments.md (sizes).
"""

from __future__ import annotations

from dataclasses import dataclass

from data_pipeline.memory import Part, check_parts

_FLOAT = 4  # float32
_CLASSES = {"ppo": "PPOConfig", "network": "NetConfig"}


@dataclass(frozen=True)
class Spelling:
    """How a message spells a setting: as a config file's key (``[ppo] n_envs = 128``)
    or as the Python API's (``PPOConfig.n_envs=128``)."""

    toml: bool

    def name(self, section: str, key: str) -> str:
        return f"[{section}] {key}" if self.toml else f"{_CLASSES[section]}.{key}"

    def setting(self, section: str, key: str, value: object) -> str:
        sep = " = " if self.toml else "="
        return f"{self.name(section, key)}{sep}{value}"


TOML = Spelling(True)
PYTHON = Spelling(False)


def rollout_step_bytes(n_features: int, lstm_hidden: int) -> int:
    """Bytes one (step, env) of a rollout holds: the observation (F + 3), the actor's LSTM
    output (H), logits (3), value, reward, the Gumbel noise (2 x 3) and the GAE terms,
    about twice while it is stacked; x 2.5 because the tensors' own sizes are 40 % of the
    peak RSS a rollout measures on the reference backend (per-step copies, the final
    stacking, the allocator's slack)."""
    f, h = int(n_features), int(lstm_hidden)
    return int(2.5 * (2 * (_FLOAT * (f + h + 3 + 3 + 1) + 1 + 8 + 12) + _FLOAT * 16))


def net_params(net, n_features: int, out_dim: int = 3) -> int:
    """Parameters of one :class:`~strategies.networks.RecurrentNet` of ``net``
    (:class:`~strategies.networks.NetConfig`) on ``n_features`` inputs: the LSTM's
    4H(F + H + 2), the position encoder, the MLP and the head."""
    f, h, m = int(n_features), int(net.lstm_hidden), int(net.mlp_hidden)
    ph = int(net.pos_hidden) if net.pos_dim else 0
    return (4 * h * (f + h + 2) + (int(net.pos_dim) * ph + ph) + (h + ph) * m + m
            + m * out_dim + out_dim)


def _net_key(net, n_features: int) -> str:
    """The network setting that dominates its parameter count."""
    f, h, m = int(n_features), int(net.lstm_hidden), int(net.mlp_hidden)
    ph = int(net.pos_hidden) if net.pos_dim else 0
    terms = {"lstm_hidden": 4 * h * (h + 2), "mlp_hidden": (h + ph) * m, "obs_dim": 4 * h * f}
    return max(terms, key=terms.__getitem__)  # ties go to the first listed


def _net_part(net, f: int, what: str, nbytes: int, spell: Spelling) -> Part:
    key = _net_key(net, f)
    value = {"lstm_hidden": net.lstm_hidden, "mlp_hidden": net.mlp_hidden, "obs_dim": f}[key]
    return Part(what, nbytes, spell.setting("network", key, value), spell.name("network", key))


def train_parts(ppo, net, n_features: int | None = None, spell: Spelling = TOML
                ) -> list[Part]:
    """The memory of one training run of ``ppo`` (:class:`~strategies.config.PPOConfig`)
    and ``net`` (:class:`~strategies.networks.NetConfig`) on ``n_features`` features
    (unknown: ``net.obs_dim``, else the smallest, 1), in bytes per part.

    Shapes (float32): the rollout buffer, :func:`rollout_step_bytes` per (step, env); the
    networks (actor and critic), :func:`net_params` each with a gradient and two
    optimiser moments (16 bytes per parameter); one minibatch keeps ~8H + 4M activations
    per (step, env) for each network's backward pass, twice for the contractive term; the
    envs hold per env an observation, the LSTM states (h, c) of both networks and the
    step's gate activations.
    """
    f = int(net.obs_dim or n_features or 1)
    h, m = int(net.lstm_hidden), int(net.mlp_hidden)
    ph = int(net.pos_hidden) if net.pos_dim else 0
    n, t, b = int(ppo.n_envs), int(ppo.rollout_len), int(ppo.minibatch_envs)
    params = 2 * net_params(net, f)
    acts = 2 * 2 * t * b * _FLOAT * (8 * h + ph + 4 * m + 8)
    env = n * (_FLOAT * (3 * (f + 3) + 2 * 2 * 2 * h + 2 * 8 * h + 2 * m) + 128)
    s = spell
    return [
        Part("the rollout buffer", t * n * rollout_step_bytes(f, h),
             f"{s.setting('ppo', 'n_envs', n)} x {s.setting('ppo', 'rollout_len', t)}",
             f"{s.name('ppo', 'n_envs')} or {s.name('ppo', 'rollout_len')}"),
        _net_part(net, f, "the networks' weights, gradients and optimiser state",
                  16 * params, s),
        Part("the activations of a minibatch", acts,
             f"{s.setting('ppo', 'minibatch_envs', b)} x {s.setting('ppo', 'rollout_len', t)}"
             f" x {s.setting('network', 'lstm_hidden', h)}",
             f"{s.name('ppo', 'minibatch_envs')}, {s.name('ppo', 'rollout_len')} or "
             f"{s.name('network', 'lstm_hidden')}"),
        Part("the envs' state", env, s.setting("ppo", "n_envs", n), s.name("ppo", "n_envs")),
    ]  # the first rows are the ones a user can lower; ties go to the first listed


def check_network(net, out_dim: int, available: int | None = None) -> None:
    """Refuse a :class:`~strategies.networks.RecurrentNet` of ``net`` whose float32
    weights alone exceed the available memory, naming ``NetConfig.lstm_hidden`` (or the
    setting that dominates)."""
    f = int(net.obs_dim or 1)
    check_parts([_net_part(net, f, "the network's weights",
                           _FLOAT * net_params(net, f, out_dim), PYTHON)],
                available=available)


def check_ppo(ppo, net, n_features: int, with_env: bool = True,
              available: int | None = None) -> None:
    """Refuse a :class:`~strategies.ppo.RecurrentPPO` of ``ppo`` and ``net`` on
    ``n_features`` features whose :func:`train_parts` exceed the available memory, naming
    the ``PPOConfig`` / ``NetConfig`` field to lower; ``with_env=False`` (a model for
    ``predict`` only) counts the networks and their optimiser alone."""
    parts = train_parts(ppo, net, n_features, PYTHON)
    if not with_env:
        parts = [parts[1]]
    check_parts(parts, available=available)


def check_rollout(n_envs: int, t_len: int, n_features: int, lstm_hidden: int,
                  available: int | None = None) -> None:
    """Refuse a rollout of ``t_len`` steps of ``n_envs`` envs whose buffer
    (:func:`rollout_step_bytes` per step and env) exceeds the available memory, naming
    ``t_len``."""
    check_parts([Part("the rollout buffer",
                      int(t_len) * int(n_envs) * rollout_step_bytes(n_features, lstm_hidden),
                      f"t_len={t_len} x {n_envs} envs", "t_len (or the env's num_envs)")],
                available=available)
