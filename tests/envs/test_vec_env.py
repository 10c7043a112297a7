"""VecEnv semantics (auto-reset, time limit vs termination, action repeat,
clipping, statistics) checked against stepping the unbatched task by hand."""

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpo_jax.envs import VecEnv, VecEnvState, make_env
from mpo_jax.envs.builtin import Pendulum, PointMass, PointMassState


def raw_step(task, task_state, action):
    """Reference: one simulator step of every env, by vmapping the bare task."""
    return jax.vmap(task.step)(task_state, action)


def tree_equal(a, b):
    return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


@pytest.mark.parametrize("reset_mode", ["fresh", "cached"])
def test_time_limit_truncates_and_auto_resets(reset_mode):
    env = make_env("builtin:pendulum", 3, episode_length=5, reset_mode=reset_mode)
    step = jax.jit(env.step)
    state = env.reset(jax.random.PRNGKey(0))
    first_state, first_obs = state.task_state, state.obs
    actions = jax.random.uniform(jax.random.PRNGKey(1), (12, 3, 1), minval=-1.0, maxval=1.0)
    hand_return = np.zeros(3)
    for t in range(12):
        _, ref_obs, ref_reward, _ = raw_step(env.task, state.task_state, actions[t])
        prev_obs = state.obs
        state, tr = step(state, actions[t])
        np.testing.assert_array_equal(tr.obs, prev_obs)
        np.testing.assert_allclose(tr.next_obs, ref_obs, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(tr.reward, ref_reward, rtol=1e-5, atol=1e-6)
        hand_return += np.asarray(ref_reward)
        np.testing.assert_array_equal(tr.discount, 1.0)  # pendulum never terminates
        if (t + 1) % 5 == 0:
            np.testing.assert_array_equal(tr.done, 1.0)
            np.testing.assert_array_equal(tr.truncated, 1.0)
            np.testing.assert_allclose(tr.episode_return, hand_return, rtol=1e-5)
            np.testing.assert_array_equal(tr.episode_length, 5)
            hand_return[:] = 0.0
            # Counters restart and the current obs is a reset one, not next_obs.
            np.testing.assert_array_equal(state.episode_length, 0)
            np.testing.assert_array_equal(state.episode_return, 0.0)
            assert np.all(np.asarray(state.obs)[:, 0] < -0.99)  # hanging down again
            assert not np.allclose(state.obs, tr.next_obs)
            if reset_mode == "cached":
                np.testing.assert_array_equal(state.obs, first_obs)
                assert tree_equal(state.task_state, first_state)
            else:
                assert not np.allclose(state.obs, first_obs)
                np.testing.assert_allclose(jax.vmap(env.task.observe)(state.task_state), state.obs)
        else:
            np.testing.assert_array_equal(tr.done, 0.0)
            np.testing.assert_array_equal(tr.truncated, 0.0)
            np.testing.assert_array_equal(tr.episode_return, 0.0)
            np.testing.assert_array_equal(tr.episode_length, 0)
            np.testing.assert_array_equal(state.obs, tr.next_obs)
            np.testing.assert_array_equal(state.episode_length, (t + 1) % 5)
            np.testing.assert_allclose(state.episode_return, hand_return, rtol=1e-5)


def exit_env(episode_length=1000, **kwargs):
    """Point mass that starts at the origin and terminates on leaving |x| <= 0.1."""
    return make_env(
        "builtin:point_mass",
        2,
        episode_length=episode_length,
        terminate_on_exit=True,
        bound=0.1,
        start_range=1e-6,
        **kwargs,
    )


def hand_episode_until_exit(task, action):
    """Steps the bare task from the origin until it terminates: (length, return)."""
    state = PointMassState(pos=jnp.zeros(2), vel=jnp.zeros(2))
    step = jax.jit(task.step)
    total, n = 0.0, 0
    while True:
        state, _, reward, terminated = step(state, action)
        total += float(reward)
        n += 1
        if bool(terminated):
            return n, total


def test_termination_zeroes_discount():
    env = exit_env()
    push = jnp.array([1.0, 0.0])
    length, ret = hand_episode_until_exit(env.task, push)
    assert 3 < length < 50
    state = env.reset(jax.random.PRNGKey(0))
    step = jax.jit(env.step)
    for t in range(length):
        state, tr = step(state, jnp.tile(push, (2, 1)))
        if t < length - 1:
            np.testing.assert_array_equal(tr.done, 0.0)
            np.testing.assert_array_equal(tr.discount, 1.0)
    np.testing.assert_array_equal(tr.done, 1.0)
    np.testing.assert_array_equal(tr.discount, 0.0)
    np.testing.assert_array_equal(tr.truncated, 0.0)
    np.testing.assert_array_equal(tr.episode_length, length)
    np.testing.assert_allclose(tr.episode_return, ret, rtol=1e-4)
    assert np.all(np.abs(np.asarray(tr.next_obs)[:, 0]) > 0.1)  # the terminal obs
    assert np.all(np.abs(np.asarray(state.obs)[:, 0]) < 1e-5)  # reset to the origin
    np.testing.assert_array_equal(state.episode_length, 0)


def test_termination_on_the_time_limit_step_is_not_truncation():
    push = jnp.array([1.0, 0.0])
    length, _ = hand_episode_until_exit(exit_env().task, push)
    env = exit_env(episode_length=length)
    state = env.reset(jax.random.PRNGKey(0))
    state, tr = jax.lax.scan(env.step, state, jnp.tile(push, (length, 2, 1)))
    tr = jax.tree.map(lambda x: x[-1], tr)
    np.testing.assert_array_equal(tr.done, 1.0)
    np.testing.assert_array_equal(tr.truncated, 0.0)
    np.testing.assert_array_equal(tr.discount, 0.0)
    # One step short of termination the same limit truncates and bootstraps.
    env = exit_env(episode_length=length - 1)
    state = env.reset(jax.random.PRNGKey(0))
    state, tr = jax.lax.scan(env.step, state, jnp.tile(push, (length - 1, 2, 1)))
    tr = jax.tree.map(lambda x: x[-1], tr)
    np.testing.assert_array_equal(tr.truncated, 1.0)
    np.testing.assert_array_equal(tr.discount, 1.0)


def test_action_repeat_sums_raw_rewards():
    k = 3
    env = make_env("builtin:pendulum", 4, action_repeat=k)
    assert env.spec.episode_length == math.ceil(200 / k)
    state = env.reset(jax.random.PRNGKey(0))
    step = jax.jit(env.step)
    for t in range(3):
        action = jax.random.uniform(jax.random.PRNGKey(t), (4, 1), minval=-1.0, maxval=1.0)
        ref_state, ref_total = state.task_state, 0.0
        for _ in range(k):
            ref_state, ref_obs, reward, _ = raw_step(env.task, ref_state, action)
            ref_total = ref_total + reward
        state, tr = step(state, action)
        np.testing.assert_allclose(tr.reward, ref_total, rtol=1e-5)
        np.testing.assert_allclose(tr.next_obs, ref_obs, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(state.task_state.theta, ref_state.theta, rtol=1e-5)


def test_action_repeat_stops_accumulating_at_termination():
    env = make_env("builtin:point_mass", 1, action_repeat=4, terminate_on_exit=True, bound=0.1)
    start = PointMassState(pos=jnp.array([[0.09, 0.0]]), vel=jnp.array([[0.5, 0.0]]))
    push = jnp.array([[1.0, 0.0]])
    # Reference: the bare task terminates inside the repeat, at raw step n < 4.
    ref, total, n = start, 0.0, 0
    while True:
        ref, ref_obs, reward, terminated = raw_step(env.task, ref, push)
        total += float(reward[0])
        n += 1
        if bool(terminated[0]):
            break
    assert n < 4
    state = env.reset(jax.random.PRNGKey(0))
    state = state._replace(task_state=start, obs=jax.vmap(env.task.observe)(start))
    state, tr = jax.jit(env.step)(state, push)
    np.testing.assert_allclose(tr.reward, [total], rtol=1e-5)
    np.testing.assert_allclose(tr.next_obs, ref_obs, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(tr.discount, [0.0])
    np.testing.assert_array_equal(tr.episode_length, [1])


def test_actions_are_clipped_and_shapes_checked():
    env = make_env("builtin:point_mass", 2)
    state = env.reset(jax.random.PRNGKey(0))
    step = jax.jit(env.step)
    _, tr_big = step(state, jnp.array([[5.0, -7.0], [0.3, 2.0]]))
    _, tr_ref = step(state, jnp.array([[1.0, -1.0], [0.3, 1.0]]))
    np.testing.assert_array_equal(tr_big.action, np.array([[1.0, -1.0], [0.3, 1.0]], np.float32))
    np.testing.assert_array_equal(tr_big.next_obs, tr_ref.next_obs)
    for bad in [(2, 3), (2,), (3, 2), (1, 2, 2)]:
        with pytest.raises(ValueError, match=r"\(2, 2\).*got \(" + ", ".join(map(str, bad))):
            step(state, jnp.zeros(bad))


@pytest.mark.parametrize("normalize", [True, False])
def test_observation_statistics_follow_acted_obs(normalize):
    env = make_env("builtin:point_mass", 8, normalize_observations=normalize)
    state = env.reset(jax.random.PRNGKey(0))
    actions = jax.random.uniform(jax.random.PRNGKey(1), (20, 8, 2), minval=-1.0, maxval=1.0)
    state, tr = jax.lax.scan(env.step, state, actions)
    if normalize:
        data = np.asarray(tr.obs, np.float64).reshape(-1, 4)
        np.testing.assert_allclose(state.obs_stats.count, 160.0)
        np.testing.assert_allclose(state.obs_stats.mean, data.mean(0), rtol=1e-4, atol=1e-6)
        np.testing.assert_allclose(state.obs_stats.var, data.var(0), rtol=1e-4)
    else:
        np.testing.assert_array_equal(state.obs_stats.count, 0.0)
        np.testing.assert_array_equal(state.obs_stats.mean, 0.0)
        np.testing.assert_array_equal(state.obs_stats.var, 1.0)
    # Observations stay raw either way.
    np.testing.assert_array_equal(tr.next_obs[-1], state.obs)


def test_jit_scan_does_not_recompile():
    env = make_env("builtin:pendulum", 16)

    @jax.jit
    def unroll(state, key):
        def body(state, k):
            action = jax.random.uniform(k, (16, 1), minval=-1.0, maxval=1.0)
            return env.step(state, action)

        return jax.lax.scan(body, state, jax.random.split(key, 30))

    state = env.reset(jax.random.PRNGKey(0))
    state, tr = unroll(state, jax.random.PRNGKey(1))
    state, tr = unroll(state, jax.random.PRNGKey(2))
    assert unroll._cache_size() == 1
    assert tr.reward.shape == (30, 16) and tr.obs.shape == (30, 16, 3)
    assert tr.episode_length.dtype == jnp.int32 and tr.done.dtype == jnp.float32
    np.testing.assert_array_equal(state.episode_length, 60)
    assert isinstance(state, VecEnvState)


@pytest.mark.parametrize("reset_mode", ["fresh", "cached"])
def test_vmap_over_seeds(reset_mode):
    env = make_env("builtin:pendulum", 4, episode_length=3, reset_mode=reset_mode)
    states = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), 5))
    step = jax.jit(jax.vmap(env.step))
    for _ in range(4):
        states, tr = step(states, jnp.zeros((5, 4, 1)))
    assert tr.obs.shape == (5, 4, 3)
    np.testing.assert_array_equal(states.episode_length, 1)
    single, _ = jax.jit(env.step)(jax.tree.map(lambda x: x[2], states), jnp.zeros((4, 1)))
    batched, _ = step(states, jnp.zeros((5, 4, 1)))
    np.testing.assert_allclose(single.obs, batched.obs[2], rtol=1e-6)


