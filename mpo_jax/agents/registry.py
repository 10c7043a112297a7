"""Algorithm look-up by name, importing an algorithm's module only when it is asked for.

An algorithm module ``mpo_jax.agents.<name>`` exposes:

* ``Config``: a frozen dataclass of the algorithm's hyper-parameters, validating
  itself in ``__post_init__``; ``Config()`` must be a working default.
* ``make_trainer(config, env, eval_env) -> mpo_jax.agents.base.Trainer``: builds
  the pure functions of a run. It must not compile anything, and it raises
  ``ValueError`` for a config that cannot work with these envs (so preparing the run can
  report it before compilation).
* optionally ``default_run_overrides() -> dict``: :class:`mpo_jax.configs.RunConfig`
  fields (``total_env_steps``, ``num_envs``, intervals, ...) for a bare
  ``mpo-jax train --algo <name>``.
"""

from __future__ import annotations

import dataclasses
import importlib
import importlib.util
from types import MappingProxyType
from typing import Any, Callable, Mapping, NamedTuple

__all__ = ["Algorithm", "KNOWN_ALGORITHMS", "available_algorithms", "get_algorithm", "register_algorithm"]

# Algorithms that live (or will live) in ``mpo_jax.agents.<name>``.
KNOWN_ALGORITHMS: tuple[str, ...] = ("mpo", "vmpo", "trpo", "npg")

_EMPTY: Mapping[str, Any] = MappingProxyType({})


class Algorithm(NamedTuple):
    """An algorithm the run loop can train.

    Attributes:
      name: the ``--algo`` name.
      config_cls: frozen dataclass type of its hyper-parameters.
      make_trainer: ``(config, env, eval_env) -> Trainer``.
      default_run_overrides: RunConfig field values for a bare run of this algorithm.
      presets: named bundles ``{"run": {...}, "algo": {...}}`` of overrides (the
        module's ``PRESETS``), e.g. small networks for a CPU-only machine.
    """

    name: str
    config_cls: type
    make_trainer: Callable[..., Any]
    default_run_overrides: Mapping[str, Any] = _EMPTY
    presets: Mapping[str, Any] = _EMPTY


_registered: dict[str, Algorithm] = {}


def register_algorithm(
    name: str,
    config_cls: type,
    make_trainer: Callable[..., Any],
    default_run_overrides: Mapping[str, Any] | None = None,
) -> Algorithm:
    """Registers an algorithm that is not a module under ``mpo_jax.agents`` (tests, plugins).

    Re-registering a name replaces it. Returns the :class:`Algorithm`.
    """
    if not name or not isinstance(name, str):
        raise ValueError(f"algorithm name must be a non-empty string, got {name!r}")
    if not (isinstance(config_cls, type) and dataclasses.is_dataclass(config_cls)):
        raise TypeError(f"config_cls of algorithm {name!r} must be a dataclass type, got {config_cls!r}")
    if not callable(make_trainer):
        raise TypeError(f"make_trainer of algorithm {name!r} must be callable")
    algo = Algorithm(name, config_cls, make_trainer, MappingProxyType(dict(default_run_overrides or {})))
    _registered[name] = algo
    return algo


def unregister_algorithm(name: str) -> None:
    """Removes an algorithm added by :func:`register_algorithm` (no error if absent)."""
    _registered.pop(name, None)


def _module_exists(name: str) -> bool:
    try:
        return importlib.util.find_spec(f"mpo_jax.agents.{name}") is not None
    except (ImportError, ValueError):
        return False


def available_algorithms() -> tuple[str, ...]:
    """Names ``get_algorithm`` may succeed for: registered ones and existing agent modules."""
    names = set(_registered)
    names.update(n for n in KNOWN_ALGORITHMS if _module_exists(n))
    return tuple(sorted(names))


def get_algorithm(name: str) -> Algorithm:
    """Returns the algorithm called ``name``.

    Raises:
      ValueError: ``name`` is not known (the message lists the available names), or
        its module does not expose ``Config`` and ``make_trainer``.
    """
    if name in _registered:
        return _registered[name]
    if name not in KNOWN_ALGORITHMS or not _module_exists(name):
        available = available_algorithms()
        planned = [n for n in KNOWN_ALGORITHMS if n not in available]
        extra = f" (planned: {', '.join(planned)})" if planned else ""
        shown = ", ".join(available) if available else "none"
        if name in KNOWN_ALGORITHMS:
            raise ValueError(f"algorithm {name!r} is not implemented yet; available: {shown}{extra}")
        raise ValueError(f"unknown algorithm {name!r}; available: {shown}{extra}")
    module = importlib.import_module(f"mpo_jax.agents.{name}")
    missing = [attr for attr in ("Config", "make_trainer") if not hasattr(module, attr)]
    if missing:
        raise ValueError(
            f"algorithm module mpo_jax.agents.{name} does not expose {' and '.join(missing)} "
            "(an algorithm module needs Config and make_trainer(config, env, eval_env))"
        )
    overrides = getattr(module, "default_run_overrides", None)
    if callable(overrides):
        overrides = overrides()
    presets = MappingProxyType(dict(getattr(module, "PRESETS", {}) or {}))
    algo = Algorithm(name, module.Config, module.make_trainer, MappingProxyType(dict(overrides or {})), presets)
    _registered[name] = algo
    return algo
