"""Replay buffer: circular insert, valid-sequence sampling, against a python model."""

import collections

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpo_jax import replay as replay_lib


def _rows(start, num_rows, num_envs):
    # Value encodes (time, env) so every sampled element says where it came from.
    t = np.arange(start, start + num_rows)[:, None]
    e = np.arange(num_envs)[None, :]
    return {"x": jnp.asarray(t * 100 + e, jnp.float32), "y": jnp.asarray(np.stack([t + 0 * e] * 2, -1), jnp.int32)}


def test_insert_wraps_and_tracks_fill():
    num_envs, cap, unroll = 3, 8, 2
    replay = replay_lib.init_replay(jax.tree.map(lambda x: x[0], _rows(0, 1, num_envs)), cap)
    model = [collections.deque(maxlen=cap) for _ in range(num_envs)]
    for i in range(7):  # 14 rows > capacity 8: wraps
        rows = _rows(i * unroll, unroll, num_envs)
        replay = replay_lib.insert(replay, rows)
        for t in range(unroll):
            for e in range(num_envs):
                model[e].append(float(rows["x"][t, e]))
        assert int(replay.filled) == min((i + 1) * unroll, cap)
        assert int(replay.insert_pos) == ((i + 1) * unroll) % cap
    # Read the buffer back in age order and compare with the deque model.
    oldest = (int(replay.insert_pos) - int(replay.filled)) % cap
    order = [(oldest + k) % cap for k in range(int(replay.filled))]
    for e in range(num_envs):
        np.testing.assert_array_equal(np.asarray(replay.data["x"])[order, e], np.array(model[e]))


def test_capacity_must_be_multiple_of_unroll():
    replay = replay_lib.init_replay(jax.tree.map(lambda x: x[0], _rows(0, 1, 2)), 7)
    with pytest.raises(ValueError, match="multiple of the rollout length"):
        replay_lib.insert(replay, _rows(0, 2, 2))


def test_insert_checks_every_leaf_and_names_it():
    replay = replay_lib.init_replay(jax.tree.map(lambda x: x[0], _rows(0, 1, 3)), 8)
    good = _rows(0, 2, 3)
    # Leaves with different numbers of steps (was: cursor moved by the first leaf's U).
    uneven = dict(good, y=_rows(0, 4, 3)["y"])
    with pytest.raises(ValueError, match=r"same number of rollout steps U; leaf \['y'\] has 4"):
        replay_lib.insert(replay, uneven)
    # A missing U axis, or a wrong E, names the leaf and the expected shape.
    with pytest.raises(ValueError, match=r"leaf \['x'\] must have shape \[U, 3\].*got \(3,\)"):
        replay_lib.insert(replay, dict(good, x=good["x"][0]))
    with pytest.raises(ValueError, match=r"leaf \['y'\] must have shape \[U, 3, 2\].*got \(2, 4, 2\)"):
        replay_lib.insert(replay, dict(good, y=jnp.zeros((2, 4, 2), jnp.int32)))
    # Floats into an integer leaf would be truncated.
    with pytest.raises(ValueError, match=r"leaf \['y'\] is stored as int32"):
        replay_lib.insert(replay, dict(good, y=good["y"].astype(jnp.float32) + 0.5))
    assert int(replay_lib.insert(replay, good).filled) == 2


@pytest.mark.parametrize("num_inserts", [2, 3, 9])  # partially filled, exactly full, wrapped
def test_sampled_sequences_are_contiguous_and_never_cross_the_write_head(num_inserts):
    num_envs, cap, unroll, seq = 4, 12, 4, 5
    replay = replay_lib.init_replay(jax.tree.map(lambda x: x[0], _rows(0, 1, num_envs)), cap)
    for i in range(num_inserts):
        replay = replay_lib.insert(replay, _rows(i * unroll, unroll, num_envs))
    batch = jax.jit(replay_lib.sample_sequences, static_argnums=(2, 3))(replay, jax.random.PRNGKey(0), 4096, seq)
    x = np.asarray(batch["x"])  # [L, B]
    assert x.shape == (seq, 4096)
    t, e = x // 100, x % 100
    # Same env along a sequence and consecutive times: no splice across the head.
    assert np.all(e == e[0:1])
    np.testing.assert_array_equal(np.diff(t, axis=0), 1)
    newest = num_inserts * unroll - 1
    oldest = max(0, newest + 1 - cap)
    assert t.min() >= oldest and t.max() <= newest
    # Uniform over all valid starts and envs.
    starts = collections.Counter(zip(t[0].tolist(), e[0].tolist()))
    num_valid = (newest - seq + 1 - oldest + 1) * num_envs
    assert len(starts) == num_valid
    counts = np.array(list(starts.values()))
    expected = 4096 / num_valid
    assert np.all(np.abs(counts - expected) < 5 * np.sqrt(expected))
    np.testing.assert_array_equal(np.asarray(batch["y"])[..., 0], t)


def test_sampling_does_not_recompile_as_buffer_fills():
    num_envs, cap = 2, 16
    replay = replay_lib.init_replay(jax.tree.map(lambda x: x[0], _rows(0, 1, num_envs)), cap)
    traces = collections.Counter()

    def counted(name, fn):
        def wrapped(*args):
            traces[name] += 1  # runs only while tracing
            return fn(*args)
        return wrapped

    sample = jax.jit(counted("sample", lambda r, k: replay_lib.sample_sequences(r, k, 8, 3)))
    insert = jax.jit(counted("insert", replay_lib.insert))
    for i in range(6):  # fills, then wraps
        replay = insert(replay, _rows(i * 4, 4, num_envs))
        sample(replay, jax.random.PRNGKey(i))
    assert traces == {"sample": 1, "insert": 1}
