"""Which config fields may differ between the agents of one vmapped program.

A field is *vmappable* when ``make_trainer`` only feeds it into arithmetic: it
decides no shape, no Python branch and no loop length, so ``make_trainer`` can be
called with a traced scalar in its place. The sets below were checked by reading
each ``train.py`` (and are exercised by ``tests/sweep/test_vmappable.py``, which
builds every algorithm with all of them traced). Excluded on purpose: network
sizes and activations, batch shapes, integer periods, booleans, ``init_std`` /
``min_std`` (flax module attributes), ``top_fraction`` (V-MPO: decides how many
samples are kept, a shape) and the ``dual_floor`` (used in eager checks).

An algorithm that is not listed here (a plugin, a test double) may declare its own
set as a class attribute ``VMAPPABLE_FIELDS`` of its config class.
"""

from __future__ import annotations

import copy
import dataclasses
from typing import Any, Mapping

from mpo_jax.configs import config_to_dict

__all__ = ["VMAPPABLE_FIELDS", "batch_key", "replace_unchecked", "vmappable_fields"]

VMAPPABLE_FIELDS: dict[str, frozenset[str]] = {
    "mpo": frozenset({
        "discount", "retrace_lambda", "reward_scale", "critic_learning_rate", "target_update_tau", "epsilon",
        "init_temperature", "epsilon_mean", "epsilon_std", "init_alpha_mean", "init_alpha_std",
        "policy_learning_rate", "dual_learning_rate", "grad_norm_clip", "epsilon_penalty",
    }),
    "vmpo": frozenset({
        "discount", "reward_scale", "learning_rate", "dual_learning_rate", "grad_norm_clip", "value_loss_scale",
        "epsilon_eta", "init_temperature", "epsilon_alpha", "epsilon_alpha_mean", "epsilon_alpha_std",
        "init_alpha", "init_alpha_std", "popart_step_size",
    }),
    "trpo": frozenset({
        "max_kl", "cg_damping", "cg_residual_tol", "backtrack_ratio", "discount", "gae_lambda", "reward_scale",
        "value_learning_rate", "value_grad_norm_clip",
    }),
}
VMAPPABLE_FIELDS["npg"] = VMAPPABLE_FIELDS["trpo"]


def vmappable_fields(algo_name: str, config_cls: type) -> frozenset[str]:
    """The fields of ``config_cls`` that may be traced (see the module docstring)."""
    declared = getattr(config_cls, "VMAPPABLE_FIELDS", None)
    if declared is not None:
        return frozenset(declared)
    return VMAPPABLE_FIELDS.get(algo_name, frozenset())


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
    fields = vmappable_fields(algo_name, type(algo_config))
    algo = {k: v for k, v in config_to_dict(algo_config).items() if k not in fields}
    return json.dumps({"algo": algo_name, "run": run, "config": algo}, sort_keys=True, default=str)
