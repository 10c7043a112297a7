"""iLQR on the builtin tasks (through autodiff of their physics) and a linear problem."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpo_jax.control import ilqr, lqr, tasks

CONFIG = ilqr.ILQRConfig(max_iterations=300)


def _initial_actions(problem, seed=0):
    # Exactly hanging down with zero torque is a saddle of the cost (all
    # gradients vanish), so start from small random actions.
    return 0.1 * jax.random.normal(jax.random.PRNGKey(seed), (problem.horizon, problem.action_size))


def _total_cost(problem):
    """The open-loop cost of an action sequence by a plain scan of the dynamics (no
    gains, no deviation coordinates: the reference for the solver's own rollout)."""
    def total(us):
        def step(x, inputs):
            u, t = inputs
            return problem.dynamics(x, u, t), problem.cost(x, u, t)

        x_T, costs = jax.lax.scan(step, problem.x0, (us, jnp.arange(problem.horizon)))
        return jnp.sum(costs) + problem.final_cost(x_T)

    return jax.jit(total)


@pytest.fixture(scope="module")
def pendulum():
    problem = tasks.pendulum_swingup()
    solve = jax.jit(ilqr.make_ilqr(problem.dynamics, problem.cost, problem.final_cost, CONFIG))
    return problem, solve


def test_pendulum_swing_up(pendulum):
    problem, solve = pendulum
    result = solve(problem.x0, _initial_actions(problem))
    theta_T, theta_dot_T = np.asarray(result.xs[-1])
    assert np.cos(theta_T) > 0.99, theta_T
    assert abs(theta_dot_T) < 0.5
    history = np.asarray(result.cost_history)
    assert np.all(np.diff(history) <= 1e-5 * history[0])  # accepted steps only ever lower the cost
    assert history[-1] < 0.5 * history[0]
    assert int(result.accepted.sum()) >= 1
    # It converges (the compounding mu schedule; with a fixed factor of 10 mu sat at
    # 10 where ~2 sufficed and the cost was still falling after 300 iterations) ...
    assert bool(result.converged) and int(result.num_iterations) < CONFIG.max_iterations
    # ... to a local minimum: no small random change of the actions lowers the cost.
    total = _total_cost(problem)
    rng = np.random.default_rng(0)
    for _ in range(8):
        assert float(total(result.us + 1e-3 * rng.normal(size=result.us.shape))) >= float(result.cost) - 1e-4
    # The trajectory is the true rollout of the actions (no model mismatch).
    x = problem.x0
    for t in range(problem.horizon):
        x = problem.dynamics(x, result.us[t], t)
    # (balanced at the top, the pendulum amplifies float32 rounding: a few 1e-3)
    np.testing.assert_allclose(x, result.xs[-1], atol=1e-2)
    assert result.K.shape == (problem.horizon, 1, 2) and result.Q_uu.shape == (problem.horizon, 1, 1)


def test_pendulum_vmap_over_initial_states(pendulum):
    problem, solve = pendulum
    x0s = problem.x0 + jnp.array([[0.0, 0.0], [0.1, 0.0], [-0.1, 0.2], [0.05, -0.1]])
    us0 = jnp.stack([_initial_actions(problem, s) for s in range(4)])
    results = jax.jit(jax.vmap(solve))(x0s, us0)
    assert results.xs.shape == (4, problem.horizon + 1, 2)
    assert np.all(np.cos(np.asarray(results.xs[:, -1, 0])) > 0.95)
    assert np.all(np.asarray(results.cost) < 0.5 * np.asarray(results.cost_history[:, 0]))


@pytest.mark.slow
def test_cartpole_reaches_goal():
    problem = tasks.cartpole_swingup()
    solve = jax.jit(ilqr.make_ilqr(problem.dynamics, problem.cost, problem.final_cost, CONFIG))
    result = solve(problem.x0, _initial_actions(problem))
    x, theta, x_dot, theta_dot = np.asarray(result.xs[-1])
    assert np.cos(theta) > 0.98, theta
    assert abs(x) < 0.2 and abs(x_dot) < 0.5 and abs(theta_dot) < 0.5
    assert np.all(np.diff(np.asarray(result.cost_history)) <= 1e-3)
    # Its optimum needs mu > 0 (Q_uu indefinite below ~0.1): convergence is still
    # detected (it used to need mu <= mu_min and ended converged=False at mu_max).
    assert bool(result.converged) and int(result.num_iterations) < CONFIG.max_iterations
    assert float(result.cost) == pytest.approx(float(_total_cost(problem)(result.us)), rel=1e-5)


def test_linear_quadratic_problem_solved_in_one_step():
    rng = np.random.default_rng(0)
    X, U, T = 3, 2, 20
    A = jnp.asarray(np.eye(X) + 0.1 * rng.normal(size=(X, X)), jnp.float32)
    B = jnp.asarray(rng.normal(size=(X, U)), jnp.float32)

    def dynamics(x, u, t):
        return A @ x + B @ u

    def cost(x, u, t):
        return 0.5 * x @ x + 0.05 * u @ u

    def final_cost(x):
        return 5.0 * x @ x

    x0 = jnp.array([1.0, -1.0, 0.5])
    result = jax.jit(ilqr.make_ilqr(dynamics, cost, final_cost, ilqr.ILQRConfig(max_iterations=5)))(
        x0, jnp.zeros((T, U))
    )
    # LQR from the origin of deviations gives the same optimum.
    F = jnp.tile(jnp.concatenate([A, B], 1), (T, 1, 1))
    C = jnp.tile(jnp.diag(jnp.array([1.0] * X + [0.1] * U)), (T, 1, 1))
    sol = lqr.lqr_backward_pass(F, jnp.zeros((T, X)), C, jnp.zeros((T, X + U)), 10.0 * jnp.eye(X))
    _, us = lqr.rollout_linear(sol.K, sol.k, F, jnp.zeros((T, X)), x0)
    np.testing.assert_allclose(result.us, us, atol=2e-3)
    assert bool(result.accepted[0])
    # Converged after the first (exact) step: at most one more iteration to notice.
    assert int(result.num_iterations) <= 3 and bool(result.converged)


def _np_riccati_gains(A, B, Q, R, Q_final, T):
    """Finite-horizon discrete Riccati recursion in float64: gains K_t and Q_uu,t."""
    P, gains, q_uus = Q_final, [], []
    for _ in range(T):
        q_uu = R + B.T @ P @ B
        K = -np.linalg.solve(q_uu, B.T @ P @ A)
        gains.append(K)
        q_uus.append(q_uu)
        P = Q + A.T @ P @ A + A.T @ P @ B @ K
    return np.array(gains[::-1]), np.array(q_uus[::-1])


@pytest.mark.parametrize("seed", range(8))
def test_linear_quadratic_problem_converges_with_riccati_gains(seed):
    # At an exact optimum no step size lowers the cost. This used to raise mu to
    # its cap (converged=False) and return the gains of that pass, K ~ 1e-9.
    rng = np.random.default_rng(seed)
    X, U, T = 3, 2, 20
    A = np.eye(X) + 0.1 * rng.normal(size=(X, X))
    B = rng.normal(size=(X, U))
    Aj, Bj = jnp.asarray(A, jnp.float32), jnp.asarray(B, jnp.float32)
    solve = jax.jit(ilqr.make_ilqr(lambda x, u, t: Aj @ x + Bj @ u, lambda x, u, t: 0.5 * x @ x + 0.05 * u @ u,
                                   lambda x: 5.0 * x @ x, ilqr.ILQRConfig(max_iterations=30)))
    result = solve(jnp.asarray(rng.normal(size=X), jnp.float32), jnp.zeros((T, U)))
    K_ref, q_uu_ref = _np_riccati_gains(A, B, np.eye(X), 0.1 * np.eye(U), 10.0 * np.eye(X), T)
    assert bool(result.converged) and int(result.num_iterations) <= 3
    assert float(result.mu) == 0.0
    np.testing.assert_allclose(result.K, K_ref, atol=1e-4 * np.abs(K_ref).max())
    np.testing.assert_allclose(result.Q_uu, q_uu_ref, rtol=1e-4)


def test_saddle_is_not_reported_as_converged(pendulum):
    # Hanging still with zero torque: every gradient vanishes, no step helps, but
    # Q_uu is indefinite there (a saddle of the swing-up cost), not a minimum.
    problem, solve = pendulum
    result = solve(problem.x0, jnp.zeros((problem.horizon, problem.action_size)))
    assert not bool(result.converged)
    assert float(result.mu) > 0.0  # the final pass needed regularisation


def test_near_saddle_starts_are_not_reported_as_converged_hanging_down(pendulum):
    # Small random torques around the saddle: gradients are tiny, Q_uu is indefinite
    # and a raise of mu from 0 overshoots what it needs (~40) by the compounded factor.
    # Counting any raise as "mu minimal" ended these solves after 1-5 iterations at
    # cost ~400, hanging down, with converged=True.
    problem, solve = pendulum
    us0 = jnp.stack([0.01 * _initial_actions(problem, seed) for seed in range(8)])
    results = jax.jit(jax.vmap(solve, in_axes=(None, 0)))(problem.x0, us0)
    cost0 = np.asarray(results.cost_history[:, 0])
    hanging = np.asarray(results.cost) > 0.9 * cost0
    assert not np.any(np.asarray(results.converged) & hanging), (results.converged, results.cost)


def test_gains_stay_finite_when_the_cost_scale_needs_large_mu():
    # The same swing-up in other cost units (x 1e5): the loop runs at large mu; the
    # final pass's search from mu = 0 must reach it, and the gains must be finite.
    problem = tasks.pendulum_swingup()
    scale = 1e5
    solve = jax.jit(ilqr.make_ilqr(problem.dynamics, lambda x, u, t: scale * problem.cost(x, u, t),
                                   lambda x: scale * problem.final_cost(x), ilqr.ILQRConfig(max_iterations=30)))
    result = solve(problem.x0, _initial_actions(problem))
    assert np.all(np.isfinite(np.asarray(result.K))) and np.all(np.isfinite(np.asarray(result.Q_uu)))


def test_bad_config_is_rejected():
    problem = tasks.point_mass()
    with pytest.raises(ValueError, match="max_iterations"):
        ilqr.make_ilqr(problem.dynamics, problem.cost, problem.final_cost, ilqr.ILQRConfig(max_iterations=0))
    with pytest.raises(ValueError, match="alphas"):
        ilqr.make_ilqr(problem.dynamics, problem.cost, problem.final_cost, ilqr.ILQRConfig(alphas=()))


def test_second_call_does_not_recompile(pendulum):
    problem, solve = pendulum
    solve(problem.x0 + 0.01, _initial_actions(problem, 1))
    size = solve._cache_size()
    solve(problem.x0 - 0.02, _initial_actions(problem, 2))
    assert solve._cache_size() == size
