"""Guided policy search: a neural policy trained from local linear-Gaussian controllers.

Shape legend:
  M  conditions (initial states);  N  rollouts per condition;  T  horizon;
  X  state;  U  action;  Z  X + U

Seed 004 ("Guided policy search"): the trajectory optimiser is a teacher that
adapts to what the learner can imitate, and the learner is fitted by supervised
learning. This is the mirror-descent form (MD-GPS; Montgomery & Levine 2016,
"Guided Policy Search via Approximate Mirror Descent"), which replaces the
Lagrange multipliers of the dual-gradient form on the slides by a KL bound to the
current policy. One iteration, every condition at once (vmapped):

1. run each condition's local controller ``p_i(u | x, t)`` ``N`` times from its
   initial state on the task's dynamics (only sampled, never differentiated);
2. fit time-varying linear-Gaussian dynamics per condition with the Gaussian
   mixture / normal-inverse-Wishart prior of LQR-FLM, the mixture fitted on the
   samples of all conditions (they share the dynamics);
3. linearise the global policy around each condition's mean trajectory,
   ``π̄_{i,t}(u | x) = N(J_t x + μ_θ(x̄_t) - J_t x̄_t, Σ_π)`` with ``J_t`` the
   Jacobian of the policy mean at ``x̄_t``;
4. C-step: ``p_i <- argmin E_p[c]  s.t.  KL(p_i(τ) || π̄_i(τ)) <= ε`` — the
   KL-constrained LQR of :mod:`kl_lqr` with the linearised policy as the
   reference distribution (LQR-FLM uses the previous controller there);
5. S-step: ``θ <- argmin_θ  sum_{i,t} E_{x ~ samples of p_i} KL(π_θ(u | x) || p_i(u | x, t))``
   by Adam on the closed-form Gaussian KL (:func:`supervised_kl`), over the
   states this iteration's rollouts visited and the new controllers' actions.

The policy is ``N(μ_θ(x), diag(σ²))``: an MLP mean on the state (time-invariant,
which is what makes it generalise across conditions) and a learned
state-independent standard deviation.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Sequence

import chex
import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from jax import lax

from mpo_jax.control import kl_lqr
from mpo_jax.control import linear_gaussian as lg
from mpo_jax.control.lqr_flm import (
    fit_local_dynamics,
    initial_controller,
    initial_state_gaussian,
    quadratise_cost,
    to_linear_gaussian,
)
from mpo_jax.control.tasks import ControlProblem, trajectory_cost


class GPSConfig(NamedTuple):
    """Settings of :func:`make_gps` (all static).

    Attributes:
      num_samples: ``N`` rollouts of each local controller per iteration (the
        reference GPS code uses 5).
      epsilon: the C-step's bound on ``KL(p_i || π̄_i)`` per condition.
      initial_state_std: std of the Gaussian noise around each condition's initial state.
      initial_controller_std: std of the zero-mean local controllers that start the iterations.
      num_components, em_iterations, prior_strength, dynamics_noise_floor: the
        dynamics prior, as in :class:`lqr_flm.LQRFLMConfig`.
      hidden_sizes: the policy mean's hidden layers (tanh); ``()`` is a linear policy.
      init_policy_std: the policy's initial standard deviation.
      learning_rate: Adam's step in the S-step.
      sgd_steps: full-batch Adam steps per S-step.
    """

    num_samples: int = 5
    epsilon: float = 1.0
    initial_state_std: float = 0.01
    initial_controller_std: float = 0.3
    num_components: int = 4
    em_iterations: int = 10
    prior_strength: float = 1.0
    dynamics_noise_floor: float = 1e-6
    hidden_sizes: Sequence[int] = (32, 32)
    init_policy_std: float = 1.0
    learning_rate: float = 3e-3
    sgd_steps: int = 200


class PolicyMean(nn.Module):
    """``μ_θ(x)``: tanh MLP with a linear output (the controls are unbounded; tasks squash them)."""

    hidden_sizes: Sequence[int]
    action_size: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for size in self.hidden_sizes:
            x = nn.tanh(nn.Dense(size)(x))
        return nn.Dense(self.action_size, kernel_init=nn.initializers.variance_scaling(0.1, "fan_in", "normal"))(x)


class PolicyParams(NamedTuple):
    """``mean``: :class:`PolicyMean` parameters; ``log_std [U]``."""

    mean: Any
    log_std: jax.Array


class GPSState(NamedTuple):
    """Carried between iterations: ``controllers`` (one per condition, leading axis ``M``),
    the global policy's ``params`` and its ``opt_state``."""

    controllers: kl_lqr.AffineGaussianController
    params: PolicyParams
    opt_state: Any


