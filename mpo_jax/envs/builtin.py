"""Built-in pure-JAX tasks: tiny, fast, deterministic given a key.

Each task is an unbatched :class:`mpo_jax.envs.core.Task`; ``VecEnv`` batches,
auto-resets and time-limits it. They exist for unit tests and learning tests
that must run in seconds on a CPU, so their dynamics are a few lines of explicit
integration. The continuous tasks have smooth rewards bounded in ``[0, 1]``; the
discrete ones are the classic benchmarks with their usual rewards.

Angles use the convention ``theta = 0`` upright, ``theta = pi`` hanging down.

Continuous tasks (actions ``[A]`` in ``[-1, 1]``):
  ``pendulum``          torque-limited swing-up, obs ``[cos, sin, theta_dot]``.
  ``point_mass``        damped 2-D point mass driven to the origin, obs ``[pos, vel]``.
  ``cartpole_swingup``  cart-pole swing-up and balance, obs
                        ``[x, cos, sin, x_dot, theta_dot]``.

Discrete tasks (``discrete = True``; following ``core.EnvSpec``, ``action_size`` is
1, the bounds are ``[0]`` and ``[num_actions - 1]``, ``VecEnv.step`` takes ``[E]``
integer indices and each task's ``step`` one index, a ``[]`` or ``[1]`` int array):
  ``catch``     catch a falling ball with a paddle, 3 actions, obs the flat
                ``rows x columns`` one-hot grid; terminates after ``rows - 1`` steps.
  ``cartpole``  classic cart-pole balance, 2 actions (push left / right), obs
                ``[x, x_dot, theta, theta_dot]``; terminates when the pole falls.

Partially observed variants (the same dynamics and rewards, the velocities left out of
the observation, so a policy must remember past observations to act well):
  ``pendulum_no_velocity``  ``pendulum`` with obs ``[cos, sin]``.
  ``cartpole_no_velocity``  ``cartpole`` with obs ``[x, theta]``.
"""

from __future__ import annotations

import math
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax


class _BuiltinTask:
    """Common attributes of the built-in tasks (see ``core.Task``)."""

    name: str
    obs_size: int
    action_size: int
    default_episode_length: int
    discrete: bool = False
    num_actions: int | None = None
    # A reset costs a handful of flops, so drawing a fresh initial state at every
    # episode start is free compared with the learner.
    default_reset_mode: str = "fresh"

    @property
    def action_low(self) -> np.ndarray:
        if self.discrete:
            return np.zeros((1,), np.float32)
        return -np.ones((self.action_size,), np.float32)

    @property
    def action_high(self) -> np.ndarray:
        if self.discrete:
            return np.full((1,), self.num_actions - 1, np.float32)
        return np.ones((self.action_size,), np.float32)

    def _action_index(self, action: jax.Array) -> jax.Array:
        """A discrete action (``[]`` or ``[1]``) as an int32 index clipped into range."""
        index = jnp.reshape(jnp.asarray(action), ()).astype(jnp.int32)
        return jnp.clip(index, 0, self.num_actions - 1)


def _check_positive(task: str, **values) -> None:
    for name, value in values.items():
        if not value > 0:
            raise ValueError(f"builtin:{task}: {name} must be > 0, got {value!r}")


def _float_carry(values: tuple, like: jax.Array) -> tuple:
    """``values`` as arrays of one floating dtype (theirs and ``like``'s, promoted), the
    carry of a ``lax.scan`` over physics substeps (its carry keeps its dtype, where an
    unrolled loop would promote an integer or weakly typed start on the first substep)."""
    dtype = jnp.result_type(*values, like, float)
    return tuple(jnp.asarray(v, dtype) for v in values)


def _check_int_at_least(task: str, minimum: int, **values) -> None:
    for name, value in values.items():
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
            raise ValueError(f"builtin:{task}: {name} must be an integer >= {minimum}, got {value!r}")


class PendulumState(NamedTuple):
    theta: jax.Array  # [] rad, 0 = upright, not wrapped
    theta_dot: jax.Array  # [] rad/s


