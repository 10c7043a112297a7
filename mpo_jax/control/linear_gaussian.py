"""Linear-Gaussian controllers and fitted time-varying linear-Gaussian dynamics.

Shape legend:
  N  sampled trajectories (rollouts)
  T  horizon;  X  state dimension;  U  action dimension
  Z  X + U (state-action);  D  2 X + U (state, action, next state)
  M  pooled samples for the prior;  K  mixture components

From seed 004 ("local models"):

* controller ``p(u_t | x_t) = N(K_t (x_t - x̂_t) + k_t + û_t, Sigma_t)`` with the
  maximum-entropy covariance ``Sigma_t = Q_uu,t^{-1}``;
* dynamics ``p(x_{t+1} | x_t, u_t) = N(A_t x_t + B_t u_t + c_t, Sigma^dyn_t)``
  fitted per step from samples, either by least squares or by conditioning a
  per-step Gaussian over ``[x_t; u_t; x_{t+1}]`` whose posterior uses a
  normal-inverse-Wishart prior built from a Gaussian mixture fitted on all
  samples (seed: "Bayesian linear dynamics fitting").
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import chex
import jax
import jax.numpy as jnp
from jax import lax


class LinearGaussianController(NamedTuple):
    """``p(u_t | x_t) = N(K_t (x_t - x̂_t) + k_t + û_t, cov_t)``.

    Attributes:
      K: ``[T, U, X]``;  k: ``[T, U]``;  x_hat: ``[T, X]``;  u_hat: ``[T, U]``;
      cov: ``[T, U, U]``;  chol: ``[T, U, U]`` lower Cholesky factor of ``cov``.
    """

    K: jax.Array
    k: jax.Array
    x_hat: jax.Array
    u_hat: jax.Array
    cov: jax.Array
    chol: jax.Array


class LinearGaussianDynamics(NamedTuple):
    """``p(x_{t+1} | x_t, u_t) = N(F_t [x_t; u_t] + f_t, cov_t)``.

    Attributes:
      F: ``[T, X, Z]`` (``[A_t, B_t]``);  f: ``[T, X]``;  cov: ``[T, X, X]``.
    """

    F: jax.Array
    f: jax.Array
    cov: jax.Array


class Samples(NamedTuple):
    """Sampled trajectories: ``xs [N, T + 1, X]``, ``us [N, T, U]``."""

    xs: jax.Array
    us: jax.Array


class GaussianMixture(NamedTuple):
    """``log_weights [K]``, ``means [K, D]``, ``covs [K, D, D]``."""

    log_weights: jax.Array
    means: jax.Array
    covs: jax.Array


def make_controller(
    K: jax.Array,
    k: jax.Array,
    x_hat: jax.Array,
    u_hat: jax.Array,
    Q_uu: jax.Array,
    covariance_scale: float | jax.Array = 1.0,
) -> LinearGaussianController:
    """The maximum-entropy controller with ``cov_t = scale * Q_uu,t^{-1}`` (seed 004).

    Args:
      K: ``[T, U, X]``; k: ``[T, U]``; x_hat: ``[T, X]`` (or ``[T + 1, X]``, the
        last state is dropped); u_hat: ``[T, U]``; Q_uu: ``[T, U, U]``, positive
        definite (as returned by a successful LQR pass).
      covariance_scale: ``[]`` multiplies the covariance.

    Returns:
      :class:`LinearGaussianController`.
    """
    T, U, X = K.shape
    x_hat = x_hat[:T]
    chex.assert_shape([k, x_hat, u_hat, Q_uu], [(T, U), (T, X), (T, U), (T, U, U)])
    L_q = jnp.linalg.cholesky(Q_uu)
    eye = jnp.broadcast_to(jnp.eye(U, dtype=Q_uu.dtype), Q_uu.shape)
    L_inv = jax.scipy.linalg.solve_triangular(L_q, eye, lower=True)
    cov = covariance_scale * jnp.swapaxes(L_inv, 1, 2) @ L_inv
    cov = 0.5 * (cov + jnp.swapaxes(cov, 1, 2))
    return LinearGaussianController(K=K, k=k, x_hat=x_hat, u_hat=u_hat, cov=cov, chol=jnp.linalg.cholesky(cov))


def controller_from_ilqr(result, covariance_scale: float | jax.Array = 1.0, include_step: bool = False):
    """:func:`make_controller` from an ``ilqr.ILQRResult``.

    The result's ``(xs, us)`` are already optimised, so by default the open-loop
    term ``k`` is zero; ``include_step=True`` keeps the result's ``k`` (the next
    Newton step, about 0 at convergence).
    """
    k = result.k if include_step else jnp.zeros_like(result.k)
    return make_controller(result.K, k, result.xs, result.us, result.Q_uu, covariance_scale)


def controller_mean(controller: LinearGaussianController, t: jax.Array, x: jax.Array) -> jax.Array:
    """Mean action ``[U]`` at step ``t`` and state ``x [X]``."""
    return controller.K[t] @ (x - controller.x_hat[t]) + controller.k[t] + controller.u_hat[t]


def controller_log_prob(controller: LinearGaussianController, t: jax.Array, x: jax.Array, u: jax.Array) -> jax.Array:
    """``log p(u | x)`` at step ``t``; x: ``[X]``, u: ``[U]`` -> ``[]``."""
    L = controller.chol[t]
    r = jax.scipy.linalg.solve_triangular(L, u - controller_mean(controller, t, x), lower=True)
    U = u.shape[0]
    return -0.5 * (r @ r) - jnp.sum(jnp.log(jnp.diag(L))) - 0.5 * U * jnp.log(2 * jnp.pi)


def sample_rollouts(
    key: jax.Array,
    controller: LinearGaussianController,
    dynamics: Callable,
    x0s: jax.Array,
    dynamics_noise: float | jax.Array = 0.0,
) -> Samples:
    """Runs the stochastic controller from each initial state (vmapped).

    Args:
      key: PRNG key.
      controller: :class:`LinearGaussianController` of horizon ``T``.
      dynamics: ``(x [X], u [U], t []) -> x_next [X]``.
      x0s: ``[N, X]`` initial states.
      dynamics_noise: std of Gaussian noise added to each next state.

    Returns:
      :class:`Samples` with ``xs [N, T + 1, X]`` and ``us [N, T, U]``.
    """
    chex.assert_rank(x0s, 2)
    T, U, X = controller.K.shape

    def one(key, x0):
        def step(x, inputs):
            t, key = inputs
            k_u, k_x = jax.random.split(key)
            u = controller_mean(controller, t, x) + controller.chol[t] @ jax.random.normal(k_u, (U,), x.dtype)
            x_next = dynamics(x, u, t) + dynamics_noise * jax.random.normal(k_x, (X,), x.dtype)
            return x_next, (x, u)

        x_last, (xs, us) = lax.scan(step, x0, (jnp.arange(T), jax.random.split(key, T)))
        return jnp.concatenate([xs, x_last[None]], 0), us

    xs, us = jax.vmap(one)(jax.random.split(key, x0s.shape[0]), x0s)
    return Samples(xs=xs, us=us)


def _joint(samples: Samples) -> jax.Array:
    """``[N, T, D]`` vectors ``[x_t; u_t; x_{t+1}]``."""
    return jnp.concatenate([samples.xs[:, :-1], samples.us, samples.xs[:, 1:]], axis=-1)


def _condition(mean: jax.Array, cov: jax.Array, Z: int) -> tuple[jax.Array, jax.Array, jax.Array]:
    """``p(y | z)`` of a joint Gaussian over ``[z; y]``: returns ``F, f, cov_y|z``."""
    S_zz, S_zy, S_yy = cov[:Z, :Z], cov[:Z, Z:], cov[Z:, Z:]
    L = jnp.linalg.cholesky(S_zz)
    F = jax.scipy.linalg.cho_solve((L, True), S_zy).T
    f = mean[Z:] - F @ mean[:Z]
    cond = S_yy - F @ S_zy
    return F, f, 0.5 * (cond + cond.T)


def _empirical(w: jax.Array, weights: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """Mean ``[D]`` and maximum-likelihood covariance ``[D, D]`` of ``w [N, D]``
    (weighted by ``weights [N]`` when given)."""
    if weights is None:
        weights = jnp.ones(w.shape[:1], w.dtype)
    total = jnp.sum(weights)
    mu = weights @ w / total
    d = w - mu
    return mu, (d * weights[:, None]).T @ d / total


def fit_dynamics_least_squares(samples: Samples, regularisation: float = 1e-6) -> LinearGaussianDynamics:
    """Per-step least squares ``x_{t+1} ~ F_t [x_t; u_t] + f_t``.

    Equivalent to ordinary least squares with an intercept, written as
    conditioning the empirical Gaussian of ``[x_t; u_t; x_{t+1}]``; the residual
    covariance is the maximum-likelihood one. ``regularisation`` is added to the
    diagonal of the state-action block so that fewer than ``Z + 1`` samples
    still give a (minimum-norm-like) answer rather than an error.

    Args:
      samples: ``xs [N, T + 1, X]``, ``us [N, T, U]``.

    Returns:
      :class:`LinearGaussianDynamics` with ``F [T, X, Z]``, ``f [T, X]``, ``cov [T, X, X]``.
    """
    X, U = samples.xs.shape[-1], samples.us.shape[-1]
    Z = X + U
    w = jnp.swapaxes(_joint(samples), 0, 1)  # [T, N, D]
    mu, cov = jax.vmap(_empirical)(w)
    reg = jnp.diag(jnp.concatenate([jnp.full((Z,), regularisation), jnp.zeros((X,))]))
    F, f, c = jax.vmap(_condition, in_axes=(0, 0, None))(mu, cov + reg, Z)
    return LinearGaussianDynamics(F=F, f=f, cov=c)


def _gaussian_log_pdf(w: jax.Array, mean: jax.Array, cov: jax.Array) -> jax.Array:
    """``[M]`` log densities of ``w [M, D]`` under ``N(mean [D], cov [D, D])``."""
    L = jnp.linalg.cholesky(cov)
    r = jax.scipy.linalg.solve_triangular(L, (w - mean).T, lower=True)
    D = w.shape[-1]
    return -0.5 * jnp.sum(r * r, axis=0) - jnp.sum(jnp.log(jnp.diag(L))) - 0.5 * D * jnp.log(2 * jnp.pi)


def gmm_log_responsibilities(gmm: GaussianMixture, w: jax.Array) -> jax.Array:
    """``[M, K]`` log posterior component probabilities of ``w [M, D]``."""
    log_p = jax.vmap(_gaussian_log_pdf, in_axes=(None, 0, 0), out_axes=1)(w, gmm.means, gmm.covs)
    log_joint = log_p + gmm.log_weights
    return log_joint - jax.nn.logsumexp(log_joint, axis=1, keepdims=True)


def fit_gmm(
    key: jax.Array,
    w: jax.Array,
    num_components: int,
    num_iterations: int = 20,
    regularisation: float = 1e-4,
    sample_weights: jax.Array | None = None,
) -> GaussianMixture:
    """EM for a full-covariance Gaussian mixture with a fixed number of components and iterations.

    Initialised with means at ``num_components`` distinct random samples, every
    covariance the covariance of all samples and uniform weights.

    Args:
      key: PRNG key for the initial means.
      w: ``[M, D]`` samples.
      num_components: ``K``, static.
      num_iterations: static number of EM iterations.
      regularisation: added to each covariance's diagonal (keeps it positive definite).
      sample_weights: optional ``[M]`` non-negative weights of the samples (e.g. a
        0/1 mask of the filled rows of a fixed-size buffer); at least
        ``num_components`` must be positive. ``None``: all ones.

    Returns:
      :class:`GaussianMixture`.
    """
    chex.assert_rank(w, 2)
    M, D = w.shape
    if not 1 <= num_components <= M:
        raise ValueError(f"num_components must be in [1, {M}] (the number of samples), got {num_components}")
    if sample_weights is None:  # (uniform draw without p: the same initial means as before weights existed)
        idx = jax.random.choice(key, M, (num_components,), replace=False)
        sample_weights = jnp.ones((M,), w.dtype)
    else:
        chex.assert_shape(sample_weights, (M,))
        sample_weights = sample_weights.astype(w.dtype)
        idx = jax.random.choice(key, M, (num_components,), replace=False, p=sample_weights / jnp.sum(sample_weights))
    total = jnp.sum(sample_weights)
    eye = jnp.eye(D, dtype=w.dtype)
    _, cov_all = _empirical(w, sample_weights)
    init = GaussianMixture(
        log_weights=jnp.full((num_components,), -jnp.log(num_components), w.dtype),
        means=w[idx],
        covs=jnp.broadcast_to(cov_all + regularisation * eye, (num_components, D, D)),
    )

    def em_step(_, gmm):
        resp = jnp.exp(gmm_log_responsibilities(gmm, w)) * sample_weights[:, None]  # E-step, [M, K]
        n_k = jnp.sum(resp, axis=0) + 1e-10
        means = resp.T @ w / n_k[:, None]
        d = w[None] - means[:, None]  # [K, M, D]
        covs = jnp.einsum("km,kmi,kmj->kij", resp.T, d, d) / n_k[:, None, None] + regularisation * eye
        return GaussianMixture(log_weights=jnp.log(n_k / total), means=means, covs=covs)

    return lax.fori_loop(0, num_iterations, em_step, init)


def gmm_moments(gmm: GaussianMixture, log_weights: jax.Array | None = None) -> tuple[jax.Array, jax.Array]:
    """Mean ``[D]`` and covariance ``[D, D]`` of the mixture (optionally with other weights)."""
    p = jnp.exp(gmm.log_weights if log_weights is None else log_weights)
    p = p / jnp.sum(p)
    mean = p @ gmm.means
    d = gmm.means - mean
    cov = jnp.einsum("k,kij->ij", p, gmm.covs) + jnp.einsum("k,ki,kj->ij", p, d, d)
    return mean, cov


class NIWPrior(NamedTuple):
    """Normal-inverse-Wishart prior of seed 004: ``mu0 [..., D]``, ``Phi [..., D, D]``, ``m``, ``n0``."""

    mu0: jax.Array
    Phi: jax.Array
    m: jax.Array
    n0: jax.Array


def niw_prior_from_gmm(gmm: GaussianMixture, w_t: jax.Array, strength: float = 1.0) -> NIWPrior:
    """Prior for one step from the global mixture, weighted by this step's samples.

    The mixture weights are replaced by the average responsibility of the
    step's samples ``w_t [N, D]`` (so the prior describes the part of the
    state-action space visited at this step), the mixture is moment-matched to
    one Gaussian ``(mu0, Sigma0)``, and ``Phi = n0 Sigma0`` so that the prior
    covariance is about ``Sigma0``. ``m = n0 = strength`` (in samples).
    """
    log_resp = gmm_log_responsibilities(gmm, w_t)
    log_w = jax.nn.logsumexp(log_resp, axis=0) - jnp.log(w_t.shape[0])
    mu0, sigma0 = gmm_moments(gmm, log_w)
    n0 = jnp.asarray(strength, w_t.dtype)
    return NIWPrior(mu0=mu0, Phi=n0 * sigma0, m=n0, n0=n0)


def niw_posterior(prior: NIWPrior, w_t: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Posterior mean ``[D]`` and covariance ``[D, D]`` of ``[x_t; u_t; x_{t+1}]`` (seed 004).

    Seed's formula, with ``N`` samples of empirical mean ``mu_hat`` and
    (maximum-likelihood) covariance ``Sigma_hat``::

        Sigma = (Phi + N Sigma_hat + N m / (N + m) (mu_hat - mu0)(mu_hat - mu0)^T) / (N + n0)
        mu    = (m mu0 + N mu_hat) / (m + N)

    The seed writes ``n0`` where ``N`` stands in the mean; we use the standard
    normal-inverse-Wishart posterior mean, which tends to ``mu_hat`` as the data
    grow (with ``n0`` there the data would never dominate the prior).
    """
    N = jnp.asarray(w_t.shape[0], w_t.dtype)
    mu_hat, sigma_hat = _empirical(w_t)
    d = mu_hat - prior.mu0
    sigma = (prior.Phi + N * sigma_hat + (N * prior.m / (N + prior.m)) * jnp.outer(d, d)) / (N + prior.n0)
    mu = (prior.m * prior.mu0 + N * mu_hat) / (prior.m + N)
    return mu, 0.5 * (sigma + sigma.T)


