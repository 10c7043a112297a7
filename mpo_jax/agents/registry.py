"""Algorithm look-up by name, importing an algorithm's package only when it is asked for.

An algorithm package ``mpo_jax.agents.<name>`` exposes ``ALGORITHM``, its
:class:`~mpo_jax.agents.base.Algorithm` (config class, presets, default run settings,
vmappable fields, the checks only it knows and ``make_trainer``), and, for users of the
library, ``Config`` and ``make_trainer``. ``make_trainer`` must not compile anything, and
it raises ``ValueError`` for a config that cannot work with the envs (so preparing the
run can report it before compilation).
"""

from __future__ import annotations

import importlib
import importlib.util
from typing import Any, Callable, Mapping

from mpo_jax.agents.base import Algorithm

__all__ = ["Algorithm", "KNOWN_ALGORITHMS", "available_algorithms", "get_algorithm", "register_algorithm",
           "unregister_algorithm"]

# Algorithms that live in ``mpo_jax.agents.<name>``.
KNOWN_ALGORITHMS: tuple[str, ...] = ("mpo", "vmpo", "trpo", "npg")


_registered: dict[str, Algorithm] = {}


def register_algorithm(
    name: str,
    config_cls: type,
    make_trainer: Callable[..., Any],
    default_run_overrides: Mapping[str, Any] | None = None,
    **description: Any,
) -> Algorithm:
    """Registers an algorithm that is not a package under ``mpo_jax.agents`` (tests, plugins).

    ``description`` holds any other :class:`~mpo_jax.agents.base.Algorithm` fields
    (``presets``, ``vmappable_fields``, ...). Re-registering a name replaces it.
    Returns the :class:`Algorithm`.
    """
    algo = Algorithm(name, config_cls, make_trainer, default_run_overrides=default_run_overrides or {}, **description)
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
        its package does not expose its ``ALGORITHM``.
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
    algo = getattr(module, "ALGORITHM", None)
    if not isinstance(algo, Algorithm) or algo.name != name:
        raise ValueError(f"algorithm package mpo_jax.agents.{name} does not expose ALGORITHM, an "
                         f"mpo_jax.agents.base.Algorithm named {name!r}")
    _registered[name] = algo
    return algo
