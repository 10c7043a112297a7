"""Linear-Gaussian controllers and dynamics fitting on known linear systems."""

import jax
import jax.numpy as jnp
import numpy as np
import scipy.stats

from mpo_jax.control import ilqr, linear_gaussian as lg, tasks

# Jitted once per module: eager dispatch of the scans costs more than compiling.
sample_rollouts = jax.jit(lg.sample_rollouts, static_argnums=2)
fit_gmm = jax.jit(lg.fit_gmm, static_argnums=(2, 3))
fit_with_prior = jax.jit(lg.fit_dynamics_with_prior)
fit_least_squares = jax.jit(lg.fit_dynamics_least_squares)


def _random_controller(T, X, U, scale=1.0):
    eye = jnp.tile(jnp.eye(U), (T, 1, 1))
    return lg.LinearGaussianController(
        K=jnp.zeros((T, U, X)), k=jnp.zeros((T, U)), x_hat=jnp.zeros((T, X)), u_hat=jnp.zeros((T, U)),
        cov=scale**2 * eye, chol=scale * eye,
    )


def _linear_system(seed, X, U, T, time_varying):
    rng = np.random.default_rng(seed)
    A0 = np.eye(X) + 0.2 * rng.normal(size=(X, X))
    A0 = 0.95 * A0 / np.max(np.abs(np.linalg.eigvals(A0)))  # stable, so states stay O(1)
    B0 = rng.normal(size=(X, U))
    drift = 0.1 * rng.normal(size=(X, X)) if time_varying else np.zeros((X, X))
    A = np.stack([A0 + drift * np.sin(t / T * np.pi) for t in range(T)])
    B = np.stack([B0] * T)
    c = 0.1 * rng.normal(size=(X,))
    A_j, B_j = jnp.asarray(A, jnp.float32), jnp.asarray(B, jnp.float32)

    def dynamics(x, u, t):
        return A_j[t] @ x + B_j[t] @ u + c

    return A, B, dynamics


def _error(fit, A, B):
    X = A.shape[1]
    return float(np.mean(np.linalg.norm(np.asarray(fit.F[:, :, :X]) - A, axis=(1, 2))
                         + np.linalg.norm(np.asarray(fit.F[:, :, X:]) - B, axis=(1, 2))))


def test_least_squares_recovers_time_varying_system():
    X, U, T, N = 3, 2, 10, 64
    A, B, dynamics = _linear_system(0, X, U, T, time_varying=True)
    x0s = jax.random.normal(jax.random.PRNGKey(0), (N, X))
    samples = sample_rollouts(
        jax.random.PRNGKey(1), _random_controller(T, X, U), dynamics, x0s, 0.01
    )
    assert samples.xs.shape == (N, T + 1, X) and samples.us.shape == (N, T, U)
    fit = fit_least_squares(samples)
    np.testing.assert_allclose(fit.F[:, :, :X], A, atol=0.02)
    np.testing.assert_allclose(fit.F[:, :, X:], B, atol=0.02)
    # Residual covariance is the injected noise.
    np.testing.assert_allclose(np.diagonal(fit.cov, axis1=1, axis2=2), 1e-4, atol=1e-4)


def test_prior_lowers_error_with_few_samples():
    X, U, T, N = 3, 2, 20, 4  # N < X + U + 1: per-step least squares is under-determined
    A, B, dynamics = _linear_system(1, X, U, T, time_varying=False)
    x0s = jax.random.normal(jax.random.PRNGKey(2), (N, X))
    samples = sample_rollouts(jax.random.PRNGKey(3), _random_controller(T, X, U), dynamics, x0s, 0.01)
    plain = fit_least_squares(samples)
    gmm = fit_gmm(jax.random.PRNGKey(4), lg.joint_samples(samples), 2, 20)
    bayes = fit_with_prior(samples, gmm)
    e_plain, e_bayes = _error(plain, A, B), _error(bayes, A, B)
    assert e_bayes < 0.5 * e_plain, (e_bayes, e_plain)
    assert np.all(np.isfinite(np.asarray(bayes.cov)))
    # With plenty of samples per step the prior's influence vanishes.
    many = sample_rollouts(jax.random.PRNGKey(5), _random_controller(T, X, U), dynamics,
                           jax.random.normal(jax.random.PRNGKey(6), (200, X)), 0.01)
    assert _error(fit_with_prior(many, gmm), A, B) < 0.05