def fit_dynamics_with_prior(
    samples: Samples,
    gmm: GaussianMixture,
    strength: float = 1.0,
) -> LinearGaussianDynamics:
    """Bayesian per-step fit: NIW posterior of the joint Gaussian, then conditioning.

    Args:
      samples: this iteration's ``xs [N, T + 1, X]``, ``us [N, T, U]``.
      gmm: mixture over ``[x; u; x']`` fitted on all samples of all steps (and
        past iterations), see :func:`fit_gmm` and :func:`joint_samples`.
      strength: prior strength ``m = n0`` in samples.

    Returns:
      :class:`LinearGaussianDynamics`.
    """
    X, U = samples.xs.shape[-1], samples.us.shape[-1]
    w = jnp.swapaxes(_joint(samples), 0, 1)  # [T, N, D]

    def one_step(w_t):
        prior = niw_prior_from_gmm(gmm, w_t, strength)
        mu, sigma = niw_posterior(prior, w_t)
        return _condition(mu, sigma, X + U)

    F, f, cov = jax.vmap(one_step)(w)
    return LinearGaussianDynamics(F=F, f=f, cov=cov)


def joint_samples(samples: Samples) -> jax.Array:
    """All ``[x_t; u_t; x_{t+1}]`` of all trajectories and steps, ``[N * T, D]`` (for :func:`fit_gmm`)."""
    w = _joint(samples)
    return w.reshape(-1, w.shape[-1])


