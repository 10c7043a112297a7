"""Time-varying LQR backward pass with a regularised Cholesky factorisation.

Shape legend:
  T  horizon (number of controlled steps)
  X  state dimension
  U  action dimension
  Z  X + U, the stacked state-action ``z = [x; u]``

Problem (seed 004, "local models" / iLQR section)::

    x_{t+1} = F_t z_t + f_t,            z_t = [x_t; u_t]
    cost_t  = 1/2 z_t^T C_t z_t + c_t^T z_t,    t = 0..T-1
    cost_T  = 1/2 x_T^T V_T x_T + v_T^T x_T     (optional terminal term)

The backward recursion builds the quadratic cost-to-go ``Q_t(z)`` with matrix
``Q_t = C_t + F_t^T V_{t+1} F_t`` and vector ``q_t = c_t + F_t^T (V_{t+1} f_t +
v_{t+1})``, minimises over ``u`` to get the affine controller ``u = K_t x + k_t``
and the value ``V_t, v_t``. ``Q_uu`` is factorised by Cholesky after adding
``mu * I``; a non-positive-definite ``Q_uu + mu I`` is reported through a flag and
the schedule in :func:`solve_lqr` raises ``mu`` and retries (Tassa et al. 2012's
compounding schedule, :class:`RegularisationSchedule`). No pseudo-inverse is
ever used.
"""

from __future__ import annotations

from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
from jax import lax


class LQRSolution(NamedTuple):
    """Result of one backward pass.

    Attributes:
      K: ``[T, U, X]`` feedback gains.
      k: ``[T, U]`` open-loop terms.
      V: ``[T + 1, X, X]`` value Hessians (``V[T]`` is the terminal one).
      v: ``[T + 1, X]`` value gradients.
      Q_uu: ``[T, U, U]`` unregularised action-action block of the cost-to-go.
      Q_uu_chol: ``[T, U, U]`` lower Cholesky factor of the regularised ``Q_uu``.
      expected_improvement: ``[2]`` the terms ``(sum k^T q_u, 1/2 sum k^T Q_uu k)``;
        an affine step scaled by ``alpha`` changes the cost by
        ``alpha * e[0] + alpha^2 * e[1]`` (Tassa et al. 2012, eq. 13).
      mu: ``[]`` the regularisation that was used.
      success: ``[]`` bool, False if ``Q_uu + mu I`` was not positive definite at
        some step (then the other fields are not meaningful).
    """

    K: jax.Array
    k: jax.Array
    V: jax.Array
    v: jax.Array
    Q_uu: jax.Array
    Q_uu_chol: jax.Array
    expected_improvement: jax.Array
    mu: jax.Array
    success: jax.Array


class RegularisationSchedule(NamedTuple):
    """The ``mu`` schedule of Tassa, Erez & Todorov (2012), Sec. II-F.

    A factor ``delta`` compounds over consecutive changes in one direction, so a
    run of failures raises ``mu`` ever faster and a run of successes lowers it
    ever faster, while a change of direction starts again from ``factor``:

        increase:  delta <- max(factor, delta * factor),   mu <- max(mu_min, mu * delta)
        decrease:  delta <- min(1 / factor, delta / factor), mu <- mu * delta, or 0 below mu_min

    ``mu > mu_max`` means give up. With a fixed factor (no compounding) ``mu``
    settles on the grid point above the regularisation a non-convex ``Q_uu``
    needs; at factor 10 that was 10 where ~2 sufficed on the pendulum swing-up,
    and the 5x smaller steps left iLQR converging linearly (cost 131 after 300
    iterations vs 107 at convergence).

    Attributes:
      mu_min: smallest non-zero ``mu`` (Tassa et al.: 1e-6).
      mu_max: ``mu`` beyond which a solve gives up.
      factor: ``Delta_0`` (Tassa et al.: 2).
      max_tries: backward passes one :func:`solve_lqr` may add after its first.
    """

    mu_min: float = 1e-6
    mu_max: float = 1e10
    factor: float = 2.0
    max_tries: int = 12


