"""A user's own regularizer (kind 'custom'): ``ppo.regularizer.function = "MODULE:NAME"``,
``MODULE`` a dotted importable module or the path of a .py file, ``NAME`` a function

    NAME(actor, minibatch, outputs) -> 0-d tensor

called on every minibatch of the update with the actor
(:class:`strategies.networks.RecurrentNet`), the minibatch
(:class:`strategies.update.Minibatch`) and the replay's outputs
(:class:`strategies.regularizers.Outputs`: logits (T, B, A), z (T, B, H), values
(T, B)); its value is L_reg, weighted by ``ppo.lam`` in J and differentiated by autograd.
It runs on the reference backend (:mod:`strategies.backend` sends every kind but the
paper's there). examples/custom_regularizer.py is a worked one.

Bad input is one line naming the setting (:class:`data_pipeline.errors.ConfigError`): a
module or file not found, a file that fails to import, no such function, not a function
of three arguments, a value that is not a finite 0-d floating-point tensor. The run's
provenance records the module, the function and the SHA-256 of its source file
(:meth:`CustomRegularizer.record`).
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import inspect
import sys
from collections.abc import Callable
from pathlib import Path
from types import ModuleType

import torch

from data_pipeline.errors import ConfigError
from strategies.networks import RecurrentNet
from strategies.regularizers import Outputs, Regularizer

__all__ = ["CustomRegularizer", "load_function"]

SETTING = "ppo.regularizer.function"


def _is_path(target: str) -> bool:
    return target.endswith(".py") or "/" in target or "\\" in target


def _import_file(path: Path, where: str) -> ModuleType:
    """The Python file ``path`` as a module of its own, named after its path and content
    digests (two files of one name, or a file edited between two runs of one process,
    never share a module); its folder is importable while it loads."""
    resolved = path.resolve()
    digest = hashlib.sha256(str(resolved).encode() + resolved.read_bytes()).hexdigest()[:12]
    name = f"tradelab_regularizer_{resolved.stem}_{digest}"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, resolved)
    if spec is None or spec.loader is None:
        raise ConfigError(f"{where}: {path} is not an importable Python file")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    sys.path.insert(0, str(resolved.parent))
    try:
        spec.loader.exec_module(module)
    except Exception as exc:  # the user's file raised while importing
        del sys.modules[name]
        raise ConfigError(f"{where}: importing {path} raised {type(exc).__name__}: "
                          f"{exc}") from None
    finally:
        sys.path.remove(str(resolved.parent))
    return module


def _import_module(target: str, where: str) -> ModuleType:
    try:
        return importlib.import_module(target)
    except ModuleNotFoundError as exc:
        if exc.name is not None and (target == exc.name or target.startswith(exc.name + ".")):
            raise ConfigError(f"{where}: no module {target!r} (give a dotted module on "
                              "the Python path, or the path of a .py file, before the "
                              "colon)") from None
        raise ConfigError(f"{where}: importing {target} raised ModuleNotFoundError: "
                          f"{exc}") from None
    except Exception as exc:  # the user's module raised while importing
        raise ConfigError(f"{where}: importing {target} raised {type(exc).__name__}: "
                          f"{exc}") from None


def load_function(spec: str) -> tuple[Callable, ModuleType, Path | None]:
    """The function ``spec`` ('MODULE:NAME', or 'FILE:NAME' with FILE a .py path) names,
    its module and its source file (None for a module without one). ConfigError (one
    line) when it cannot."""
    where = f"{SETTING} {spec!r}"
    target, colon, name = spec.strip().rpartition(":")
    if not colon or not target or not name.isidentifier():
        raise ConfigError(f"{where}: use 'module:function' or 'path/to/file.py:function'")
    if _is_path(target):
        path = Path(target)
        if not path.is_file():
            raise ConfigError(f"{where}: no Python file {path}")
        module = _import_file(path, where)
    else:
        module = _import_module(target, where)
    if not hasattr(module, name):
        public = sorted(n for n, v in vars(module).items()
                        if not n.startswith("_") and callable(v))[:12]
        raise ConfigError(f"{where}: {target} has no {name!r} (its callables: "
                          f"{', '.join(public) or 'none'})")
    fn = getattr(module, name)
    if not callable(fn):
        raise ConfigError(f"{where}: {target}.{name} is not callable (a "
                          f"{type(fn).__name__})")
    try:
        inspect.signature(fn).bind(None, None, None)
    except TypeError:
        raise ConfigError(f"{where}: {name}{inspect.signature(fn)} cannot be called as "
                          f"{name}(actor, minibatch, outputs)") from None
    except ValueError:  # no signature to read (a builtin): the first call will tell
        pass
    src = getattr(module, "__file__", None)
    return fn, module, Path(src).resolve() if src else None


def check_value(value, spec: str) -> torch.Tensor:
    """``value`` when it is a finite 0-d floating-point tensor, else ConfigError naming
    the function and what it returned."""
    where = f"{SETTING} {spec!r}"
    need = "it must return a finite 0-d floating-point tensor (e.g. a .mean() or .sum())"
    if not isinstance(value, torch.Tensor):
        raise ConfigError(f"{where} returned {value!r} (a {type(value).__name__}, not a "
                          f"tensor): {need}")
    if value.dim() != 0:
        raise ConfigError(f"{where} returned a tensor of shape {tuple(value.shape)}: {need}")
    if not value.is_floating_point():
        raise ConfigError(f"{where} returned a {value.dtype} tensor: {need}")
    if not bool(torch.isfinite(value)):
        raise ConfigError(f"{where} returned {float(value.detach())}: {need}")
    return value


class CustomRegularizer(Regularizer):
    """L_reg = the user's ``function(actor, minibatch, outputs)`` (module docstring); the
    function is loaded when the run is built, so a bad setting stops the run before it
    trains.

    A function that draws random numbers should draw them from a generator of its own
    seeded in its module: the run's checkpoints restore the trainer's random streams,
    not the global ones, so a resumed run equals the uninterrupted one only then.
    """

    def __init__(self, config, seed: int, lam: float):
        super().__init__(config, seed, lam)
        self.spec = config.function
        self.function, self.module, self.source = load_function(config.function)
        # the digest of the source as loaded (a later edit of the file does not run)
        self.source_sha256 = (hashlib.sha256(self.source.read_bytes()).hexdigest()
                              if self.source is not None and self.source.is_file()
                              else None)

    def penalty(self, actor: RecurrentNet, mb, out: Outputs) -> torch.Tensor:
        return check_value(self.function(actor, mb, out), self.spec)

    def record(self) -> dict:
        """The kind and label, and what ran: ``module`` (as the setting names it, a dotted
        module or the file's path), ``function``, ``source`` (the resolved source file)
        and ``source_sha256`` (the SHA-256 of its bytes when the run loaded it)."""
        target, _, name = self.spec.strip().rpartition(":")
        return {**super().record(), "module": target, "function": name,
                "source": None if self.source is None else str(self.source),
                "source_sha256": self.source_sha256}
