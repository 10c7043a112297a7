"""The contract between an algorithm and the host side that trains it (:mod:`mpo_jax.runs`).

An algorithm module exposes a frozen config dataclass and
``make_trainer(config, env, eval_env)``
returning a :class:`Trainer`: a bundle of pure functions. Everything jitted lives
inside those functions; the run loop only loops over chunks, logs, evaluates and
checkpoints between them.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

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
