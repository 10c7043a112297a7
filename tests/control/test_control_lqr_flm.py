"""Sample -> fit (GMM prior) -> KL-constrained update on the builtin point mass."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpo_jax.control import lqr_flm, tasks


@pytest.mark.slow
def test_lqr_flm_lowers_sample_cost_on_point_mass():
    problem = tasks.point_mass(horizon=30)
    config = lqr_flm.LQRFLMConfig(epsilon=2.0, num_samples=8)
    step = jax.jit(lqr_flm.make_lqr_flm_step(problem, config))
    state = lqr_flm.initial_state(problem, 0.3, config)
    key = jax.random.PRNGKey(0)
    history = []
    for _ in range(10):
        key, sub = jax.random.split(key)
        state, metrics = step(sub, state)
        assert bool(metrics.success)
        np.testing.assert_allclose(metrics.kl, config.epsilon, rtol=1e-3)  # every step uses its KL budget
        history.append(float(metrics.sample_cost))
    assert history[-1] < 0.5 * history[0], history


def test_bad_config_is_rejected():
    problem = tasks.point_mass()
    with pytest.raises(ValueError, match="num_samples"):
        lqr_flm.make_lqr_flm_step(problem, lqr_flm.LQRFLMConfig(num_samples=1))
    with pytest.raises(ValueError, match="epsilon"):
        lqr_flm.make_lqr_flm_step(problem, lqr_flm.LQRFLMConfig(epsilon=0.0))


def _adaptive_run(problem, config, seed, iterations):
    """Sample costs and bounds of ``iterations`` LQR-FLM steps from a 0.3-std start."""
    step = jax.jit(lqr_flm.make_lqr_flm_step(problem, config))
    state = lqr_flm.initial_state(problem, 0.3, config)
    key = jax.random.PRNGKey(seed)
    costs, epsilons = [], []
    for _ in range(iterations):
        key, sub = jax.random.split(key)
        state, metrics = step(sub, state)
        costs.append(float(metrics.sample_cost))
        epsilons.append(float(metrics.epsilon))
    return costs, epsilons


@pytest.mark.slow
def test_adaptive_epsilon_runs_and_stays_in_range():
    config = lqr_flm.LQRFLMConfig(epsilon=1.0, adapt_epsilon=True, epsilon_min=0.1, epsilon_max=20.0)
    costs, epsilons = _adaptive_run(tasks.point_mass(horizon=30), config, seed=1, iterations=8)
    assert epsilons[0] == 1.0 and epsilons[1] != 1.0  # adapted from the second iteration on
    assert all(0.1 <= e <= 20.0 for e in epsilons)
    assert costs[-1] < 0.6 * costs[0], costs


def test_adapt_epsilon_rule():
    # Predicted 10 and delivered 10: the bound grows by the clipped factor 10 / (2 * 1e-4) -> 10.
    np.testing.assert_allclose(lqr_flm.adapt_epsilon(1.0, 10.0, 10.0, 0.01, 100.0), 10.0)
    # Predicted 10, delivered 6: factor 10 / (2 * 4).
    np.testing.assert_allclose(lqr_flm.adapt_epsilon(1.0, 10.0, 6.0, 0.01, 100.0), 10.0 / 8.0, rtol=1e-6)
    # Predicted 10 but the cost rose by 5: factor 10 / (2 * 15).
    np.testing.assert_allclose(lqr_flm.adapt_epsilon(1.0, 10.0, -5.0, 0.01, 100.0), 10.0 / 30.0, rtol=1e-6)
    # Clipped to the range; unchanged on the first iteration or after a failed update (nan).
    np.testing.assert_allclose(lqr_flm.adapt_epsilon(50.0, 10.0, 10.0, 0.01, 100.0), 100.0)
    assert float(lqr_flm.adapt_epsilon(1.0, float("nan"), 3.0, 0.01, 100.0)) == 1.0
    assert float(lqr_flm.adapt_epsilon(1.0, 3.0, float("nan"), 0.01, 100.0)) == 1.0


def test_cost_expansion_matches_the_cost_at_the_expansion_point():
    # A non-quadratic cost (the pendulum's): with its constant the expansion equals the
    # true cost at z_bar, and a Dirac trajectory there has exactly that expected cost.
    from mpo_jax.control import kl_lqr

    problem = tasks.pendulum_swingup(horizon=12)
    X, U = problem.state_size, problem.action_size
    rng = np.random.default_rng(0)
    z_bar = jnp.asarray(rng.normal(size=(12, X + U)), jnp.float32)
    x_final = jnp.asarray(rng.normal(size=(X,)), jnp.float32)
    C, c, V, v, constant = lqr_flm.quadratise_cost(problem, z_bar, x_final)
    true = sum(float(problem.cost(z_bar[t, :X], z_bar[t, X:], t)) for t in range(12)) + float(problem.final_cost(x_final))
    marg = kl_lqr.TrajectoryMarginals(mu_z=z_bar, sigma_z=jnp.zeros((12, X + U, X + U)), mu_x_final=x_final,
                                      sigma_x_final=jnp.zeros((X, X)))
    np.testing.assert_allclose(float(kl_lqr.expected_cost(marg, C, c, V, v) + constant), true, rtol=1e-5, atol=1e-4)


@pytest.mark.slow
def test_adaptive_epsilon_does_not_collapse_on_a_non_quadratic_cost():
    # Pendulum swing-up (cost in 1 - cos theta). Comparing a model cost that leaves out
    # the expansion's constant with sample costs drove the bound to its floor (0.01)
    # by the third iteration. Measured within one frame each, the bound grows while
    # the model predicts well and shrinks when it over-promises.
    config = lqr_flm.LQRFLMConfig(epsilon=1.0, adapt_epsilon=True, epsilon_min=0.01, epsilon_max=100.0)
    costs, epsilons = _adaptive_run(tasks.pendulum_swingup(horizon=50), config, seed=0, iterations=12)
    assert epsilons[1] > 1.0 and min(epsilons) > 0.1, epsilons
    assert costs[-1] < 0.8 * costs[0], costs


def test_prior_window_and_model_cost_estimate():
    problem = tasks.point_mass(horizon=20)
    config = lqr_flm.LQRFLMConfig(epsilon=1.0, num_samples=8, prior_history=3)
    step = jax.jit(lqr_flm.make_lqr_flm_step(problem, config))
    state = lqr_flm.initial_state(problem, 0.3, config)
    rows = 8 * 20
    assert state.prior_samples.shape == (3 * rows, 2 * problem.state_size + problem.action_size)
    key = jax.random.PRNGKey(0)
    filled = []
    for _ in range(4):
        key, sub = jax.random.split(key)
        previous = state.prior_samples
        state, metrics = step(sub, state)
        filled.append(float(state.prior_weights.sum()))
        # Newest first: the previous window moved back by one iteration's rows.
        np.testing.assert_array_equal(state.prior_samples[rows:], previous[: 2 * rows])
        # The model's cost estimate of the controller that ran (fitted dynamics,
        # linear here, and an exact quadratic cost) agrees with the Monte-Carlo mean
        # of its own 8 rollouts to within their sampling noise.
        np.testing.assert_allclose(float(state.previous_model_cost), float(metrics.sample_cost), rtol=0.25)
    assert filled == [rows, 2 * rows, 3 * rows, 3 * rows]
    with pytest.raises(ValueError, match="prior_history"):
        lqr_flm.make_lqr_flm_step(problem, lqr_flm.LQRFLMConfig(prior_history=0))


def test_state_built_for_another_config_is_refused():
    problem = tasks.point_mass(horizon=20)
    step = lqr_flm.make_lqr_flm_step(problem, lqr_flm.LQRFLMConfig(num_samples=32, prior_history=1))
    state = lqr_flm.initial_state(problem, 0.3, lqr_flm.LQRFLMConfig())  # 3 x 8 x 20 rows, not 32 x 20
    with pytest.raises(ValueError, match="sample window"):
        step(jax.random.PRNGKey(0), state)
