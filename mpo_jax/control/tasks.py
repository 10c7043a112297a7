"""Differentiable trajectory-optimisation problems built on the builtin tasks.

Shape legend:
  X  state dimension;  U  action dimension;  T  horizon

Each problem wraps the unbatched ``step`` of a task in ``mpo_jax.envs.builtin``
(the physics is imported, not copied) as ``dynamics(x, u, t) -> x_next`` on a
flat state vector, and adds a smooth cost ``cost(x, u, t)`` and terminal cost
``final_cost(x)``. The builtin tasks clip actions to ``[-1, 1]``, which has zero
derivative outside the box; the problems here therefore feed ``tanh(u)`` to the
task (``u`` is an unbounded control, the task's action is ``tanh(u)``) so the
dynamics stay smooth everywhere, and charge a quadratic cost on ``u``.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from mpo_jax.envs import builtin


class ControlProblem(NamedTuple):
    """A finite-horizon problem for :mod:`mpo_jax.control.ilqr`.

    Attributes:
      dynamics: ``(x [X], u [U], t []) -> x_next [X]``.
      cost: ``(x [X], u [U], t []) -> []`` running cost.
      final_cost: ``x [X] -> []`` terminal cost.
      x0: ``[X]`` nominal initial state.
      horizon: ``T``.
      state_size: ``X``.
      action_size: ``U``.
      action: ``u [U] -> a [U]``, the task action a control maps to.
    """

    dynamics: Callable
    cost: Callable
    final_cost: Callable
    x0: jax.Array
    horizon: int
    state_size: int
    action_size: int
    action: Callable


def trajectory_cost(problem: ControlProblem, xs: jax.Array, us: jax.Array) -> jax.Array:
    """Total cost ``sum_t cost(x_t, u_t, t) + final_cost(x_T)`` of ``xs [T + 1, X]``, ``us [T, U]``."""
    return jnp.sum(jax.vmap(problem.cost)(xs[:-1], us, jnp.arange(us.shape[0]))) + problem.final_cost(xs[-1])


def pendulum_swingup(
    horizon: int = 100,
    angle_weight: float = 1.0,
    velocity_weight: float = 0.01,
    control_weight: float = 0.1,
    final_weight: float = 100.0,
    **task_kwargs,
) -> ControlProblem:
    """Swing-up of ``builtin:pendulum``; state ``x = [theta, theta_dot]`` (0 upright).

    Cost ``w_a (1 - cos theta) + w_v theta_dot^2 + w_u u^2`` per step and
    ``w_f [(1 - cos theta) + 0.1 theta_dot^2]`` at the end.
    """
    task = builtin.Pendulum(**task_kwargs)

    def dynamics(x, u, t):
        del t
        s, _, _, _ = task.step(builtin.PendulumState(theta=x[0], theta_dot=x[1]), jnp.tanh(u))
        return jnp.stack([s.theta, s.theta_dot])

    return pendulum_swingup_problem(dynamics, horizon, angle_weight, velocity_weight, control_weight, final_weight)


def pendulum_swingup_problem(
    dynamics: Callable, horizon: int, angle_weight: float, velocity_weight: float, control_weight: float,
    final_weight: float,
) -> ControlProblem:
    """The swing-up cost of :func:`pendulum_swingup` around any pendulum ``dynamics``
    on ``x = [theta, theta_dot]`` (0 upright), started hanging down. Shared with the
    MJX pendulum in :mod:`mpo_jax.control.mjx_tasks`."""

    def cost(x, u, t):
        del t
        return (
            angle_weight * (1.0 - jnp.cos(x[0]))
            + velocity_weight * jnp.square(x[1])
            + control_weight * jnp.sum(jnp.square(u))
        )

    def final_cost(x):
        return final_weight * ((1.0 - jnp.cos(x[0])) + 0.1 * jnp.square(x[1]))

    return ControlProblem(
        dynamics=dynamics,
        cost=cost,
        final_cost=final_cost,
        x0=jnp.array([jnp.pi, 0.0]),
        horizon=int(horizon),
        state_size=2,
        action_size=1,
        action=jnp.tanh,
    )


def cartpole_swingup(
    horizon: int = 80,
    position_weight: float = 0.1,
    angle_weight: float = 1.0,
    control_weight: float = 0.01,
    final_weight: float = 100.0,
    **task_kwargs,
) -> ControlProblem:
    """Swing-up of ``builtin:cartpole_swingup``; state ``x = [x, theta, x_dot, theta_dot]``.

    Goal: pole upright (``theta = 0``) with the cart at rest at the origin.
    Cost ``w_x x^2 + w_a (1 - cos theta) + w_u u^2`` per step and
    ``w_f [x^2 + (1 - cos theta) + 0.1 (x_dot^2 + theta_dot^2)]`` at the end.
    """
    task = builtin.CartpoleSwingup(**task_kwargs)

    def dynamics(x, u, t):
        del t
        s = builtin.CartpoleState(x=x[0], theta=x[1], x_dot=x[2], theta_dot=x[3])
        s, _, _, _ = task.step(s, jnp.tanh(u))
        return jnp.stack([s.x, s.theta, s.x_dot, s.theta_dot])

    return cartpole_swingup_problem(dynamics, horizon, position_weight, angle_weight, control_weight, final_weight)


def cartpole_swingup_problem(
    dynamics: Callable, horizon: int, position_weight: float, angle_weight: float, control_weight: float,
    final_weight: float,
) -> ControlProblem:
    """The swing-up cost of :func:`cartpole_swingup` around any cart-pole ``dynamics``
    on ``x = [x, theta, x_dot, theta_dot]`` (theta 0 upright), started hanging down.
    Shared with the MJX cart-pole in :mod:`mpo_jax.control.mjx_tasks`."""

    def cost(x, u, t):
        del t
        return (
            position_weight * jnp.square(x[0])
            + angle_weight * (1.0 - jnp.cos(x[1]))
            + control_weight * jnp.sum(jnp.square(u))
        )

    def final_cost(x):
        return final_weight * (
            jnp.square(x[0]) + (1.0 - jnp.cos(x[1])) + 0.1 * (jnp.square(x[2]) + jnp.square(x[3]))
        )

    return ControlProblem(
        dynamics=dynamics,
        cost=cost,
        final_cost=final_cost,
        x0=jnp.array([0.0, jnp.pi, 0.0, 0.0]),
        horizon=int(horizon),
        state_size=4,
        action_size=1,
        action=jnp.tanh,
    )


def point_mass(
    horizon: int = 50, position_weight: float = 1.0, control_weight: float = 0.01, final_weight: float = 10.0,
    **task_kwargs,
) -> ControlProblem:
    """``builtin:point_mass`` driven to the origin; state ``x = [pos (2), vel (2)]``."""
    task = builtin.PointMass(**task_kwargs)

    def dynamics(x, u, t):
        del t
        s, _, _, _ = task.step(builtin.PointMassState(pos=x[:2], vel=x[2:]), jnp.tanh(u))
        return jnp.concatenate([s.pos, s.vel])

    def cost(x, u, t):
        del t
        return position_weight * jnp.sum(jnp.square(x[:2])) + control_weight * jnp.sum(jnp.square(u))

    def final_cost(x):
        return final_weight * jnp.sum(jnp.square(x))

    return ControlProblem(
        dynamics=dynamics,
        cost=cost,
        final_cost=final_cost,
        x0=jnp.array([1.0, -0.5, 0.0, 0.0]),
        horizon=horizon,
        state_size=4,
        action_size=2,
        action=jnp.tanh,
    )
