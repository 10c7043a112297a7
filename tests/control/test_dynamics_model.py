"""The ensemble dynamics model against known answers: a linear system (one-step error,
Jacobians equal to A and B) and the builtin pendulum's analytic dynamics; bad input."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpo_jax.control import dynamics_model as dm
from mpo_jax.control import tasks


def _linear_system(seed=0, X=3, U=2):
    rng = np.random.default_rng(seed)
    return np.eye(X) + 0.1 * rng.normal(size=(X, X)), 0.5 * rng.normal(size=(X, U))


def test_fit_of_a_linear_system_has_its_jacobians():
    A, B = _linear_system()
    rng = np.random.default_rng(1)
    xs, us = rng.normal(size=(2000, 3)), rng.normal(size=(2000, 2))
    config = dm.ModelConfig(epochs=200, batch_size=128, learning_rate=1e-2)
    model, info = dm.fit(jax.random.PRNGKey(0), xs, us, xs @ A.T + us @ B.T, config)
    assert float(info.losses[-1]) < 1e-3 * float(info.losses[0])
    dynamics = dm.make_dynamics(model, config)
    xt = rng.normal(size=(200, 3)).astype(np.float32)
    ut = rng.normal(size=(200, 2)).astype(np.float32)
    t = jnp.zeros(200)
    true = xt @ A.T + ut @ B.T
    pred = np.asarray(jax.vmap(dynamics)(xt, ut, t))
    # Measured: max error 0.033 where the state changes by 0.82 (std).
    assert np.abs(pred - true).max() < 0.08 * np.std(true - xt), np.abs(pred - true).max()
    Ja = np.asarray(jax.vmap(jax.jacfwd(dynamics, 0))(xt[:20], ut[:20], t[:20]))
    Jb = np.asarray(jax.vmap(jax.jacfwd(dynamics, 1))(xt[:20], ut[:20], t[:20]))
    # Measured: 0.009 and 0.012 at most.
    np.testing.assert_allclose(Ja, np.broadcast_to(A, Ja.shape), atol=0.03)
    np.testing.assert_allclose(Jb, np.broadcast_to(B, Jb.shape), atol=0.03)
    # The residual covariance is the training residuals' (small against the data).
    assert np.all(np.diag(np.asarray(model.residual_cov)) < 1e-3)


def _pendulum_transitions(rng, n, problem):
    xs = np.stack([rng.uniform(-np.pi, 3 * np.pi, n), rng.uniform(-8, 8, n)], 1).astype(np.float32)
    us = (1.5 * rng.normal(size=(n, 1))).astype(np.float32)
    return xs, us, np.asarray(jax.vmap(problem.dynamics, in_axes=(0, 0, None))(xs, us, 0))


def _rollout(dynamics, x0, us):
    return jax.lax.scan(lambda x, u: (dynamics(x, u, 0), None), x0, us)[0]


def test_fit_of_the_builtin_pendulum_predicts_one_and_twenty_steps():
    problem = tasks.pendulum_swingup()
    rng = np.random.default_rng(0)
    config = dm.ModelConfig(epochs=100, angle_dims=(0,))
    model, _ = dm.fit(jax.random.PRNGKey(0), *_pendulum_transitions(rng, 4000, problem), config, action=jnp.tanh)
    dynamics = dm.make_dynamics(model, config, jnp.tanh)
    xs = np.stack([rng.uniform(-np.pi, 3 * np.pi, 500), rng.uniform(-6, 6, 500)], 1).astype(np.float32)
    us = rng.normal(size=(500, 1)).astype(np.float32)
    pred = np.asarray(jax.vmap(dynamics, in_axes=(0, 0, None))(xs, us, 0))
    true = np.asarray(jax.vmap(problem.dynamics, in_axes=(0, 0, None))(xs, us, 0))
    # Measured: at most 0.005 rad and 0.010 rad/s, where one step moves 0.17 rad and 0.36 rad/s (std).
    assert np.all(np.abs(pred - true).max(0) < [0.02, 0.04]), np.abs(pred - true).max(0)
    sequences = rng.normal(size=(100, 20, 1)).astype(np.float32)
    model_end = jax.vmap(lambda x, u: _rollout(dynamics, x, u))(xs[:100], sequences)
    true_end = jax.vmap(lambda x, u: _rollout(problem.dynamics, x, u))(xs[:100], sequences)
    error = np.abs(np.asarray(model_end - true_end))
    # Measured over 20 steps (1 s): at most 0.055 rad and 0.13 rad/s, median 0.011 and 0.024.
    assert np.all(error.max(0) < [0.2, 0.4]) and np.all(np.median(error, 0) < [0.04, 0.08]), error.max(0)
    # The ensemble's members agree with each other to about the same accuracy.
    members = np.asarray(jax.vmap(lambda x, u: dm.predict_members(model, x, u, jnp.tanh, (0,)))(xs, us))
    assert members.shape == (500, 3, 2) and np.abs(members - true[:, None]).max() < 0.05


@pytest.mark.parametrize("make, message", [
    (lambda: dm.ModelConfig(ensemble_size=0), r"ModelConfig.ensemble_size=0 is invalid; allowed: an integer >= 1"),
    (lambda: dm.ModelConfig(epochs=1.5), r"ModelConfig.epochs=1.5 is invalid"),
    (lambda: dm.ModelConfig(hidden_sizes=(0,)), r"ModelConfig.hidden_sizes=\(0,\) is invalid"),
    (lambda: dm.ModelConfig(learning_rate=-1.0), r"ModelConfig.learning_rate=-1.0 is invalid"),
    (lambda: dm.ModelConfig(weight_decay=float("nan")), r"ModelConfig.weight_decay=nan is invalid"),
    (lambda: dm.ModelConfig(angle_dims=(-1,)), r"ModelConfig.angle_dims=\(-1,\) is invalid"),
    (lambda: dm.fit(jax.random.PRNGKey(0), np.zeros((5, 2)), np.zeros((4, 1)), np.zeros((5, 2))),
     r"transitions disagree in shape: states \(5, 2\), controls \(4, 1\), next states \(5, 2\)"),
    (lambda: dm.fit(jax.random.PRNGKey(0), np.zeros(5), np.zeros((5, 1)), np.zeros(5)),
     r"transitions must be 2-d arrays"),
    (lambda: dm.fit(jax.random.PRNGKey(0), np.zeros((1, 2)), np.zeros((1, 1)), np.zeros((1, 2))),
     r"fit needs at least 2 transitions, got 1"),
    (lambda: dm.fit(jax.random.PRNGKey(0), np.full((4, 2), np.nan), np.zeros((4, 1)), np.zeros((4, 2))),
     r"transitions contain non-finite values"),
    (lambda: dm.fit(jax.random.PRNGKey(0), np.zeros((4, 2)), np.zeros((4, 1)), np.zeros((4, 2)),
                    dm.ModelConfig(angle_dims=(2,))), r"angle_dims=\(2,\) names a state dimension >= 2"),
    (lambda: dm.fit(jax.random.PRNGKey(0), np.zeros((4, 2)), np.zeros((4, 1)), np.zeros((4, 2)), {}),
     r"config must be a ModelConfig, got dict"),
])
def test_bad_input_raises(make, message):
    with pytest.raises(ValueError, match=message):
        make()
