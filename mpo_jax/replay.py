"""On-device circular replay of sequences.

Legend: ``C`` time capacity per env, ``E`` number of envs, ``U`` rows inserted at
once (a rollout of ``U`` steps of every env), ``L`` sampled sequence length,
``B`` sampled sequences.

The buffer is a pytree of arrays ``[C, E, ...]`` living in device memory: every
env owns one column, a rollout writes ``U`` consecutive rows of all columns, and a
sequence is ``L`` consecutive rows of one column. Keeping each env's history
contiguous in time makes a sequence a strided gather instead of a pointer chase,
and keeps episode structure (``done`` flags) available for Retrace.

All functions are pure and jittable; the buffer's shapes never change, so a
sampling function compiled once serves the whole run.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np


class ReplayState(NamedTuple):
    """Replay storage and cursors.

    Attributes:
      data: pytree with leaves ``[C, E, ...]``.
      insert_pos: int32 row where the next rollout is written.
      filled: int32 number of valid rows (``<= C``).
    """

    data: Any
    insert_pos: jax.Array
    filled: jax.Array


def init_replay(example_row: Any, capacity: int) -> ReplayState:
    """Allocates a zeroed buffer.

    Args:
      example_row: pytree with leaves ``[E, ...]`` (one env step of all envs); only
        its shapes and dtypes are used.
      capacity: rows per env (``C``).
    """
    if capacity < 1:
        raise ValueError(f"replay capacity must be >= 1 row per env, got {capacity}")
    data = jax.tree.map(
        lambda x: jnp.zeros((capacity,) + tuple(x.shape), x.dtype), example_row
    )
    return ReplayState(data, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))


def capacity_of(replay: ReplayState) -> int:
    return jax.tree.leaves(replay.data)[0].shape[0]


def insert(replay: ReplayState, rows: Any) -> ReplayState:
    """Writes a rollout ``[U, E, ...]`` at the insert position (circularly).

    ``C`` must be a multiple of ``U`` (checked at trace time), so a rollout never
    straddles the end of the buffer and the write is one ``dynamic_update_slice``.
    """
    capacity = capacity_of(replay)
    chex.assert_trees_all_equal_structs(replay.data, rows)
    bufs, _ = jax.tree_util.tree_flatten_with_path(replay.data)
    news = jax.tree.leaves(rows)
    num_rows = None
    for (path, buf), new in zip(bufs, news):
        name = jax.tree_util.keystr(path) or "rows"
        shape = tuple(np.shape(new))
        if len(shape) != buf.ndim or shape[1:] != buf.shape[1:]:
            raise ValueError(
                f"replay insert: leaf {name} must have shape [U, {', '.join(map(str, buf.shape[1:]))}] "
                f"(U rollout steps, then the row shape [E, ...] the buffer was made with), got {shape}"
            )
        if num_rows is None:
            num_rows = shape[0]
        elif shape[0] != num_rows:
            raise ValueError(
                f"replay insert: every leaf needs the same number of rollout steps U; leaf {name} has "
                f"{shape[0]}, the first leaf {num_rows}"
            )
        new_dtype = jnp.result_type(new)
        if jnp.issubdtype(buf.dtype, jnp.integer) and not jnp.issubdtype(new_dtype, jnp.integer) \
                and new_dtype != jnp.bool_:
            raise ValueError(f"replay insert: leaf {name} is stored as {buf.dtype}; got {new_dtype}, "
                             "which would be truncated")
    if num_rows is None or num_rows < 1:
        raise ValueError(f"replay insert: a rollout needs U >= 1 steps, got {num_rows}")
    if capacity % num_rows:
        raise ValueError(
            f"replay capacity ({capacity} rows per env) must be a multiple of the "
            f"rollout length U ({num_rows})"
        )

    def write(buf, new):
        start = (replay.insert_pos,) + (0,) * (buf.ndim - 1)
        return jax.lax.dynamic_update_slice(buf, new.astype(buf.dtype), start)

    data = jax.tree.map(write, replay.data, rows)
    insert_pos = (replay.insert_pos + num_rows) % capacity
    filled = jnp.minimum(replay.filled + num_rows, capacity)
    return ReplayState(data, insert_pos, filled)


def sample_sequences(
    replay: ReplayState, key: jax.Array, num_sequences: int, sequence_length: int
) -> Any:
    """Samples ``B`` sequences of ``L`` consecutive steps, uniformly.

    Every valid (env, start) pair is equally likely: a start is valid when all
    ``L`` rows lie in the written region and do not cross the write head (which
    would splice the newest data onto the oldest). Requires ``filled >= L``; the
    caller ensures it by prefilling.

    Returns:
      pytree with leaves ``[L, B, ...]`` (time-major, as the losses expect).
    """
    num_envs = jax.tree.leaves(replay.data)[0].shape[1]
    rows, env_idx = _sample_indices(replay, key, num_sequences, sequence_length, num_envs)
    return jax.tree.map(lambda buf: buf[rows, env_idx[None, :]], replay.data)


def _sample_indices(replay: ReplayState, key: jax.Array, num_sequences: int, sequence_length: int,
                    num_envs: int) -> tuple[jax.Array, jax.Array]:
    """Rows ``[L, B]`` and env columns ``[B]`` of ``B`` uniform sequences among ``num_envs``."""
    capacity = capacity_of(replay)
    if sequence_length > capacity:
        raise ValueError(
            f"sequence_length {sequence_length} exceeds replay capacity of "
            f"{capacity} rows per env"
        )
    env_key, start_key = jax.random.split(key)
    env_idx = jax.random.randint(env_key, (num_sequences,), 0, num_envs)
    num_starts = jnp.maximum(replay.filled - sequence_length + 1, 1)
    offset = jax.random.randint(start_key, (num_sequences,), 0, num_starts)
    oldest = (replay.insert_pos - replay.filled) % capacity
    start = (oldest + offset) % capacity
    rows = (start[None, :] + jnp.arange(sequence_length)[:, None]) % capacity  # [L, B]
    return rows, env_idx


def sample_sequences_sharded(
    replay: ReplayState, key: jax.Array, num_sequences: int, sequence_length: int,
    axis_name: str, num_devices: int,
) -> Any:
    """:func:`sample_sequences` of a buffer whose env columns are split over devices.

    Runs inside ``shard_map`` over ``axis_name`` with ``num_devices`` entries; each
    device holds columns ``[d * E_l, (d + 1) * E_l)`` of the global ``[C, E, ...]``
    buffer (``insert_pos`` and ``filled`` replicated). The ``B`` indices are drawn
    exactly as the single-device call draws them for the global buffer (same key,
    same ``E``); each device gathers the sequences whose column it holds (zeros for
    the others) and a reduce-scatter (``psum_scatter``) over the batch axis leaves
    device ``d`` with sequences ``[d * B / N, (d + 1) * B / N)`` of the global
    sample. Adding zeros is exact, so the concatenation over devices *is* the
    single-device batch. Communication: ``L x B`` rows per call.

    Returns:
      pytree with leaves ``[L, B / N, ...]``.
    """
    if num_sequences % num_devices:
        raise ValueError(f"{num_sequences} sequences do not split over {num_devices} devices")
    local_envs = jax.tree.leaves(replay.data)[0].shape[1]
    rows, env_idx = _sample_indices(replay, key, num_sequences, sequence_length, local_envs * num_devices)
    mine = (env_idx // local_envs) == jax.lax.axis_index(axis_name)  # [B]
    column = env_idx % local_envs

    def take(buf):
        seq = buf[rows, column[None, :]]  # [L, B, ...]
        keep = mine.reshape((1, -1) + (1,) * (seq.ndim - 2))
        seq = jnp.where(keep, seq, jnp.zeros((), seq.dtype))
        return jax.lax.psum_scatter(seq, axis_name, scatter_dimension=1, tiled=True)

    return jax.tree.map(take, replay.data)
