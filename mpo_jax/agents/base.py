"""The contract between an algorithm and the host side that trains it (:mod:`mpo_jax.runs`).

An algorithm module exposes a frozen config dataclass and
``make_trainer(config, env, eval_env)``
returning a :class:`Trainer`: a bundle of pure functions. Everything jitted lives
inside those functions; the run loop only loops over chunks, logs, evaluates and
checkpoints between them. :class:`Algorithm` describes an algorithm to the rest of the
package: its config, presets, run defaults, which fields a sweep may vmap over, and
the checks and figures that only it knows.
"""

from __future__ import annotations

import dataclasses
import inspect
from types import MappingProxyType
from typing import Any, Callable, Mapping, NamedTuple

import jax


class Trainer(NamedTuple):
    """Pure functions of one configured training run.

    Attributes:
      init: ``key -> state``. ``state`` is a pytree (params, optimiser states,
        duals, replay, env state, counters). It has integer leaves
        ``state.env_steps`` and ``state.iteration``.
      train_chunk: ``state -> (state, metrics)``, jitted; one XLA program that runs
        ``iterations_per_chunk`` iterations. ``metrics`` is a flat dict of scalar
        arrays with namespaced keys (``loss/critic``, ``dual/temperature``, ...),
        averaged over the chunk.
      evaluate: ``(state, key) -> metrics``, jitted; full episodes on a separate
        batch of envs with the deterministic policy. Keys ``eval/return_mean``,
        ``eval/return_std``, ``eval/length_mean``.
      env_steps_per_chunk: environment steps (agent steps, summed over envs) that
        one ``train_chunk`` call adds to ``state.env_steps``.
      spec: the environment's :class:`mpo_jax.envs.EnvSpec`.
      init_env_steps: env steps that ``init`` itself collects (``state.env_steps``
        after ``init``; MPO's replay prefill), so a run's ``total_env_steps`` must exceed it.
      internals: optional mapping of the unjitted pure functions a training step is
        built from (e.g. MPO's ``losses`` and ``update_targets``), for tests and
        inspection; single-device semantics. Not part of the checkpointed state.
      state_sharding: ``None`` for a single-device trainer; for a data-parallel one
        (``devices > 1``, :mod:`mpo_jax.parallel`) a function from an abstract
        state (``jax.eval_shape(init, key)``) to the tree of ``NamedSharding`` its
        leaves live in, so a checkpoint can be restored straight into that layout.
    """

    init: Callable[[jax.Array], Any]
    train_chunk: Callable[[Any], tuple[Any, dict[str, jax.Array]]]
    evaluate: Callable[[Any, jax.Array], dict[str, jax.Array]]
    env_steps_per_chunk: int
    spec: Any
    state_sharding: Callable[[Any], Any] | None = None
    init_env_steps: int = 0
    internals: Any = None


def _frozen(mapping: Mapping[str, Any] | None) -> Mapping[str, Any]:
    return MappingProxyType(dict(mapping or {}))


@dataclasses.dataclass(frozen=True)
class Algorithm:
    """What the run engine, the sweeps and the benchmarks know about one algorithm.

    Each ``mpo_jax.agents.<name>`` package builds its own as ``ALGORITHM``
    (:mod:`mpo_jax.agents.registry` finds it by name); nothing outside ``agents/``
    lists algorithms or probes their configs for optional attributes.

    Attributes:
      name: the ``--algo`` name.
      config_cls: frozen dataclass type of its hyper-parameters; ``config_cls()`` works.
      make_trainer: ``(config, env, eval_env[, devices]) -> Trainer``; must not compile,
        raises ``ValueError`` for a config that cannot work with these envs.
      presets: named bundles ``{"run": {...}, "algo": {...}}`` of overrides (``--preset``),
        e.g. small networks for a CPU-only machine.
      default_run_overrides: :class:`~mpo_jax.configs.RunConfig` values for a bare run.
      vmappable_fields: config fields ``make_trainer`` only feeds into arithmetic (no
        shape, no Python branch, no loop length), so runs that differ only in them (and
        the seed) can train as one vmapped program; checked by tracing them all.
      off_policy: learns from a replay of past experience (benchmarks pair it with SAC,
        on-policy algorithms with PPO).
      multi_task: ``make_trainer`` takes a multi-task env (task strings joined by ",").
      prefill_note: ``(config, num_envs) -> str``: why ``init`` collects env steps
        before the first update (``Trainer.init_env_steps``), said when a run's budget
        leaves nothing to train; None for an algorithm that collects none.
      check_new_run: ``config -> None``, raising ``ValueError``: checks for new runs only
        (a saved run that predates one still resumes and evaluates).
      validate_for_env: ``(config, num_envs) -> None``, raising ``ValueError``: the checks
        that depend on the env batch, without building a trainer.
      updates_per_iteration: ``config -> int``: gradient steps one iteration takes; None
        where there is no fixed count (TRPO's conjugate gradient).
      advice: ``(config, metrics) -> (topic, text) | None``: reads a logged point's training
        metrics and names a setting that does not suit this run (e.g. a return support too
        narrow for the env's rewards); the run loop shows the first text of each topic once
        per run (the text may quote the metrics, which change from point to point).
    """

    name: str
    config_cls: type
    make_trainer: Callable[..., Trainer]
    presets: Mapping[str, Mapping[str, Mapping[str, Any]]] = dataclasses.field(default_factory=dict)
    default_run_overrides: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    vmappable_fields: frozenset[str] = frozenset()
    off_policy: bool = False
    multi_task: bool = False
    prefill_note: Callable[[Any, int], str] | None = None
    check_new_run: Callable[[Any], None] | None = None
    validate_for_env: Callable[[Any, int], None] | None = None
    updates_per_iteration: Callable[[Any], int] | None = None
    advice: Callable[[Any, Mapping[str, float]], tuple[str, str] | None] | None = None

    def __post_init__(self):
        if not self.name or not isinstance(self.name, str):
            raise ValueError(f"algorithm name must be a non-empty string, got {self.name!r}")
        if not (isinstance(self.config_cls, type) and dataclasses.is_dataclass(self.config_cls)):
            raise TypeError(f"config_cls of algorithm {self.name!r} must be a dataclass type, got {self.config_cls!r}")
        for field in ("make_trainer", "prefill_note", "check_new_run", "validate_for_env", "updates_per_iteration",
                      "advice"):
            value = getattr(self, field)
            if not (callable(value) or (value is None and field != "make_trainer")):
                raise TypeError(f"{field} of algorithm {self.name!r} must be callable, got {value!r}")
        fields = frozenset(self.vmappable_fields)
        names = {f.name for f in dataclasses.fields(self.config_cls)}
        if fields - names:
            raise ValueError(f"vmappable_fields of algorithm {self.name!r} name no fields of "
                             f"{self.config_cls.__name__}: {sorted(fields - names)}")
        object.__setattr__(self, "vmappable_fields", fields)
        object.__setattr__(self, "presets", _frozen({k: _frozen(v) for k, v in (self.presets or {}).items()}))
        object.__setattr__(self, "default_run_overrides", _frozen(self.default_run_overrides))

    @property
    def data_parallel(self) -> bool:
        """Whether ``make_trainer`` takes ``devices`` (a data-parallel trainer, :mod:`mpo_jax.parallel`)."""
        return "devices" in inspect.signature(self.make_trainer).parameters
