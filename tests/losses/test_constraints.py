"""The KL-constraint Lagrangians of mpo_jax.losses.constraints against numpy formulas on random batches."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpo_jax.losses import constraints, mpo, vmpo
from mpo_jax.losses.constraints import LagrangePenalty

f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731


def _np_lagrangian(kl_bd, alpha, eps, per_dim, mask=None):
    """sum_D [alpha KL + alpha (eps - KL)] with KL the (masked) mean over states, in float64."""
    kl_bd = np.asarray(kl_bd, np.float64)
    w = np.ones(kl_bd.shape[0]) if mask is None else np.asarray(mask, np.float64)
    kl_d = (w[:, None] * kl_bd).sum(0) / max(w.sum(), 1e-8)
    kl = kl_d if per_dim else kl_d.sum()
    kept = 1.0 if w.sum() > 0 else 0.0
    loss_alpha = np.sum(alpha * (eps * kept - kl))
    penalty = np.sum(alpha * kl)
    return dict(loss=penalty + loss_alpha, kl=np.mean(kl), kl_per_dim=kl_d, loss_alpha=loss_alpha,
                penalty_kl=penalty, alpha=np.mean(alpha))


def _np_kl_gauss(m_p, s_p, m_q, s_q):
    return np.log(s_q / s_p) + (s_p ** 2 + (m_p - m_q) ** 2) / (2 * s_q ** 2) - 0.5


@pytest.mark.parametrize("per_dim", [False, True])
@pytest.mark.parametrize("masked", [False, True])
def test_kl_constraint_matches_numpy_on_a_random_batch(per_dim, masked):
    rng = np.random.default_rng(11)
    b, d = 9, 4
    kl_bd = rng.uniform(0.0, 0.2, size=(b, d))
    alpha = rng.uniform(0.1, 3.0, size=d) if per_dim else np.float64(1.7)
    eps = 0.03
    mask = (rng.random(b) > 0.4).astype(np.float64) if masked else None
    ref = _np_lagrangian(kl_bd, alpha, eps, per_dim, mask)
    penalty = LagrangePenalty(f32(alpha), eps, per_dim)
    loss, extras = constraints.kl_constraint(f32(kl_bd), penalty, None if mask is None else f32(mask))
    np.testing.assert_allclose(loss, ref["loss"], rtol=1e-5, atol=1e-7)
    for name in ConstraintFields:
        np.testing.assert_allclose(getattr(extras, name), ref[name], rtol=1e-5, atol=1e-7, err_msg=name)
    # The multiplier gets eps - KL, the KLs get alpha times their state weight / count.
    g_kl, g_alpha = jax.grad(
        lambda k, a: constraints.kl_constraint(k, LagrangePenalty(a, eps, per_dim),
                                               None if mask is None else f32(mask))[0],
        argnums=(0, 1))(f32(kl_bd), f32(alpha))
    kl = ref["kl_per_dim"] if per_dim else ref["kl_per_dim"].sum()
    np.testing.assert_allclose(g_alpha, eps - kl, rtol=1e-4, atol=1e-6)
    w = np.ones(b) if mask is None else mask
    np.testing.assert_allclose(g_kl, (w / w.sum())[:, None] * np.broadcast_to(alpha, (d,))[None], rtol=1e-5)
    # Diagnostics carry no gradient.
    g = jax.grad(lambda k: sum(jax.tree.leaves(constraints.kl_constraint(k, penalty)[1])).sum())(f32(kl_bd))
    np.testing.assert_array_equal(g, np.zeros_like(g))


ConstraintFields = constraints.ConstraintExtras._fields


def test_an_all_masked_batch_leaves_the_multiplier_without_gradient():
    kl = f32(np.full((5, 2), 0.3))
    g = jax.grad(lambda a: constraints.kl_constraint(kl, LagrangePenalty(a, 0.1, True), jnp.zeros(5))[0])(
        f32([1.0, 2.0]))
    np.testing.assert_array_equal(g, np.zeros(2))


@pytest.mark.parametrize("per_dim", [False, True])
def test_decoupled_trust_region_matches_numpy_and_is_shared_by_mpo_and_vmpo(per_dim):
    rng = np.random.default_rng(3)
    n, b, d = 6, 8, 3
    tm, ts = rng.normal(size=(b, d)), rng.uniform(0.3, 1.5, size=(b, d))
    om, os_ = tm + 0.2 * rng.normal(size=(b, d)), ts * rng.uniform(0.7, 1.3, size=(b, d))
    am = rng.uniform(0.5, 2.0, size=d) if per_dim else np.float64(1.2)
    as_ = rng.uniform(0.5, 2.0, size=d) if per_dim else np.float64(0.4)
    em, es = 0.02, 0.004
    mask = np.array([1, 1, 0, 1, 1, 0, 1, 1], np.float64)
    ref_m = _np_lagrangian(_np_kl_gauss(tm, ts, om, ts), am, em, per_dim, mask)
    ref_s = _np_lagrangian(_np_kl_gauss(tm, ts, tm, os_), as_, es, per_dim, mask)
    pens = LagrangePenalty(f32(am), em, per_dim), LagrangePenalty(f32(as_), es, per_dim)
    stats = tuple(f32(x) for x in (om, os_, tm, ts))
    loss, extras = constraints.decoupled_gaussian_kl_constraint(*stats, *pens, f32(mask))
    np.testing.assert_allclose(loss, ref_m["loss"] + ref_s["loss"], rtol=1e-5, atol=1e-6)
    for half, ref in (("mean", ref_m), ("std", ref_s)):
        for name in ConstraintFields:
            np.testing.assert_allclose(getattr(getattr(extras, half), name), ref[name], rtol=1e-5, atol=1e-7,
                                       err_msg=f"{half}.{name}")
    # V-MPO's trust region is the same function, in the same argument order.
    v_loss, v_extras = vmpo.gaussian_kl_constraint(*stats, *pens, f32(mask))
    chex.assert_trees_all_equal((v_loss, v_extras), (loss, extras))
    # MPO's M-step is the weighted likelihood of each half plus that trust region.
    logits = rng.normal(size=(n, b))
    w = np.exp(logits) / np.exp(logits).sum(0)
    a = tm + ts * rng.normal(size=(n, b, d))
    log_n = lambda x, m, s: -0.5 * ((x - m) / s) ** 2 - np.log(s) - 0.5 * np.log(2 * np.pi)  # noqa: E731
    nll = lambda m, s: -np.sum(mask * np.sum(w * log_n(a, m, s).sum(-1), 0)) / mask.sum()  # noqa: E731
    m_loss, m_extras = mpo.decoupled_gaussian_m_step(f32(w), f32(a), *stats, *pens, f32(mask))
    np.testing.assert_allclose(m_loss, nll(om, ts) + nll(tm, os_) + ref_m["loss"] + ref_s["loss"],
                               rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(m_extras.loss_policy_mean, nll(om, ts), rtol=1e-5)
    np.testing.assert_allclose(m_extras.loss_policy_std, nll(tm, os_), rtol=1e-5)
    chex.assert_trees_all_close((m_extras.mean, m_extras.std), (extras.mean, extras.std), rtol=1e-6)


def test_categorical_constraint_is_the_one_dimensional_kl_constraint():
    rng = np.random.default_rng(5)
    online, target = f32(rng.normal(size=(7, 4))), f32(rng.normal(size=(7, 4)))
    p = jax.nn.softmax(np.asarray(target, np.float64), -1)
    q = jax.nn.softmax(np.asarray(online, np.float64), -1)
    kl_b = np.sum(p * (np.log(p) - np.log(q)), -1)
    ref = _np_lagrangian(kl_b[:, None], 0.6, 0.01, False)
    loss, extras = vmpo.categorical_kl_constraint(online, target, LagrangePenalty(f32(0.6), 0.01))
    np.testing.assert_allclose(loss, ref["loss"], rtol=1e-5)
    for name in ConstraintFields:
        np.testing.assert_allclose(getattr(extras, name), ref[name], rtol=1e-5, atol=1e-7, err_msg=name)
    with pytest.raises(ValueError, match="per_dimension"):
        vmpo.categorical_kl_constraint(online, target, LagrangePenalty(f32([0.6]), 0.01, True))


def test_lagrange_penalty_is_a_pytree_with_a_static_per_dimension_flag():
    pen = LagrangePenalty(f32([1.0, 2.0]), f32(0.1), True)
    leaves, treedef = jax.tree.flatten(pen)
    assert len(leaves) == 2 and jax.tree.unflatten(treedef, leaves).per_dimension is True
    assert jax.tree.structure(LagrangePenalty(f32(1.0), 0.1, False)) != jax.tree.structure(
        LagrangePenalty(f32(1.0), 0.1, True))
    # A population of multipliers and bounds (e.g. a vmapped sweep) with one flag.
    kl = f32(np.full((3, 2), 0.05))
    pens = LagrangePenalty(f32([[1.0, 1.0], [2.0, 2.0]]), f32([0.1, 0.2]), True)
    losses = jax.vmap(lambda p: constraints.kl_constraint(kl, p)[0])(pens)
    np.testing.assert_allclose(losses, [2 * 0.1, 4 * 0.2], rtol=1e-6)
    # Gradients with respect to a penalty reach its leaves.
    g = jax.grad(lambda p: constraints.kl_constraint(kl, p)[0])(pen)
    np.testing.assert_allclose(g.alpha, [0.05, 0.05], rtol=1e-5)
    np.testing.assert_allclose(g.epsilon, 3.0, rtol=1e-6)
    assert g.per_dimension is True
