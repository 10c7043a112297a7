"""Receding-horizon control: iLQR-MPC against LQR's Riccati feedback, MPPI against LQR's
cost, swing-ups of the builtin pendulum, and bad input."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpo_jax.control import ilqr, mpc, tasks
from mpo_jax.control.tasks import ControlProblem

X, U = 3, 2


def _system(seed=0):
    """A linear system with one unstable mode (|eig| ~1.08), Q = I, R = 0.1 I."""
    rng = np.random.default_rng(seed)
    A = np.eye(X) + 0.1 * rng.normal(size=(X, X))
    B = 0.5 * rng.normal(size=(X, U))
    return A, B, np.eye(X), 0.1 * np.eye(U)


def _riccati(A, B, Q, R, P_final, steps):
    """``steps`` backward steps of the discrete Riccati recursion in float64 from ``P_final``;
    returns ``(K, P)`` of the last step (the gain applied ``steps`` steps before the end)."""
    P = P_final
    for _ in range(steps):
        K = -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        P = Q + A.T @ P @ A + A.T @ P @ B @ K
    return K, P


def _problem(A, B, Q, R, P_final, horizon):
    Aj, Bj, Qj, Rj, Pj = (jnp.asarray(m, jnp.float32) for m in (A, B, Q, R, P_final))
    return ControlProblem(
        dynamics=lambda x, u, t: Aj @ x + Bj @ u,
        cost=lambda x, u, t: 0.5 * x @ Qj @ x + 0.5 * u @ Rj @ u,
        final_cost=lambda x: 0.5 * x @ Pj @ x,
        x0=jnp.ones((X,)), horizon=horizon, state_size=X, action_size=U, action=lambda u: u)


def _starts(n, seed=1):
    return jnp.asarray(np.random.default_rng(seed).normal(size=(n, X)), jnp.float32)


def _lqr_closed_loop(A, B, K, x0s, steps):
    """Actions and states of ``u = K x`` in float64."""
    xs, us, x = [], [], np.asarray(x0s, np.float64)
    for _ in range(steps):
        u = x @ K.T
        xs.append(x)
        us.append(u)
        x = x @ A.T + u @ B.T
    return np.stack(xs, 1), np.stack(us, 1)


def test_ilqr_mpc_applies_the_infinite_horizon_lqr_feedback():
    # With the infinite-horizon value 1/2 x^T P x as terminal cost the H-step problem's
    # first gain is the infinite-horizon one, so the closed loop is LQR's, and its
    # cost (steps plus the terminal value) is 1/2 x0^T P x0.
    A, B, Q, R = _system()
    K_inf, P_inf = _riccati(A, B, Q, R, Q, 2000)
    problem = _problem(A, B, Q, R, P_inf, horizon=5)
    controller = mpc.make_ilqr_mpc(problem, mpc.MPCConfig(iterations=1, initial_iterations=0))
    x0s, steps = _starts(3), 20
    us_init = jnp.asarray(np.random.default_rng(2).normal(size=(3, 5, U)), jnp.float32)
    run = jax.jit(jax.vmap(mpc.make_closed_loop(problem, controller, steps)))
    result = run(x0s, us_init, jax.random.split(jax.random.PRNGKey(0), 3))
    xs_ref, us_ref = _lqr_closed_loop(A, B, K_inf, x0s, steps)
    np.testing.assert_allclose(result.us, us_ref, atol=2e-3 * np.abs(us_ref).max())
    np.testing.assert_allclose(result.xs[:, :-1], xs_ref, atol=2e-3 * np.abs(xs_ref).max())
    optimum = np.einsum("bi,ij,bj->b", np.asarray(x0s, np.float64), P_inf, np.asarray(x0s, np.float64)) / 2
    np.testing.assert_allclose(result.cost, optimum, rtol=1e-3)
    assert np.all(np.asarray(result.info.plan_cost) <= np.asarray(result.info.warm_cost) + 1e-5)


def test_ilqr_mpc_applies_the_finite_horizon_gain_of_its_horizon():
    # A 2-step horizon without terminal cost: every step applies the first gain of the
    # 2-step Riccati recursion from P = 0, which is not the infinite-horizon gain.
    A, B, Q, R = _system()
    K_2, _ = _riccati(A, B, Q, R, 0 * Q, 2)
    K_inf, _ = _riccati(A, B, Q, R, Q, 2000)
    assert np.abs(K_2 - K_inf).max() > 0.15 * np.abs(K_inf).max()  # the test can tell them apart
    problem = _problem(A, B, Q, R, 0 * Q, horizon=2)
    controller = mpc.make_ilqr_mpc(problem, mpc.MPCConfig(iterations=1, initial_iterations=0))
    x0s, steps = _starts(3, seed=3), 15
    run = jax.jit(jax.vmap(mpc.make_closed_loop(problem, controller, steps)))
    result = run(x0s, jnp.zeros((3, 2, U)), jax.random.split(jax.random.PRNGKey(0), 3))
    xs = np.asarray(result.xs[:, :-1], np.float64)
    np.testing.assert_allclose(result.us, xs @ K_2.T, atol=2e-3 * np.abs(result.us).max())
    _, us_ref = _lqr_closed_loop(A, B, K_2, x0s, steps)
    np.testing.assert_allclose(result.us, us_ref, atol=2e-3 * np.abs(us_ref).max())


def test_mppi_on_the_linear_system_comes_within_5_percent_of_the_lqr_cost():
    A, B, Q, R = _system()
    _, P_inf = _riccati(A, B, Q, R, Q, 2000)
    problem = _problem(A, B, Q, R, P_inf, horizon=10)
    config = mpc.MPPIConfig(num_samples=256, temperature=0.003, noise_std=0.05, iterations=8, initial_iterations=20)
    x0s, steps = _starts(4), 30
    run = jax.jit(jax.vmap(mpc.make_closed_loop(problem, mpc.make_mppi(problem, config), steps)))
    result = run(x0s, jnp.zeros((4, 10, U)), jax.random.split(jax.random.PRNGKey(0), 4))
    x64 = np.asarray(x0s, np.float64)
    optimum = np.einsum("bi,ij,bj->b", x64, P_inf, x64) / 2
    cost = np.asarray(result.cost)
    assert np.all(cost >= optimum * (1 - 1e-4)), (cost, optimum)  # nothing beats LQR
    assert np.all(cost <= 1.05 * optimum), (cost, optimum)
    zero = jax.vmap(lambda x0: mpc.rollout_cost(problem, x0, jnp.zeros((steps, U))))(x0s)
    assert np.all(np.asarray(zero) > 10 * optimum)  # the tolerance is tight against doing nothing
    # No step's plan costs the model more than its warm start.
    assert np.all(np.asarray(result.info.plan_cost) <= np.asarray(result.info.warm_cost) * (1 + 1e-6))


PENDULUM_STARTS = jnp.array([[jnp.pi, 0.0], [jnp.pi + 0.2, -0.3], [jnp.pi - 0.3, 0.5], [jnp.pi + 0.1, 0.8]])
PENDULUM_STEPS = 120  # 6 s; the builtin pendulum needs a few swings (2-4.5 s) to get up


def _pendulum_us_init(horizon, seed=0):
    return 0.1 * jax.random.normal(jax.random.PRNGKey(seed), (len(PENDULUM_STARTS), horizon, 1))


@pytest.fixture(scope="module")
def pendulum():
    """The swing-up planned over 40 steps, its controller, and the batched closed loop
    on the exact model (jitted once for the module: every batch here has 4 starts)."""
    problem = tasks.pendulum_swingup(horizon=40)
    controller = mpc.make_ilqr_mpc(problem, mpc.MPCConfig(iterations=2, initial_iterations=30))
    run = jax.jit(jax.vmap(mpc.make_closed_loop(problem, controller, PENDULUM_STEPS)))
    return problem, controller, run


def test_ilqr_mpc_swings_up_the_pendulum_where_zero_and_open_loop_policies_do_not(pendulum):
    problem, controller, run_on_model = pendulum
    keys = jax.random.split(jax.random.PRNGKey(1), len(PENDULUM_STARTS))
    us_init = _pendulum_us_init(40)
    # A plant 5% heavier and twice as damped as the model the planner uses.
    plant = tasks.pendulum_swingup(mass=1.05, damping=0.1).dynamics
    run_on_plant = jax.jit(jax.vmap(mpc.make_closed_loop(problem, controller, PENDULUM_STEPS, plant=plant)))
    bound = 170.0  # measured: at most 134 (exact model) and 150 (this plant) over these starts
    for run in (run_on_model, run_on_plant):
        result = run(PENDULUM_STARTS, us_init, keys)
        assert np.all(np.asarray(result.cost) < bound), result.cost
        assert np.all(np.cos(np.asarray(result.xs[:, -10:, 0])) > 0.99)  # balanced upright at the end
        assert np.all(np.abs(np.asarray(result.xs[:, -1, 1])) < 0.2)
        if run is run_on_model:
            on_model = result
    # Doing nothing stays down, and the actions that swung it up on the model, played
    # open loop on the other plant, miss the top: the feedback does the work.
    long = tasks.pendulum_swingup(horizon=PENDULUM_STEPS)
    zero = jax.vmap(lambda x0: mpc.rollout_cost(long, x0, jnp.zeros((PENDULUM_STEPS, 1))))(PENDULUM_STARTS)
    assert np.all(np.asarray(zero) > bound), zero
    on_plant = tasks.pendulum_swingup(horizon=PENDULUM_STEPS, mass=1.05, damping=0.1)
    open_loop = jax.vmap(lambda x0, us: mpc.rollout_cost(on_plant, x0, us))(PENDULUM_STARTS, on_model.us)
    assert np.all(np.asarray(open_loop) > bound), open_loop


def test_mppi_swings_up_from_the_saddle_where_ilqr_mpc_stays_down(pendulum):
    # Hanging still with zero controls every gradient of the swing-up cost vanishes:
    # the linearised model sees nothing to gain, sampling does.
    problem, _, run_ilqr_mpc = pendulum
    x0 = problem.x0
    x0s, us0 = jnp.tile(x0, (4, 1)), jnp.zeros((4, 40, 1))
    keys = jax.random.split(jax.random.PRNGKey(0), 4)  # MPPI: four noise seeds
    stuck = run_ilqr_mpc(x0s, us0, keys)
    zero_cost = float(mpc.rollout_cost(tasks.pendulum_swingup(horizon=PENDULUM_STEPS), x0,
                                       jnp.zeros((PENDULUM_STEPS, 1))))
    assert np.all(np.asarray(stuck.cost) > 0.99 * zero_cost) and np.all(np.cos(np.asarray(stuck.xs[:, -1, 0])) < -0.99)
    mppi = mpc.make_mppi(problem, mpc.MPPIConfig(num_samples=64, temperature=1.0, noise_std=0.5))
    result = jax.jit(jax.vmap(mpc.make_closed_loop(problem, mppi, PENDULUM_STEPS)))(x0s, us0, keys)
    assert np.all(np.asarray(result.cost) < 0.6 * zero_cost), (result.cost, zero_cost)
    assert np.all(np.cos(np.asarray(result.xs[:, -10:, 0])) > 0.9)
    assert np.all(np.asarray(result.info.plan_cost) <= np.asarray(result.info.warm_cost) * (1 + 1e-6))


def test_a_step_is_ilqr_from_the_shifted_plan(pendulum):
    problem, controller, _ = pendulum
    key = jax.random.PRNGKey(0)
    states = mpc.PlanState(us=_pendulum_us_init(40))
    u, new_states, info = jax.jit(jax.vmap(controller.step, in_axes=(0, 0, None)))(states, PENDULUM_STARTS, key)
    # Independently: two iterations of the library's iLQR from the same warm starts.
    solve = ilqr.make_ilqr(problem.dynamics, problem.cost, problem.final_cost,
                           ilqr.ILQRConfig(max_iterations=2, relative_tolerance=0.0))
    plans = jax.jit(jax.vmap(solve))(PENDULUM_STARTS, states.us)
    np.testing.assert_allclose(u, plans.us[:, 0], atol=1e-5)
    np.testing.assert_allclose(info.plan_cost, plans.cost, rtol=1e-5)
    np.testing.assert_allclose(info.warm_cost, plans.cost_history[:, 0], rtol=1e-5)
    np.testing.assert_allclose(new_states.us[:, :-1], plans.us[:, 1:], atol=1e-5)
    np.testing.assert_allclose(new_states.us[:, -1], plans.us[:, -1], atol=1e-5)  # shift_fill="last"


def test_shift_plan():
    us = jnp.arange(6.0).reshape(3, 2)
    np.testing.assert_array_equal(mpc.shift_plan(us), [[2, 3], [4, 5], [4, 5]])
    np.testing.assert_array_equal(mpc.shift_plan(us, "zero"), [[2, 3], [4, 5], [0, 0]])


@pytest.mark.parametrize("make, message", [
    (lambda: mpc.MPCConfig(iterations=0), r"MPCConfig.iterations=0 is invalid; allowed: an integer >= 1"),
    (lambda: mpc.MPCConfig(horizon=0), r"MPCConfig.horizon=0 is invalid"),
    (lambda: mpc.MPCConfig(initial_iterations=-1), r"MPCConfig.initial_iterations=-1 is invalid"),
    (lambda: mpc.MPCConfig(iterations=2.5), r"MPCConfig.iterations=2.5 is invalid"),
    (lambda: mpc.MPCConfig(shift_fill="wrap"), r"shift_fill='wrap' is invalid; allowed: last, zero"),
    (lambda: mpc.MPCConfig(alphas=()), r"MPCConfig.alphas=\(\) is invalid"),
    (lambda: mpc.MPCConfig(relative_tolerance=-1.0), r"relative_tolerance=-1.0 is invalid"),
    (lambda: mpc.MPPIConfig(num_samples=1), r"MPPIConfig.num_samples=1 is invalid; allowed: an integer >= 2"),
    (lambda: mpc.MPPIConfig(temperature=0.0), r"MPPIConfig.temperature=0.0 is invalid; allowed: finite and > 0"),
    (lambda: mpc.MPPIConfig(noise_std=float("nan")), r"MPPIConfig.noise_std=nan is invalid"),
    (lambda: mpc.make_ilqr_mpc(tasks.point_mass(), mpc.MPPIConfig()), r"config must be an MPCConfig"),
    (lambda: mpc.make_mppi(tasks.point_mass(), mpc.MPCConfig()), r"config must be an MPPIConfig"),
    (lambda: mpc.make_closed_loop(tasks.point_mass(), None, 0), r"num_steps=0 is invalid"),
    (lambda: mpc.shift_plan(jnp.zeros((3, 1)), "first"), r"shift_plan.shift_fill='first' is invalid"),
])
def test_bad_configs_raise(make, message):
    with pytest.raises(ValueError, match=message):
        make()


def test_bad_shapes_raise():
    problem = tasks.point_mass(horizon=5)
    for controller in (mpc.make_ilqr_mpc(problem), mpc.make_mppi(problem)):
        key = jax.random.PRNGKey(0)
        with pytest.raises(ValueError, match=r"actions must have shape \(5, 2\) \(horizon, action size\), "
                                             r"got \(4, 2\)"):
            controller.init(problem.x0, jnp.zeros((4, 2)), key)
        with pytest.raises(ValueError, match=r"state must have shape \(4,\), got \(3,\)"):
            controller.init(jnp.zeros((3,)), jnp.zeros((5, 2)), key)
        state = mpc.PlanState(us=jnp.zeros((5, 2)))
        with pytest.raises(ValueError, match=r"state must have shape \(4,\), got \(2, 4\)"):
            controller.step(state, jnp.zeros((2, 4)), key)  # a batch needs jax.vmap
