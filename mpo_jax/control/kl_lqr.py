"""KL-constrained trajectory update for linear-Gaussian dynamics and controllers.

Shape legend:
  T  horizon;  X  state dimension;  U  action dimension;  Z  X + U

Seed 004 ("constraint optimization in iLQR"): with linear-Gaussian dynamics
``p(x_{t+1} | x_t, u_t) = N(F_t z_t + f_t, W_t)`` and a previous controller
``p̄(u_t | x_t)``, solve::

    min_p  sum_t E_p[c(x_t, u_t)]   s.t.  KL(p(tau) || p̄(tau)) <= epsilon,
    KL(p(tau) || p̄(tau)) = sum_t E_p[-log p̄(u_t | x_t) - H(p(u_t | x_t))].

The Lagrangian ``E[c] + eta (KL - epsilon)`` divided by ``eta`` is the
maximum-entropy problem ``sum_t E[c / eta - log p̄(u|x)] - H(p)``, which LQR on
the surrogate cost ``c / eta - log p̄`` solves with ``p(u|x) = N(K x + k,
Q̃_uu^{-1})`` (seed: "if we can get D_KL into the cost, we can just use iLQR").
The dual function's derivative is ``dg/d eta = KL(p_eta || p̄) - epsilon``
(seed: dual gradient descent); KL decreases with ``eta``, so we find its root
by bisection on ``log eta`` (a bracketing search with a fixed number of steps,
jittable). KL and expected cost are evaluated analytically by propagating the
Gaussian state-action marginals forward through the linear dynamics.

Controllers here are in absolute affine form ``u = K_t x + k_t`` (see
:func:`affine_from_controller`).
"""

from __future__ import annotations

from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
from jax import lax

from mpo_jax.control import lqr
from mpo_jax.control.linear_gaussian import LinearGaussianController, LinearGaussianDynamics


class AffineGaussianController(NamedTuple):
    """``p(u_t | x_t) = N(K_t x_t + k_t, cov_t)``: ``K [T, U, X]``, ``k [T, U]``, ``cov [T, U, U]``."""

    K: jax.Array
    k: jax.Array
    cov: jax.Array


class TrajectoryMarginals(NamedTuple):
    """Gaussian marginals of a linear-Gaussian system under a controller.

    ``mu_z [T, Z]``, ``sigma_z [T, Z, Z]`` state-action; ``mu_x_final [X]``,
    ``sigma_x_final [X, X]`` the last state.
    """

    mu_z: jax.Array
    sigma_z: jax.Array
    mu_x_final: jax.Array
    sigma_x_final: jax.Array


class KLUpdateResult(NamedTuple):
    """Output of :func:`kl_constrained_update`.

    Attributes:
      controller: the new :class:`AffineGaussianController`.
      eta: ``[]`` the temperature (Lagrange multiplier) found.
      kl: ``[]`` ``KL(p(tau) || p̄(tau))`` of the new controller.
      expected_cost: ``[]`` its expected total cost.
      constraint_active: ``[]`` bool, False when even the smallest ``eta`` keeps
        the KL below ``epsilon`` (then the update is the unconstrained optimum).
      success: ``[]`` bool, False if no ``eta`` in range gave a positive-definite LQR pass.
    """

    controller: AffineGaussianController
    eta: jax.Array
    kl: jax.Array
    expected_cost: jax.Array
    constraint_active: jax.Array
    success: jax.Array


def affine_from_controller(controller: LinearGaussianController) -> AffineGaussianController:
    """``u = K (x - x̂) + k + û`` rewritten as ``u = K x + (k + û - K x̂)``."""
    k = controller.k + controller.u_hat - jnp.einsum("tux,tx->tu", controller.K, controller.x_hat)
    return AffineGaussianController(K=controller.K, k=k, cov=controller.cov)


def forward_marginals(
    controller: AffineGaussianController,
    dynamics: LinearGaussianDynamics,
    mu_x0: jax.Array,
    sigma_x0: jax.Array,
) -> TrajectoryMarginals:
    """Propagates ``N(mu_x, Sigma_x)`` through controller and dynamics.

    ``mu_u = K mu_x + k``, ``Sigma_z = [[S, S K^T], [K S, K S K^T + Sigma_u]]``,
    ``mu_x' = F mu_z + f``, ``Sigma_x' = F Sigma_z F^T + W``.

    Args:
      controller: ``K [T, U, X]``, ``k [T, U]``, ``cov [T, U, U]``.
      dynamics: ``F [T, X, Z]``, ``f [T, X]``, ``cov [T, X, X]``.
      mu_x0: ``[X]``; sigma_x0: ``[X, X]``.
    """

    def step(carry, inputs):
        mu_x, S = carry
        K, k, S_u, F, f, W = inputs
        mu_z = jnp.concatenate([mu_x, K @ mu_x + k])
        SK = S @ K.T
        sigma_z = jnp.block([[S, SK], [SK.T, K @ SK + S_u]])
        mu_next = F @ mu_z + f
        S_next = F @ sigma_z @ F.T + W
        return (mu_next, 0.5 * (S_next + S_next.T)), (mu_z, sigma_z)

    (mu_T, S_T), (mu_z, sigma_z) = lax.scan(
        step,
        (mu_x0, sigma_x0),
        (controller.K, controller.k, controller.cov, dynamics.F, dynamics.f, dynamics.cov),
    )
    return TrajectoryMarginals(mu_z=mu_z, sigma_z=sigma_z, mu_x_final=mu_T, sigma_x_final=S_T)


