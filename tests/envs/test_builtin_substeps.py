"""The builtin tasks integrate their physics substeps with ``lax.scan``; these tests hold
them to the plain Python loop over substeps (written out here) on random states and actions."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpo_jax.envs.builtin import CartpoleState, CartpoleSwingup, Pendulum, PendulumState


def pendulum_loop_step(task: Pendulum, state: PendulumState, action):
    u = jnp.clip(action[0], -1.0, 1.0)
    inertia = task.mass * task.length**2
    h = task.dt / task.substeps
    theta, theta_dot = state.theta, state.theta_dot
    for _ in range(task.substeps):
        torque = task.mass * task.gravity * task.length * jnp.sin(theta) + task.max_torque * u \
            - task.damping * theta_dot
        theta_dot = jnp.clip(theta_dot + h * torque / inertia, -task.max_speed, task.max_speed)
        theta = theta + h * theta_dot
    upright = 0.5 * (1.0 + jnp.cos(theta))
    return PendulumState(theta=theta, theta_dot=theta_dot), upright * (1.0 - task.control_cost * jnp.square(u))


def cartpole_loop_step(task: CartpoleSwingup, s: CartpoleState, action):
    u = jnp.clip(action[0], -1.0, 1.0)
    force = task.max_force * u
    h = task.dt / task.substeps
    for _ in range(task.substeps):
        x_ddot, theta_ddot = task.accelerations(s, force)
        x_dot = s.x_dot + h * x_ddot
        theta_dot = s.theta_dot + h * theta_ddot
        x = s.x + h * x_dot
        theta = s.theta + h * theta_dot
        hit_wall = jnp.abs(x) > task.track_limit
        s = CartpoleState(x=jnp.clip(x, -task.track_limit, task.track_limit), theta=theta,
                          x_dot=jnp.where(hit_wall, 0.0, x_dot), theta_dot=theta_dot)
    reward = (0.5 * (1.0 + jnp.cos(s.theta)) * 0.5 * (1.0 + jnp.exp(-jnp.square(s.x)))
              * (4.0 + (1.0 - jnp.square(u))) / 5.0 * 0.5 * (1.0 + jnp.exp(-jnp.square(s.theta_dot) / 25.0)))
    return s, reward


def random_pendulum_states(key, n, task):
    k1, k2 = jax.random.split(key)
    # Speeds up to 1.2x the limit, so the clip at max_speed is exercised.
    return PendulumState(theta=jax.random.uniform(k1, (n,), minval=-8.0, maxval=8.0),
                         theta_dot=jax.random.uniform(k2, (n,), minval=-1.2, maxval=1.2) * task.max_speed)


def random_cartpole_states(key, n, task):
    k = jax.random.split(key, 4)
    # Positions up to the wall and speeds that reach it within one step, so the wall is exercised.
    return CartpoleState(x=jax.random.uniform(k[0], (n,), minval=-task.track_limit, maxval=task.track_limit),
                         theta=jax.random.uniform(k[1], (n,), minval=-8.0, maxval=8.0),
                         x_dot=jax.random.uniform(k[2], (n,), minval=-6.0, maxval=6.0),
                         theta_dot=jax.random.uniform(k[3], (n,), minval=-15.0, maxval=15.0))


CASES = [
    (Pendulum, pendulum_loop_step, random_pendulum_states, 2),
    (Pendulum, pendulum_loop_step, random_pendulum_states, 1),
    (Pendulum, pendulum_loop_step, random_pendulum_states, 7),
    (CartpoleSwingup, cartpole_loop_step, random_cartpole_states, 5),
    (CartpoleSwingup, cartpole_loop_step, random_cartpole_states, 1),
    (CartpoleSwingup, cartpole_loop_step, random_cartpole_states, 3),
]


@pytest.mark.parametrize("cls,loop_step,states,substeps", CASES)
def test_scanned_substeps_match_the_loop(cls, loop_step, states, substeps):
    task = cls(substeps=substeps)
    n = 512
    k_s, k_a = jax.random.split(jax.random.PRNGKey(substeps))
    s0 = states(k_s, n, task)
    actions = jax.random.uniform(k_a, (n, 1), minval=-1.5, maxval=1.5)  # some outside [-1, 1]
    for transform in (lambda f: f, jax.jit):
        new, _, reward, terminated = transform(jax.vmap(task.step))(s0, actions)
        ref, ref_reward = transform(jax.vmap(lambda s, a: loop_step(task, s, a)))(s0, actions)
        for got, want in zip(tuple(new) + (reward,), tuple(ref) + (ref_reward,)):
            assert got.dtype == want.dtype == jnp.float32
            np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-6, atol=1e-5)
        assert not np.any(np.asarray(terminated))
    if cls is CartpoleSwingup:  # the states reached the wall in some rows
        assert np.any(np.abs(np.asarray(new.x)) == task.track_limit)
    else:
        assert np.any(np.abs(np.asarray(new.theta_dot)) == np.float32(task.max_speed))


@pytest.mark.parametrize("cls,loop_step,states,substeps", [CASES[0], CASES[3]])
def test_scanned_substeps_have_the_loops_jacobian(cls, loop_step, states, substeps):
    task = cls(substeps=substeps)
    s0 = states(jax.random.PRNGKey(3), 64, task)
    actions = jax.random.uniform(jax.random.PRNGKey(4), (64, 1), minval=-0.9, maxval=0.9)

    def flat(step):
        def f(x, a):
            s = type(s0)(*x)
            return jnp.stack(tuple(step(s, a)[0]))
        return jax.vmap(jax.jacfwd(f, argnums=(0, 1)))

    got = flat(task.step)(jnp.stack(tuple(s0), -1), actions)
    want = flat(lambda s, a: loop_step(task, s, a))(jnp.stack(tuple(s0), -1), actions)
    for g, w in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)):
        np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=1e-5, atol=1e-4)


def test_python_number_and_integer_states_step_as_float32():
    pendulum = Pendulum()
    new, _, _, _ = pendulum.step(PendulumState(theta=3, theta_dot=0.0), jnp.array([0.5]))
    ref, _ = pendulum_loop_step(pendulum, PendulumState(theta=3.0, theta_dot=0.0), jnp.array([0.5]))
    assert new.theta.dtype == new.theta_dot.dtype == jnp.float32
    np.testing.assert_allclose([new.theta, new.theta_dot], [ref.theta, ref.theta_dot], rtol=1e-6)
    cartpole = CartpoleSwingup()
    new, _, _, _ = cartpole.step(CartpoleState(x=0, theta=3.0, x_dot=0, theta_dot=0.0), jnp.array([1.0]))
    ref, _ = cartpole_loop_step(cartpole, CartpoleState(x=0.0, theta=3.0, x_dot=0.0, theta_dot=0.0),
                                jnp.array([1.0]))
    assert all(v.dtype == jnp.float32 for v in new)
    np.testing.assert_allclose(np.stack(tuple(new)), np.stack(tuple(ref)), rtol=1e-6, atol=1e-7)
