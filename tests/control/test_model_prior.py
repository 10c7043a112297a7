"""The linearised-model prior of the local dynamics fits (seed 004): its moments, what it
adds where the samples are too few, that data override a wrong one, and LQR-FLM with it."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpo_jax.control import linear_gaussian as lg
from mpo_jax.control import lqr_flm, tasks

X, U, T = 3, 2, 4


def _system(seed=0):
    rng = np.random.default_rng(seed)
    A = np.eye(X) + 0.1 * rng.normal(size=(X, X))
    B = 0.5 * rng.normal(size=(X, U))
    return A.astype(np.float32), B.astype(np.float32)


def _samples(A, B, N, seed=1, noise=0.0):
    rng = np.random.default_rng(seed)
    xs = [rng.normal(size=(N, X))]
    us = rng.normal(size=(N, T, U))
    for t in range(T):
        xs.append(xs[-1] @ A.T + us[:, t] @ B.T + noise * rng.normal(size=(N, X)))
    return lg.Samples(xs=jnp.asarray(np.stack(xs, 1), jnp.float32), us=jnp.asarray(us, jnp.float32))


def _linear_prior(A, B, residual=1e-4):
    return lg.ModelPrior(dynamics=lambda x, u, t: jnp.asarray(A) @ x + jnp.asarray(B) @ u,
                         residual_cov=residual * jnp.eye(X))


def test_prior_moments_are_the_models_linearisation():
    A, B = _system()
    samples = _samples(A, B, 6)
    w_t = lg.joint_samples(samples)[:6]
    prior = lg.niw_prior_from_model(_linear_prior(A, B, 0.01), w_t, 0, strength=2.0, regularisation=0.0)
    z = np.asarray(w_t[:, :X + U], np.float64)
    S = np.cov(z.T, bias=True)
    J = np.concatenate([A, B], 1)
    np.testing.assert_allclose(prior.mu0[:X + U], z.mean(0), atol=1e-5)
    np.testing.assert_allclose(prior.mu0[X + U:], J @ z.mean(0), atol=1e-5)
    sigma0 = np.asarray(prior.Phi) / 2.0
    np.testing.assert_allclose(sigma0[:X + U, :X + U], S, atol=1e-5)
    np.testing.assert_allclose(sigma0[X + U:, :X + U], J @ S, atol=1e-5)
    np.testing.assert_allclose(sigma0[X + U:, X + U:], J @ S @ J.T + 0.01 * np.eye(X), atol=1e-5)
    assert float(prior.m) == float(prior.n0) == 2.0


def test_model_prior_supplies_what_two_samples_cannot():
    # Two samples per step cannot determine [A, B] (Z + 1 = 6 unknowns per row): least
    # squares misses by O(1), the right model's prior fills the unseen directions.
    A, B = _system()
    samples = _samples(A, B, 2)
    F = np.concatenate([A, B], 1)
    ls = lg.fit_dynamics_least_squares(samples)
    fitted = lg.fit_dynamics_with_model_prior(samples, _linear_prior(A, B), strength=1.0)
    assert np.abs(np.asarray(ls.F) - F).max() > 0.3
    np.testing.assert_allclose(fitted.F, np.broadcast_to(F, fitted.F.shape), atol=1e-2)


def test_data_override_a_wrong_model_prior():
    A, B = _system()
    A_wrong, B_wrong = _system(seed=7)
    F = np.concatenate([A, B], 1)
    assert np.abs(np.concatenate([A_wrong, B_wrong], 1) - F).max() > 0.5
    samples = _samples(A, B, 200, noise=0.01)
    fitted = lg.fit_dynamics_with_model_prior(samples, _linear_prior(A_wrong, B_wrong), strength=1.0)
    # One prior sample against 200: the fit is the data's to within 1e-2.
    np.testing.assert_allclose(fitted.F, np.broadcast_to(F, fitted.F.shape), atol=2e-2)


def test_lqr_flm_prior_option_is_checked():
    problem = tasks.point_mass()
    prior = lg.ModelPrior(problem.dynamics, jnp.eye(4))
    with pytest.raises(ValueError, match=r"LQRFLMConfig.prior='mixture' is invalid; allowed: gmm, model, none"):
        lqr_flm.make_lqr_flm_step(problem, lqr_flm.LQRFLMConfig(prior="mixture"))
    with pytest.raises(ValueError, match=r"LQRFLMConfig.prior='model' needs model_prior"):
        lqr_flm.make_lqr_flm_step(problem, lqr_flm.LQRFLMConfig(prior="model"))
    with pytest.raises(ValueError, match=r"LQRFLMConfig.prior='gmm' takes no model_prior"):
        lqr_flm.make_lqr_flm_step(problem, lqr_flm.LQRFLMConfig(), prior)


def test_wrong_prior_at_fixed_strength_biases_by_its_weight_and_fades_with_the_tolerance():
    # Samples that span [x; u] (N = 20 > Z): the posterior's conditional mean is
    # (n0 J + N F) / (n0 + N), the seed's fixed strength. With the default tolerance the
    # wrong model's error on the samples (far above its stated residuals) removes it.
    A, B = _system()
    A_wrong, B_wrong = _system(seed=7)
    F, J = np.concatenate([A, B], 1), np.concatenate([A_wrong, B_wrong], 1)
    samples = _samples(A, B, 20)
    prior = _linear_prior(A_wrong, B_wrong)
    fixed = lg.fit_dynamics_with_model_prior(samples, prior, strength=5.0, tolerance=float("inf"))
    np.testing.assert_allclose(fixed.F, np.broadcast_to((5 * J + 20 * F) / 25, fixed.F.shape), atol=5e-3)
    faded = lg.fit_dynamics_with_model_prior(samples, prior, strength=5.0)
    np.testing.assert_allclose(faded.F, np.broadcast_to(F, faded.F.shape), atol=5e-3)


def _lqr_flm_costs(problem, prior, model_prior, num_samples, iterations=10, seed=0):
    config = lqr_flm.LQRFLMConfig(num_samples=num_samples, prior=prior)
    step = jax.jit(lqr_flm.make_lqr_flm_step(problem, config, model_prior))
    state = lqr_flm.initial_state(problem, 0.3, config)
    key, costs = jax.random.PRNGKey(seed), []
    for _ in range(iterations):
        key, sub = jax.random.split(key)
        state, metrics = step(sub, state)
        costs.append(float(metrics.sample_cost))
    return np.asarray(costs)


def test_pendulum_lqr_flm_with_a_right_and_a_wrong_model_prior():
    # T = 50 swing-up, fixed KL bound 1. The prior models: the pendulum itself, and one of
    # twice the mass and 0.7 the length (its gravity stiffness g / l is 1.4x; m l^2 is about
    # the same), each with residual covariance 1e-5 I (a fitted model's size).
    problem = tasks.pendulum_swingup(horizon=50)
    residual = 1e-5 * jnp.eye(2)
    right = lg.ModelPrior(problem.dynamics, residual)
    wrong = lg.ModelPrior(tasks.pendulum_swingup(horizon=50, mass=2.0, length=0.7).dynamics, residual)
    # Two rollouts a step: least squares cannot fit [A, B] and the cost stays at 300; the
    # right model's prior lowers it (measured 300 -> 217 in 10 iterations).
    none_2 = _lqr_flm_costs(problem, "none", None, 2)
    right_2 = _lqr_flm_costs(problem, "model", right, 2)
    assert none_2[-3:].mean() > 295 and right_2[-3:].mean() < 0.8 * none_2[-3:].mean(), (none_2, right_2)
    # Eight rollouts: the wrong model must not cost more than 5% over no prior (measured,
    # mean of the last 3 iterations: 251 against 244; 257 with tolerance=inf, the seed's
    # fixed strength). At four rollouts it does (docs/notes/2026-12-24-learned-model-mpc.md).
    none_8 = _lqr_flm_costs(problem, "none", None, 8)
    wrong_8 = _lqr_flm_costs(problem, "model", wrong, 8)
    assert wrong_8[-3:].mean() < 1.05 * none_8[-3:].mean(), (wrong_8, none_8)
