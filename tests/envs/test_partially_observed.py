"""The partially observed builtin variants: the full task's dynamics with the velocities hidden."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpo_jax.envs import evaluate_episodes, make_env


@pytest.mark.parametrize("variant, full, kept, actions", [
    ("builtin:cartpole_no_velocity", "builtin:cartpole", [0, 2], lambda k: jax.random.randint(k, (16,), 0, 2)),
    ("builtin:pendulum_no_velocity", "builtin:pendulum", [0, 1], lambda k: jax.random.uniform(k, (16, 1), minval=-1)),
])
def test_variant_is_the_full_task_without_its_velocities(variant, full, kept, actions):
    a, b = make_env(variant, 16), make_env(full, 16)
    assert a.spec.obs_size == 2 and a.spec.replace(name=full, obs_size=b.spec.obs_size) == b.spec
    sa, sb = a.reset(jax.random.PRNGKey(0)), b.reset(jax.random.PRNGKey(0))
    step_a, step_b = jax.jit(a.step), jax.jit(b.step)
    for t in range(40):
        act = actions(jax.random.PRNGKey(t))
        np.testing.assert_array_equal(sa.obs, sb.obs[:, kept])
        sa, ta = step_a(sa, act)
        sb, tb = step_b(sb, act)
        for field in ("reward", "discount", "done"):
            np.testing.assert_array_equal(getattr(ta, field), getattr(tb, field))


def _cartpole_return(policy, carry0):
    """Mean return over 256 episodes of ``builtin:cartpole_no_velocity`` with a policy carrying
    ``carry`` (the previous observation) between steps."""
    env = make_env("builtin:cartpole_no_velocity", 256)

    def run(key):
        state = env.reset(key)

        def step(c, _):
            state, prev, ret, running = c
            action, prev = policy(state.obs, prev)
            state, tr = env.step(state, action)
            prev = jnp.where(tr.done[:, None] > 0, state.obs, prev)  # a new episode: no history yet
            ret = ret + jnp.where(running, tr.reward, 0.0)
            return (state, prev, ret, running & (tr.done < 0.5)), None

        c = (state, state.obs, jnp.zeros(256), jnp.ones(256, bool))
        (_, _, ret, _), _ = jax.lax.scan(step, c, None, length=env.spec.episode_length)
        return ret

    return np.asarray(jax.jit(run)(jax.random.PRNGKey(0)))


def test_cartpole_without_velocities_needs_memory():
    """Known answers of the docstring (256 episodes): the memoryless ``push right iff theta > 0``
    scores ~42.6; with the velocities differenced from the last two observations, ``theta + 0.5
    theta_dot`` averages ~495 and ``+ 0.05 x + 0.1 x_dot`` holds the 500-step limit in every episode."""
    dt = 0.02
    memoryless = _cartpole_return(lambda obs, prev: ((obs[:, 1] > 0).astype(jnp.int32), obs), None)

    def differencing(cart):
        def policy(obs, prev):
            x_dot, theta_dot = (obs[:, 0] - prev[:, 0]) / dt, (obs[:, 1] - prev[:, 1]) / dt
            u = obs[:, 1] + 0.5 * theta_dot + cart * (0.05 * obs[:, 0] + 0.1 * x_dot)
            return (u > 0).astype(jnp.int32), obs
        return policy

    pole, pole_and_cart = _cartpole_return(differencing(0.0), None), _cartpole_return(differencing(1.0), None)
    assert 35 < memoryless.mean() < 50 and memoryless.max() < 100, memoryless.mean()
    assert 480 < pole.mean() < 500, pole.mean()
    assert pole_and_cart.min() == 500.0, pole_and_cart.min()
