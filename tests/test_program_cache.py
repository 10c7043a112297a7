"""The program cache (mpo_jax.program_cache): a stored program is used instead of tracing, gives
the same numbers as the jitted function, and anything unusable falls back to tracing."""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpo_jax import program_cache
from mpo_jax.program_cache import ProgramCache

pytest.importorskip("flatbuffers")  # jax.export's serialisation


def _counted():
    """A jitted function of a (dict, array) pytree that counts its traces."""
    traces = []

    def f(state, key):
        traces.append(1)
        noise = jax.random.normal(key, state["x"].shape)
        return {"x": state["x"] * 2.0 + noise, "n": state["n"] + 1}, jnp.sum(state["x"])

    return jax.jit(f), traces


def _state():
    return {"x": jnp.arange(6.0).reshape(2, 3), "n": jnp.asarray(3, jnp.int32)}


def test_a_second_cache_on_the_same_directory_loads_the_program_without_tracing(tmp_path):
    fn, traces = _counted()
    key = jax.random.PRNGKey(1)
    expected = jax.device_get(fn(_state(), key))
    assert len(traces) == 1

    first = ProgramCache(tmp_path, {"run": "a"}).wrap("step", fn)
    got_first = jax.device_get(first(_state(), key))
    assert first.hits == 0 and len(traces) == 1  # exported from jit's own trace of it
    assert len(list(tmp_path.glob("*.program"))) == 1

    fn2, traces2 = _counted()  # a fresh function object: as in a new process
    second = ProgramCache(tmp_path, {"run": "a"}).wrap("step", fn2)
    got_second = jax.device_get(second(_state(), key))
    assert second.hits == 1 and traces2 == []  # loaded, never traced
    for got in (got_first, got_second):
        np.testing.assert_array_equal(got[0]["x"], expected[0]["x"])
        assert int(got[0]["n"]) == 4 and float(got[1]) == float(expected[1])


def test_the_key_covers_the_description_and_the_argument_shapes(tmp_path):
    fn, traces = _counted()
    key = jax.random.PRNGKey(0)
    ProgramCache(tmp_path, {"run": "a"}).wrap("step", fn)(_state(), key)
    other = ProgramCache(tmp_path, {"run": "b"}).wrap("step", fn)
    other(_state(), key)
    assert other.hits == 0
    same = ProgramCache(tmp_path, {"run": "a"}).wrap("step", fn)
    wider = {"x": jnp.zeros((4, 3)), "n": jnp.asarray(0, jnp.int32)}
    out, total = same(wider, key)
    assert same.hits == 0 and out["x"].shape == (4, 3)  # another signature: its own program
    assert len(list(tmp_path.glob("*.program"))) == 3
    weak = {"x": jnp.arange(6.0).reshape(2, 3), "n": jnp.asarray(3)}  # a weakly typed int
    assert program_cache._signature((weak, key)) != program_cache._signature((_state(), key))


def test_a_corrupt_program_file_is_removed_reported_and_traced_again(tmp_path):
    fn, _ = _counted()
    key = jax.random.PRNGKey(2)
    expected = jax.device_get(fn(_state(), key))
    ProgramCache(tmp_path, {"run": "a"}).wrap("step", fn)(_state(), key)
    (path,) = tmp_path.glob("*.program")
    path.write_bytes(path.read_bytes()[:100])  # truncated
    notes = []
    cached = ProgramCache(tmp_path, {"run": "a"}, note=notes.append).wrap("step", fn)
    got = jax.device_get(cached(_state(), key))
    np.testing.assert_array_equal(got[0]["x"], expected[0]["x"])
    assert cached.hits == 0 and len(notes) == 1 and "could not be loaded" in notes[0] and path.name in notes[0]
    again = ProgramCache(tmp_path, {"run": "a"}).wrap("step", fn)  # rewritten by the traced run
    again(_state(), key)
    assert again.hits == 1


def test_donate_first_donates_the_state_buffers(tmp_path):
    fn, _ = _counted()
    cached = ProgramCache(tmp_path, {"run": "a"}).wrap("step", fn, donate_first=True)
    state = _state()
    cached.precompile(state, jax.random.PRNGKey(0))
    out, _ = cached(state, jax.random.PRNGKey(0))
    assert out["x"].shape == (2, 3)
    if jax.default_backend() != "cpu":  # the CPU backend ignores donation
        assert state["x"].is_deleted()


def test_a_description_that_is_not_json_is_refused(tmp_path):
    with pytest.raises(ValueError, match="not JSON-serialisable"):
        ProgramCache(tmp_path, {"run": object()})


