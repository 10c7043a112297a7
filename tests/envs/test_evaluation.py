"""evaluate_episodes: ordering of a good and a random policy, and masking of
everything after each env's first episode."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpo_jax.envs import evaluate_episodes, make_env
from mpo_jax.envs.builtin import PointMassState
from mpo_jax.running_stats import RunningStats
from test_builtin_tasks import pendulum_swing_up_controller


def test_hand_controller_beats_random_on_pendulum():
    env = make_env("builtin:pendulum", 16)
    evaluate = jax.jit(lambda act_fn, key: evaluate_episodes(env, act_fn, key), static_argnums=0)
    hand = evaluate(lambda obs, key: pendulum_swing_up_controller(obs), jax.random.PRNGKey(0))
    rand = evaluate(
        lambda obs, key: jax.random.uniform(key, (16, 1), minval=-1.0, maxval=1.0),
        jax.random.PRNGKey(0),
    )
    assert hand["returns"].shape == (16,)
    assert float(hand["return_mean"]) > 120.0 > 10.0 > float(rand["return_mean"])
    np.testing.assert_allclose(hand["length_mean"], 200.0)
    np.testing.assert_allclose(hand["return_std"], np.std(hand["returns"]), rtol=1e-5)


def test_only_the_first_episode_counts():
    # Start at the origin, push right until leaving |x| <= 0.1: every env
    # terminates after the same number of steps, then auto-resets and repeats.
    env = make_env(
        "builtin:point_mass", 3, terminate_on_exit=True, bound=0.1, start_range=1e-6, episode_length=40
    )
    push = lambda obs, key: jnp.tile(jnp.array([1.0, 0.0]), (obs.shape[0], 1))
    state = PointMassState(pos=jnp.zeros(2), vel=jnp.zeros(2))
    total, length = 0.0, 0
    step = jax.jit(env.task.step)
    while True:
        state, _, reward, terminated = step(state, jnp.array([1.0, 0.0]))
        total, length = total + float(reward), length + 1
        if bool(terminated):
            break
    assert 2 * length < 40  # several episodes fit in the evaluation window
    out = jax.jit(lambda key: evaluate_episodes(env, push, key))(jax.random.PRNGKey(1))
    np.testing.assert_array_equal(out["lengths"], length)
    np.testing.assert_allclose(out["returns"], total, rtol=1e-4)
    np.testing.assert_allclose(out["length_mean"], length)

    # With obs_stats the policy sees normalised observations: a mean of +100 makes
    # every normalised position -10 (clipped), so "-obs" pushes right as above.
    stats = RunningStats(mean=jnp.full((4,), 100.0), var=jnp.ones(4), count=jnp.float32(10.0))
    flip = lambda obs, key: jnp.clip(-obs[:, :2] * jnp.array([1.0, 0.0]), -1.0, 1.0)
    out_norm = jax.jit(lambda key: evaluate_episodes(env, flip, key, obs_stats=stats))(jax.random.PRNGKey(1))
    np.testing.assert_array_equal(out_norm["lengths"], length)


def test_a_stateful_policy_needs_its_state_and_its_observe_function_together():
    env = make_env("builtin:point_mass", 2)
    zeros = jnp.zeros((2, env.spec.action_size))
    with pytest.raises(ValueError, match="policy_state and observe"):
        evaluate_episodes(env, lambda obs, key, n: (zeros, n), jax.random.PRNGKey(0), policy_state=jnp.zeros(()))
    # A step counter as the carried state: the episodes run as they do without one.
    counted = evaluate_episodes(env, lambda obs, key, n: (zeros, n + 1), jax.random.PRNGKey(0),
                                policy_state=jnp.zeros((), jnp.int32), observe=lambda pending, transition: pending)
    plain = evaluate_episodes(env, lambda obs, key: zeros, jax.random.PRNGKey(0))
    assert float(counted["return_mean"]) == float(plain["return_mean"])
