"""Categorical critic pieces against C51's projection written as a numpy loop."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpo_jax.losses import categorical


def _np_projection(values, probs, support):
    """C51, Bellemare et al. 2017, Algorithm 1: split each mass between the atoms l = floor(b), u = ceil(b)."""
    v_min, v_max, k = support[0], support[-1], len(support)
    delta = (v_max - v_min) / (k - 1)
    out = np.zeros(values.shape[:-1] + (k,))
    for idx in np.ndindex(values.shape[:-1]):
        for v, p in zip(values[idx], probs[idx]):
            b = (min(max(v, v_min), v_max) - v_min) / delta
            lo, hi = int(np.floor(b)), int(np.ceil(b))
            if lo == hi:
                out[idx + (lo,)] += p
            else:
                out[idx + (lo,)] += p * (hi - b)
                out[idx + (hi,)] += p * (b - lo)
    return out


def test_projection_matches_the_c51_loop():
    rng = np.random.default_rng(0)
    support = np.linspace(-10.0, 10.0, 11)
    values = rng.uniform(-14.0, 14.0, size=(3, 4, 7))  # some beyond the support: clipped
    values[0, 0, :3] = [-10.0, 0.0, 4.0]  # on atoms
    probs = rng.dirichlet(np.ones(7), size=(3, 4))
    out = categorical.categorical_projection(jnp.asarray(values, jnp.float32), jnp.asarray(probs, jnp.float32),
                                             jnp.asarray(support, jnp.float32))
    ref = _np_projection(values, probs, support)
    np.testing.assert_allclose(out, ref, atol=1e-5)
    np.testing.assert_allclose(np.asarray(out).sum(-1), 1.0, atol=1e-5)
    # Inside the support the projection keeps the mean.
    inside = np.clip(values, -10, 10)
    np.testing.assert_allclose(np.asarray(out) @ support, (probs * inside).sum(-1), atol=1e-4)


def test_td_targets_shift_and_shrink_the_next_distribution_and_stop_at_terminations():
    support = jnp.linspace(0.0, 10.0, 11)
    next_probs = jnp.zeros((2, 11)).at[:, 5].set(1.0)  # Z' = 5 surely
    reward, discount = jnp.array([1.0, 1.0]), jnp.array([1.0, 0.0])
    t = categorical.categorical_td_targets(reward, discount, next_probs, support, 0.8)
    np.testing.assert_allclose(np.asarray(t[0]), np.eye(11)[5], atol=1e-6)  # 1 + 0.8 * 5 = 5: an atom
    np.testing.assert_allclose(np.asarray(t[1]), np.eye(11)[1], atol=1e-6)  # terminal: r alone
    assert jax.grad(lambda p: jnp.sum(categorical.categorical_td_targets(reward, discount, p, support, 0.8)))(
        next_probs).sum() == 0.0  # targets are stopped


def test_cross_entropy_is_minimised_by_the_target():
    target = jnp.array([0.1, 0.6, 0.3])
    loss = lambda logits: categorical.categorical_cross_entropy(logits, target)
    best = jnp.log(target)
    assert float(loss(best)) < float(loss(best + jnp.array([0.3, -0.2, 0.0])))
    np.testing.assert_allclose(jax.grad(loss)(best), 0.0, atol=1e-6)
    np.testing.assert_allclose(categorical.categorical_mean(best, jnp.array([0.0, 1.0, 2.0])), 1.2, rtol=1e-6)


def test_bad_support_is_refused():
    with pytest.raises(ValueError, match="num_atoms >= 2"):
        categorical.atoms(0.0, 1.0, 1)
    with pytest.raises(ValueError, match="v_max > v_min"):
        categorical.atoms(1.0, 0.0, 11)
