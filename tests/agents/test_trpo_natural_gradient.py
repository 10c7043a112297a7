"""TRPO's natural-gradient step against independent references: numpy solves, explicit Fisher matrices."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree

from mpo_jax.distributions import categorical_log_prob, gaussian_log_prob
from mpo_jax.agents.trpo import natural_gradient as ng
from mpo_jax.losses import trpo


def _spd(n, seed=0):
    rng = np.random.default_rng(seed)
    m = rng.normal(size=(n, n))
    return m @ m.T / n + 0.5 * np.eye(n), rng.normal(size=n)


def test_conjugate_gradient_solves_spd_system():
    a, b = _spd(12)
    res = ng.conjugate_gradient(lambda v: jnp.asarray(a, jnp.float32) @ v, jnp.asarray(b, jnp.float32),
                                  iters=40, residual_tol=1e-10)
    expected = np.linalg.solve(a, b)
    np.testing.assert_allclose(res.x, expected, rtol=1e-3, atol=1e-3)
    assert float(res.residual) < 1e-3
    assert np.linalg.norm(b - a @ np.asarray(res.x)) < 1e-3
    # The tolerance stops the loop before the iteration budget (n = 12 steps suffice in exact arithmetic).
    assert int(res.iterations) < 40


def test_conjugate_gradient_few_iterations_reduce_residual_and_validate_iters():
    a, b = _spd(30, seed=1)
    mv = lambda v: jnp.asarray(a, jnp.float32) @ v
    r1 = ng.conjugate_gradient(mv, jnp.asarray(b, jnp.float32), iters=2)
    r2 = ng.conjugate_gradient(mv, jnp.asarray(b, jnp.float32), iters=10)
    assert int(r1.iterations) == 2 and int(r2.iterations) == 10
    assert float(r2.residual) < float(r1.residual) < np.linalg.norm(b)
    with pytest.raises(ValueError, match="iters"):
        ng.conjugate_gradient(mv, jnp.asarray(b), iters=0)


class _Tiny(nn.Module):
    out: int
    gaussian: bool

    @nn.compact
    def __call__(self, x):
        h = nn.tanh(nn.Dense(4)(x))
        if self.gaussian:
            return nn.Dense(self.out)(h), nn.softplus(nn.Dense(self.out)(h)) + 0.1
        return nn.Dense(self.out)(h)


def _tiny_policy(gaussian, seed=0):
    net = _Tiny(2 if gaussian else 3, gaussian)
    obs = jax.random.normal(jax.random.PRNGKey(seed), (16, 3))
    params = net.init(jax.random.PRNGKey(seed + 1), obs)
    flat, unravel = ravel_pytree(params)
    return net, obs, flat, unravel


def _mean_kl_fn(net, obs, flat0, unravel, gaussian):
    old = jax.lax.stop_gradient(net.apply(unravel(flat0), obs))

    def kl(flat):
        out = net.apply(unravel(flat), obs)
        if gaussian:
            return trpo.gaussian_mean_kl(*old, *out)
        return trpo.categorical_mean_kl(old, out)

    return kl


@pytest.mark.parametrize("gaussian", [False, True])
def test_fisher_vector_product_equals_full_kl_hessian(gaussian):
    net, obs, flat, unravel = _tiny_policy(gaussian)
    kl = _mean_kl_fn(net, obs, flat, unravel, gaussian)
    v = jax.random.normal(jax.random.PRNGKey(7), flat.shape)
    hessian = jax.jit(jax.hessian(kl))(flat)  # [P, P], by reverse-over-reverse
    damping = 0.1
    fvp = jax.jit(lambda p, u: ng.fisher_vector_product(kl, p, u, damping))(flat, v)
    np.testing.assert_allclose(fvp, hessian @ v + damping * v, rtol=1e-4, atol=1e-5)


def test_fisher_vector_product_equals_score_outer_product_expectation():
    # Independent reference: F = mean_s sum_a pi(a|s) grad log pi(a|s) grad log pi(a|s)^T.
    net, obs, flat, unravel = _tiny_policy(False, seed=3)
    kl = _mean_kl_fn(net, obs, flat, unravel, False)
    probs = jax.nn.softmax(net.apply(unravel(flat), obs))
    fisher = np.zeros((flat.size, flat.size))
    for a in range(3):
        scores = jax.jit(jax.jacobian(lambda p: categorical_log_prob(net.apply(unravel(p), obs),
                                                                     jnp.full((16,), a))))(flat)
        fisher += np.einsum("b,bi,bj->ij", np.asarray(probs[:, a]), scores, scores) / 16
    v = jax.random.normal(jax.random.PRNGKey(8), flat.shape)
    fvp = jax.jit(lambda p, u: ng.fisher_vector_product(kl, p, u, 0.0))(flat, v)
    np.testing.assert_allclose(fvp, fisher @ np.asarray(v),
                               rtol=1e-4, atol=1e-5)


def _batch_problem(gaussian, seed=0):
    net, obs, flat, unravel = _tiny_policy(gaussian, seed)
    key_a, key_adv = jax.random.split(jax.random.PRNGKey(seed + 10))
    old = net.apply(unravel(flat), obs)
    if gaussian:
        actions = old[0] + old[1] * jax.random.normal(key_a, old[0].shape)
        log_prob = lambda out: gaussian_log_prob(actions, *out)
    else:
        actions = jax.random.categorical(key_a, old)
        log_prob = lambda out: categorical_log_prob(out, actions)
    adv = jax.random.normal(key_adv, (16,))
    old_log_prob = log_prob(old)

    def loss_and_kl(p):
        out = net.apply(unravel(p), obs)
        kl = trpo.gaussian_mean_kl(*old, *out) if gaussian else trpo.categorical_mean_kl(old, out)
        return trpo.surrogate_loss(log_prob(out), old_log_prob, adv)[0], kl

    return loss_and_kl, flat


@pytest.mark.parametrize("gaussian", [False, True])
def test_trpo_step_respects_trust_region_and_improves_surrogate(gaussian):
    loss_and_kl, flat = _batch_problem(gaussian)
    max_kl = 0.01
    new, e = jax.jit(lambda p: ng.trpo_update(loss_and_kl, p, max_kl=max_kl))(flat)
    loss_new, kl_new = jax.jit(loss_and_kl)(new)
    assert float(e.fraction) > 0
    assert float(kl_new) <= max_kl * 1.0001
    assert float(loss_new) < float(loss_and_kl(flat)[0])
    np.testing.assert_allclose(e.kl, kl_new, rtol=1e-5)
    np.testing.assert_allclose(e.loss_after, loss_new, rtol=1e-5)
    assert float(e.expected_gain) > 0


def test_step_scale_matches_quadratic_trust_region():
    # (T5): 1/2 (beta x)^T F (beta x) == delta exactly for the scaled step.
    a, _ = _spd(5, seed=4)
    x = jnp.arange(1.0, 6.0)
    step, beta = ng.trust_region_step(x, jnp.asarray(a, jnp.float32) @ x, 0.02)
    np.testing.assert_allclose(0.5 * step @ (a @ np.asarray(step)), 0.02, rtol=1e-5)
    np.testing.assert_allclose(beta, np.sqrt(2 * 0.02 / (x @ (a @ np.asarray(x)))), rtol=1e-5)


def test_line_search_takes_first_fraction_that_qualifies():
    # Quadratic KL 50 |p|^2 and loss -sum(p): along step s = (1, 1) the KL is 100 f^2,
    # so with delta = 0.01 fractions above 0.01 fail; ratio 0.5 gives 0.5^7 = 0.0078 first.
    loss_and_kl = lambda p: (-jnp.sum(p), 50.0 * jnp.sum(p**2))
    res = ng.backtracking_line_search(loss_and_kl, jnp.zeros(2), jnp.ones(2), 0.01, ratio=0.5, tries=10)
    np.testing.assert_allclose(res.fraction, 0.5**7, rtol=1e-6)
    np.testing.assert_allclose(res.params, [0.5**7] * 2, rtol=1e-6)
    assert float(res.kl) <= 0.01 and float(res.loss) < float(res.loss_before)


def test_line_search_falls_back_to_no_step():
    loss_and_kl = lambda p: (-jnp.sum(p), 50.0 * jnp.sum(p**2))
    p0 = jnp.zeros(2)
    # Every fraction 0.8^k, k < 10 (smallest 0.134) violates the KL bound...
    too_far = ng.backtracking_line_search(loss_and_kl, p0, jnp.ones(2), 0.01, ratio=0.8, tries=10)
    # ...and a step uphill never improves the surrogate.
    uphill = ng.backtracking_line_search(loss_and_kl, p0, -0.001 * jnp.ones(2), 0.01, ratio=0.8, tries=10)
    for res in (too_far, uphill):
        assert float(res.fraction) == 0.0
        np.testing.assert_array_equal(res.params, p0)
        assert float(res.loss) == float(res.loss_before) and float(res.kl) == 0.0


def test_line_search_rejects_a_non_finite_proposal_without_touching_params():
    loss_and_kl = lambda p: (-jnp.sum(p), 50.0 * jnp.sum(p**2))
    p0 = jnp.array([0.5, -1.0, 2.0])
    for bad in (jnp.nan, jnp.inf):
        res = ng.backtracking_line_search(loss_and_kl, p0, jnp.array([bad, 0.0, 0.0]), 0.01, ratio=0.8, tries=5)
        assert float(res.fraction) == 0.0
        np.testing.assert_array_equal(res.params, p0)


def test_conjugate_gradient_exact_solve_with_zero_tolerance_stays_finite():
    # A = 2 I: one CG step solves exactly, after which r = p = 0 (0 / 0 unguarded).
    res = ng.conjugate_gradient(lambda v: 2.0 * v, jnp.ones(3), iters=3, residual_tol=0.0)
    np.testing.assert_allclose(res.x, 0.5 * np.ones(3), rtol=1e-6)
    assert float(res.residual) == 0.0 and int(res.iterations) == 1
    # A zero right-hand side: x = 0 at once.
    zero = ng.conjugate_gradient(lambda v: 2.0 * v, jnp.zeros(3), iters=3, residual_tol=0.0)
    np.testing.assert_array_equal(zero.x, np.zeros(3))
    assert int(zero.iterations) == 0


def test_trpo_update_with_zero_cg_tolerance_gives_finite_params():
    loss_and_kl, flat = _batch_problem(False, seed=5)
    for line_search in (True, False):
        new, extras = ng.trpo_update(loss_and_kl, flat, max_kl=0.01, cg_iters=10 * flat.size, cg_damping=0.1,
                                       cg_residual_tol=0.0, backtrack_ratio=0.8, line_search_tries=10,
                                       line_search=line_search)
        assert np.all(np.isfinite(new)) and np.isfinite(float(extras.expected_gain))


def test_npg_and_trpo_agree_when_full_step_is_accepted():
    loss_and_kl, flat = _batch_problem(False, seed=5)
    trpo_new, te = jax.jit(lambda p: ng.trpo_update(loss_and_kl, p, max_kl=0.001))(flat)
    npg_new, ne = jax.jit(lambda p: ng.trpo_update(loss_and_kl, p, max_kl=0.001, line_search=False))(flat)
    assert float(te.fraction) == 1.0  # small delta: the quadratic model is accurate, so the full step passes
    np.testing.assert_allclose(trpo_new, npg_new, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(te.kl, ne.kl, rtol=1e-5)
