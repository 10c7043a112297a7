"""KL-constrained LQR update: bound met, epsilon -> inf is plain LQR, analytic KL vs Monte Carlo."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpo_jax.control import kl_lqr, lqr
from mpo_jax.control import linear_gaussian as lg

X, U, T = 3, 2, 15
NOISE = 0.05


def _problem(seed=0):
    rng = np.random.default_rng(seed)
    A = np.eye(X) + 0.1 * rng.normal(size=(X, X))
    B = 0.5 * rng.normal(size=(X, U))
    F = jnp.asarray(np.tile(np.concatenate([A, B], 1), (T, 1, 1)), jnp.float32)
    f = jnp.asarray(np.tile(0.05 * rng.normal(size=(X,)), (T, 1)), jnp.float32)
    dyn = lg.LinearGaussianDynamics(F=F, f=f, cov=jnp.tile(NOISE**2 * jnp.eye(X), (T, 1, 1)))
    C = jnp.tile(jnp.diag(jnp.array([1.0] * X + [0.1] * U)), (T, 1, 1))
    c = jnp.tile(jnp.concatenate([jnp.zeros(X), 0.05 * jnp.ones(U)]), (T, 1))
    old = kl_lqr.AffineGaussianController(
        K=jnp.zeros((T, U, X)), k=jnp.zeros((T, U)), cov=jnp.tile(0.3 * jnp.eye(U), (T, 1, 1))
    )
    mu0, sigma0 = jnp.array([1.0, -1.0, 0.5]), 0.01 * jnp.eye(X)
    return dyn, C, c, old, mu0, sigma0


update = jax.jit(kl_lqr.kl_constrained_update)


@pytest.mark.parametrize("epsilon", [0.5, 2.0, 8.0])
def test_meets_kl_bound(epsilon):
    dyn, C, c, old, mu0, sigma0 = _problem()
    res = update(dyn, C, c, old, mu0, sigma0, epsilon)
    assert bool(res.success) and bool(res.constraint_active)
    np.testing.assert_allclose(res.kl, epsilon, rtol=1e-3)
    old_cost = kl_lqr.expected_cost(kl_lqr.forward_marginals(old, dyn, mu0, sigma0), C, c)
    assert float(res.expected_cost) < float(old_cost)


def test_bound_out_of_reach_of_eta_max_is_a_failure():
    dyn, C, c, old, mu0, sigma0 = _problem()
    # eta <= 1e-5 weights the cost so heavily that the step's KL far exceeds 0.01.
    res = kl_lqr.kl_constrained_update(dyn, C, c, old, mu0, sigma0, 0.01, eta_min=1e-6, eta_max=1e-5)
    assert bool(res.constraint_active) and float(res.kl) > 0.01
    assert not bool(res.success)


def test_larger_epsilon_lowers_cost():
    dyn, C, c, old, mu0, sigma0 = _problem()
    costs = [float(update(dyn, C, c, old, mu0, sigma0, e).expected_cost) for e in (0.25, 1.0, 4.0, 16.0)]
    assert np.all(np.diff(costs) < 0), costs


def test_infinite_epsilon_is_plain_lqr():
    dyn, C, c, old, mu0, sigma0 = _problem()
    res = update(dyn, C, c, old, mu0, sigma0, 1e9)
    assert not bool(res.constraint_active)
    plain = lqr.lqr_backward_pass(dyn.F, dyn.f, C, c)
    np.testing.assert_allclose(res.controller.K, plain.K, atol=1e-3)
    np.testing.assert_allclose(res.controller.k, plain.k, atol=1e-3)
    # Covariance eta * Q_uu^-1 vanishes: the deterministic LQR controller.
    assert float(jnp.max(res.controller.cov)) < 1e-4


def test_analytic_kl_and_cost_match_monte_carlo():
    dyn, C, c, old, mu0, sigma0 = _problem()
    res = update(dyn, C, c, old, mu0, sigma0, 2.0)
    new = res.controller

    def as_lg(ctrl):
        return lg.LinearGaussianController(
            K=ctrl.K, k=ctrl.k, x_hat=jnp.zeros((T, X)), u_hat=jnp.zeros((T, U)),
            cov=ctrl.cov, chol=jnp.linalg.cholesky(ctrl.cov),
        )

    A, B = dyn.F[0, :, :X], dyn.F[0, :, X:]

    def dynamics(x, u, t):
        return A @ x + B @ u + dyn.f[t]

    n = 20000
    x0s = mu0 + jax.random.normal(jax.random.PRNGKey(0), (n, X)) @ jnp.linalg.cholesky(sigma0).T
    samples = jax.jit(lg.sample_rollouts, static_argnums=2)(jax.random.PRNGKey(1), as_lg(new), dynamics, x0s, NOISE)

    def log_ratio(x, u):
        ts = jnp.arange(T)
        lp = jax.vmap(lambda t, x, u: lg.controller_log_prob(as_lg(new), t, x, u))(ts, x, u)
        lq = jax.vmap(lambda t, x, u: lg.controller_log_prob(as_lg(old), t, x, u))(ts, x, u)
        return jnp.sum(lp - lq)

    mc_kl = jnp.mean(jax.jit(jax.vmap(log_ratio))(samples.xs[:, :-1], samples.us))
    np.testing.assert_allclose(mc_kl, res.kl, rtol=0.05)
    z = jnp.concatenate([samples.xs[:, :-1], samples.us], -1)
    mc_cost = jnp.mean(jnp.sum(0.5 * jnp.einsum("nti,tij,ntj->nt", z, C, z) + jnp.einsum("nti,ti->nt", z, c), 1))
    np.testing.assert_allclose(mc_cost, res.expected_cost, rtol=0.02)