class Pendulum(_BuiltinTask):
    """Swing-up of a torque-limited pendulum.

    Dynamics (point mass ``m`` on a massless rod of length ``l``, viscous joint
    damping ``b``), integrated with ``substeps`` semi-implicit Euler steps per
    agent step of ``dt`` seconds::

        m l^2 theta_ddot = m g l sin(theta) + max_torque * u - b theta_dot

    ``max_torque`` (default 4 N m) is about 0.4 of the peak gravity torque
    ``m g l`` (9.81 N m, the same ratio as Gym's pendulum), so full torque one way
    only tilts the pendulum by about 50 degrees: the policy has to pump energy
    over a few swings, then catch and balance it (it can hold it only within
    about 24 degrees of upright).

    Reward ``(1 + cos theta) / 2 * (1 - control_cost * u^2)`` lies in ``[0, 1]``:
    1 upright with no effort, 0 hanging down. The episode starts hanging down
    with ``init_noise`` (uniform, rad and rad/s) perturbations; no termination.

    Measured over 64 episodes of 200 steps (``tests/envs/test_builtin_tasks.py``):
    a uniform random policy scores 2.8 +- 1.9, the energy-pumping plus PD hand
    controller of the tests 147 (min 146.7; the swing-up takes 40-90 steps).
    """

    name = "builtin:pendulum"
    obs_size = 3
    action_size = 1

    def __init__(
        self,
        *,
        max_torque: float = 4.0,
        dt: float = 0.05,
        substeps: int = 2,
        gravity: float = 9.81,
        length: float = 1.0,
        mass: float = 1.0,
        damping: float = 0.05,
        max_speed: float = 4 * math.pi,
        init_noise: float = 0.1,
        control_cost: float = 0.1,
        episode_length: int = 200,
    ):
        _check_positive(
            "pendulum",
            max_torque=max_torque,
            dt=dt,
            substeps=substeps,
            gravity=gravity,
            length=length,
            mass=mass,
            max_speed=max_speed,
            episode_length=episode_length,
        )
        if not 0.0 <= control_cost <= 1.0:
            raise ValueError(f"builtin:pendulum: control_cost must be in [0, 1], got {control_cost}")
        self.max_torque = float(max_torque)
        self.dt = float(dt)
        self.substeps = int(substeps)
        self.gravity = float(gravity)
        self.length = float(length)
        self.mass = float(mass)
        self.damping = float(damping)
        self.max_speed = float(max_speed)
        self.init_noise = float(init_noise)
        self.control_cost = float(control_cost)
        self.default_episode_length = int(episode_length)

    def observe(self, state: PendulumState) -> jax.Array:
        return jnp.stack([jnp.cos(state.theta), jnp.sin(state.theta), state.theta_dot])

    def reset(self, key: jax.Array) -> tuple[PendulumState, jax.Array]:
        noise = jax.random.uniform(key, (2,), minval=-self.init_noise, maxval=self.init_noise)
        state = PendulumState(theta=jnp.pi + noise[0], theta_dot=noise[1])
        return state, self.observe(state)

    def step(self, state: PendulumState, action: jax.Array):
        u = jnp.clip(action[0], -1.0, 1.0)
        inertia = self.mass * self.length**2
        h = self.dt / self.substeps

        def substep(carry, _):
            theta, theta_dot = carry
            torque = (
                self.mass * self.gravity * self.length * jnp.sin(theta)
                + self.max_torque * u
                - self.damping * theta_dot
            )
            theta_dot = jnp.clip(theta_dot + h * torque / inertia, -self.max_speed, self.max_speed)
            return (theta + h * theta_dot, theta_dot), None

        # lax.scan keeps one substep in the traced program (an unrolled loop grows it, and its
        # Jacobians, with every substep).
        (theta, theta_dot), _ = lax.scan(substep, _float_carry((state.theta, state.theta_dot), u), None,
                                         length=self.substeps)
        new_state = PendulumState(theta=theta, theta_dot=theta_dot)
        # Reward of the state reached, so the agent is paid for where it gets to.
        upright = 0.5 * (1.0 + jnp.cos(theta))
        reward = upright * (1.0 - self.control_cost * jnp.square(u))
        return new_state, self.observe(new_state), reward.astype(jnp.float32), jnp.array(False)


class PointMassState(NamedTuple):
    pos: jax.Array  # [2]
    vel: jax.Array  # [2]