def test_the_directory_is_pruned_to_its_cap_oldest_first(tmp_path):
    fn, _ = _counted()
    key = jax.random.PRNGKey(0)
    cache = ProgramCache(tmp_path, {"run": "a"}, max_bytes=10**9)
    for n in (1, 2, 3):
        cache.wrap("step", fn)({"x": jnp.zeros((n, 3)), "n": jnp.asarray(0, jnp.int32)}, key)
    files = sorted(tmp_path.glob("*.program"), key=lambda p: p.stat().st_mtime)
    assert len(files) == 3
    import os

    for i, p in enumerate(files):
        os.utime(p, (1000 + i, 1000 + i))
    cache.max_bytes = sum(p.stat().st_size for p in files[1:])
    cache.prune()
    assert sorted(tmp_path.glob("*.program")) == sorted(files[1:])


def test_a_trainer_chunk_from_the_cache_equals_the_jitted_chunk(tmp_path):
    """MPO's init, train_chunk and evaluate on a builtin task: stored by one cache (exported, not
    run), loaded by a second cache on a freshly built trainer, they give the jitted functions'
    state, metrics and evaluation to the bit."""
    from mpo_jax.agents.mpo import MPOConfig, make_trainer
    from mpo_jax.envs import make_env

    config = MPOConfig(policy_hidden_sizes=(16,), critic_hidden_sizes=(16,), num_samples=4, batch_sequences=4,
                       sequence_length=2, iterations_per_chunk=3, min_replay_size=16, replay_capacity=256)

    def build():
        return make_trainer(config, make_env("builtin:pendulum", 4), make_env("builtin:pendulum", 2))

    def wrapped(t):
        cache = ProgramCache(tmp_path, {"algo": "mpo", "config": repr(config)})
        return (cache.wrap("init", t.init), cache.wrap("train_chunk", t.train_chunk, True),
                cache.wrap("evaluate", t.evaluate))

    plain = build()
    key, ekey = jax.random.PRNGKey(3), jax.random.PRNGKey(4)
    s0 = plain.init(key)
    init, chunk, evaluate = wrapped(plain)
    init._program((key,))  # export and store only
    chunk._program((s0,))
    s1, m1 = plain.train_chunk(s0)
    evaluate._program((s1, ekey))
    e1 = plain.evaluate(s1, ekey)
    ref = jax.device_get((s1, m1, e1))
    assert len(list(tmp_path.glob("*.program"))) == 3

    init, chunk, evaluate = wrapped(build())
    s = init(key)
    chunk.precompile(s)
    s, m = chunk(s)
    e = evaluate(s, ekey)
    assert (init.hits, chunk.hits, evaluate.hits) == (1, 1, 1)
    got = jax.device_get((s, m, e))
    assert jax.tree.structure(got) == jax.tree.structure(ref)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(ref)):
        np.testing.assert_array_equal(a, b)


def test_the_signature_does_not_depend_on_object_addresses_in_static_node_data():
    """MJX keeps numpy arrays in its pytrees' static data, whose text is '<... object at 0x...>':
    two processes must still compute the same key for the same state."""

    class Box:
        def __repr__(self):
            return f"<Box object at {hex(id(self))}>"

    import dataclasses

    @dataclasses.dataclass
    class Node:
        x: jax.Array
        box: Box

    jax.tree_util.register_dataclass(Node, data_fields=["x"], meta_fields=["box"])

    def tree_of(box):
        return Node(jnp.zeros(2), box)

    a, b = program_cache._signature((tree_of(Box()),)), program_cache._signature((tree_of(Box()),))
    assert a == b and "0x" not in a


def test_a_program_file_stored_for_other_shapes_is_not_called(tmp_path, monkeypatch):
    """Should a file under this key hold a program of other input shapes (a key that failed to
    separate them), it is removed and the function traced, not called with the wrong arguments."""
    fn, _ = _counted()
    key = jax.random.PRNGKey(0)
    small = {"x": jnp.zeros((1, 3)), "n": jnp.asarray(0, jnp.int32)}
    ProgramCache(tmp_path, {"run": "a"}).wrap("step", fn)(small, key)
    (stored,) = tmp_path.glob("*.program")
    monkeypatch.setattr(program_cache, "_signature", lambda args: "one signature for all")
    cache = ProgramCache(tmp_path, {"run": "a"}, note=(notes := []).append)
    stored.rename(cache.path("step", (_state(), key)))
    cached = cache.wrap("step", fn)
    out, _ = cached(_state(), key)
    assert out["x"].shape == (2, 3) and cached.hits == 0
    assert len(notes) == 1 and "other argument shapes" in notes[0]