class GPSMetrics(NamedTuple):
    """One iteration's diagnostics.

    Attributes:
      policy_cost: ``[]`` mean over conditions of the total cost of the global
        policy's mean action run from each condition's initial state (the result).
      local_cost: ``[]`` mean total cost of the local controllers' rollouts this iteration.
      kl: ``[]`` mean over conditions of ``KL(p_i || π̄_i)`` after the C-step.
      eta: ``[]`` mean C-step temperature.
      success: ``[]`` fraction of conditions whose C-step succeeded (a failed one keeps its controller).
      s_loss_before, s_loss_after: ``[]`` the S-step objective before and after the SGD steps.
      policy_std: ``[]`` mean of the policy's standard deviations.
    """

    policy_cost: jax.Array
    local_cost: jax.Array
    kl: jax.Array
    eta: jax.Array
    success: jax.Array
    s_loss_before: jax.Array
    s_loss_after: jax.Array
    policy_std: jax.Array


def supervised_kl(
    mean: jax.Array, log_std: jax.Array, target_mean: jax.Array, target_cov: jax.Array
) -> jax.Array:
    """``KL(N(mean, diag(exp(2 log_std))) || N(target_mean, target_cov))`` per sample.

    ``1/2 [tr(P Σ) + (m - m_p)^T P (m - m_p) - U + log|Σ_p| - log|Σ|]`` with
    ``P = Σ_p^{-1}``: a precision-weighted squared error on the mean (the
    controller's confident directions count most) plus a term that drives the
    policy's variance to ``1 / diag(P)``.

    Args:
      mean: ``[..., U]``; log_std: ``[U]`` (or broadcastable to ``mean``);
      target_mean: ``[..., U]``; target_cov: ``[..., U, U]`` positive definite.

    Returns:
      ``[...]``.
    """
    U = mean.shape[-1]
    L = jnp.linalg.cholesky(target_cov)
    d = jax.scipy.linalg.solve_triangular(L, (mean - target_mean)[..., None], lower=True)[..., 0]
    eye = jnp.broadcast_to(jnp.eye(U, dtype=target_cov.dtype), target_cov.shape)
    L_inv = jax.scipy.linalg.solve_triangular(L, eye, lower=True)
    precision_diag = jnp.sum(jnp.square(L_inv), axis=-2)  # diag(L^-T L^-1) = diag(P)
    var = jnp.exp(2.0 * log_std)
    logdet_target = 2.0 * jnp.sum(jnp.log(jnp.diagonal(L, axis1=-2, axis2=-1)), -1)
    return 0.5 * (jnp.sum(precision_diag * var, -1) + jnp.sum(jnp.square(d), -1) - U
                  + logdet_target - 2.0 * jnp.sum(log_std * jnp.ones_like(mean), -1))