class ChainState(NamedTuple):
    position: jax.Array


class Chain:
    """A discrete test task: move left/stay/right on a line; reward at the right end."""

    name = "test:chain"
    obs_size = 1
    action_size = 1
    action_low = np.zeros(1, np.float32)
    action_high = np.full(1, 2.0, np.float32)
    default_episode_length = 10
    discrete = True
    num_actions = 3
    default_reset_mode = "fresh"

    def reset(self, key):
        state = ChainState(position=jnp.int32(0))
        return state, jnp.zeros(1)

    def step(self, state, action):
        position = jnp.clip(state.position + action - 1, 0, 4)
        return ChainState(position), position[None].astype(jnp.float32), (position == 4).astype(jnp.float32), position == 4


def test_discrete_task_path():
    env = VecEnv(Chain(), 2)
    assert env.spec.discrete and env.spec.num_actions == 3
    state = env.reset(jax.random.PRNGKey(0))
    step = jax.jit(env.step)
    for _ in range(3):
        state, tr = step(state, jnp.array([2, 0]))
    state, tr = step(state, jnp.array([9, -4]))  # clipped to [2, 0]
    np.testing.assert_array_equal(tr.action, [2, 0])
    np.testing.assert_array_equal(tr.next_obs[:, 0], [4.0, 0.0])
    np.testing.assert_array_equal(tr.discount, [0.0, 1.0])
    np.testing.assert_array_equal(tr.episode_return, [1.0, 0.0])
    with pytest.raises(ValueError, match=r"\(2,\)"):
        step(state, jnp.zeros((2, 1), jnp.int32))