class Regularisation(NamedTuple):
    """The schedule's state: ``mu`` and the compounding factor ``delta`` (1 = no run
    in either direction yet). As returned by :func:`solve_lqr`, also ``raised``:
    whether that solve had to raise ``mu`` above the value it was given, and
    ``failed_mu``: the largest ``mu`` that failed in it (0 if none did). The
    smallest workable ``mu`` lies in ``(failed_mu, mu]`` when ``raised``."""

    mu: jax.Array
    delta: jax.Array
    raised: jax.Array | bool = False
    failed_mu: jax.Array | float = 0.0


def increase_mu(mu: jax.Array, delta: jax.Array = 1.0,
                schedule: RegularisationSchedule = RegularisationSchedule()) -> tuple[jax.Array, jax.Array]:
    """``(mu, delta)`` raised after a failure (see :class:`RegularisationSchedule`)."""
    delta = jnp.maximum(schedule.factor, delta * schedule.factor)
    return jnp.maximum(schedule.mu_min, mu * delta), delta


def decrease_mu(mu: jax.Array, delta: jax.Array = 1.0,
                schedule: RegularisationSchedule = RegularisationSchedule()) -> tuple[jax.Array, jax.Array]:
    """``(mu, delta)`` lowered after a success, ``mu`` to 0 below ``mu_min`` (see
    :class:`RegularisationSchedule`)."""
    delta = jnp.minimum(1.0 / schedule.factor, delta / schedule.factor)
    lowered = mu * delta
    return jnp.where(lowered > schedule.mu_min, lowered, 0.0), delta


def _symmetrise(m: jax.Array) -> jax.Array:
    return 0.5 * (m + jnp.swapaxes(m, -1, -2))


