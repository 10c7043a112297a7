"""DAgger with the receding-horizon iLQR expert: LQR's gain recovered on a linear-quadratic task,
the shadow expert's labels, the iLQR expert's numbers unchanged, bad settings."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from mpo_jax.control import dagger, gps, mpc, tasks
from mpo_jax.control.tasks import ControlProblem

X, U = 3, 2


def _linear_quadratic(horizon=20):
    """A linear system with one unstable mode, Q = I, R = 0.1 I, and the infinite-horizon value
    ``1/2 x^T P x`` (discrete algebraic Riccati equation) as terminal cost; returns the problem and
    the LQR gain ``K`` (``u = K x``)."""
    rng = np.random.default_rng(0)
    A = np.eye(X) + 0.1 * rng.normal(size=(X, X))
    B = 0.5 * rng.normal(size=(X, U))
    Q, R = np.eye(X), 0.1 * np.eye(U)
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    K = -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    Aj, Bj, Qj, Rj, Pj = (jnp.asarray(m, jnp.float32) for m in (A, B, Q, R, P))
    problem = ControlProblem(
        dynamics=lambda x, u, t: Aj @ x + Bj @ u,
        cost=lambda x, u, t: 0.5 * x @ Qj @ x + 0.5 * u @ Rj @ u,
        final_cost=lambda x: 0.5 * x @ Pj @ x,
        x0=jnp.ones((X,)), horizon=horizon, state_size=X, action_size=U, action=lambda u: u)
    return problem, K


# One iLQR iteration is exact on a linear-quadratic problem, and with the infinite-horizon value as
# terminal cost every horizon's first gain is LQR's: the MPC expert is u = K x at every state.
EXACT_MPC = mpc.MPCConfig(horizon=5, iterations=1, initial_iterations=0)


def test_dagger_with_the_mpc_expert_recovers_the_lqr_gain():
    problem, K = _linear_quadratic()
    conditions = jnp.asarray(np.random.default_rng(1).normal(size=(3, X)), jnp.float32)
    config = dagger.DAggerConfig(expert="mpc", mpc=EXACT_MPC, hidden_sizes=(), num_samples=2, initial_state_std=0.5,
                                 sgd_steps=800, learning_rate=2e-2, batch_size=256, capacity=3 * 2 * 20 * 3)
    init, step, mean_fn, experts = dagger.make_dagger(problem, conditions, config)
    state, step = init(jax.random.PRNGKey(0)), jax.jit(step)
    key = jax.random.PRNGKey(2)
    for i in range(3):
        key, sub = jax.random.split(key)
        state, m = step(sub, state)
        assert float(m.beta) == 0.5 ** i
    # The learnt linear policy u = W x + b is the LQR feedback.
    b = np.asarray(mean_fn(state.params, jnp.zeros((X,))))
    W = np.stack([np.asarray(mean_fn(state.params, e)) - b for e in jnp.eye(X)], axis=1)
    np.testing.assert_allclose(W, K, atol=1e-2 * np.abs(K).max())
    np.testing.assert_allclose(b, 0.0, atol=1e-2 * np.abs(K).max())
    assert float(m.loss) < 1e-4
    # The experts' cost is LQR's optimum 1/2 x0^T P x0, and the learner's matches it.
    policy_cost = jax.vmap(lambda x0: gps.policy_rollout_cost(problem, lambda x: mean_fn(state.params, x), x0))(
        conditions)
    np.testing.assert_allclose(policy_cost, experts.cost, rtol=1e-3)


def test_the_shadow_expert_labels_the_states_the_learner_drives_to():
    problem, K = _linear_quadratic()
    controller, us_init = dagger.mpc_expert(problem, EXACT_MPC)
    x0 = jnp.array([1.0, -0.5, 0.3])
    # beta = 1: the expert drives, and the rollout is its own closed loop.
    xs, us, labels = dagger.shadow_rollout(problem, controller, us_init, lambda x: jnp.zeros((U,)), x0, 1.0,
                                           jax.random.PRNGKey(0))
    loop = mpc.make_closed_loop(problem, controller, problem.horizon)(x0, us_init, jax.random.PRNGKey(0))
    np.testing.assert_allclose(xs, loop.xs, atol=1e-5)
    np.testing.assert_allclose(labels, us, atol=0)
    # beta = 0: a poor policy drives; every visited state still gets the expert's action there, K x.
    policy = lambda x: 0.3 * jnp.ones((U,))  # noqa: E731
    for policy_start, compare_after in ((False, False), (True, False), (True, True)):
        xs, us, labels = dagger.shadow_rollout(problem, controller, us_init, policy, x0, 0.0, jax.random.PRNGKey(0),
                                               policy_start, compare_after)
        np.testing.assert_allclose(us, 0.3, atol=0)
        np.testing.assert_allclose(labels, np.asarray(xs[:-1]) @ K.T, atol=2e-3 * np.abs(labels).max())


def test_the_ilqr_expert_gives_the_numbers_it_gave_before_the_mpc_expert():
    # Recorded with the module before the MPC expert was added (point mass, 2 iterations).
    problem = tasks.point_mass(horizon=30)
    conditions = gps.default_conditions(problem, 3, 0.3, jax.random.PRNGKey(1))
    expected = {"dagger": [(28.566869735717773, 0.5689200758934021), (26.620819091796875, 0.3916528522968292)],
                "plato": [(28.566869735717773, 0.5689200758934021), (27.34929656982422, 0.6684273481369019)]}
    assert dagger.DAggerConfig().expert == "ilqr"  # the default expert is the one recorded
    for method, want in expected.items():
        init, step, _, _ = dagger.make_dagger(problem, conditions, dagger.DAggerConfig(method=method, sgd_steps=50))
        state, step = init(jax.random.PRNGKey(0)), jax.jit(step)
        key = jax.random.PRNGKey(2)
        for policy_cost, loss in want:
            key, sub = jax.random.split(key)
            state, m = step(sub, state)
            np.testing.assert_allclose([float(m.policy_cost), float(m.loss)], [policy_cost, loss], rtol=1e-4)


def test_angle_inputs_feed_the_learner_sin_and_cos():
    problem = tasks.pendulum_swingup(horizon=10)
    conditions = problem.x0[None]
    config = dagger.DAggerConfig(expert="mpc", mpc=mpc.MPCConfig(horizon=5, initial_iterations=2), angle_dims=(0,),
                                 num_samples=1, sgd_steps=1)
    init, _, mean_fn, _ = dagger.make_dagger(problem, conditions, config)
    params = init(jax.random.PRNGKey(0)).params
    x = jnp.array([0.4, -1.0])
    np.testing.assert_allclose(mean_fn(params, x), mean_fn(params, x + jnp.array([2 * jnp.pi, 0.0])), atol=1e-5)


def test_bad_mpc_expert_settings_are_refused():
    problem, _ = _linear_quadratic()
    conditions = jnp.ones((2, X))
    with pytest.raises(ValueError, match="expert 'lqr' is unknown; allowed: ilqr, mpc"):
        dagger.make_dagger(problem, conditions, dagger.DAggerConfig(expert="lqr"))
    with pytest.raises(ValueError, match="expert='mpc' is for method='dagger' only"):
        dagger.make_dagger(problem, conditions, dagger.DAggerConfig(method="plato", expert="mpc"))
    with pytest.raises(ValueError, match="must be an MPCConfig"):
        dagger.make_dagger(problem, conditions, dagger.DAggerConfig(expert="mpc", mpc={"horizon": 5}))
    with pytest.raises(ValueError, match=r"angle_dims=\(3,\)"):
        dagger.make_dagger(problem, conditions, dagger.DAggerConfig(angle_dims=(3,)))


def test_compare_after_labels_with_the_plan_that_costs_less_after_planning():
    """One iLQR iteration from either warm start reaches the same optimum on a linear-quadratic task,
    so with a planner that cannot improve (an iteration of step size ~0) the comparison after planning
    is the comparison of the warm starts themselves: the label is the first action of the cheaper one."""
    problem, _ = _linear_quadratic()
    frozen = mpc.MPCConfig(horizon=5, iterations=1, initial_iterations=0, alphas=(1e-12,))
    controller = mpc.make_ilqr_mpc(problem, frozen)
    x0 = jnp.array([1.0, -0.5, 0.3])
    for policy_u, expect_policy in ((jnp.full((U,), 0.2), True), (jnp.full((U,), 3.0), False)):
        policy = lambda x, u=policy_u: u  # noqa: E731
        shadow = jnp.full((5, U), 1.5)  # the expert's own warm start: a costly constant push
        _, _, labels = dagger.shadow_rollout(problem, controller, shadow, policy, x0, 0.0, jax.random.PRNGKey(0),
                                             True, True)
        own_cost = mpc.rollout_cost(problem, x0, jnp.broadcast_to(policy_u, (5, U)))
        assert (own_cost < mpc.rollout_cost(problem, x0, shadow)) == expect_policy
        np.testing.assert_allclose(labels[0], policy_u if expect_policy else shadow[0], atol=1e-5)