class PointMass(_BuiltinTask):
    """A damped 2-D point mass pushed towards the origin.

    ``vel += dt * (force_gain * u - damping * vel) / mass``; ``pos += dt * vel``
    (semi-implicit Euler), ``u`` in ``[-1, 1]^2``. It starts at rest, uniformly in
    ``[-start_range, start_range]^2``. Reward ``1 / (1 + 10 |pos|^2)`` lies in
    ``(0, 1]``. A linear feedback ``u = -k_p pos - k_d vel`` solves it: over 64
    episodes of 100 steps ``u = clip(-3 pos - 1.5 vel)`` scores 87, uniform random
    actions 20 +- 16.

    With ``terminate_on_exit=True`` the episode terminates (discount 0) when the
    mass leaves the box ``|pos|_inf > bound``; this exists so termination is
    testable on a built-in task.
    """

    name = "builtin:point_mass"
    obs_size = 4
    action_size = 2

    def __init__(
        self,
        *,
        dt: float = 0.05,
        mass: float = 1.0,
        force_gain: float = 2.0,
        damping: float = 1.0,
        start_range: float = 1.0,
        bound: float = 2.0,
        terminate_on_exit: bool = False,
        episode_length: int = 100,
    ):
        _check_positive(
            "point_mass",
            dt=dt,
            mass=mass,
            force_gain=force_gain,
            start_range=start_range,
            bound=bound,
            episode_length=episode_length,
        )
        if damping < 0:
            raise ValueError(f"builtin:point_mass: damping must be >= 0, got {damping}")
        self.dt = float(dt)
        self.mass = float(mass)
        self.force_gain = float(force_gain)
        self.damping = float(damping)
        self.start_range = float(start_range)
        self.bound = float(bound)
        self.terminate_on_exit = bool(terminate_on_exit)
        self.default_episode_length = int(episode_length)

    def observe(self, state: PointMassState) -> jax.Array:
        return jnp.concatenate([state.pos, state.vel])

    def reset(self, key: jax.Array) -> tuple[PointMassState, jax.Array]:
        pos = jax.random.uniform(key, (2,), minval=-self.start_range, maxval=self.start_range)
        state = PointMassState(pos=pos, vel=jnp.zeros((2,), jnp.float32))
        return state, self.observe(state)

    def step(self, state: PointMassState, action: jax.Array):
        u = jnp.clip(action, -1.0, 1.0)
        accel = (self.force_gain * u - self.damping * state.vel) / self.mass
        vel = state.vel + self.dt * accel
        pos = state.pos + self.dt * vel
        new_state = PointMassState(pos=pos, vel=vel)
        reward = 1.0 / (1.0 + 10.0 * jnp.sum(jnp.square(pos)))
        if self.terminate_on_exit:
            terminated = jnp.max(jnp.abs(pos)) > self.bound
        else:
            terminated = jnp.array(False)
        return new_state, self.observe(new_state), reward.astype(jnp.float32), terminated


class CartpoleState(NamedTuple):
    x: jax.Array
    theta: jax.Array  # 0 = upright
    x_dot: jax.Array
    theta_dot: jax.Array


