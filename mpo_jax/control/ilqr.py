"""Iterative LQR for any differentiable dynamics and cost.

Shape legend:
  T  horizon;  X  state dimension;  U  action dimension;  Z  X + U
  A  number of line-search step sizes (alphas)
  I  maximum number of iterations

Each iteration (seed 004, iLQR with local models; Tassa, Erez & Todorov 2012):
1. linearise the dynamics ``x_{t+1} ~ x̂_{t+1} + F_t [x - x̂_t; u - û_t]`` with
   ``jax.jacfwd`` and quadratise the cost with ``jax.grad`` / ``jax.hessian``,
   all vmapped over time;
2. solve the LQR problem in deviation coordinates (:func:`lqr.solve_lqr`);
3. roll out ``u_t = û_t + K_t (x_t - x̂_t) + alpha k_t`` on the true dynamics for
   every ``alpha`` at once (vmap) and accept the cheapest if it improves the cost;
   otherwise increase the regularisation ``mu`` and retry. ``mu`` follows Tassa et
   al.'s compounding schedule (:class:`lqr.RegularisationSchedule`): lowered after
   an accepted step, raised after a rejected one or an indefinite ``Q_uu``.

It stops when an accepted step improves the cost by less than
``relative_tolerance`` of it with ``mu`` at its minimum or within one schedule factor
of the smallest workable ``mu`` (``mu / factor`` left ``Q_uu`` indefinite in that
pass, as non-convex costs can at their optimum), or when no step size
improves the cost and the model itself, with ``mu`` at its minimum, predicts less
than that (a stationary point to numerical precision; without this test an exact optimum drove ``mu`` to
its cap and ended as a failure). The returned gains come from a fresh LQR pass
around the final trajectory at the smallest workable ``mu`` (bracketed and bisected,
:func:`lqr.solve_lqr_smallest_mu`), not from the regularisation the last iteration
happened to end with.

Everything is a pure function of arrays: :func:`make_ilqr` returns a jittable
``solve(x0, us_init)`` that can be vmapped over initial states.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from mpo_jax.control import lqr


class ILQRConfig(NamedTuple):
    """Static settings of :func:`make_ilqr`.

    Attributes:
      max_iterations: ``I``, the most iterations run (the history has this length).
      alphas: line-search step sizes tried in parallel, largest first.
      relative_tolerance: stop when an accepted step, computed with
        ``mu <= schedule.mu_min`` or with ``mu`` at most ``schedule.factor`` times one
        that failed in that pass, lowers the cost by less than this fraction of
        it, or when no step lowers it and the LQR model (again with
        ``mu <= mu_min``) predicts a reduction of less than this fraction
        (``-(e_0 + e_1)`` at ``alpha = 1``).
      mu_init: initial regularisation of ``Q_uu``.
      schedule: the regularisation schedule (see :class:`lqr.RegularisationSchedule`).
      state_regularisation: regularise ``V_{t+1}`` instead of ``Q_uu`` (see
        :func:`lqr.lqr_backward_pass`).
    """

    max_iterations: int = 50
    alphas: tuple[float, ...] = tuple(float(a) for a in 0.5 ** np.arange(10))
    relative_tolerance: float = 1e-5
    mu_init: float = 0.0
    schedule: lqr.RegularisationSchedule = lqr.RegularisationSchedule()
    state_regularisation: bool = False


class ILQRResult(NamedTuple):
    """Output of an iLQR solve.

    Attributes:
      xs: ``[T + 1, X]`` optimised state trajectory ``x̂``.
      us: ``[T, U]`` optimised actions ``û``.
      K: ``[T, U, X]`` feedback gains of an LQR pass around ``(xs, us)`` at the
        smallest workable ``mu`` (0 if that works; else to within ~2%, see
        :func:`lqr.solve_lqr_smallest_mu`; if its tries run out, the pass at the
        loop's final ``mu``).
      k: ``[T, U]`` open-loop terms of that pass (about 0 at convergence).
      Q_uu: ``[T, U, U]`` the (regularised) cost-to-go Hessians that pass computed
        the gains with, ``Q_uu + mu I`` (``Q_uu + mu B^T B`` with state
        regularisation), so ``Sigma = Q_uu^-1`` agrees with ``K``.
      cost: ``[]`` total cost of ``(xs, us)``.
      cost_history: ``[I + 1]`` cost before the first and after each iteration
        (entries after the stop repeat the final cost).
      accepted: ``[I]`` bool, whether iteration ``i`` accepted a step.
      num_iterations: ``[]`` iterations run.
      converged: ``[]`` bool, True if a convergence test stopped it (False: the
        iteration budget ran out, or ``mu`` passed ``mu_max``).
      mu: ``[]`` the regularisation of the final pass (the one ``K`` and ``Q_uu``
        come from).
    """

    xs: jax.Array
    us: jax.Array
    K: jax.Array
    k: jax.Array
    Q_uu: jax.Array
    cost: jax.Array
    cost_history: jax.Array
    accepted: jax.Array
    num_iterations: jax.Array
    converged: jax.Array
    mu: jax.Array


class _Loop(NamedTuple):
    xs: jax.Array
    us: jax.Array
    cost: jax.Array
    mu: jax.Array
    delta: jax.Array  # the schedule's compounding factor (lqr.Regularisation.delta)
    iteration: jax.Array
    done: jax.Array
    converged: jax.Array
    history: jax.Array
    accepted: jax.Array


def make_ilqr(
    dynamics: Callable,
    cost: Callable,
    final_cost: Callable,
    config: ILQRConfig = ILQRConfig(),
) -> Callable[[jax.Array, jax.Array], ILQRResult]:
    """Builds ``solve(x0 [X], us_init [T, U]) -> ILQRResult``.

    Args:
      dynamics: ``(x [X], u [U], t []) -> x_next [X]``, differentiable.
      cost: ``(x [X], u [U], t []) -> []`` running cost, twice differentiable.
      final_cost: ``x [X] -> []`` terminal cost.
      config: :class:`ILQRConfig`.

    Returns:
      A pure function, jittable and vmappable over ``x0`` (and ``us_init``).
    """
    if config.max_iterations < 1:
        raise ValueError(f"ILQRConfig.max_iterations must be >= 1, got {config.max_iterations}")
    if len(config.alphas) < 1 or any(not a > 0 for a in config.alphas):
        raise ValueError(f"ILQRConfig.alphas must be a non-empty tuple of positive floats, got {config.alphas}")
    alphas = jnp.asarray(config.alphas)
    schedule = config.schedule

    def rollout(x0, xs_ref, us_ref, K, k, alpha):
        """True-dynamics rollout of ``u = û + K (x - x̂) + alpha k``; returns xs, us, total cost."""
        T = us_ref.shape[0]

        def step(x, inputs):
            x_hat, u_hat, K_t, k_t, t = inputs
            u = u_hat + K_t @ (x - x_hat) + alpha * k_t
            return dynamics(x, u, t), (x, u, cost(x, u, t))

        x_last, (xs, us, costs) = lax.scan(step, x0, (xs_ref, us_ref, K, k, jnp.arange(T)))
        total = jnp.sum(costs) + final_cost(x_last)
        return jnp.concatenate([xs, x_last[None]], 0), us, total

    def approximate(xs, us):
        """Linear dynamics and quadratic cost around ``(xs, us)``, deviation coordinates."""
        T, X = us.shape[0], xs.shape[1]
        ts = jnp.arange(T)
        f_x, f_u = jax.vmap(jax.jacfwd(dynamics, argnums=(0, 1)))(xs[:-1], us, ts)
        F = jnp.concatenate([f_x, f_u], axis=-1)

        def cost_z(z, t):
            return cost(z[:X], z[X:], t)

        zs = jnp.concatenate([xs[:-1], us], axis=-1)
        c = jax.vmap(jax.grad(cost_z))(zs, ts)
        C = jax.vmap(jax.hessian(cost_z))(zs, ts)
        V_final = jax.hessian(final_cost)(xs[-1])
        v_final = jax.grad(final_cost)(xs[-1])
        return F, jnp.zeros((T, X), F.dtype), C, c, V_final, v_final

    def backward(xs, us, mu, delta=1.0):
        return lqr.solve_lqr(
            *approximate(xs, us), mu=mu, schedule=schedule, state_regularisation=config.state_regularisation,
            delta=delta,
        )

    def solve(x0: jax.Array, us_init: jax.Array) -> ILQRResult:
        chex.assert_rank([x0, us_init], [1, 2])
        T, U = us_init.shape
        X = x0.shape[0]
        dtype = jnp.result_type(x0.dtype, us_init.dtype, jnp.float32)
        x0 = x0.astype(dtype)
        us_init = us_init.astype(dtype)
        zeros_K = jnp.zeros((T, U, X), dtype)
        xs0, us0, cost0 = rollout(x0, jnp.zeros((T, X), dtype), us_init, zeros_K, jnp.zeros((T, U), dtype), 0.0)
        history = jnp.full((config.max_iterations + 1,), cost0)

        def cond(s: _Loop):
            return (~s.done) & (s.iteration < config.max_iterations)

        def body(s: _Loop):
            sol, reg = backward(s.xs, s.us, s.mu, s.delta)
            # All line-search candidates at once.
            cand_xs, cand_us, cand_cost = jax.vmap(rollout, in_axes=(None, None, None, None, None, 0))(
                x0, s.xs[:-1], s.us, sol.K, sol.k, alphas
            )
            cand_cost = jnp.where(jnp.isfinite(cand_cost), cand_cost, jnp.inf)
            best = jnp.argmin(cand_cost)
            new_cost = cand_cost[best]
            accept = sol.success & (new_cost < s.cost)
            xs = jnp.where(accept, cand_xs[best], s.xs)
            us = jnp.where(accept, cand_us[best], s.us)
            cost_now = jnp.where(accept, new_cost, s.cost)
            # Tassa et al.'s schedule: lower mu after an accepted step, raise it
            # after a rejected one, compounding over runs of either.
            mu_down, delta_down = lqr.decrease_mu(sol.mu, reg.delta, schedule)
            mu_up, delta_up = lqr.increase_mu(sol.mu, reg.delta, schedule)
            mu = jnp.where(accept, mu_down, mu_up)
            delta = jnp.where(accept, delta_down, delta_up)
            improvement = s.cost - new_cost
            # A small improvement means convergence only if the step was not held
            # back by regularisation: near the saddle of a swing-up (hanging
            # down, all gradients ~0) a heavily regularised step also improves
            # little, and stopping there would be premature. "Not held back": mu
            # at its minimum, or within one schedule factor of the smallest
            # workable mu (this pass raised mu once: mu / factor left Q_uu
            # indefinite, which a non-convex cost can need even at its optimum, as
            # the cart-pole swing-up does). Counting any raise was not enough: near
            # the hanging saddle a raise from 0 overshoots the needed mu (~40) by
            # up to the compounded factor (to 134), the step is held back, and a
            # small first improvement ended the solve hanging down.
            minimal_mu = (sol.mu <= schedule.mu_min) | (reg.raised & (sol.mu <= schedule.factor * reg.failed_mu))
            converged = (
                accept
                & (improvement <= config.relative_tolerance * jnp.abs(s.cost))
                & minimal_mu
            )
            # No step size helps, and the model agrees there is (almost) nothing to
            # gain: a stationary point to numerical precision. Predicted change of
            # the full step: e_0 + e_1 (negative is a reduction). Only with mu at
            # its minimum (the second-order condition): at a saddle, e.g. a pendulum
            # hanging still, every gradient vanishes, so no step size helps and the
            # model predicts nothing at any mu, but Q_uu is indefinite and mu has
            # been raised. A stationary point that needs mu > 0 is therefore not
            # told from a saddle here (it can still stop through the test above,
            # on an accepted step; else it ends at mu_max, converged=False).
            predicted = -(sol.expected_improvement[0] + sol.expected_improvement[1])
            stationary = (sol.success & (~accept) & (sol.mu <= schedule.mu_min)
                          & (predicted <= config.relative_tolerance * jnp.abs(s.cost)))
            converged = converged | stationary
            # Give up when mu is beyond its cap: no step can be found any more.
            gave_up = (~accept) & (mu > schedule.mu_max)
            # After the stop the remaining entries repeat the final cost.
            history = jnp.where(jnp.arange(s.history.shape[0]) > s.iteration, cost_now, s.history)
            return _Loop(
                xs=xs,
                us=us,
                cost=cost_now,
                mu=mu,
                delta=delta,
                iteration=s.iteration + 1,
                done=converged | gave_up,
                converged=converged,
                history=history,
                accepted=s.accepted.at[s.iteration].set(accept),
            )

        init = _Loop(
            xs=xs0,
            us=us0,
            cost=cost0,
            mu=jnp.asarray(config.mu_init, dtype),
            delta=jnp.ones((), dtype),
            iteration=jnp.array(0),
            done=jnp.array(False),
            converged=jnp.array(False),
            history=history,
            accepted=jnp.zeros((config.max_iterations,), bool),
        )
        final = lax.while_loop(cond, body, init)
        # One more LQR pass around the final trajectory: its gains and Q_uu define
        # the local linear-Gaussian controller (seed: Sigma_t = Q_uu^-1), at the
        # smallest workable mu (to ~2%): the loop's mu may have been raised far
        # beyond what the final trajectory needs (up to mu_max), and the schedule's
        # compounding steps overshoot, either of which would shrink K and Sigma.
        final_model = approximate(final.xs, final.us)  # once: both branches below use it
        smallest = lqr.solve_lqr_smallest_mu(*final_model, schedule=schedule,
                                             state_regularisation=config.state_regularisation)
        # If the search's tries from 0 stop short of what the loop reached (a tiny
        # max_tries): the pass at the loop's own mu.
        def at_loop_mu():
            return lqr.solve_lqr(*final_model, mu=final.mu, schedule=schedule,
                                 state_regularisation=config.state_regularisation)[0]

        sol = lax.cond(smallest.success, lambda: smallest, at_loop_mu)
        q_uu = sol.Q_uu_chol @ jnp.swapaxes(sol.Q_uu_chol, -1, -2)  # regularised, as used for K
        return ILQRResult(
            xs=final.xs,
            us=final.us,
            K=sol.K,
            k=sol.k,
            Q_uu=q_uu,
            cost=final.cost,
            cost_history=final.history,
            accepted=final.accepted,
            num_iterations=final.iteration,
            converged=final.converged,
            mu=sol.mu,
        )

    return solve