def expected_cost(
    marginals: TrajectoryMarginals,
    C: jax.Array,
    c: jax.Array,
    V_final: jax.Array | None = None,
    v_final: jax.Array | None = None,
) -> jax.Array:
    """``sum_t E[1/2 z^T C z + c^T z]`` (+ terminal) = ``1/2 tr(C Sigma) + 1/2 mu^T C mu + c^T mu``."""
    quad = 0.5 * jnp.einsum("tij,tji->", C, marginals.sigma_z)
    quad += 0.5 * jnp.einsum("ti,tij,tj->", marginals.mu_z, C, marginals.mu_z)
    total = quad + jnp.sum(c * marginals.mu_z)
    if V_final is not None:
        m, S = marginals.mu_x_final, marginals.sigma_x_final
        total += 0.5 * jnp.trace(V_final @ S) + 0.5 * m @ V_final @ m
    if v_final is not None:
        total += v_final @ marginals.mu_x_final
    return total


def trajectory_kl(
    new: AffineGaussianController,
    old: AffineGaussianController,
    marginals: TrajectoryMarginals,
) -> jax.Array:
    """``KL(p(tau) || p̄(tau)) = sum_t E_{p(x_t)} KL(p(u_t|x_t) || p̄(u_t|x_t))`` (seed 004).

    The dynamics are shared, so only the controllers' terms remain. With
    ``dK = K - K̄``, ``dk = k - k̄`` and ``P = Sigmā^{-1}``, per step::

        1/2 [tr(P Sigma) - U + log|Sigmā| - log|Sigma|
             + (dK mu_x + dk)^T P (dK mu_x + dk) + tr(dK^T P dK Sigma_x)].

    Args:
      new, old: controllers of horizon ``T``; marginals: of ``new`` (from
        :func:`forward_marginals`).
    """
    X = new.K.shape[2]

    def one(K, k, S, K_o, k_o, S_o, mu_z, sigma_z):
        U = k.shape[0]
        mu_x, S_x = mu_z[:X], sigma_z[:X, :X]
        L_o = jnp.linalg.cholesky(S_o)
        L = jnp.linalg.cholesky(S)
        P = jax.scipy.linalg.cho_solve((L_o, True), jnp.eye(U, dtype=S.dtype))
        dK, dk = K - K_o, k - k_o
        d = dK @ mu_x + dk
        logdet_o = 2 * jnp.sum(jnp.log(jnp.diag(L_o)))
        logdet = 2 * jnp.sum(jnp.log(jnp.diag(L)))
        return 0.5 * (
            jnp.trace(P @ S) - U + logdet_o - logdet + d @ P @ d + jnp.trace(dK.T @ P @ dK @ S_x)
        )

    per_step = jax.vmap(one)(new.K, new.k, new.cov, old.K, old.k, old.cov, marginals.mu_z, marginals.sigma_z)
    return jnp.sum(per_step)