def _cartpole_accelerations(params, s: CartpoleState, force: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Cart-pole ``(x_ddot, theta_ddot)`` for a horizontal force on the cart.

    ``params`` has ``gravity``, ``cart_mass``, ``pole_mass`` and ``pole_half_length``
    (the distance from the pivot to the pole's centre of mass). A positive
    ``theta`` leans the pole towards ``+x``; gravity increases it and a positive
    force on the cart decreases it.
    """
    total_mass = params.cart_mass + params.pole_mass
    ml = params.pole_mass * params.pole_half_length
    sin, cos = jnp.sin(s.theta), jnp.cos(s.theta)
    temp = (force + ml * jnp.square(s.theta_dot) * sin) / total_mass
    theta_ddot = (params.gravity * sin - cos * temp) / (
        params.pole_half_length * (4.0 / 3.0 - params.pole_mass * jnp.square(cos) / total_mass)
    )
    x_ddot = temp - ml * theta_ddot * cos / total_mass
    return x_ddot, theta_ddot


class CartpoleSwingup(_BuiltinTask):
    """Cart-pole swing-up with a continuous force, pure JAX.

    Classic cart-pole equations of motion (Barto, Sutton & Anderson 1983, with the
    sign of gravity for ``theta = 0`` upright; ``pole_half_length`` is the distance
    to the pole's centre of mass), ``substeps`` semi-implicit Euler steps per agent
    step. The cart is stopped by walls at ``|x| = track_limit`` (position clamped,
    velocity zeroed). Starts hanging down near the centre; no termination.

    Reward in ``[0, 1]``, a product of smooth factors (like the DM Control
    cart-pole): ``upright = (1 + cos theta) / 2``, ``centred = (1 + exp(-x^2)) / 2``,
    ``small_control = (4 + 1 - u^2) / 5`` and
    ``small_velocity = (1 + exp(-theta_dot^2 / 25)) / 2``. Uniform random actions
    score 13 +- 9 per 200-step episode; an LQR controller (tests) holds ~1 per
    step once upright.
    """

    name = "builtin:cartpole_swingup"
    obs_size = 5
    action_size = 1

    def __init__(
        self,
        *,
        dt: float = 0.05,
        substeps: int = 5,
        gravity: float = 9.81,
        cart_mass: float = 1.0,
        pole_mass: float = 0.1,
        pole_half_length: float = 0.5,
        max_force: float = 10.0,
        track_limit: float = 2.4,
        init_noise: float = 0.05,
        episode_length: int = 200,
    ):
        _check_positive(
            "cartpole_swingup",
            dt=dt,
            substeps=substeps,
            gravity=gravity,
            cart_mass=cart_mass,
            pole_mass=pole_mass,
            pole_half_length=pole_half_length,
            max_force=max_force,
            track_limit=track_limit,
            episode_length=episode_length,
        )
        self.dt = float(dt)
        self.substeps = int(substeps)
        self.gravity = float(gravity)
        self.cart_mass = float(cart_mass)
        self.pole_mass = float(pole_mass)
        self.pole_half_length = float(pole_half_length)
        self.max_force = float(max_force)
        self.track_limit = float(track_limit)
        self.init_noise = float(init_noise)
        self.default_episode_length = int(episode_length)

    def observe(self, s: CartpoleState) -> jax.Array:
        return jnp.stack([s.x, jnp.cos(s.theta), jnp.sin(s.theta), s.x_dot, s.theta_dot])

    def reset(self, key: jax.Array) -> tuple[CartpoleState, jax.Array]:
        n = jax.random.uniform(key, (4,), minval=-self.init_noise, maxval=self.init_noise)
        s = CartpoleState(x=n[0], theta=jnp.pi + n[1], x_dot=n[2], theta_dot=n[3])
        return s, self.observe(s)

    def accelerations(self, s: CartpoleState, force: jax.Array) -> tuple[jax.Array, jax.Array]:
        """``(x_ddot, theta_ddot)`` for a horizontal force on the cart."""
        return _cartpole_accelerations(self, s, force)

    def step(self, s: CartpoleState, action: jax.Array):
        u = jnp.clip(action[0], -1.0, 1.0)
        force = self.max_force * u
        h = self.dt / self.substeps

        def substep(s, _):
            x_ddot, theta_ddot = self.accelerations(s, force)
            x_dot = s.x_dot + h * x_ddot
            theta_dot = s.theta_dot + h * theta_ddot
            x = s.x + h * x_dot
            theta = s.theta + h * theta_dot
            hit_wall = jnp.abs(x) > self.track_limit
            x = jnp.clip(x, -self.track_limit, self.track_limit)
            x_dot = jnp.where(hit_wall, 0.0, x_dot)
            return CartpoleState(x=x, theta=theta, x_dot=x_dot, theta_dot=theta_dot), None

        # One substep in the traced program, as in Pendulum.step (jacfwd of the unrolled five
        # substeps was 35x slower).
        s, _ = lax.scan(substep, CartpoleState(*_float_carry(tuple(s), force)), None, length=self.substeps)
        upright = 0.5 * (1.0 + jnp.cos(s.theta))
        centred = 0.5 * (1.0 + jnp.exp(-jnp.square(s.x)))
        small_control = (4.0 + (1.0 - jnp.square(u))) / 5.0
        small_velocity = 0.5 * (1.0 + jnp.exp(-jnp.square(s.theta_dot) / 25.0))
        reward = upright * centred * small_control * small_velocity
        return s, self.observe(s), reward.astype(jnp.float32), jnp.array(False)


class CatchState(NamedTuple):
    ball_x: jax.Array  # [] int32 column
    ball_y: jax.Array  # [] int32 row, 0 = top
    paddle_x: jax.Array  # [] int32 column of the paddle (on the bottom row)


class Catch(_BuiltinTask):
    """Catch a falling ball: the classic discrete "catch" task.

    A ``rows x columns`` grid (default 10 x 5). The ball starts on the top row in
    a uniformly random column, the paddle in the middle of the bottom row
    (column ``columns // 2``). Each step the paddle moves by ``action - 1``
    (0 left, 1 stay, 2 right; clamped at the edges), then the ball falls one
    row. When the ball reaches the bottom row, after exactly ``rows - 1`` steps
    (9 by default), the episode terminates with reward +1 if the paddle is under
    it and -1 otherwise; every earlier reward is 0. The default episode length
    is ``rows - 1``, so the time limit never truncates an episode.

    Observation: the grid as a flat one-hot vector of ``rows * columns`` float32,
    row-major (cell ``(r, c)`` at index ``r * columns + c``): 1.0 at the ball and
    at the paddle (on the last row), 0.0 elsewhere.

    Returns: moving towards the ball catches it every time (+1; the ball is at
    most ``columns // 2`` columns away and there are ``rows - 1`` moves). Any
    policy that ignores the ball, uniform random included, catches it with
    probability exactly ``1 / columns`` because the ball's column is uniform and
    independent of the paddle, so its expected return is
    ``2 / columns - 1 = -0.6`` (std 0.8 per episode). Measured over 8192
    episodes (``tests/envs/test_discrete_tasks.py``): uniform random -0.605
    (std 0.796), always-stay -0.6 within the same error, and the
    move-towards-the-ball hand policy +1 in every episode.
    """

    name = "builtin:catch"
    action_size = 1
    discrete = True
    num_actions = 3

    def __init__(self, *, rows: int = 10, columns: int = 5):
        _check_int_at_least("catch", 2, rows=rows, columns=columns)
        self.rows = int(rows)
        self.columns = int(columns)
        self.obs_size = self.rows * self.columns
        self.default_episode_length = self.rows - 1

    def observe(self, state: CatchState) -> jax.Array:
        ball = state.ball_y * self.columns + state.ball_x
        paddle = (self.rows - 1) * self.columns + state.paddle_x
        cells = jnp.arange(self.obs_size)
        return jnp.logical_or(cells == ball, cells == paddle).astype(jnp.float32)

    def reset(self, key: jax.Array) -> tuple[CatchState, jax.Array]:
        state = CatchState(
            ball_x=jax.random.randint(key, (), 0, self.columns, dtype=jnp.int32),
            ball_y=jnp.zeros((), jnp.int32),
            paddle_x=jnp.full((), self.columns // 2, jnp.int32),
        )
        return state, self.observe(state)

    def step(self, state: CatchState, action: jax.Array):
        move = self._action_index(action) - 1
        paddle_x = jnp.clip(state.paddle_x + move, 0, self.columns - 1)
        ball_y = jnp.minimum(state.ball_y + 1, self.rows - 1)
        new_state = CatchState(ball_x=state.ball_x, ball_y=ball_y, paddle_x=paddle_x)
        terminated = ball_y == self.rows - 1
        caught = jnp.where(paddle_x == state.ball_x, 1.0, -1.0)
        reward = jnp.where(terminated, caught, 0.0).astype(jnp.float32)
        return new_state, self.observe(new_state), reward, terminated


class CartpoleBalance(_BuiltinTask):
    """Classic discrete cart-pole balance (Barto, Sutton & Anderson 1983).

    The cart-pole equations of motion of ``cartpole_swingup`` (same defaults as
    the classic-control benchmark: gravity 9.8, cart 1 kg, pole 0.1 kg, pole
    half-length 0.5 m), integrated with one explicit Euler step of ``dt = 0.02``
    s per agent step (positions advance with the old velocities, then the
    velocities with the accelerations of the old state). Two actions: 0 pushes
    the cart with ``-force`` (10 N), 1 with ``+force``. A positive ``theta`` leans
    the pole towards ``+x``, so action 1 pushes the cart under it.

    Observation ``[x, x_dot, theta, theta_dot]`` (m, m/s, rad, rad/s), each
    uniform in ``[-init_noise, init_noise]`` (0.05) at reset. Reward 1.0 every
    step, the terminating one included. The episode terminates when the state
    reached has ``|theta| > angle_limit`` (12 degrees) or ``|x| > track_limit``
    (2.4 m); ``episode_length`` (500) is the time limit, a truncation applied by
    ``VecEnv``.

    Measured over 256 episodes of at most 500 steps
    (``tests/envs/test_discrete_tasks.py``): uniform random actions score
    21.6 +- 11.1 (min 8, max 66); the hand policy ``push right iff
    theta + 0.5 theta_dot > 0`` reaches the 500-step limit in every episode. It
    ignores the cart, which slowly drifts: with a 5000-step limit it averages
    3074 (min 512) before leaving the track, while adding ``0.05 x + 0.1 x_dot``
    to the switching function survives all 5000 steps.
    """

    name = "builtin:cartpole"
    obs_size = 4
    action_size = 1
    discrete = True
    num_actions = 2

    def __init__(
        self,
        *,
        dt: float = 0.02,
        gravity: float = 9.8,
        cart_mass: float = 1.0,
        pole_mass: float = 0.1,
        pole_half_length: float = 0.5,
        force: float = 10.0,
        angle_limit: float = 12 * math.pi / 180,
        track_limit: float = 2.4,
        init_noise: float = 0.05,
        episode_length: int = 500,
    ):
        _check_positive(
            "cartpole",
            dt=dt,
            gravity=gravity,
            cart_mass=cart_mass,
            pole_mass=pole_mass,
            pole_half_length=pole_half_length,
            force=force,
            angle_limit=angle_limit,
            track_limit=track_limit,
            episode_length=episode_length,
        )
        if init_noise < 0:
            raise ValueError(f"builtin:cartpole: init_noise must be >= 0, got {init_noise}")
        self.dt = float(dt)
        self.gravity = float(gravity)
        self.cart_mass = float(cart_mass)
        self.pole_mass = float(pole_mass)
        self.pole_half_length = float(pole_half_length)
        self.force = float(force)
        self.angle_limit = float(angle_limit)
        self.track_limit = float(track_limit)
        self.init_noise = float(init_noise)
        self.default_episode_length = int(episode_length)

    def observe(self, s: CartpoleState) -> jax.Array:
        return jnp.stack([s.x, s.x_dot, s.theta, s.theta_dot])

    def reset(self, key: jax.Array) -> tuple[CartpoleState, jax.Array]:
        n = jax.random.uniform(key, (4,), minval=-self.init_noise, maxval=self.init_noise)
        s = CartpoleState(x=n[0], theta=n[2], x_dot=n[1], theta_dot=n[3])
        return s, self.observe(s)

    def step(self, s: CartpoleState, action: jax.Array):
        force = jnp.where(self._action_index(action) == 1, self.force, -self.force)
        x_ddot, theta_ddot = _cartpole_accelerations(self, s, force)
        s = CartpoleState(
            x=s.x + self.dt * s.x_dot,
            theta=s.theta + self.dt * s.theta_dot,
            x_dot=s.x_dot + self.dt * x_ddot,
            theta_dot=s.theta_dot + self.dt * theta_ddot,
        )
        terminated = jnp.logical_or(jnp.abs(s.theta) > self.angle_limit, jnp.abs(s.x) > self.track_limit)
        return s, self.observe(s), jnp.ones((), jnp.float32), terminated


class PendulumNoVelocity(Pendulum):
    """:class:`Pendulum` observed without its angular velocity: obs ``[cos, sin]``.

    A policy of the observation alone applies a torque that depends on the angle only,
    a conservative force: it cannot pump energy into the swing (it cannot tell which way
    the pendulum moves), so the swing-up needs memory (two successive angles give the
    velocity). Same keyword arguments, dynamics and reward as ``pendulum``.
    """

    name = "builtin:pendulum_no_velocity"
    obs_size = 2

    def observe(self, state: PendulumState) -> jax.Array:
        return jnp.stack([jnp.cos(state.theta), jnp.sin(state.theta)])


class CartpoleNoVelocity(CartpoleBalance):
    """:class:`CartpoleBalance` observed without the velocities: obs ``[x, theta]``.

    The classic partially observed cart-pole. Measured over 256 episodes
    (``tests/envs/test_partially_observed.py``): the memoryless hand policy ``push right
    iff theta > 0`` scores 42.6 (min 24, max 64); with the velocities estimated from the
    last two observations (``(theta_t - theta_{t-1}) / dt``), ``theta + 0.5 theta_dot > 0``
    averages 495 (min 249) and adding ``0.05 x + 0.1 x_dot`` holds the 500-step limit in
    every episode.
    Same keyword arguments, dynamics, reward and terminations as ``cartpole``.
    """

    name = "builtin:cartpole_no_velocity"
    obs_size = 2

    def observe(self, s: CartpoleState) -> jax.Array:
        return jnp.stack([s.x, s.theta])


# name -> constructor taking the task's keyword arguments.
BUILTIN_TASKS: dict[str, Callable[..., _BuiltinTask]] = {
    "pendulum": Pendulum,
    "point_mass": PointMass,
    "cartpole_swingup": CartpoleSwingup,
    "catch": Catch,
    "cartpole": CartpoleBalance,
    "pendulum_no_velocity": PendulumNoVelocity,
    "cartpole_no_velocity": CartpoleNoVelocity,
}