def lqr_backward_pass(
    F: jax.Array,
    f: jax.Array,
    C: jax.Array,
    c: jax.Array,
    V_final: jax.Array | None = None,
    v_final: jax.Array | None = None,
    mu: jax.Array | float = 0.0,
    state_regularisation: bool = False,
) -> LQRSolution:
    """One backward Riccati pass with ``Q_uu + mu I`` (no retries).

    Args:
      F: ``[T, X, Z]`` dynamics matrices ``[A_t, B_t]``.
      f: ``[T, X]`` dynamics offsets.
      C: ``[T, Z, Z]`` cost Hessians (symmetrised here).
      c: ``[T, Z]`` cost gradients.
      V_final: ``[X, X]`` terminal value Hessian, zeros if None.
      v_final: ``[X]`` terminal value gradient, zeros if None.
      mu: ``[]`` non-negative regularisation added to ``Q_uu``.
      state_regularisation: static; if True, add ``mu I`` to ``V_{t+1}`` in the
        action rows instead, i.e. use ``Q_uu + mu B^T B`` and ``Q_ux + mu B^T A``
        (Tassa et al. 2012, eq. 10): it penalises deviations of the next state
        rather than of the action, so it does not shrink the gains of actions
        that hardly move the state. ``Q_uu`` in the result is unregularised.

    Returns:
      :class:`LQRSolution`; ``success`` is False when a Cholesky factor failed.
    """
    chex.assert_rank([F, f, C, c], [3, 2, 3, 2])
    T, X, Z = F.shape
    U = Z - X
    if U <= 0:
        raise ValueError(f"F must be [T, X, X + U] with U >= 1, got shape {F.shape}")
    chex.assert_shape(f, (T, X))
    chex.assert_shape(C, (T, Z, Z))
    chex.assert_shape(c, (T, Z))
    dtype = F.dtype
    V_final = jnp.zeros((X, X), dtype) if V_final is None else jnp.asarray(V_final, dtype)
    v_final = jnp.zeros((X,), dtype) if v_final is None else jnp.asarray(v_final, dtype)
    chex.assert_shape(V_final, (X, X))
    chex.assert_shape(v_final, (X,))
    mu = jnp.asarray(mu, dtype)
    eye_u = jnp.eye(U, dtype=dtype)

    def step(carry, inputs):
        V_next, v_next, ok = carry
        F_t, f_t, C_t, c_t = inputs
        # Cost-to-go of z_t (seed: "cost to go" Q(x_t, u_t) = 1/2 z^T Q z + z^T q).
        Q = _symmetrise(C_t + F_t.T @ V_next @ F_t)
        q = c_t + F_t.T @ (V_next @ f_t + v_next)
        Q_xx, Q_xu, Q_uu = Q[:X, :X], Q[:X, X:], Q[X:, X:]
        q_x, q_u = q[:X], q[X:]
        if state_regularisation:
            F_u = F_t[:, X:]
            Q_uu_reg = Q_uu + mu * F_u.T @ F_u
            Q_ux_reg = Q_xu.T + mu * F_u.T @ F_t[:, :X]
        else:
            Q_uu_reg = Q_uu + mu * eye_u
            Q_ux_reg = Q_xu.T
        L = jnp.linalg.cholesky(Q_uu_reg)
        ok_t = jnp.all(jnp.isfinite(L))
        # K = -(Q_uu + mu I)^{-1} Q_ux, k = -(Q_uu + mu I)^{-1} q_u by two triangular solves.
        rhs = jnp.concatenate([Q_ux_reg, q_u[:, None]], axis=1)
        sol = jax.scipy.linalg.cho_solve((L, True), rhs)
        K_t, k_t = -sol[:, :X], -sol[:, X]
        # Value update in the form that stays consistent when mu > 0
        # (Tassa et al. 2012, eq. 11): V = Q_xx + K^T Q_uu K + K^T Q_ux + Q_xu K.
        V_t = _symmetrise(Q_xx + K_t.T @ Q_uu @ K_t + K_t.T @ Q_xu.T + Q_xu @ K_t)
        v_t = q_x + K_t.T @ Q_uu @ k_t + K_t.T @ q_u + Q_xu @ k_t
        dv = jnp.stack([k_t @ q_u, 0.5 * k_t @ Q_uu @ k_t])
        return (V_t, v_t, ok & ok_t), (K_t, k_t, V_t, v_t, Q_uu, L, dv)

    (_, _, ok), (K, k, V, v, Q_uu, L, dv) = lax.scan(
        step, (V_final, v_final, jnp.array(True)), (F, f, C, c), reverse=True
    )
    V = jnp.concatenate([V, V_final[None]], axis=0)
    v = jnp.concatenate([v, v_final[None]], axis=0)
    return LQRSolution(
        K=K,
        k=k,
        V=V,
        v=v,
        Q_uu=Q_uu,
        Q_uu_chol=L,
        expected_improvement=jnp.sum(dv, axis=0),
        mu=mu,
        success=ok,
    )


def solve_lqr(
    F: jax.Array,
    f: jax.Array,
    C: jax.Array,
    c: jax.Array,
    V_final: jax.Array | None = None,
    v_final: jax.Array | None = None,
    mu: jax.Array | float = 0.0,
    schedule: RegularisationSchedule = RegularisationSchedule(),
    state_regularisation: bool = False,
    delta: jax.Array | float = 1.0,
) -> tuple[LQRSolution, Regularisation]:
    """Backward pass with the regularisation schedule.

    Tries ``mu``; while some ``Q_uu + mu I`` is not positive definite, raises
    ``mu`` by :func:`increase_mu` (compounding ``delta``) and retries, at most
    ``schedule.max_tries`` times and never beyond ``mu_max``.

    Args: as :func:`lqr_backward_pass`, plus ``schedule`` and the schedule's
      compounding factor ``delta`` carried from the previous solve (1.0 to start).

    Returns:
      ``(solution, reg)``: ``solution.mu`` is the ``mu`` that was used,
      ``solution.success`` False if every try failed; ``reg`` is the schedule's
      state at that pass (``reg.mu == solution.mu``, ``reg.delta`` after any raises,
      ``reg.raised``). Lowering ``mu`` after a step that worked is the caller's
      decision (:func:`decrease_mu`): iLQR lowers it only once the line search
      accepts a step, as Tassa et al. do.
    """
    mu0 = jnp.asarray(mu, F.dtype)
    delta0 = jnp.asarray(delta, F.dtype)

    def attempt(m):
        return lqr_backward_pass(F, f, C, c, V_final, v_final, m, state_regularisation)

    first = attempt(mu0)

    def cond(state):
        sol, _, tries, _ = state
        return (~sol.success) & (tries < schedule.max_tries) & (sol.mu < schedule.mu_max)

    def body(state):
        sol, d, tries, _ = state
        m, d = increase_mu(sol.mu, d, schedule)
        return attempt(m), d, tries + 1, sol.mu

    sol, d, tries, failed = lax.while_loop(cond, body, (first, delta0, jnp.array(0), jnp.zeros((), F.dtype)))
    return sol, Regularisation(sol.mu, d, tries > 0, failed)


