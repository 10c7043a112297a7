"""The parametric E-step (mpo_jax.losses.mpo.parametric_e_step) against the closed-form optimum of a
quadratic Q under Gaussian trust regions."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from scipy import optimize

from mpo_jax.losses import mpo
from mpo_jax.losses.constraints import LagrangePenalty as LP


def _standard_noise(key, n, b, d):
    """N(0, 1) draws made exactly zero-mean and unit-variance along the sample axis, so that the
    sample mean of a quadratic Q is its exact expectation under the Gaussian."""
    z = np.asarray(jax.random.normal(key, (n, b, d)), np.float64)
    z = (z - z.mean(0)) / z.std(0)
    return jnp.asarray(z, jnp.float32)


def _closed_form(mu0, sigma0, a_star, eps_mean, eps_std):
    """Per dimension, Q(a) = -h/2 (a - a*)^2 and pi_target = N(mu0, sigma0^2):
    the mean half maximises -h/2 (mu - a*)^2 under (mu - mu0)^2 / (2 sigma0^2) <= eps_mean; the
    std half maximises -h/2 sigma^2 under log(sigma/sigma0) + sigma0^2/(2 sigma^2) - 1/2 <= eps_std,
    whose optimum is the smaller root of the bound (found by brentq)."""
    reach = sigma0 * math.sqrt(2 * eps_mean)
    mu = mu0 + np.clip(a_star - mu0, -reach, reach)
    kl = lambda s, s0: math.log(s / s0) + s0 ** 2 / (2 * s ** 2) - 0.5
    sigma = np.array([optimize.brentq(lambda s: kl(s, s0) - eps_std, 1e-6 * s0, s0) for s0 in sigma0])
    return mu, sigma


def test_the_constrained_optimum_of_a_quadratic_q_is_reached():
    d = 3
    h = np.array([1.0, 4.0, 0.5])
    mu0, sigma0 = np.array([0.0, 0.3, -0.2]), np.array([0.5, 0.2, 0.8])
    a_star = np.array([2.0, 0.31, -0.9])  # dim 1's optimum lies inside its trust region
    eps_mean, eps_std = 0.05, 0.02
    want_mu, want_sigma = _closed_form(mu0, sigma0, a_star, eps_mean, eps_std)
    assert abs(want_mu[1] - a_star[1]) < 1e-12 and abs(want_mu[0] - a_star[0]) > 1.0  # both cases present

    noise = _standard_noise(jax.random.PRNGKey(0), 512, 1, d)
    q = lambda a: -0.5 * jnp.sum(h * jnp.square(a - a_star), axis=-1)  # [N, B]
    target_mean, target_std = jnp.asarray(mu0[None], jnp.float32), jnp.asarray(sigma0[None], jnp.float32)

    def loss_fn(params):
        mean, std = params["mean"], jnp.exp(params["log_std"])
        a_mean, a_std = mpo.decoupled_reparameterized_actions(noise, mean, std, target_mean, target_std)
        loss, extras = mpo.parametric_e_step(q(a_mean), q(a_std), mean, std, target_mean, target_std,
                                             LP(jnp.exp(params["log_alpha_mean"]), jnp.float32(eps_mean), True),
                                             LP(jnp.exp(params["log_alpha_std"]), jnp.float32(eps_std), True))
        return loss, extras

    params = {"mean": target_mean, "log_std": jnp.log(target_std),
              "log_alpha_mean": jnp.zeros(d), "log_alpha_std": jnp.zeros(d)}
    opt = optax.adam(3e-3)

    def step(carry, _):
        params, state = carry
        grads, _ = jax.grad(loss_fn, has_aux=True)(params)
        updates, state = opt.update(grads, state)
        return (optax.apply_updates(params, updates), state), None

    (params, _), _ = jax.lax.scan(step, (params, opt.init(params)), None, length=12_000)
    _, extras = loss_fn(params)
    np.testing.assert_allclose(np.asarray(params["mean"][0]), want_mu, atol=0.01)
    np.testing.assert_allclose(np.exp(np.asarray(params["log_std"][0])), want_sigma, rtol=0.02)
    # The bounds bind where the unconstrained optimum lies outside them (mean dims 0 and 2, every std dim).
    np.testing.assert_allclose(np.asarray(extras.mean.kl_per_dim)[[0, 2]], eps_mean, rtol=0.05)
    np.testing.assert_allclose(np.asarray(extras.std.kl_per_dim), eps_std, rtol=0.05)
    assert float(np.exp(params["log_alpha_mean"][1])) < 0.05  # the slack constraint's multiplier falls


def test_each_half_moves_only_its_own_parameter_and_masked_states_do_not_count():
    key_n, key_m = jax.random.split(jax.random.PRNGKey(1))
    b, d = 4, 2
    noise = jax.random.normal(key_n, (16, b, d))
    target_mean = jax.random.normal(key_m, (b, d))
    target_std = jnp.full((b, d), 0.4)
    mean, std = target_mean + 0.1, target_std * 0.9
    q = lambda a: -jnp.sum(jnp.square(a - 1.0), axis=-1)
    mask = jnp.array([1.0, 1.0, 0.0, 1.0])

    def loss(mean, std, half, mask=None):
        a_mean, a_std = mpo.decoupled_reparameterized_actions(noise, mean, std, target_mean, target_std)
        q_mean, q_std = (q(a_mean), jnp.zeros_like(q(a_std))) if half == "mean" else (jnp.zeros_like(q(a_mean)), q(a_std))
        out, _ = mpo.parametric_e_step(q_mean, q_std, mean, std, target_mean, target_std,
                                       LP(jnp.zeros(d), jnp.float32(0.1), True),
                                       LP(jnp.zeros(d), jnp.float32(0.1), True), mask=mask)
        return out

    g_mean = jax.grad(loss, argnums=(0, 1))(mean, std, "mean")
    g_std = jax.grad(loss, argnums=(0, 1))(mean, std, "std")
    assert np.abs(np.asarray(g_mean[0])).max() > 0 and np.abs(np.asarray(g_mean[1])).max() == 0
    assert np.abs(np.asarray(g_std[1])).max() > 0 and np.abs(np.asarray(g_std[0])).max() == 0
    # With zero multipliers the loss is -E[Q]: its gradient in the mean is mean_N 2 (a - 1) / B.
    a_mean = mean[None] + target_std[None] * noise
    np.testing.assert_allclose(g_mean[0], np.mean(2 * (a_mean - 1.0), axis=0) / b, rtol=1e-5, atol=1e-6)
    g_masked = jax.grad(loss)(mean, std, "mean", mask)
    assert np.all(np.asarray(g_masked)[2] == 0) and np.all(np.asarray(g_masked)[[0, 1, 3]] != 0)


def test_shapes_are_checked():
    with pytest.raises(AssertionError):
        mpo.parametric_e_step(jnp.zeros((4, 3)), jnp.zeros((4, 2)), *(jnp.zeros((3, 2)),) * 4,
                              LP(jnp.zeros(2), 0.1, True), LP(jnp.zeros(2), 0.1, True))