def test_gmm_em_separates_two_clusters():
    key = jax.random.PRNGKey(0)
    a = jax.random.normal(key, (200, 2)) * 0.1 + jnp.array([2.0, 0.0])
    b = jax.random.normal(jax.random.PRNGKey(1), (100, 2)) * 0.1 - jnp.array([2.0, 0.0])
    gmm = fit_gmm(jax.random.PRNGKey(2), jnp.concatenate([a, b]), 2, 30)
    order = np.argsort(np.asarray(gmm.means[:, 0]))
    np.testing.assert_allclose(np.asarray(gmm.means)[order], [[-2.0, 0.0], [2.0, 0.0]], atol=0.05)
    np.testing.assert_allclose(np.exp(np.asarray(gmm.log_weights))[order], [1 / 3, 2 / 3], atol=0.01)


def test_gmm_sample_weights_ignore_masked_rows():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(60, 2)) + np.array([5.0, 0.0])
    b = rng.normal(size=(60, 2)) - np.array([5.0, 0.0])
    junk = rng.normal(size=(40, 2)) * 0.1 + np.array([0.0, 50.0])  # unfilled rows of a buffer
    w = jnp.asarray(np.concatenate([a, b, junk]), jnp.float32)
    mask = jnp.asarray(np.r_[np.ones(120), np.zeros(40)], jnp.float32)
    # One component: exactly the weighted (= subset) mean and ML covariance, plus the regularisation.
    one = lg.fit_gmm(jax.random.PRNGKey(0), w, 1, 3, regularisation=1e-4, sample_weights=mask)
    subset = np.concatenate([a, b])
    np.testing.assert_allclose(one.means[0], subset.mean(0), atol=1e-4)
    np.testing.assert_allclose(one.covs[0], np.cov(subset.T, bias=True) + 1e-4 * np.eye(2), rtol=1e-4, atol=1e-4)
    # Two components: the clusters, whatever the masked rows hold.
    two = lg.fit_gmm(jax.random.PRNGKey(1), w, 2, 20, sample_weights=mask)
    means = np.asarray(two.means)[np.argsort(np.asarray(two.means)[:, 0])]
    np.testing.assert_allclose(means, [b.mean(0), a.mean(0)], atol=0.05)
    np.testing.assert_allclose(np.exp(np.asarray(two.log_weights)).sum(), 1.0, rtol=1e-5)


def test_controller_from_ilqr_uses_inverse_q_uu():
    problem = tasks.point_mass(horizon=20)
    result = jax.jit(ilqr.make_ilqr(problem.dynamics, problem.cost, problem.final_cost))(
        problem.x0, jnp.zeros((problem.horizon, 2))
    )
    ctrl = lg.controller_from_ilqr(result)
    np.testing.assert_allclose(ctrl.cov @ result.Q_uu, np.broadcast_to(np.eye(2), (20, 2, 2)), atol=1e-4)
    x, u = problem.x0 + 0.1, result.us[0] + 0.2
    ref = scipy.stats.multivariate_normal(np.asarray(lg.controller_mean(ctrl, 0, x)), np.asarray(ctrl.cov[0]))
    np.testing.assert_allclose(lg.controller_log_prob(ctrl, 0, x, u), ref.logpdf(np.asarray(u)), rtol=1e-4)
    # At the nominal state the mean is the optimised action.
    np.testing.assert_allclose(lg.controller_mean(ctrl, 3, result.xs[3]), result.us[3], atol=1e-6)
    samples = sample_rollouts(jax.random.PRNGKey(0), ctrl, problem.dynamics,
                                 jnp.tile(problem.x0, (4000, 1)))
    np.testing.assert_allclose(np.cov(np.asarray(samples.us[:, 0]).T), ctrl.cov[0], atol=0.1 * float(ctrl.cov[0].max()))