def surrogate_cost(
    C: jax.Array, c: jax.Array, old: AffineGaussianController, eta: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Quadratic form of ``c(z) / eta - log p̄(u | x)`` (constants dropped).

    With ``r = u - K̄ x - k̄ = M z - k̄``, ``M = [-K̄, I]`` and ``P = Sigmā^{-1}``:
    ``-log p̄ = 1/2 r^T P r + const``, so ``C̃ = C / eta + M^T P M`` and
    ``c̃ = c / eta - M^T P k̄``.

    Returns:
      ``(C̃ [T, Z, Z], c̃ [T, Z])``.
    """
    T, U, X = old.K.shape
    M = jnp.concatenate([-old.K, jnp.broadcast_to(jnp.eye(U, dtype=old.K.dtype), (T, U, U))], axis=2)
    P = jnp.linalg.inv(old.cov)  # U x U, positive definite by construction of the old controller
    P = 0.5 * (P + jnp.swapaxes(P, 1, 2))
    MtP = jnp.swapaxes(M, 1, 2) @ P
    C_s = C / eta + MtP @ M
    c_s = c / eta - jnp.einsum("tzu,tu->tz", MtP, old.k)
    return C_s, c_s


class _Evaluated(NamedTuple):
    controller: AffineGaussianController
    kl: jax.Array
    cost: jax.Array
    ok: jax.Array


def solve_for_eta(
    eta: jax.Array,
    dynamics: LinearGaussianDynamics,
    C: jax.Array,
    c: jax.Array,
    old: AffineGaussianController,
    mu_x0: jax.Array,
    sigma_x0: jax.Array,
    V_final: jax.Array | None = None,
    v_final: jax.Array | None = None,
) -> _Evaluated:
    """LQR on the surrogate cost for one ``eta``; returns controller, KL, expected cost, success.

    The terminal cost, if any, is divided by ``eta`` like the running cost.
    """
    C_s, c_s = surrogate_cost(C, c, old, eta)
    Vf = None if V_final is None else V_final / eta
    vf = None if v_final is None else v_final / eta
    sol = lqr.lqr_backward_pass(dynamics.F, dynamics.f, C_s, c_s, Vf, vf, mu=0.0)
    # Maximum-entropy covariance: Sigma = Q̃_uu^{-1} (seed 004).
    U = sol.Q_uu.shape[-1]
    eye = jnp.broadcast_to(jnp.eye(U, dtype=sol.Q_uu.dtype), sol.Q_uu.shape)
    L_inv = jax.scipy.linalg.solve_triangular(sol.Q_uu_chol, eye, lower=True)
    cov = jnp.swapaxes(L_inv, 1, 2) @ L_inv
    new = AffineGaussianController(K=sol.K, k=sol.k, cov=0.5 * (cov + jnp.swapaxes(cov, 1, 2)))
    marg = forward_marginals(new, dynamics, mu_x0, sigma_x0)
    kl = trajectory_kl(new, old, marg)
    cost = expected_cost(marg, C, c, V_final, v_final)
    ok = sol.success & jnp.isfinite(kl) & jnp.isfinite(cost)
    return _Evaluated(controller=new, kl=jnp.where(ok, kl, jnp.inf), cost=cost, ok=ok)


def kl_constrained_update(
    dynamics: LinearGaussianDynamics,
    C: jax.Array,
    c: jax.Array,
    old: AffineGaussianController,
    mu_x0: jax.Array,
    sigma_x0: jax.Array,
    epsilon: float | jax.Array,
    V_final: jax.Array | None = None,
    v_final: jax.Array | None = None,
    eta_min: float = 1e-6,
    eta_max: float = 1e6,
    num_bisections: int = 60,
) -> KLUpdateResult:
    """The KL-constrained linear-Gaussian update (seed 004, dual problem in ``eta``).

    Bisection on ``log eta`` in ``[eta_min, eta_max]``: ``KL(eta) > epsilon``
    (the dual gradient ``KL - epsilon`` is positive) means ``eta`` is too small.
    If ``KL(eta_min) <= epsilon`` the constraint is inactive and the
    ``eta_min`` solution, which approaches plain LQR on ``c``, is returned.
    The result meets ``KL <= epsilon`` whenever ``eta_max`` suffices (the upper
    end of the final bracket is returned when the constraint is active); when it
    does not (by more than 0.1%), ``success`` is False.

    Args:
      dynamics: fitted ``F [T, X, Z]``, ``f [T, X]``, ``cov [T, X, X]``.
      C: ``[T, Z, Z]``, c: ``[T, Z]`` quadratic cost (e.g. a quadratisation).
      old: the previous controller ``p̄`` (absolute affine form).
      mu_x0: ``[X]``, sigma_x0: ``[X, X]`` initial-state Gaussian.
      epsilon: ``[]`` KL bound (> 0).
      V_final, v_final: optional terminal cost ``1/2 x^T V x + v^T x``.
      eta_min, eta_max, num_bisections: the bracket and its number of halvings (static).

    Returns:
      :class:`KLUpdateResult`.
    """
    chex.assert_rank([C, c, mu_x0, sigma_x0], [3, 2, 1, 2])
    if not 0 < eta_min < eta_max:
        raise ValueError(f"need 0 < eta_min < eta_max, got eta_min={eta_min}, eta_max={eta_max}")
    dtype = C.dtype
    epsilon = jnp.asarray(epsilon, dtype)

    def evaluate(log_eta):
        return solve_for_eta(jnp.exp(log_eta), dynamics, C, c, old, mu_x0, sigma_x0, V_final, v_final)

    lo0, hi0 = jnp.log(jnp.asarray(eta_min, dtype)), jnp.log(jnp.asarray(eta_max, dtype))
    at_min = evaluate(lo0)
    active = ~(at_min.ok & (at_min.kl <= epsilon))

    def bisect(_, bracket):
        lo, hi = bracket
        mid = 0.5 * (lo + hi)
        too_far = evaluate(mid).kl > epsilon  # dg/d eta = KL - epsilon > 0: raise eta
        return jnp.where(too_far, mid, lo), jnp.where(too_far, hi, mid)

    _, hi = lax.fori_loop(0, num_bisections, bisect, (lo0, hi0))
    log_eta = jnp.where(active, hi, lo0)
    final = evaluate(log_eta)
    return KLUpdateResult(
        controller=final.controller,
        eta=jnp.exp(log_eta),
        kl=final.kl,
        expected_cost=final.cost,
        constraint_active=active,
        # An active constraint that even eta_max cannot meet is a failure, not a
        # step. The slack: re-evaluating at the bracket's end can land above epsilon
        # (2e-7 relative seen on the pendulum); 1e-3 leaves margin for ill-conditioned
        # fits while still telling a bound out of reach from one met.
        success=final.ok & (~active | (final.kl <= epsilon * (1.0 + 1e-3))),
    )
