"""Running observation statistics against numpy on the concatenated data."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpo_jax.running_stats import init_stats, normalize, update_stats


def test_init_is_identity():
    stats = init_stats(3)
    x = jnp.array([[0.5, -2.0, 3.0]])
    np.testing.assert_allclose(normalize(stats, x), x, rtol=1e-6)
    assert float(stats.count) == 0.0
    # Statistics that saw no data (normalisation off) do not clip either.
    big = jnp.array([[12.5, -40.0, 3.0]])
    np.testing.assert_array_equal(normalize(stats, big, clip=10.0), big)


def test_batches_match_numpy_on_concatenation():
    rng = np.random.default_rng(0)
    # Offset mean >> std to exercise the cancellation the merge must avoid.
    batches = [rng.normal(1000.0, 0.1 + i, size=(n, 3)).astype(np.float32) for i, n in enumerate([1, 7, 64, 3])]
    stats = init_stats(3)
    for b in batches:
        stats = update_stats(stats, jnp.asarray(b))
    data = np.concatenate(batches).astype(np.float64)
    assert float(stats.count) == len(data)
    np.testing.assert_allclose(stats.mean, data.mean(0), rtol=1e-6)
    np.testing.assert_allclose(stats.var, data.var(0), rtol=1e-3)


def test_leading_dims_are_flattened_and_jittable():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(4, 5, 2)).astype(np.float32)
    stats = jax.jit(update_stats)(init_stats(2), jnp.asarray(x))
    flat = x.reshape(-1, 2)
    np.testing.assert_allclose(stats.mean, flat.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(stats.var, flat.var(0), rtol=1e-5)


def test_many_updates_under_scan():
    rng = np.random.default_rng(2)
    x = rng.uniform(-3, 5, size=(200, 16, 4)).astype(np.float32)
    stats, _ = jax.lax.scan(lambda s, b: (update_stats(s, b), None), init_stats(4), jnp.asarray(x))
    flat = x.reshape(-1, 4).astype(np.float64)
    np.testing.assert_allclose(stats.mean, flat.mean(0), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(stats.var, flat.var(0), rtol=1e-4)


def test_normalize_standardises_and_clips():
    rng = np.random.default_rng(3)
    x = rng.normal(5.0, 2.0, size=(1000, 2)).astype(np.float32)
    stats = update_stats(init_stats(2), jnp.asarray(x))
    z = normalize(stats, jnp.asarray(x))
    np.testing.assert_allclose(np.mean(z, 0), 0.0, atol=1e-4)
    np.testing.assert_allclose(np.std(z, 0), 1.0, atol=1e-3)
    far = normalize(stats, jnp.array([[1e6, -1e6]]), clip=10.0)
    np.testing.assert_allclose(far, [[10.0, -10.0]])


def test_constant_dimension_is_safe():
    stats = update_stats(init_stats(2), jnp.array([[1.0, 2.0], [1.0, 3.0]]))
    z = normalize(stats, jnp.array([[1.0, 2.5]]))
    assert np.all(np.isfinite(z))
    assert float(z[0, 0]) == 0.0


def test_bad_shapes():
    with pytest.raises(ValueError, match=r"\[\.\.\., 3\]"):
        update_stats(init_stats(3), jnp.zeros((4, 2)))
    with pytest.raises(ValueError, match="positive int"):
        init_stats(0)
