"""Sample-based trajectory optimisation: LQR with fitted local models (LQR-FLM).

Shape legend:
  N  rollouts per iteration;  T  horizon;  X  state;  U  action;  Z  X + U

One iteration (seed 004, "iLQR with learned local models"):
1. run the current linear-Gaussian controller on the real (here: builtin task)
   dynamics from ``N`` initial states and record ``(x_t, u_t, x_{t+1})``;
2. fit time-varying linear-Gaussian dynamics with the GMM / normal-inverse-
   Wishart prior (:mod:`linear_gaussian`), the mixture fitted on the samples of
   the last ``prior_history`` iterations (seed: "all samples of all iterations";
   the reference GPS code keeps a window of recent rollouts the same way);
3. quadratise the cost around the samples' mean trajectory;
4. take the KL-constrained step of :mod:`kl_lqr` (``KL(p || p̄) <= epsilon``).

5. optionally adapt ``epsilon`` from the predicted versus the actual improvement
   (Levine & Abbeel 2014, Sec. 4; see :func:`adapt_epsilon`).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from mpo_jax.control import kl_lqr
from mpo_jax.control import linear_gaussian as lg
from mpo_jax.control.tasks import ControlProblem, trajectory_cost


class LQRFLMConfig(NamedTuple):
    """Settings of :func:`make_lqr_flm_step` (all static).

    Attributes:
      num_samples: ``N`` rollouts per iteration.
      epsilon: KL bound per iteration.
      initial_state_std: std of the Gaussian around ``problem.x0`` initial states are drawn from.
      num_components: mixture components of the dynamics prior.
      em_iterations: EM iterations of the prior.
      prior_history: iterations whose samples the prior's mixture is fitted on
        (this one and the ``prior_history - 1`` before it; 3 x 8 rollouts is
        about the 20-rollout window of the reference GPS code).
      prior_strength: ``m = n0`` of the normal-inverse-Wishart prior.
      dynamics_noise_floor: added to the fitted dynamics covariance's diagonal.
      adapt_epsilon: adapt the bound from predicted vs actual improvement.
      epsilon_min, epsilon_max: range of the adapted bound.
      prior: prior of the per-step dynamics fits: ``"gmm"`` (the mixture above),
        ``"model"`` (a global model's linearisation, :func:`lg.niw_prior_from_model`;
        give the model to :func:`make_lqr_flm_step`) or ``"none"`` (least squares).
      model_prior_tolerance: the model prior fades where the model's error on a
        step's samples exceeds this many times its residuals (``inf``: never).
    """

    num_samples: int = 8
    epsilon: float = 1.0
    initial_state_std: float = 0.01
    num_components: int = 4
    em_iterations: int = 10
    prior_history: int = 3
    prior_strength: float = 1.0
    dynamics_noise_floor: float = 1e-6
    adapt_epsilon: bool = False
    epsilon_min: float = 1e-2
    epsilon_max: float = 1e2
    prior: str = "gmm"
    model_prior_tolerance: float = 10.0


class LQRFLMState(NamedTuple):
    """Carried between iterations.

    Attributes:
      controller: the current :class:`kl_lqr.AffineGaussianController`.
      epsilon: ``[]`` the KL bound of the next update.
      previous_model_cost: ``[]`` the expected cost of the controller that ran in the
        previous iteration under that iteration's fitted dynamics and cost expansion,
        constants included (nan at first).
      predicted_improvement: ``[]`` how much the last update was predicted to lower the
        cost: previous minus current controller, both under the previous iteration's
        fitted dynamics and cost expansion (nan at first, and after a failed update).
      prior_samples: ``[prior_history * N * T, 2X + U]`` joint samples
        ``[x_t; u_t; x_{t+1}]`` of the last iterations, newest first.
      prior_weights: ``[prior_history * N * T]`` 1 where ``prior_samples`` holds
        data, 0 for the rows not filled yet.
    """

    controller: kl_lqr.AffineGaussianController
    epsilon: jax.Array
    previous_model_cost: jax.Array
    predicted_improvement: jax.Array
    prior_samples: jax.Array
    prior_weights: jax.Array


class LQRFLMMetrics(NamedTuple):
    """``sample_cost`` (mean total cost of this iteration's rollouts), ``kl``, ``eta``,
    ``predicted_cost`` (expected total cost of the new controller under the fitted
    dynamics and the second-order cost expansion, constants included), ``success``,
    ``epsilon`` (the bound used)."""

    epsilon: jax.Array
    sample_cost: jax.Array
    kl: jax.Array
    eta: jax.Array
    predicted_cost: jax.Array
    success: jax.Array


def initial_controller(horizon: int, state_size: int, action_size: int, std: float) -> kl_lqr.AffineGaussianController:
    """The zero-mean controller ``N(0, std^2 I)`` that starts the iterations."""
    return kl_lqr.AffineGaussianController(
        K=jnp.zeros((horizon, action_size, state_size)),
        k=jnp.zeros((horizon, action_size)),
        cov=jnp.tile(std**2 * jnp.eye(action_size), (horizon, 1, 1)),
    )


def initial_state(
    problem: ControlProblem, action_std: float, config: LQRFLMConfig = LQRFLMConfig()
) -> LQRFLMState:
    """Starts from :func:`initial_controller` and ``config.epsilon``, an empty sample window."""
    nan = jnp.array(jnp.nan, jnp.float32)
    rows = config.prior_history * config.num_samples * problem.horizon
    return LQRFLMState(
        controller=initial_controller(problem.horizon, problem.state_size, problem.action_size, action_std),
        epsilon=jnp.asarray(config.epsilon, jnp.float32),
        previous_model_cost=nan,
        predicted_improvement=nan,
        prior_samples=jnp.zeros((rows, 2 * problem.state_size + problem.action_size), jnp.float32),
        prior_weights=jnp.zeros((rows,), jnp.float32),
    )


def adapt_epsilon(
    epsilon: jax.Array,
    predicted_improvement: jax.Array,
    actual_improvement: jax.Array,
    epsilon_min: float,
    epsilon_max: float,
) -> jax.Array:
    """Step-size rule of Levine & Abbeel (2014), Sec. 4.

    With predicted improvement ``pi`` (old minus new controller, both under the
    model the update was computed with, so the model's own bias cancels) and
    actual improvement ``ai`` (the old controller under its iteration's model
    minus the new one under the model fitted to its own samples, as the reference
    GPS code does: a Laplace estimate each, far less noisy than the difference of
    two means of a few sampled costs), the bound is
    multiplied by ``pi / (2 max(pi - ai, 1e-4))`` (a model that was right,
    ``ai ~ pi``, lets the bound grow; one that over-promised shrinks it), the
    factor clipped to ``[0.1, 10]`` and the bound to ``[epsilon_min,
    epsilon_max]``. Non-finite inputs (the first iteration, a failed update) leave
    ``epsilon`` unchanged.
    """
    pi, ai = predicted_improvement, actual_improvement
    factor = jnp.clip(pi / (2.0 * jnp.maximum(pi - ai, 1e-4)), 0.1, 10.0)
    new = jnp.clip(epsilon * factor, epsilon_min, epsilon_max)
    ok = jnp.isfinite(new) & jnp.isfinite(pi) & jnp.isfinite(ai)
    return jnp.where(ok, new, epsilon)


def to_linear_gaussian(controller: kl_lqr.AffineGaussianController) -> lg.LinearGaussianController:
    """``u = K x + k`` as a :class:`lg.LinearGaussianController` (``x̂ = 0, û = 0``)."""
    T, U, X = controller.K.shape
    return lg.LinearGaussianController(
        K=controller.K, k=controller.k, x_hat=jnp.zeros((T, X)), u_hat=jnp.zeros((T, U)),
        cov=controller.cov, chol=jnp.linalg.cholesky(controller.cov),
    )


def fit_local_dynamics(samples: lg.Samples, gmm: lg.GaussianMixture, prior_strength: float,
                       noise_floor: float) -> lg.LinearGaussianDynamics:
    """:func:`lg.fit_dynamics_with_prior` with ``noise_floor`` added to the covariance's diagonal."""
    dyn = lg.fit_dynamics_with_prior(samples, gmm, prior_strength)
    return dyn._replace(cov=dyn.cov + noise_floor * jnp.eye(dyn.cov.shape[-1], dtype=dyn.cov.dtype))


def initial_state_gaussian(x0s: jax.Array, noise_floor: float) -> tuple[jax.Array, jax.Array]:
    """Mean ``[X]`` and (biased, floored) covariance ``[X, X]`` of the initial states ``x0s [N, X]``."""
    mu = jnp.mean(x0s, axis=0)
    d = x0s - mu
    return mu, d.T @ d / x0s.shape[0] + noise_floor * jnp.eye(x0s.shape[1], dtype=x0s.dtype)


def quadratise_cost(problem: ControlProblem, z_bar: jax.Array, x_final: jax.Array):
    """Second-order expansion of the cost in absolute coordinates around ``z_bar [T, Z]``.

    ``cost(z) ~ 1/2 z^T C z + (g - C z̄)^T z + k`` with ``g, C`` the gradient and
    Hessian at ``z̄`` and ``k = cost(z̄) - g^T z̄ + 1/2 z̄^T C z̄`` (so the expansion
    equals the cost at ``z̄``); likewise the terminal cost around ``x_final [X]``.

    Returns:
      ``(C [T, Z, Z], c [T, Z], V_final [X, X], v_final [X], constant [])`` with
      ``constant`` the sum of the ``k`` over time and the terminal one: what
      :func:`kl_lqr.expected_cost` leaves out.
    """
    X = problem.state_size
    ts = jnp.arange(z_bar.shape[0])

    def cost_z(z, t):
        return problem.cost(z[:X], z[X:], t)

    value = jax.vmap(cost_z)(z_bar, ts)
    g = jax.vmap(jax.grad(cost_z))(z_bar, ts)
    C = jax.vmap(jax.hessian(cost_z))(z_bar, ts)
    c = g - jnp.einsum("tij,tj->ti", C, z_bar)
    V = jax.hessian(problem.final_cost)(x_final)
    g_final = jax.grad(problem.final_cost)(x_final)
    v = g_final - V @ x_final
    constant = jnp.sum(value - jnp.einsum("ti,ti->t", g, z_bar) + 0.5 * jnp.einsum("ti,tij,tj->t", z_bar, C, z_bar))
    constant += problem.final_cost(x_final) - g_final @ x_final + 0.5 * x_final @ V @ x_final
    return C, c, V, v, constant


PRIORS = ("gmm", "model", "none")


def make_lqr_flm_step(problem: ControlProblem, config: LQRFLMConfig = LQRFLMConfig(),
                      model_prior: lg.ModelPrior | None = None):
    """Builds ``step(key, state: LQRFLMState) -> (new_state, LQRFLMMetrics)``, jittable.

    Args:
      problem: a :class:`ControlProblem`; its ``dynamics`` play the real system
        (only sampled, never differentiated), its cost is quadratised.
      config: :class:`LQRFLMConfig`.
      model_prior: the :class:`lg.ModelPrior` of ``config.prior="model"`` (a global
        dynamics model and its residual covariance); only with that prior.
    """
    if config.prior not in PRIORS:
        raise ValueError(f"LQRFLMConfig.prior={config.prior!r} is invalid; allowed: {', '.join(PRIORS)}")
    if (config.prior == "model") != (model_prior is not None):
        raise ValueError(f"LQRFLMConfig.prior={config.prior!r} " + (
            "needs model_prior (a linear_gaussian.ModelPrior)" if model_prior is None else "takes no model_prior"))
    if config.num_samples < 2:
        raise ValueError(f"LQRFLMConfig.num_samples must be >= 2, got {config.num_samples}")
    if not isinstance(config.prior_history, int) or config.prior_history < 1:
        raise ValueError(f"LQRFLMConfig.prior_history must be an int >= 1, got {config.prior_history!r}")
    if not config.epsilon > 0:
        raise ValueError(f"LQRFLMConfig.epsilon must be > 0, got {config.epsilon}")
    X, N = problem.state_size, config.num_samples

    window_shape = (config.prior_history * N * problem.horizon, 2 * X + problem.action_size)

    def step(key, state: LQRFLMState):
        if state.prior_samples.shape != window_shape or state.prior_weights.shape != window_shape[:1]:
            raise ValueError(
                f"LQR-FLM state holds a sample window of shape {state.prior_samples.shape}; this step needs "
                f"{window_shape} (prior_history x num_samples x horizon rows): build the state with "
                "initial_state(problem, action_std, config) using the same config as the step"
            )
        controller = state.controller
        k_x0, k_roll, k_gmm = jax.random.split(key, 3)
        x0s = problem.x0 + config.initial_state_std * jax.random.normal(k_x0, (N, X))
        samples = lg.sample_rollouts(k_roll, to_linear_gaussian(controller), problem.dynamics, x0s)
        costs = jax.vmap(lambda xs, us: trajectory_cost(problem, xs, us))(samples.xs, samples.us)
        # The window of recent samples, newest first: this iteration's replace the oldest.
        joint = lg.joint_samples(samples).astype(state.prior_samples.dtype)
        kept = window_shape[0] - joint.shape[0]  # rows of earlier iterations that stay
        window = jnp.concatenate([joint, state.prior_samples[:kept]])
        window_weights = jnp.concatenate([jnp.ones((joint.shape[0],), state.prior_weights.dtype),
                                          state.prior_weights[:kept]])
        if config.prior == "gmm":
            gmm = lg.fit_gmm(k_gmm, window, config.num_components, config.em_iterations,
                             sample_weights=window_weights)
            dyn = fit_local_dynamics(samples, gmm, config.prior_strength, config.dynamics_noise_floor)
        else:
            if config.prior == "model":
                dyn = lg.fit_dynamics_with_model_prior(samples, model_prior, config.prior_strength,
                                                       config.model_prior_tolerance)
            else:
                dyn = lg.fit_dynamics_least_squares(samples)
            dyn = dyn._replace(cov=dyn.cov + config.dynamics_noise_floor * jnp.eye(X, dtype=dyn.cov.dtype))
        z_bar = jnp.mean(jnp.concatenate([samples.xs[:, :-1], samples.us], -1), axis=0)
        C, c, V, v, constant = quadratise_cost(problem, z_bar, jnp.mean(samples.xs[:, -1], axis=0))
        mu_x0, sigma_x0 = initial_state_gaussian(x0s, config.dynamics_noise_floor)
        sample_cost_now = jnp.mean(costs)
        # The controller that just ran, under the model fitted to its samples
        # (without the expansion's constant; with it, a cost estimate).
        old_model_cost = kl_lqr.expected_cost(kl_lqr.forward_marginals(controller, dyn, mu_x0, sigma_x0), C, c, V, v)
        model_cost_now = old_model_cost + constant
        if config.adapt_epsilon:
            epsilon = adapt_epsilon(
                state.epsilon, state.predicted_improvement, state.previous_model_cost - model_cost_now,
                config.epsilon_min, config.epsilon_max,
            )
        else:
            epsilon = state.epsilon
        res = kl_lqr.kl_constrained_update(dyn, C, c, controller, mu_x0, sigma_x0, epsilon, V, v)
        new = jax.tree.map(lambda a, b: jnp.where(res.success, a, b), res.controller, controller)
        new_state = LQRFLMState(
            controller=new,
            epsilon=epsilon,
            previous_model_cost=model_cost_now,
            predicted_improvement=jnp.where(res.success, old_model_cost - res.expected_cost, jnp.nan),
            prior_samples=window,
            prior_weights=window_weights,
        )
        metrics = LQRFLMMetrics(
            epsilon=epsilon,
            sample_cost=sample_cost_now, kl=res.kl, eta=res.eta, predicted_cost=res.expected_cost + constant,
            success=res.success,
        )
        return new_state, metrics

    return step