def solve_lqr_smallest_mu(
    F: jax.Array,
    f: jax.Array,
    C: jax.Array,
    c: jax.Array,
    V_final: jax.Array | None = None,
    v_final: jax.Array | None = None,
    schedule: RegularisationSchedule = RegularisationSchedule(),
    state_regularisation: bool = False,
    num_bisections: int = 8,
) -> LQRSolution:
    """The backward pass at (nearly) the smallest ``mu`` that makes every ``Q_uu + mu I``
    positive definite: 0 if that works, else the compounding search of
    :func:`solve_lqr` from 0 brackets it and ``num_bisections`` halvings in log space
    narrow the bracket (from a factor ``r`` to ``r ** (1 / 2 ** num_bisections)``).

    For the gains and ``Q_uu`` a caller keeps (iLQR's final controller, whose
    covariance is ``Q_uu^-1``): the compounding steps overshoot by up to the last
    factor (x128 and more), which would shrink ``K`` and the covariance.

    Returns:
      the :class:`LQRSolution` at the upper end of the final bracket
      (``success`` False if no ``mu`` up to ``mu_max`` worked).
    """
    sol, reg = solve_lqr(F, f, C, c, V_final, v_final, 0.0, schedule, state_regularisation)

    def attempt(m):
        return lqr_backward_pass(F, f, C, c, V_final, v_final, m, state_regularisation)

    def bisect(_, state):
        lo, best = state
        mid = jnp.sqrt(lo * best.mu)
        trial = attempt(mid)
        return (jnp.where(trial.success, lo, mid),
                jax.tree.map(lambda a, b: jnp.where(trial.success, a, b), trial, best))

    # Below mu_min the schedule itself goes to 0, so the bracket's lower end is mu_min.
    lo = jnp.maximum(reg.failed_mu, jnp.asarray(schedule.mu_min, F.dtype))
    refine = sol.success & reg.raised & (sol.mu > lo)
    _, refined = lax.fori_loop(0, num_bisections, bisect, (lo, sol))
    return jax.tree.map(lambda a, b: jnp.where(refine, a, b), refined, sol)


def rollout_linear(
    K: jax.Array, k: jax.Array, F: jax.Array, f: jax.Array, x0: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Roll out ``u_t = K_t x_t + k_t`` on ``x_{t+1} = F_t [x_t; u_t] + f_t``.

    Args:
      K: ``[T, U, X]``; k: ``[T, U]``; F: ``[T, X, Z]``; f: ``[T, X]``; x0: ``[X]``.

    Returns:
      ``(xs [T + 1, X], us [T, U])``.
    """

    def step(x, inputs):
        K_t, k_t, F_t, f_t = inputs
        u = K_t @ x + k_t
        x_next = F_t @ jnp.concatenate([x, u]) + f_t
        return x_next, (x, u)

    x_last, (xs, us) = lax.scan(step, x0, (K, k, F, f))
    return jnp.concatenate([xs, x_last[None]], axis=0), us
