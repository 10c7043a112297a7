"""Several runs trained together as one vmapped XLA program.

The runs of a batch differ only in seed and in vmappable float fields (see
:mod:`mpo_jax.sweep.vmappable`). ``make_trainer`` is called *inside* the vmapped
functions with those fields as traced scalars::

    init  = jit(vmap(lambda hp, key: build(hp).init(key)))
    chunk = jit(vmap(lambda hp, state: build(hp).train_chunk(state)))
    evalu = jit(vmap(lambda hp, state, key: build(hp).evaluate(state, key)))

so one compile serves every agent. The batch trains in the same host loop as a
single run, :func:`mpo_jax.runs.loop.train_members` (same intervals, metrics records,
eval keys, checkpoints and ``summary.json``), with this program of K members: each
member writes its own run directory (holding its lock), and a member whose metrics
turn NaN/inf is marked ``nan`` and ignored from then on while the others keep
training. A stop signal (:mod:`mpo_jax.runs.stop_signals`) ends the batch after the
current chunk with a checkpoint of every running member; a failed write ends it with
each member's newest checkpoint named.
"""

from __future__ import annotations

from typing import Any, Callable, Mapping, Sequence

import jax
import jax.numpy as jnp

from mpo_jax.runs import loop, prepare, run_lock
from mpo_jax.runs.loop import BatchDisplay, TrainResult
from mpo_jax.runs.prepare import PreparedRun
from mpo_jax.runs.progress import PlainProgress
from mpo_jax.sweep.vmappable import replace_unchecked

__all__ = ["BatchedTrainer", "make_batched_trainer", "train_batch"]


class BatchedTrainer:
    """Jitted, vmapped ``init`` / ``train_chunk`` / ``evaluate`` over K agents: the
    program of K members that :func:`mpo_jax.runs.loop.train_members` drives (see
    :class:`mpo_jax.runs.loop.OneRun` for the interface).

    Attributes:
      hparams: ``{field: [K] float32}`` - the traced fields (those whose values differ).
      init: ``keys [K, 2] -> state`` (every leaf gets a leading ``[K]`` axis).
      train_chunk: ``state -> (state, metrics)``, metrics ``{name: [K]}``; donates ``state``.
      evaluate: ``(state, keys [K, 2]) -> {name: [K]}``.
    """

    def __init__(self, algorithm: Any, configs: Sequence[Any], env: Any, eval_env: Any,
                 env_steps_per_chunk: int | None = None):
        base = configs[0]
        fields = algorithm.vmappable_fields
        differing = sorted(f for f in fields if len({getattr(c, f) for c in configs}) > 1)
        self.hparams = {f: jnp.asarray([float(getattr(c, f)) for c in configs], jnp.float32) for f in differing}
        self.size = len(configs)
        self.env_steps_per_chunk = env_steps_per_chunk
        self.summary_fields = {"batch_size": self.size, "batched_fields": differing}
        self.record_fields = {"train/batch_agents": self.size}

        def build(hp):
            return algorithm.make_trainer(replace_unchecked(base, hp), env, eval_env)

        self._init = jax.jit(jax.vmap(lambda hp, key: build(hp).init(key)))
        self._chunk = jax.jit(jax.vmap(lambda hp, state: build(hp).train_chunk(state)), donate_argnums=1)
        self._evaluate = jax.jit(jax.vmap(lambda hp, state, key: build(hp).evaluate(state, key)))

    def init(self, keys: jax.Array | Sequence[jax.Array]) -> Any:
        return self._init(self.hparams, jnp.stack(list(keys)))

    def train_chunk(self, state: Any) -> tuple[Any, dict[str, jax.Array]]:
        return self._chunk(self.hparams, state)

    def evaluate(self, state: Any, keys: jax.Array | Sequence[jax.Array]) -> dict[str, jax.Array]:
        return self._evaluate(self.hparams, state, jnp.stack(list(keys)))

    def member(self, tree: Any, i: int) -> Any:
        """Member ``i``'s part of a batched pytree."""
        return jax.tree.map(lambda x: x[i], tree)

    def stack(self, trees: Sequence[Any]) -> Any:
        """The batched pytree of one tree per member (the inverse of :meth:`member`)."""
        return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)

    def split(self, metrics: Mapping[str, Any]) -> list[dict[str, Any]]:
        """One metrics dict per member, from ``{name: [K]}``."""
        return [{name: v[i] for name, v in metrics.items()} for i in range(self.size)]

    def abstract_init(self, keys: jax.Array | Sequence[jax.Array]) -> Any:
        """:meth:`init`'s result as shapes, dtypes and shardings, without running it."""
        return loop.abstract_call(self.init, keys)

    def compile_chunk(self, state: Any) -> float:
        """Seconds to compile ``train_chunk`` for ``state`` (lands in jit's cache)."""
        return loop.aot_compile(self._chunk, self.hparams, state)

    def compile_evaluate(self, state: Any, keys: jax.Array | Sequence[jax.Array]) -> float:
        return loop.aot_compile(self._evaluate, self.hparams, state, jnp.stack(list(keys)))

    def programs_loaded(self) -> int:
        return 0  # a sweep's vmapped program is traced each time (mpo_jax.program_cache serves single runs)


def make_batched_trainer(members: Sequence[PreparedRun]) -> BatchedTrainer:
    """The :class:`BatchedTrainer` of prepared runs that share one batch key."""
    run = members[0].run_config
    kwargs = prepare.env_kwargs(run)
    env = prepare.env_factory(run.env, run.num_envs, **kwargs)
    eval_env = prepare.env_factory(run.env, run.eval_num_envs, **kwargs)
    return BatchedTrainer(members[0].algorithm, [m.algo_config for m in members], env, eval_env,
                          env_steps_per_chunk=int(members[0].trainer.env_steps_per_chunk))


def train_batch(members: Sequence[PreparedRun], log: Callable[[str], None] | None = None) -> list[TrainResult]:
    """Trains prepared runs (one batch key, same ``total_env_steps``) as one program.

    Each member's run directory gets what :func:`mpo_jax.runs.loop.train` writes
    (config.json, metrics.jsonl, tb/, checkpoints/, learning_curve.png,
    summary.json). Returns one :class:`TrainResult` per member, in order.

    Raises:
      RunLockedError: another process writes a member's directory (nothing was written).
    """
    log = log or PlainProgress().message
    members = list(members)
    locks: list[run_lock.RunLock] = []
    try:
        for m in members:
            m.paths.root.mkdir(parents=True, exist_ok=True)
            locks.append(run_lock.acquire(m.paths.root, "sweep"))
    except BaseException:
        for lock in locks:
            lock.release()
        raise
    try:
        program = make_batched_trainer(members)
        return loop.train_members(members, program, BatchDisplay(log, members[0].run_config.env),
                                  resume_hint=lambda p: "it continues from there when the sweep starts again")
    finally:
        for lock in locks:
            lock.release()