def linearise_policy(
    mean_fn, log_std: jax.Array, x_bar: jax.Array
) -> kl_lqr.AffineGaussianController:
    """``π̄_t(u | x) = N(J_t x + μ(x̄_t) - J_t x̄_t, diag(σ²))``, ``J_t = dμ/dx (x̄_t)``.

    Args:
      mean_fn: ``x [X] -> [U]``, the policy mean.
      log_std: ``[U]``.
      x_bar: ``[T, X]`` the states to linearise at.
    """
    J = jax.vmap(jax.jacfwd(mean_fn))(x_bar)  # [T, U, X]
    k = jax.vmap(mean_fn)(x_bar) - jnp.einsum("tux,tx->tu", J, x_bar)
    cov = jnp.broadcast_to(jnp.diag(jnp.exp(2.0 * log_std)), (x_bar.shape[0],) + J.shape[1:2] * 2)
    return kl_lqr.AffineGaussianController(K=J, k=k, cov=cov)


def policy_rollout_cost(problem: ControlProblem, mean_fn, x0: jax.Array) -> jax.Array:
    """Total cost of the deterministic policy ``u = μ(x)`` from ``x0`` over the horizon."""

    def step(x, t):
        u = mean_fn(x)
        return problem.dynamics(x, u, t), problem.cost(x, u, t)

    x_final, costs = lax.scan(step, x0, jnp.arange(problem.horizon))
    return jnp.sum(costs) + problem.final_cost(x_final)


def default_conditions(problem: ControlProblem, num_conditions: int, spread: float, key: jax.Array) -> jax.Array:
    """``[M, X]`` initial states: ``problem.x0`` and ``M - 1`` draws from ``N(x0, spread² I)``."""
    if num_conditions < 1:
        raise ValueError(f"num_conditions must be >= 1, got {num_conditions}")
    noise = spread * jax.random.normal(key, (num_conditions - 1, problem.state_size))
    return jnp.concatenate([problem.x0[None], problem.x0 + noise])


def _check(config: GPSConfig, problem: ControlProblem, conditions: jax.Array) -> None:
    if config.num_samples < 2:
        raise ValueError(f"GPSConfig.num_samples must be >= 2 (the dynamics fit needs several rollouts), "
                         f"got {config.num_samples}")
    for name in ("epsilon", "init_policy_std", "learning_rate", "initial_controller_std"):
        if not getattr(config, name) > 0:
            raise ValueError(f"GPSConfig.{name} must be > 0, got {getattr(config, name)}")
    if config.sgd_steps < 1:
        raise ValueError(f"GPSConfig.sgd_steps must be >= 1, got {config.sgd_steps}")
    if conditions.ndim != 2 or conditions.shape[1] != problem.state_size:
        raise ValueError(f"conditions must have shape [M, {problem.state_size}] (initial states), "
                         f"got {tuple(conditions.shape)}")
    transitions = conditions.shape[0] * config.num_samples * problem.horizon
    if transitions < config.num_components:
        raise ValueError(f"{transitions} transitions per iteration are fewer than the {config.num_components} "
                         "mixture components of the dynamics prior")


