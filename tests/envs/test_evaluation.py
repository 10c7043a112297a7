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


@pytest.mark.parametrize("task, options", [
    # Episodes end early at different steps (random starts), then fresh resets follow.
    ("builtin:point_mass", dict(terminate_on_exit=True, bound=0.3, start_range=0.2, episode_length=40)),
    ("builtin:pendulum", dict(reset_mode="cached", episode_length=30)),
    ("builtin:catch", {}),
])
def test_copies_give_the_episodes_of_separate_evaluations_with_the_same_key(task, options):
    env = make_env(task, 5, **options)
    n, spec = env.num_envs, env.spec
    if spec.discrete:
        steady = lambda obs, key: jnp.zeros((obs.shape[0],), jnp.int32) + 1
        noisy = lambda obs, key: jax.random.randint(key, (obs.shape[0],), 0, spec.num_actions)
    else:
        steady = lambda obs, key: jnp.clip(jnp.tanh(obs[:, :spec.action_size]), -1.0, 1.0)
        noisy = lambda obs, key: jax.random.uniform(key, (obs.shape[0], spec.action_size), minval=-1.0, maxval=1.0)
    both = lambda obs, key: jnp.concatenate([steady(obs[:n], key), noisy(obs[n:], key)], axis=0)
    key = jax.random.PRNGKey(4)
    run = jax.jit(lambda act_fn, copies: evaluate_episodes(env, act_fn, key, copies=copies), static_argnums=(0, 1))
    folded = run(both, 2)
    separate = [run(steady, None), run(noisy, None)]
    assert folded["returns"].shape == (2, n) and folded["return_mean"].shape == (2,)
    for c, alone in enumerate(separate):
        for name, value in alone.items():
            np.testing.assert_array_equal(folded[name][c], value, err_msg=f"copy {c}, {name}")
    assert not np.array_equal(folded["returns"][0], folded["returns"][1])  # two different policies
    if task == "builtin:point_mass":
        assert 1 < int(jnp.min(folded["lengths"])) < 40  # early terminations were masked
    one = run(steady, 1)
    assert one["returns"].shape == (1, n)
    np.testing.assert_array_equal(one["returns"][0], separate[0]["returns"])


def test_copies_carry_a_policy_state_per_row_and_must_be_positive():
    env = make_env("builtin:point_mass", 2)
    zeros = jnp.zeros((4, env.spec.action_size))
    # The carried state counts steps per row: 4 rows for 2 copies of 2 envs.
    out = evaluate_episodes(env, lambda obs, key, s: (zeros, s + 1), jax.random.PRNGKey(0), copies=2,
                            policy_state=jnp.zeros((4,), jnp.int32), observe=lambda pending, transition: pending)
    assert out["returns"].shape == (2, 2)
    with pytest.raises(ValueError, match="copies"):
        evaluate_episodes(env, lambda obs, key: zeros, jax.random.PRNGKey(0), copies=0)
