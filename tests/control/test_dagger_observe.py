"""The DAgger learner observing less than the MPC expert: the observer, stacked frames, noise, and
the restarts of the iLQR-MPC planner."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpo_jax.control import dagger, gps, mpc, tasks
from mpo_jax.control.ilqr import ILQRConfig, make_ilqr


def test_a_stack_of_positions_after_a_reset_repeats_the_first_frame_and_then_shifts():
    observer = dagger.make_observer(4, observed_dims=(0, 1), stack=2)
    x0 = jnp.array([0.5, 3.0, -1.0, 2.0])
    x1 = jnp.array([0.4, 2.9, -2.0, -2.0])
    first = observer.first(x0)
    np.testing.assert_array_equal(first, np.float32([0.5, 3.0, 0.5, 3.0]))
    np.testing.assert_array_equal(observer.push(first, x1, 1), np.float32([0.5, 3.0, 0.4, 2.9]))
    np.testing.assert_array_equal(observer.along(jnp.stack([x0, x1])),
                                  np.float32([[0.5, 3.0, 0.5, 3.0], [0.5, 3.0, 0.4, 2.9]]))
    assert observer.size == 4
    # The whole state, one frame: the input is the state itself.
    whole = dagger.make_observer(4)
    np.testing.assert_array_equal(whole.first(x0), x0)
    np.testing.assert_array_equal(whole.push(x0, x1, 1), x1)


def test_observation_noise_is_drawn_from_the_key_and_the_step():
    observer = dagger.make_observer(2, observed_dims=(0,), stack=3, noise_std=0.1)
    key = jax.random.PRNGKey(3)
    xs = jnp.array([[1.0, 5.0], [2.0, 5.0], [3.0, 5.0], [4.0, 5.0]])
    noise = [0.1 * float(jax.random.normal(jax.random.fold_in(key, t), (1,))[0]) for t in range(4)]
    seen = np.asarray(observer.along(xs, key))
    np.testing.assert_allclose(seen[0], [1.0 + noise[0]] * 3, rtol=1e-6)
    np.testing.assert_allclose(seen[3], [2.0 + noise[1], 3.0 + noise[2], 4.0 + noise[3]], rtol=1e-6)
    np.testing.assert_array_equal(observer.along(xs), [[1, 1, 1], [1, 1, 2], [1, 2, 3], [2, 3, 4]])  # no key


def test_an_observed_rollout_of_the_whole_state_costs_what_the_state_policy_costs():
    problem = tasks.pendulum_swingup(horizon=30)
    policy = lambda x: jnp.array([-0.8 * x[0] - 0.3 * x[1]])  # noqa: E731
    x0 = jnp.array([0.6, -0.2])
    np.testing.assert_allclose(dagger.observed_rollout_cost(problem, dagger.make_observer(2), policy, x0),
                               gps.policy_rollout_cost(problem, policy, x0), rtol=1e-6)


def test_the_shadow_rollout_feeds_the_policy_its_stacked_observations():
    """A policy that outputs the change of the observed angle between its two frames: 0 at the reset
    (the first frame fills the stack), then theta_t - theta_(t-1) along the rollout it drives."""
    problem = tasks.pendulum_swingup(horizon=8)
    controller, us_init = dagger.mpc_expert(problem, mpc.MPCConfig(horizon=4, initial_iterations=1))
    observer = dagger.make_observer(2, observed_dims=(0,), stack=2)
    policy = lambda h: h[1:] - h[:1]  # noqa: E731
    xs, us, labels = dagger.shadow_rollout(problem, controller, us_init, policy, jnp.array([2.0, 1.0]), 0.0,
                                           jax.random.PRNGKey(0), observer=observer)
    np.testing.assert_allclose(us[0], 0.0, atol=0)
    np.testing.assert_allclose(us[1:, 0], np.diff(np.asarray(xs[:-1, 0])), rtol=1e-6)
    assert labels.shape == us.shape


def test_dagger_stores_the_learners_inputs_and_evaluates_through_the_observer():
    problem = tasks.pendulum_swingup(horizon=6)
    config = dagger.DAggerConfig(expert="mpc", mpc=mpc.MPCConfig(horizon=4, initial_iterations=1), angle_dims=(0,),
                                 observed_dims=(0,), stack=2, num_samples=1, sgd_steps=1, capacity=6)
    init, step, mean_fn, _ = dagger.make_dagger(problem, problem.x0[None], config)
    state = init(jax.random.PRNGKey(0))
    assert state.obs.shape == (6, 2)
    state, m = jax.jit(step)(jax.random.PRNGKey(1), state)
    obs = np.asarray(state.obs)
    assert obs[0, 0] == obs[0, 1]  # the reset repeats the first frame
    np.testing.assert_array_equal(obs[1:, 0], obs[:-1, 1])  # then each row shifts the last one
    # The learner sees each frame's angle as (sin, cos): a turn of 2 pi in either frame changes nothing.
    h = jnp.array([0.4, -1.0])
    for shift in ([2 * jnp.pi, 0.0], [0.0, -2 * jnp.pi]):
        np.testing.assert_allclose(mean_fn(state.params, h), mean_fn(state.params, h + jnp.array(shift)), atol=1e-5)
    want = dagger.observed_rollout_cost(problem, dagger.learner_observer(problem, config),
                                        lambda h: mean_fn(state.params, h), problem.x0, dagger.evaluation_keys(1)[0])
    np.testing.assert_allclose(m.policy_cost, want, rtol=1e-5)


def test_bad_observation_settings_are_refused(monkeypatch):
    problem = tasks.pendulum_swingup(horizon=6)
    conditions = problem.x0[None]

    def solved(*args, **kwargs):
        raise AssertionError("the experts were solved (compiled) before the settings were checked")

    monkeypatch.setattr(dagger, "solve_mpc_experts", solved)  # refused before anything compiles
    monkeypatch.setattr(dagger, "solve_experts", solved)
    with pytest.raises(ValueError, match=r"^DAggerConfig.observed_dims=\(2,\) is invalid; allowed: distinct state "
                                         r"dimensions in \[0, 2\)$"):
        dagger.make_dagger(problem, conditions, dagger.DAggerConfig(expert="mpc", observed_dims=(2,)))
    with pytest.raises(ValueError, match=r"^DAggerConfig.stack=0 is invalid; allowed: an integer >= 1$"):
        dagger.make_dagger(problem, conditions, dagger.DAggerConfig(expert="mpc", stack=0))
    with pytest.raises(ValueError, match=r"^DAggerConfig.obs_noise=-1.0 is invalid; allowed: finite and >= 0$"):
        dagger.make_dagger(problem, conditions, dagger.DAggerConfig(expert="mpc", obs_noise=-1.0))
    with pytest.raises(ValueError, match="are for expert='mpc' only"):
        dagger.make_dagger(problem, conditions, dagger.DAggerConfig(stack=2))


def _linear_quadratic(X=3, U=1, horizon=5):
    A = jnp.array([[1.0, 0.1, 0.0], [0.0, 1.0, 0.1], [0.0, 0.0, 1.0]])
    B = jnp.array([[0.0], [0.0], [0.1]])
    return tasks.ControlProblem(
        dynamics=lambda x, u, t: A @ x + B @ u, cost=lambda x, u, t: x @ x + u @ u, final_cost=lambda x: x @ x,
        x0=jnp.ones((X,)), horizon=horizon, state_size=X, action_size=U, action=lambda u: u)


def test_a_cold_restart_replaces_a_warm_plan_that_costs_more():
    """With a planner that cannot move (a step size of ~0) every plan keeps its initial controls, so the
    step applies the first action of the cheaper of the warm start and the restart's fixed controls."""
    problem = _linear_quadratic()
    config = mpc.MPCConfig(horizon=5, iterations=1, initial_iterations=0, alphas=(1e-12,), restarts=1,
                           restart_iterations=1, restart_std=0.1)
    controller = mpc.make_ilqr_mpc(problem, config)
    step = jax.jit(controller.step)  # one compilation for both calls, not two eager plans
    restart_us = 0.1 * jax.random.normal(jax.random.PRNGKey(1), (1, 5, 1))[0]
    x = jnp.array([1.0, -0.5, 0.3])
    costly = jnp.full((5, 1), 3.0)
    u, state, info = step(mpc.PlanState(us=costly), x)
    np.testing.assert_allclose(u, restart_us[0], rtol=1e-6)
    np.testing.assert_allclose(state.us[:4], restart_us[1:], rtol=1e-6)
    np.testing.assert_allclose(info.warm_cost, mpc.rollout_cost(problem, x, costly), rtol=1e-6)
    np.testing.assert_allclose(info.plan_cost, mpc.rollout_cost(problem, x, restart_us), rtol=1e-6)
    # The optimal plan (one exact iLQR iteration on this linear-quadratic task) is cheaper than the restart's.
    cheap = make_ilqr(problem.dynamics, problem.cost, problem.final_cost, ILQRConfig(max_iterations=1))(
        x, jnp.zeros((5, 1))).us
    assert mpc.rollout_cost(problem, x, cheap) < mpc.rollout_cost(problem, x, restart_us)
    u, _, info = step(mpc.PlanState(us=cheap), x)
    np.testing.assert_allclose(u, cheap[0], rtol=1e-6)
    np.testing.assert_allclose(info.plan_cost, info.warm_cost, rtol=1e-6)