def make_gps(problem: ControlProblem, conditions: jax.Array, config: GPSConfig = GPSConfig()):
    """Builds ``(init(key) -> GPSState, step(key, state) -> (GPSState, GPSMetrics), mean_fn(params, x))``.

    ``step`` is jittable and does the whole MD-GPS iteration of the module
    docstring for all ``M`` conditions.

    Args:
      problem: a :class:`ControlProblem` (its dynamics play the real system).
      conditions: ``[M, X]`` initial states, e.g. from :func:`default_conditions`.
      config: :class:`GPSConfig`.
    """
    conditions = jnp.asarray(conditions, jnp.float32)
    _check(config, problem, conditions)
    M, N, T, X, U = conditions.shape[0], config.num_samples, problem.horizon, problem.state_size, problem.action_size
    net = PolicyMean(tuple(config.hidden_sizes), U)
    optimiser = optax.adam(config.learning_rate)

    def mean_fn(params: PolicyParams, x):
        return net.apply(params.mean, x)

    def init(key) -> GPSState:
        params = PolicyParams(mean=net.init(key, jnp.zeros((X,))),
                              log_std=jnp.full((U,), jnp.log(config.init_policy_std), jnp.float32))
        local = initial_controller(T, X, U, config.initial_controller_std)
        controllers = jax.tree.map(lambda a: jnp.broadcast_to(a, (M,) + a.shape), local)
        return GPSState(controllers=controllers, params=params, opt_state=optimiser.init(params))

    def s_loss(params, xs, target_mean, target_cov):
        mean = jax.vmap(lambda x: mean_fn(params, x))(xs)
        return jnp.mean(supervised_kl(mean, params.log_std, target_mean, target_cov))

    def step(key, state: GPSState):
        chex.assert_shape(state.controllers.K, (M, T, U, X))
        k_x0, k_roll, k_gmm = jax.random.split(key, 3)
        x0s = conditions[:, None] + config.initial_state_std * jax.random.normal(k_x0, (M, N, X))

        def rollouts(k, controller, x0s_i):
            return lg.sample_rollouts(k, to_linear_gaussian(controller), problem.dynamics, x0s_i)

        samples = jax.vmap(rollouts)(jax.random.split(k_roll, M), state.controllers, x0s)  # xs [M, N, T+1, X]
        costs = jax.vmap(jax.vmap(lambda xs, us: trajectory_cost(problem, xs, us)))(samples.xs, samples.us)  # [M, N]
        local_cost = jnp.mean(costs)
        joint = jax.vmap(lg.joint_samples)(samples).reshape(M * N * T, -1)
        gmm = lg.fit_gmm(k_gmm, joint, config.num_components, config.em_iterations)

        def c_step(samples_i, x0s_i, controller):
            dyn = fit_local_dynamics(samples_i, gmm, config.prior_strength, config.dynamics_noise_floor)
            x_bar = jnp.mean(samples_i.xs, axis=0)  # [T + 1, X]
            z_bar = jnp.concatenate([x_bar[:-1], jnp.mean(samples_i.us, axis=0)], -1)
            C, c, V, v, _ = quadratise_cost(problem, z_bar, x_bar[-1])
            reference = linearise_policy(lambda x: mean_fn(state.params, x), state.params.log_std, x_bar[:-1])
            mu_x0, sigma_x0 = initial_state_gaussian(x0s_i, config.dynamics_noise_floor)
            res = kl_lqr.kl_constrained_update(dyn, C, c, reference, mu_x0, sigma_x0, config.epsilon, V, v)
            new = jax.tree.map(lambda a, b: jnp.where(res.success, a, b), res.controller, controller)
            return new, res

        controllers, res = jax.vmap(c_step)(samples, x0s, state.controllers)

        # S-step data: every visited state with the new controller's action distribution there.
        xs = samples.xs[:, :, :-1]  # [M, N, T, X]
        target_mean = jnp.einsum("mtux,mntx->mntu", controllers.K, xs) + controllers.k[:, None]
        target_cov = jnp.broadcast_to(controllers.cov[:, None], (M, N, T, U, U))
        flat = (xs.reshape(-1, X), target_mean.reshape(-1, U), target_cov.reshape(-1, U, U))
        loss_and_grad = jax.value_and_grad(s_loss)

        def sgd(carry, _):
            params, opt_state = carry
            loss, grads = loss_and_grad(params, *flat)
            updates, opt_state = optimiser.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), loss

        (params, opt_state), losses = lax.scan(sgd, (state.params, state.opt_state), None, length=config.sgd_steps)
        policy_cost = jnp.mean(jax.vmap(lambda x0: policy_rollout_cost(problem, lambda x: mean_fn(params, x), x0))(
            conditions))
        metrics = GPSMetrics(
            policy_cost=policy_cost, local_cost=local_cost, kl=jnp.mean(res.kl), eta=jnp.mean(res.eta),
            success=jnp.mean(res.success.astype(jnp.float32)), s_loss_before=losses[0],
            s_loss_after=s_loss(params, *flat), policy_std=jnp.mean(jnp.exp(params.log_std)),
        )
        return GPSState(controllers=controllers, params=params, opt_state=opt_state), metrics

    return init, step, mean_fn
