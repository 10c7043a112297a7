"""Which runs of a sweep can share one vmapped program, and the config copies it traces.

A field is *vmappable* when ``make_trainer`` only feeds it into arithmetic: it decides
no shape, no Python branch and no loop length, so ``make_trainer`` can be called with a
traced scalar in its place. Each algorithm declares its own set
(:attr:`mpo_jax.agents.base.Algorithm.vmappable_fields`, next to its config in
``agents/<name>/config.py``); ``tests/sweep/test_vmappable.py`` builds every algorithm
with all of them traced.
"""

from __future__ import annotations

import copy
import dataclasses
from typing import Any, Mapping

from mpo_jax.agents import registry
from mpo_jax.configs import config_to_dict

__all__ = ["batch_key", "replace_unchecked", "vmappable_fields"]


def vmappable_fields(algo_name: str) -> frozenset[str]:
    """The fields of algorithm ``algo_name``'s config that may be traced."""
    return registry.get_algorithm(algo_name).vmappable_fields


def replace_unchecked(cfg: Any, changes: Mapping[str, Any]) -> Any:
    """A copy of frozen dataclass ``cfg`` with ``changes``, *without* ``__post_init__``.

    For traced hyper-parameters only: the concrete values were validated when each
    run's config was built, and ``__post_init__`` cannot compare tracers.
    """
    names = {f.name for f in dataclasses.fields(cfg)}
    unknown = set(changes) - names
    if unknown:
        raise KeyError(f"{type(cfg).__name__} has no fields {sorted(unknown)}")
    out = copy.copy(cfg)
    for name, value in changes.items():
        object.__setattr__(out, name, value)
    return out


def batch_key(algo_name: str, run_config: Any, algo_config: Any) -> str:
    """Runs with equal keys can share one vmapped program: everything but the seed and
    the vmappable fields is equal."""
    import json

    run = config_to_dict(run_config)
    run.pop("seed", None)
    fields = vmappable_fields(algo_name)
    algo = {k: v for k, v in config_to_dict(algo_config).items() if k not in fields}
    return json.dumps({"algo": algo_name, "run": run, "config": algo}, sort_keys=True, default=str)