def test_episode_length_default_and_spec():
    env = make_env("builtin:point_mass", 1)
    assert env.spec.episode_length == 100 and env.spec.obs_size == 4 and env.spec.action_size == 2
    np.testing.assert_array_equal(env.spec.action_low, [-1.0, -1.0])
    assert env.reset_mode == "fresh"
    assert make_env("builtin:point_mass", 1, episode_length=7).spec.episode_length == 7
    assert hash(env.spec) == hash(make_env("builtin:point_mass", 3).spec)
    with pytest.raises(Exception):
        env.spec.obs_size = 3
    with pytest.raises(ValueError):
        env.spec.action_low[0] = 5.0  # read-only array: the spec is immutable


def test_observation_statistics_count_reset_observations():
    # Catch's ball starts in the top row and only ever is there at a reset, so the
    # top-row cells have variance only if reset observations are merged.
    env = make_env("builtin:catch", 4)
    state = env.reset(jax.random.PRNGKey(0))
    actions = jax.random.randint(jax.random.PRNGKey(1), (40, 4), 0, env.spec.num_actions)
    state, tr = jax.lax.scan(env.step, state, actions)
    assert float(tr.done.sum()) >= 4  # several episodes ended and restarted
    data = np.asarray(tr.obs, np.float64).reshape(-1, env.spec.obs_size)
    np.testing.assert_allclose(state.obs_stats.mean, data.mean(0), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(state.obs_stats.var, data.var(0), rtol=1e-4, atol=1e-7)
    # The top row (cells 0..columns-1) is lit only in reset observations.
    cols = env.task.columns
    assert float(np.sum(np.asarray(state.obs_stats.mean)[:cols])) > 0


def test_reset_can_keep_observation_statistics():
    env = make_env("builtin:point_mass", 4)
    state = env.reset(jax.random.PRNGKey(0))
    actions = jnp.zeros((5, 4, 2))
    state, _ = jax.lax.scan(env.step, state, actions)
    kept = env.reset(jax.random.PRNGKey(3), obs_stats=state.obs_stats)
    for a, b in zip(kept.obs_stats, state.obs_stats):
        np.testing.assert_array_equal(a, b)
    assert float(env.reset(jax.random.PRNGKey(3)).obs_stats.count) == 0.0
