"""Which implementation runs the algorithm: the PyTorch reference or the compiled plug-in.

One switch: ``PPOConfig.backend`` ('auto', 'reference', 'native'), overridden by the
environment variable ``TRADELAB_BACKEND`` (CI forces the reference path with it).

* ``reference``: this package's modules, plain PyTorch with autograd
  (:class:`strategies.networks.RecurrentNet`, :func:`strategies.ppo_loss.ppo_loss`,
  :func:`strategies.contractive.contractive_norms`, :mod:`strategies.update`). It defines
  the behaviour and runs anywhere torch does.
* ``native``: :mod:`strategies.accel`, the C kernels built by ``pip install`` (one build
  per ISA class, picked at run time). Tested to equal the reference up to float rounding.
* ``auto``: native where it computes exactly what the reference in this tree computes,
  else the reference.

The Python is the truth: the kernels are registered for the stock reference parts only
(:mod:`strategies.accel.mirrors`). The native backend runs only where

1. the kernels are built and load on this CPU;
2. the parts the trainer would run are the stock ones (:class:`Parts`): the network class
   is :class:`~strategies.networks.RecurrentNet` itself (not a subclass), the loss
   :func:`~strategies.ppo_loss.ppo_loss`, the regularizer
   :func:`~strategies.contractive.contractive_norms`, the minibatch loss
   ``RecurrentPPO.minibatch_terms`` not overridden, the ``[ppo.regularizer]`` the
   paper's reading in J, and no function or method of the mirrored modules replaced at
   run time;
3. the code of the mirrored reference files is the code the kernels are verified to
   mirror (:data:`strategies.accel.mirrors.VERIFIED`): an edit of
   ``strategies/ppo_loss.py``, before or after a build, runs;
4. the kernels were built from the C sources in the tree (the build's record,
   :func:`strategies.accel.mirrors.stale_build`).

Where one fails, ``auto`` runs the reference and logs why in one warning line; ``native``
is then an error naming the reason and the fix. :attr:`Backend.reason` keeps the why for
the run's records.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

from data_pipeline.errors import ConfigError
from strategies.config import RegularizerConfig

log = logging.getLogger(__name__)

ENV_VAR = "TRADELAB_BACKEND"
CHOICES = ("auto", "reference", "native")


@dataclass(frozen=True)
class Backend:
    """The parts of the algorithm a backend provides.

    Attributes:
        name: 'reference' or 'native'; variant: the native build that runs (e.g. 'avx2'),
            None for the reference.
        net_class: the network class (a :class:`strategies.networks.RecurrentNet`).
        ppo_loss: ``(logits, values, actions, logp_old, adv, returns, clip_eps, c1, c2)
            -> (loss, stats)`` as :func:`strategies.ppo_loss.ppo_loss`.
        contractive_norms: ``(lstm, x, z, state, starts) -> (T, B)`` as
            :func:`strategies.contractive.contractive_norms`.
        gradient_step: ``(actor, critic, config, loss_fn) -> step``, the object that turns
            a minibatch into a clipped optimizer step (:class:`strategies.update.AutogradStep`).
    """

    name: str
    variant: str | None
    net_class: type
    ppo_loss: Callable
    contractive_norms: Callable
    gradient_step: Callable
    reason: str = ""  # why this backend runs, one line (for logs and the run's records)

    @property
    def label(self) -> str:
        return self.name if self.variant is None else f"{self.name} ({self.variant})"

    def record(self) -> dict:
        """What a run records of it: ``name``, ``variant`` (None for the reference) and
        ``reason``."""
        return {"name": self.name, "variant": self.variant, "reason": self.reason}


@dataclass(frozen=True)
class Parts:
    """The reference parts a trainer runs; None is the stock one.

    Attributes:
        net_class: the network class (stock: :class:`strategies.networks.RecurrentNet`).
        ppo_loss: as :func:`strategies.ppo_loss.ppo_loss` (stock: that function).
        contractive_norms: as :func:`strategies.contractive.contractive_norms` (stock:
            that function).
        minibatch_terms: the trainer's minibatch loss, the function on its class (stock:
            ``strategies.ppo.RecurrentPPO.minibatch_terms``, not overridden).
        regularizer: the run's ``[ppo.regularizer]``
            (:class:`strategies.config.RegularizerConfig`; stock: the paper's reading).
    """

    net_class: type | None = None
    ppo_loss: Callable | None = None
    contractive_norms: Callable | None = None
    minibatch_terms: Callable | None = None
    regularizer: RegularizerConfig | None = None


def requested(config_value: str = "auto") -> str:
    """The backend asked for: ``$TRADELAB_BACKEND`` if set, else ``config_value``."""
    value = os.environ.get(ENV_VAR, "").strip().lower() or config_value
    if value not in CHOICES:
        raise ConfigError(f"{_source()} = {value!r} unknown: use {', '.join(CHOICES)}")
    return value


def _source() -> str:
    return f"${ENV_VAR}" if os.environ.get(ENV_VAR, "").strip() else "ppo.backend"


def reference(parts: Parts | None = None, reason: str = "") -> Backend:
    """The reference backend running ``parts`` (default: the stock ones)."""
    from strategies.contractive import contractive_norms
    from strategies.networks import RecurrentNet
    from strategies.ppo_loss import ppo_loss
    from strategies.update import AutogradStep

    p = parts or Parts()
    return Backend("reference", None, p.net_class or RecurrentNet, p.ppo_loss or ppo_loss,
                   p.contractive_norms or contractive_norms, AutogradStep, reason)


def native() -> Backend | None:
    """The native backend (for the stock parts), or None where :mod:`strategies.accel` is
    not usable."""
    try:
        from strategies import accel
    except ImportError as exc:  # a partial install
        log.debug("strategies.accel not importable: %s", exc)
        return None
    try:
        if not getattr(accel, "available", lambda: False)():
            return None
    except accel.AccelError as exc:  # TRADELAB_ISA forces a variant that cannot run
        raise ConfigError(str(exc)) from exc
    from strategies.accel.flat import FlatStep
    from strategies.accel.native import NativeRecurrentNet, contractive_norms, ppo_loss

    return Backend("native", accel.variant(), NativeRecurrentNet, ppo_loss,
                   contractive_norms, FlatStep,
                   "the compiled kernels mirror this tree's reference code")


def native_unavailable_reason() -> str:
    try:
        from strategies import accel
    except ImportError as exc:
        return f"strategies.accel cannot be imported ({exc})"
    reason = getattr(accel, "unavailable_reason", None)
    return (reason() if reason is not None else "strategies.accel is incomplete") or "unknown"


def _name(obj) -> str:
    return f"{getattr(obj, '__module__', '?')}.{getattr(obj, '__qualname__', repr(obj))}"


def not_stock(parts: Parts | None = None) -> str | None:
    """Why the parts are not the stock ones the kernels mirror (one clause), or None."""
    import strategies
    from strategies import contractive, networks
    from strategies import ppo_loss as loss_module
    from strategies.accel import mirrors

    p = parts or Parts()
    if p.regularizer is not None and not p.regularizer.is_paper:
        return (f"the regularizer {p.regularizer.label} is not the paper's Eq. 4 in J "
                "(the family runs in PyTorch: docs/regularizers.md)")
    if p.net_class is not None and p.net_class is not networks.RecurrentNet:
        return f"the network {_name(p.net_class)} is not strategies.networks.RecurrentNet"
    for given, module, what in ((p.ppo_loss, loss_module, "ppo_loss"),
                                (p.contractive_norms, contractive, "contractive_norms")):
        if given is not None and given is not getattr(module, what):
            return f"the {what} {_name(given)} is not {module.__name__}.{what}"
    if p.minibatch_terms is not None:
        ppo_file = Path(strategies.__file__).parent / "ppo.py"
        if not (mirrors.defined_in(p.minibatch_terms, ppo_file)
                and p.minibatch_terms.__qualname__ == "RecurrentPPO.minibatch_terms"):
            return (f"the minibatch loss {_name(p.minibatch_terms)} is not "
                    "strategies.ppo.RecurrentPPO.minibatch_terms")
    where = mirrors.replaced()
    if where is not None:
        return f"{where} is not the code in its file (replaced at run time)"
    return None


def _roots() -> tuple[Path, Path]:
    import strategies

    package = Path(strategies.__file__).resolve().parent
    return package.parent, package / "accel"


def changed_reference() -> str | None:
    """Which mirrored reference files in this tree hold other code than the kernels mirror,
    or None (:func:`strategies.accel.mirrors.changed_reference`)."""
    from strategies.accel import mirrors

    return mirrors.changed_reference(_roots()[0])


def stale_build() -> str | None:
    """Why the built kernels may not be built from this tree's C sources, or None
    (:func:`strategies.accel.mirrors.stale_build`)."""
    from strategies.accel import mirrors

    return mirrors.stale_build(*_roots())


def why_not_native(parts: Parts | None = None) -> tuple[str, str] | None:
    """Why the kernels would not compute what the reference running ``parts`` computes,
    and the fix, as (why, fix); None where they would (given they load)."""
    why = not_stock(parts)
    if why is not None:
        return why, ("the kernels mirror only the stock reference code: use backend 'auto' "
                     "or 'reference'")
    why = changed_reference()
    if why is not None:
        return why, ("the edit runs on backend 'auto' or 'reference'; to run it natively, "
                     "port it to strategies/accel/src and record the new code in "
                     "strategies/accel/mirrors.py (python -m strategies.accel.mirrors)")
    why = stale_build()
    if why is not None:
        return why, ("rebuild the kernels with `pip install -e . --no-deps` or use backend "
                     "'auto' or 'reference'")
    return None


_warned: set[str] = set()


def select(config_value: str = "auto", parts: Parts | None = None) -> Backend:
    """The backend to run ``parts`` (default: the stock ones; see the module docstring)."""
    want = requested(config_value)
    if want == "reference":
        return reference(parts, f"requested ({_source()} = 'reference')")
    found = native()
    if found is None:
        if want == "native":
            raise ConfigError(f"backend 'native' requested but the compiled kernels are not "
                              f"usable: {native_unavailable_reason()}. Reinstall with a C "
                              f"compiler (pip install -e .) or use backend 'reference'/'auto'")
        why = f"the compiled kernels are unavailable ({native_unavailable_reason()})"
        log.info("%s; running the PyTorch reference path", why)
        return reference(parts, why)
    found_why = why_not_native(parts)
    if found_why is None:
        return found if want == "auto" else replace(
            found, reason=f"requested ({_source()} = 'native')")
    why, fix = found_why
    if want == "native":
        raise ConfigError(f"backend 'native' requested but {why}: {fix}")
    if why not in _warned:  # once per process, not once per model
        _warned.add(why)
        rebuild = "pip install -e . --no-deps" in fix
        log.warning("%s: running the PyTorch reference (backend 'auto')%s", why,
                    "; `pip install -e . --no-deps` rebuilds the kernels" if rebuild else "")
    return reference(parts, why)
