"""DAgger and PLATO with iLQR experts: labels, aggregation, the teacher's limits, end to end."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpo_jax.control import dagger, gps, tasks
from mpo_jax.control.ilqr import ILQRConfig, make_ilqr


@pytest.fixture(scope="module")
def point_mass():
    problem = tasks.point_mass(horizon=30)
    conditions = gps.default_conditions(problem, 3, 0.3, jax.random.PRNGKey(1))
    return problem, conditions


def test_expert_labels_are_ilqr_feedback_around_its_trajectory(point_mass):
    problem, conditions = point_mass
    experts = dagger.solve_experts(problem, conditions, 50)
    e = jax.tree.map(lambda a: a[1], experts.controller)
    xs = experts.xs[1, :-1] + 0.05 * jax.random.normal(jax.random.PRNGKey(0), (problem.horizon, problem.state_size))
    got = dagger.expert_labels(e, xs)
    want = [np.asarray(e.K[t]) @ np.asarray(xs[t] - experts.xs[1, t]) + np.asarray(experts.us[1, t])
            for t in range(problem.horizon)]
    np.testing.assert_allclose(np.asarray(got), want, atol=1e-5)
    # On its own trajectory the expert reproduces its plan, whose cost iLQR reports.
    np.testing.assert_allclose(dagger.expert_labels(e, experts.xs[1, :-1]), experts.us[1], atol=1e-5)


def test_plato_teacher_is_the_expert_for_small_lambda_and_the_learner_for_large(point_mass):
    problem, conditions = point_mass
    solve = make_ilqr(problem.dynamics, problem.cost, problem.final_cost, ILQRConfig(max_iterations=50))
    us_init = 0.1 * jax.random.normal(jax.random.PRNGKey(0), (problem.horizon, problem.action_size))
    result = jax.jit(solve)(conditions[0], us_init)
    xs, us = result.xs, result.us
    net = gps.PolicyMean((8,), problem.action_size)
    params = net.init(jax.random.PRNGKey(3), jnp.zeros(problem.state_size))
    mean_fn = lambda x: net.apply(params, x)  # noqa: E731
    x0_cov = 1e-4 * jnp.eye(problem.state_size)
    model = dagger.local_model(problem, xs, us)
    teacher = jax.jit(lambda lam: dagger.plato_teacher(problem, xs, model, mean_fn, 0.3, lam, x0_cov))  # one compile
    # lambda -> 0: plain LQR on the expansion around iLQR's trajectory, i.e. iLQR's own
    # last pass there: its mean on the plan's states is the plan plus iLQR's remaining
    # Newton step k (iLQR stops at a relative tolerance), its gains are iLQR's.
    near_expert, _ = teacher(1e-6)
    mean_on_plan = jnp.einsum("tux,tx->tu", near_expert.K, xs[:-1]) + near_expert.k
    np.testing.assert_allclose(mean_on_plan, us + result.k, atol=2e-3)
    # (iLQR's gains come from a pass at its smallest workable regularisation mu, ~5e-4 off here.)
    np.testing.assert_allclose(near_expert.K, result.K, rtol=5e-3, atol=1e-3)
    # lambda -> infinity: the learner linearised on the expert's states (KL -> 0).
    near_learner, kl = teacher(1e6)
    learner = gps.linearise_policy(mean_fn, jnp.full((problem.action_size,), jnp.log(0.3)), xs[:-1])
    np.testing.assert_allclose(near_learner.K, learner.K, atol=1e-3)
    np.testing.assert_allclose(near_learner.k, learner.k, atol=1e-3)
    np.testing.assert_allclose(near_learner.cov, learner.cov, rtol=1e-3, atol=1e-6)
    assert float(kl) < 1e-3
    # In between, the teacher's KL to the learner falls as lambda grows.
    kls = [float(teacher(lam)[1]) for lam in (0.1, 1.0, 10.0)]
    assert kls[0] > kls[1] > kls[2] > 0


def test_the_dataset_aggregates_every_iteration_and_wraps_when_full(point_mass):
    problem, conditions = point_mass
    rows = 3 * 2 * problem.horizon  # conditions x samples x horizon
    config = dagger.DAggerConfig(num_samples=2, capacity=2 * rows + 10, sgd_steps=2, hidden_sizes=(8,))
    init, step, _, experts = dagger.make_dagger(problem, conditions, config)
    state, step = init(jax.random.PRNGKey(0)), jax.jit(step)
    state, m0 = step(jax.random.PRNGKey(1), state)
    assert int(state.filled) == rows and float(m0.beta) == 1.0
    # Iteration 0 is the experts' own rollouts, labelled with their own actions.
    first = np.asarray(state.obs[:problem.horizon])
    e0 = jax.tree.map(lambda a: a[0], experts.controller)
    np.testing.assert_allclose(np.asarray(state.labels[:problem.horizon]),
                               np.asarray(dagger.expert_labels(e0, jnp.asarray(first))), atol=1e-5)
    kept = np.asarray(state.obs[:rows])
    state, m1 = step(jax.random.PRNGKey(2), state)
    assert int(state.filled) == 2 * rows and float(m1.beta) == 0.5 and int(m1.dataset_size) == 2 * rows
    np.testing.assert_array_equal(np.asarray(state.obs[:rows]), kept)  # aggregated, not replaced
    state, _ = step(jax.random.PRNGKey(3), state)
    assert int(state.filled) == config.capacity and int(state.cursor) == (3 * rows) % config.capacity


def test_bad_settings_are_refused(point_mass):
    problem, conditions = point_mass
    with pytest.raises(ValueError, match="method 'bc' is unknown; allowed: dagger, plato"):
        dagger.make_dagger(problem, conditions, dagger.DAggerConfig(method="bc"))
    with pytest.raises(ValueError, match="cannot hold one iteration's 360 rows"):
        dagger.make_dagger(problem, conditions, dagger.DAggerConfig(capacity=100))
    with pytest.raises(ValueError, match=r"conditions must have shape \[M, 4\]"):
        dagger.make_dagger(problem, conditions[:, :3])


@pytest.mark.slow
@pytest.mark.parametrize("method", dagger.METHODS)
def test_the_learner_matches_the_experts_from_every_condition(method, point_mass):
    problem, conditions = point_mass
    init, step, mean_fn, experts = dagger.make_dagger(problem, conditions, dagger.DAggerConfig(method=method))
    state, step = init(jax.random.PRNGKey(0)), jax.jit(step)
    key = jax.random.PRNGKey(2)
    for _ in range(4):
        key, sub = jax.random.split(key)
        state, m = step(sub, state)
    if method == "plato":
        assert float(m.beta) == 0.0 and float(m.teacher_kl) > 0
    for x0, optimum in zip(conditions, experts.cost):
        cost = float(gps.policy_rollout_cost(problem, lambda x: mean_fn(state.params, x), x0))
        assert float(optimum) <= cost <= 1.02 * float(optimum), (method, float(optimum), cost)
