"""Fixtures shared by several test folders."""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

import jax
import pytest

# The CLI turns JAX's persistent compilation cache on (mpo_jax.compile_cache); in the tests a user
# cache directory would outlive the run and a cache hit would hide the compilations some tests count.
# Off here and in the tests' subprocesses; tests/cli/test_compile_cache.py turns it on where it tests it.
os.environ["MPO_JAX_NO_COMPILE_CACHE"] = "1"

_CACHE_OPTIONS = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs",
                  "jax_persistent_cache_min_entry_size_bytes")


def _reset_cache() -> None:
    try:
        from jax._src import compilation_cache as cc

        cc.reset_cache()
    except (ImportError, AttributeError):  # private API moved: the cache is only a speed-up
        pass


@contextlib.contextmanager
def _persistent_cache(cache_dir: Path):
    saved = {n: getattr(jax.config, n) for n in _CACHE_OPTIONS}
    jax.config.update("jax_compilation_cache_dir", str(cache_dir))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    _reset_cache()
    try:
        yield
    finally:
        for n, v in saved.items():
            jax.config.update(n, v)
        _reset_cache()


@pytest.fixture
def compile_count():
    """A callable returning how many XLA backend compilations happened since the test began."""
    from jax._src import dispatch, monitoring

    count = [0]

    def listener(event, duration, **kw):
        if event == dispatch.BACKEND_COMPILE_EVENT:
            count[0] += 1

    monitoring.register_event_duration_secs_listener(listener)
    yield lambda: count[0]
    monitoring.unregister_event_duration_listener(listener)


@pytest.fixture(scope="session")
def persistent_xla_cache():
    """``with persistent_xla_cache(dir):`` caches every compiled XLA program in ``dir``
    (no size or compile-time threshold) and restores JAX's cache settings afterwards.
    Tests that build fresh trainers (new closures, same programs) then pay for each
    program's compilation once."""
    return _persistent_cache


def _n_step_reference(r, discount, done, v, gamma, n):
    """Python loop over ``[T, B]`` numpy sequences: the sum of up to ``n`` discounted rewards from
    each t, cut after an episode end (``done``) or at the sequence's end, plus gamma^m d v at the
    window's last step."""
    import numpy as np

    t_len, b_len = r.shape
    out = np.zeros_like(r)
    for b in range(b_len):
        for t in range(t_len):
            total = 0.0
            for i in range(n):
                s = t + i
                total += gamma ** i * r[s, b]
                if done[s, b] or i == n - 1 or s == t_len - 1:
                    total += gamma ** (i + 1) * discount[s, b] * v[s, b]
                    break
            out[t, b] = total
    return out


@pytest.fixture
def n_step_reference():
    """The n-step target reference loop (tests of the return estimators and of MPO's critic targets)."""
    return _n_step_reference