def test_restarts_swing_the_cart_pole_up_from_a_start_where_the_warm_plan_fails():
    """Fresh start 3 of seed 0 (2026-12-24 note): the warm-started expert (H = 60) costs 708 and ends
    off upright; with two cold restarts a step it swings up and holds."""
    problem = tasks.cartpole_swingup(horizon=100)
    x0 = gps.default_conditions(problem, 9, 0.3, jax.random.fold_in(jax.random.PRNGKey(0), 1))[4]
    experts = dagger.solve_mpc_experts(problem, x0[None], mpc.MPCConfig(horizon=60, restarts=2))
    assert float(experts.cost[0]) < 120
    assert float(jnp.cos(experts.xs[0, -1, 1])) > 0.99
    with pytest.raises(ValueError, match=r"^MPCConfig.restarts=-1 is invalid; allowed: an integer >= 0$"):
        mpc.MPCConfig(restarts=-1)
    with pytest.raises(ValueError, match=r"^MPCConfig.restart_std=0.0 is invalid; allowed: finite and > 0$"):
        mpc.MPCConfig(restart_std=0.0)


def test_frame_rates_give_the_latest_frame_and_the_finite_difference_rate():
    """A linear learner (no hidden layer) reads its features one at a time through unit kernels: the
    latest angle as (sin, cos), then (theta_t - theta_(t-1)) / interval."""
    problem = tasks.pendulum_swingup(horizon=6)
    config = dagger.DAggerConfig(expert="mpc", mpc=mpc.MPCConfig(horizon=4, initial_iterations=1), angle_dims=(0,),
                                 observed_dims=(0,), stack=2, frame_interval=0.05, hidden_sizes=(), num_samples=1,
                                 sgd_steps=1, capacity=6)
    init, _, mean_fn, _ = dagger.make_dagger(problem, problem.x0[None], config)
    params = init(jax.random.PRNGKey(0)).params
    h = jnp.array([2.9, 3.0])
    read = []
    for k in range(3):
        unit = jax.tree_util.tree_map(jnp.zeros_like, params)
        unit["params"]["Dense_0"]["kernel"] = unit["params"]["Dense_0"]["kernel"].at[k, 0].set(1.0)
        read.append(float(mean_fn(unit, h)[0]))
    np.testing.assert_allclose(read, [np.sin(3.0), np.cos(3.0), 0.1 / 0.05], rtol=1e-5)
    with pytest.raises(ValueError, match=r"^DAggerConfig.frame_interval=0.05 is invalid; allowed: None, or > 0 with "
                                         r"stack > 1$"):
        dagger.make_dagger(problem, problem.x0[None], config._replace(stack=1))
