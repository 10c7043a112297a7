"""One tiny smoke test per real simulator adapter (MJX compiles take 10-40 s on CPU)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpo_jax.envs import make_env

pytestmark = pytest.mark.simulator


def _avals(tree):
    return [(x.shape, x.dtype, x.weak_type) for x in jax.tree.leaves(tree)]


def _assert_step_keeps_avals(env):
    """Abstract evaluation only (tracing, no compile)."""
    reset_aval = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    zero_action = jnp.zeros((env.num_envs, env.spec.action_size))
    stepped_aval, _ = jax.eval_shape(env.step, reset_aval, zero_action)
    assert _avals(stepped_aval) == _avals(reset_aval)


def _smoke(env, steps=4):
    """Reset and a few random steps in one jitted program; returns the transitions."""
    spec = env.spec
    low, high = jnp.asarray(spec.action_low), jnp.asarray(spec.action_high)
    # The state a step returns has the reset state's exact avals (weak types included),
    # else a jitted chunk fed the reset state compiles a second time for the stepped one
    # (dmc:CheetahRun's reset types data.time weakly: one extra compile per run on the GPU, 2026-12-21).
    _assert_step_keeps_avals(env)

    @jax.jit
    def unroll(key):
        state = env.reset(key)

        def body(state, k):
            # Beyond the bounds on purpose: the adapter must clip.
            action = jax.random.uniform(k, (env.num_envs, spec.action_size), minval=2 * low, maxval=2 * high)
            return env.step(state, action)

        return jax.lax.scan(body, state, jax.random.split(key, steps))

    state, tr = unroll(jax.random.PRNGKey(0))
    E, O, A = env.num_envs, spec.obs_size, spec.action_size
    assert tr.obs.shape == (steps, E, O) and tr.next_obs.shape == (steps, E, O)
    assert tr.action.shape == (steps, E, A) and tr.reward.shape == (steps, E)
    assert state.obs.shape == (E, O)
    for leaf in [tr.obs, tr.next_obs, tr.reward, state.obs, state.obs_stats.mean, state.obs_stats.var]:
        assert np.all(np.isfinite(leaf))
    assert np.all(tr.action >= spec.action_low) and np.all(tr.action <= spec.action_high)
    # discount = 0 exactly on terminations, never on time-outs.
    np.testing.assert_array_equal(tr.discount, 1.0 - tr.done * (1.0 - tr.truncated))
    assert float(state.obs_stats.count) == steps * E
    return tr


def test_brax_inverted_pendulum():
    env = make_env("brax:inverted_pendulum", 2)
    assert env.reset_mode == "cached" and env.spec.obs_size == 4 and env.spec.action_size == 1
    np.testing.assert_array_equal(env.spec.action_high, [3.0])  # the actuator's ctrlrange
    assert env.spec.episode_length == 1000
    tr = _smoke(env)
    np.testing.assert_array_equal(tr.truncated, 0.0)
    # Brax's done flag is a termination: the pole tipping (not a time limit).
    with pytest.raises(ValueError, match=r"Did you mean brax:inverted_pendulum"):
        make_env("brax:inverted_pendulm", 2)


def test_dmc_cartpole_balance():
    env = make_env("dmc:CartpoleBalance", 2, action_repeat=2)
    assert env.reset_mode == "cached" and env.spec.obs_size == 5 and env.spec.action_size == 1
    assert env.spec.episode_length == 500  # 1000 simulator steps / repeat 2
    tr = _smoke(env)
    np.testing.assert_array_equal(tr.discount, 1.0)  # DM Control never terminates early
    assert np.all(tr.reward > 0.0) and np.all(tr.reward <= 2.0)  # two repeats of [0, 1]
    with pytest.raises(ValueError, match=r"Did you mean dmc:CartpoleBalance"):
        make_env("dmc:cartpolebalance", 2)


def test_dmc_cheetah_stepped_state_has_the_reset_state_types():
    # CheetahRun's reset sets data.time from a Python float (weakly typed); CartpoleBalance's
    # does not. Without the env layer's canonicalisation this fails on .task_state.data.time.
    env = make_env("dmc:CheetahRun", 2)
    assert not [x for x in jax.tree.leaves(jax.eval_shape(env.reset, jax.random.PRNGKey(0))) if x.weak_type]
    _assert_step_keeps_avals(env)


def test_list_envs_reads_the_simulator_registries():
    from mpo_jax.envs import list_envs

    envs = list_envs()
    assert set(envs) == {"builtin", "brax", "dmc"}
    assert "pendulum" in envs["builtin"] and "cartpole_swingup" in envs["builtin"]
    assert "inverted_pendulum" in envs["brax"] and "ant" in envs["brax"]
    assert "CartpoleBalance" in envs["dmc"] and "CheetahRun" in envs["dmc"]
