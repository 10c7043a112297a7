"""Guided policy search (MD-GPS): the S-step objective, the policy linearisation, end to end."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from mpo_jax.control import gps, tasks
from mpo_jax.control.ilqr import ILQRConfig, make_ilqr


def _numpy_kl(m0, S0, m1, S1):
    """KL(N(m0, S0) || N(m1, S1)) in float64, written out with numpy's inverse and slogdet."""
    P1 = np.linalg.inv(S1)
    d = m1 - m0
    return 0.5 * (np.trace(P1 @ S0) + d @ P1 @ d - len(m0) + np.linalg.slogdet(S1)[1] - np.linalg.slogdet(S0)[1])


def test_supervised_kl_is_the_gaussian_kl_from_the_diagonal_policy_to_the_controller():
    rng = np.random.default_rng(0)
    U, B = 3, 5
    mean, target = rng.normal(size=(B, U)), rng.normal(size=(B, U))
    A = rng.normal(size=(B, U, U))
    cov = A @ np.swapaxes(A, 1, 2) + 0.3 * np.eye(U)
    log_std = rng.normal(size=U) * 0.5
    got = gps.supervised_kl(jnp.asarray(mean, jnp.float32), jnp.asarray(log_std, jnp.float32),
                            jnp.asarray(target, jnp.float32), jnp.asarray(cov, jnp.float32))
    want = [_numpy_kl(mean[b], np.diag(np.exp(2 * log_std)), target[b], cov[b]) for b in range(B)]
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-4, atol=1e-5)


def test_s_step_objective_recovers_a_linear_controller_and_the_diagonal_precision_variance():
    # Known answer: for a linear policy class and targets u = K x + k with a fixed
    # covariance S, KL(pi || p) is minimised by the mean K x + k and the variances
    # 1 / diag(S^-1) (not diag(S): the policy's diagonal Gaussian inside p).
    rng = np.random.default_rng(1)
    X, U = 3, 2
    K, k = rng.normal(size=(U, X)), rng.normal(size=U)
    S = np.array([[0.5, 0.2], [0.2, 0.3]])
    xs = jnp.asarray(rng.normal(size=(256, X)), jnp.float32)
    target = xs @ K.T + k
    net = gps.PolicyMean((), U)
    params = gps.PolicyParams(net.init(jax.random.PRNGKey(0), jnp.zeros(X)), jnp.zeros(U))
    opt = optax.adam(3e-2)

    def loss(p):
        return jnp.mean(gps.supervised_kl(net.apply(p.mean, xs), p.log_std, target, jnp.asarray(S, jnp.float32)))

    @jax.jit
    def update(p, s):
        g = jax.grad(loss)(p)
        u, s = opt.update(g, s, p)
        return optax.apply_updates(p, u), s

    state = opt.init(params)
    for _ in range(1500):
        params, state = update(params, state)
    dense = params.mean["params"]["Dense_0"]
    np.testing.assert_allclose(np.asarray(dense["kernel"]).T, K, atol=2e-3)
    np.testing.assert_allclose(np.asarray(dense["bias"]), k, atol=2e-3)
    np.testing.assert_allclose(np.exp(2 * np.asarray(params.log_std)), 1 / np.diag(np.linalg.inv(S)), rtol=2e-3)


def test_linearising_a_policy_gives_its_jacobian_and_the_value_at_each_state():
    X, U, T = 3, 2, 4
    net = gps.PolicyMean((8,), U)
    params = net.init(jax.random.PRNGKey(0), jnp.zeros(X))
    fn = lambda x: net.apply(params, x)  # noqa: E731
    x_bar = jax.random.normal(jax.random.PRNGKey(1), (T, X))
    log_std = jnp.log(jnp.array([0.5, 2.0]))
    lin = gps.linearise_policy(fn, log_std, x_bar)
    for t in range(T):
        # At x̄_t the affine model equals the policy; one small step away, its first-order change.
        np.testing.assert_allclose(lin.K[t] @ x_bar[t] + lin.k[t], fn(x_bar[t]), atol=1e-6)
        dx = 1e-3 * jnp.array([1.0, -2.0, 0.5])
        np.testing.assert_allclose(lin.K[t] @ dx, fn(x_bar[t] + dx) - fn(x_bar[t]), atol=1e-6)
        np.testing.assert_allclose(lin.cov[t], np.diag([0.25, 4.0]), rtol=1e-6)
    # A linear policy is its own linearisation everywhere.
    lin_net = gps.PolicyMean((), U)
    p = lin_net.init(jax.random.PRNGKey(2), jnp.zeros(X))
    lin = gps.linearise_policy(lambda x: lin_net.apply(p, x), log_std, x_bar)
    np.testing.assert_allclose(lin.K, np.broadcast_to(np.asarray(p["params"]["Dense_0"]["kernel"]).T, (T, U, X)),
                               atol=1e-6)
    np.testing.assert_allclose(lin.k, np.broadcast_to(np.asarray(p["params"]["Dense_0"]["bias"]), (T, U)), atol=1e-6)


def test_bad_settings_are_refused_before_anything_is_built():
    problem = tasks.point_mass(horizon=10)
    conditions = gps.default_conditions(problem, 2, 0.3, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="num_samples must be >= 2"):
        gps.make_gps(problem, conditions, gps.GPSConfig(num_samples=1))
    with pytest.raises(ValueError, match="epsilon must be > 0"):
        gps.make_gps(problem, conditions, gps.GPSConfig(epsilon=0.0))
    with pytest.raises(ValueError, match=r"conditions must have shape \[M, 4\]"):
        gps.make_gps(problem, conditions[:, :2], gps.GPSConfig())
    with pytest.raises(ValueError, match="num_conditions must be >= 1"):
        gps.default_conditions(problem, 0, 0.3, jax.random.PRNGKey(0))


@pytest.mark.slow
def test_one_global_policy_matches_ilqr_from_every_condition_on_point_mass():
    # Independent reference: iLQR with the exact dynamics, solved from each condition
    # on its own. MD-GPS only samples the dynamics, and its one time-invariant policy
    # must do (nearly) as well as each condition's own open-loop-optimal plan.
    problem = tasks.point_mass(horizon=50)
    conditions = gps.default_conditions(problem, 4, 0.3, jax.random.PRNGKey(1))
    init, step, mean_fn = gps.make_gps(problem, conditions, gps.GPSConfig())
    state, step = init(jax.random.PRNGKey(0)), jax.jit(step)
    key = jax.random.PRNGKey(2)
    history = []
    for _ in range(25):
        key, sub = jax.random.split(key)
        state, m = step(sub, state)
        history.append(jax.device_get(m))
    assert all(float(m.success) == 1.0 for m in history)
    assert all(abs(float(m.kl) - 1.0) < 1e-2 for m in history)  # the C-step's bound is active and met
    assert all(float(m.s_loss_after) < float(m.s_loss_before) for m in history)
    solve = jax.jit(make_ilqr(problem.dynamics, problem.cost, problem.final_cost, ILQRConfig(max_iterations=100)))
    us0 = 0.1 * jax.random.normal(jax.random.PRNGKey(0), (problem.horizon, problem.action_size))
    for x0 in conditions:
        optimum = float(solve(x0, us0).cost)
        policy = float(gps.policy_rollout_cost(problem, lambda x: mean_fn(state.params, x), x0))
        assert optimum <= policy <= 1.05 * optimum, (optimum, policy)
    assert float(history[0].policy_cost) > 2 * float(history[-1].policy_cost)  # it learnt, from a poor start