class ModelPrior(NamedTuple):
    """A global dynamics model as the prior of the per-step fits (seed 004, "linearised model").

    Attributes:
      dynamics: ``(x [X], u [U], t []) -> x_next [X]``, differentiable (e.g.
        :func:`mpo_jax.control.dynamics_model.make_dynamics`).
      residual_cov: ``[X, X]`` covariance of the model's one-step residuals.
    """

    dynamics: Callable
    residual_cov: jax.Array


def niw_prior_from_model(prior: ModelPrior, w_t: jax.Array, t: jax.Array, strength: float = 1.0,
                         regularisation: float = 1e-4, tolerance: float = 10.0) -> NIWPrior:
    """Prior for one step from the model linearised at the step's mean state-action (seed 004).

    With ``z̄`` the mean of the step's ``[x_t; u_t]``, ``J = df/dz (z̄)`` ``[X, Z]`` and
    ``Sigma_zz`` the step's empirical state-action covariance (plus ``regularisation``
    on the diagonal, so directions the samples do not span take ``J``)::

        mu0    = [z̄; f(z̄)]
        Sigma0 = [[Sigma_zz,      Sigma_zz J^T],
                  [J Sigma_zz,  J Sigma_zz J^T + residual_cov]]

    and ``Phi = n0 Sigma0``, ``m = n0 = strength`` as :func:`niw_prior_from_gmm` -- unless
    its linearisation mispredicts the step's own samples: with ``e`` their mean squared
    error ``|x_{t+1} - f(z̄) - J (z_t - z̄)|^2`` and ``r = tr(residual_cov)``, the strength
    is multiplied by ``min(1, tolerance r / e)``, so a model of another system (its
    error far above its own residuals) fades out and the fit becomes the data's
    (``tolerance=inf``: the seed's fixed strength). The linearisation, not the model
    itself, is tested: near the pendulum's bottom a model with the wrong gravity
    predicts the next state well (``sin theta ~ 0``) while its ``J`` is wrong. The conditional mean of the
    posterior is ``(n0 J + N F_hat) / (n0 + N)`` when the samples span ``z``: a wrong
    ``J`` at full strength would bias every fit by ``n0 / (n0 + N)``.
    """
    X = prior.residual_cov.shape[0]
    Z = w_t.shape[-1] - X
    z = w_t[:, :Z]
    z_bar, S = _empirical(z)
    S = S + regularisation * jnp.eye(Z, dtype=w_t.dtype)

    def f(z):
        return prior.dynamics(z[:X], z[X:], t)

    J = jax.jacfwd(f)(z_bar)
    mu0 = jnp.concatenate([z_bar, f(z_bar)])
    SJ = S @ J.T
    sigma0 = jnp.block([[S, SJ], [SJ.T, J @ SJ + prior.residual_cov]])
    linearised = mu0[Z:] + (z - z_bar) @ J.T
    error = jnp.mean(jnp.sum(jnp.square(w_t[:, Z:] - linearised), axis=-1))
    weight = jnp.minimum(1.0, tolerance * jnp.trace(prior.residual_cov) / jnp.maximum(error, 1e-30))
    n0 = jnp.asarray(strength, w_t.dtype) * weight.astype(w_t.dtype)
    return NIWPrior(mu0=mu0, Phi=n0 * sigma0, m=n0, n0=n0)


def fit_dynamics_with_model_prior(samples: Samples, prior: ModelPrior, strength: float = 1.0,
                                  tolerance: float = 10.0) -> LinearGaussianDynamics:
    """Bayesian per-step fit as :func:`fit_dynamics_with_prior`, the prior from a global model
    (:func:`niw_prior_from_model`) instead of a mixture."""
    X, U = samples.xs.shape[-1], samples.us.shape[-1]
    w = jnp.swapaxes(_joint(samples), 0, 1)  # [T, N, D]

    def one_step(w_t, t):
        mu, sigma = niw_posterior(niw_prior_from_model(prior, w_t, t, strength, tolerance=tolerance), w_t)
        return _condition(mu, sigma, X + U)

    F, f, cov = jax.vmap(one_step)(w, jnp.arange(w.shape[0]))
    return LinearGaussianDynamics(F=F, f=f, cov=cov)
