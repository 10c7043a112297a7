"""Receding-horizon model-predictive control: iLQR-MPC and MPPI (pure, jittable).

Shape legend:
  H  planning horizon;  X  state dimension;  U  action dimension
  K  sampled action sequences (MPPI);  N  closed-loop control steps

At every control step the planner optimises an ``H``-step action sequence from
the current state through the model, applies only its first action, and keeps
the rest, shifted by one step, as the warm start of the next step (seed 004,
"use model predictive control with iLQR for computing the policy at every time
step"). Two planners share that loop:

- :func:`make_ilqr_mpc`: a fixed number of iterations of
  :func:`mpo_jax.control.ilqr.make_ilqr` per step (its line search, regularisation
  schedule and acceptance test, unchanged); the first step runs
  ``initial_iterations`` from the caller's actions, since it has no warm start.
- :func:`make_mppi`: model predictive path integral control (Williams et al.,
  2017) for tasks where linearisation misleads: ``K`` Gaussian perturbations of
  the nominal sequence are rolled out through the model and the nominal moves to
  their average weighted by ``exp(-S_k / lambda)`` (``S_k`` the total cost of
  sample ``k``), or to the cheapest sample when that average costs more.
  ``lambda -> 0`` keeps the cheapest sample (predictive sampling); a large
  ``lambda`` averages all. The weights use the problem's trajectory cost alone
  (its running cost already charges ``u^2``).

Both take a :class:`mpo_jax.control.tasks.ControlProblem` (the builtin and
``mjx:`` tasks, or any problem with the same fields) and return a
:class:`Controller`: ``init(x0, us_init, key) -> state`` and ``step(state, x, key)
-> (u, state, info)``, pure and vmappable over states, so a batch of
environments is one ``jax.vmap``. The planner calls the problem's ``dynamics``
and ``cost`` with plan-relative times ``0..H-1`` (the tasks here are
time-invariant). :func:`make_closed_loop` runs a controller against a plant
(the model itself unless another ``plant`` is given) for ``N`` steps with
``lax.scan``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from mpo_jax.control import lqr
from mpo_jax.control.ilqr import ILQRConfig, make_ilqr
from mpo_jax.control.tasks import ControlProblem

SHIFT_FILLS = ("last", "zero")


def _check_count(owner: str, minimum: int, **values) -> None:
    for name, value in values.items():
        if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
            raise ValueError(f"{owner}.{name}={value!r} is invalid; allowed: an integer >= {minimum}")


def _check_positive(owner: str, **values) -> None:
    for name, value in values.items():
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise ValueError(f"{owner}.{name}={value!r} is invalid; allowed: finite and > 0")


def _check_fill(owner: str, fill: str) -> None:
    if fill not in SHIFT_FILLS:
        raise ValueError(f"{owner}.shift_fill={fill!r} is invalid; allowed: {', '.join(SHIFT_FILLS)}")


@dataclasses.dataclass(frozen=True)
class MPCConfig:
    """Settings of :func:`make_ilqr_mpc` (all static).

    Attributes:
      horizon: ``H``; None plans over the problem's own ``horizon``.
      iterations: iLQR iterations per control step, warm-started from the previous
        plan shifted by one step.
      initial_iterations: iLQR iterations of the first step's cold start (from
        the caller's ``us_init``), run before that step's ``iterations``; 0 starts
        straight from ``us_init``.
      shift_fill: the action appended at the end of the shifted plan: ``"last"``
        repeats the plan's final action, ``"zero"`` appends zeros.
      relative_tolerance: iLQR's convergence test (:class:`ILQRConfig`); 0 runs
        all ``iterations`` unless a step hits an exact stationary point or the
        regularisation gives up.
      alphas: iLQR's line-search step sizes.
      schedule: iLQR's regularisation schedule.
      restarts: cold plans per control step besides the warm-started one: each runs
        ``restart_iterations`` iLQR iterations from its own fixed small random controls
        (std ``restart_std``, the same every step), and the step keeps whichever of
        them and the warm-started plan costs the model least after its iterations.
        0 plans from the warm start alone.
      restart_iterations: iLQR iterations of each cold plan.
      restart_std: std of the cold plans' initial controls.
    """

    horizon: int | None = None
    iterations: int = 2
    initial_iterations: int = 30
    shift_fill: str = "last"
    relative_tolerance: float = 0.0
    alphas: tuple[float, ...] = ILQRConfig().alphas
    schedule: lqr.RegularisationSchedule = lqr.RegularisationSchedule()
    restarts: int = 0
    restart_iterations: int = 10
    restart_std: float = 0.1

    def __post_init__(self):
        if self.horizon is not None:
            _check_count("MPCConfig", 1, horizon=self.horizon)
        _check_count("MPCConfig", 1, iterations=self.iterations)
        _check_count("MPCConfig", 0, initial_iterations=self.initial_iterations)
        _check_fill("MPCConfig", self.shift_fill)
        _check_count("MPCConfig", 0, restarts=self.restarts)
        _check_count("MPCConfig", 1, restart_iterations=self.restart_iterations)
        _check_positive("MPCConfig", restart_std=self.restart_std)
        if not (math.isfinite(self.relative_tolerance) and self.relative_tolerance >= 0):
            raise ValueError(f"MPCConfig.relative_tolerance={self.relative_tolerance!r} is invalid; "
                             "allowed: finite and >= 0")
        if len(self.alphas) < 1 or any(not a > 0 for a in self.alphas):
            raise ValueError(f"MPCConfig.alphas={self.alphas!r} is invalid; allowed: a non-empty tuple of "
                             "positive floats")


@dataclasses.dataclass(frozen=True)
class MPPIConfig:
    """Settings of :func:`make_mppi` (all static).

    Attributes:
      horizon: ``H``; None plans over the problem's own ``horizon``.
      num_samples: ``K`` perturbed sequences per update (the first one is the
        unperturbed nominal, so an update never loses the nominal's cost).
      temperature: ``lambda`` of the weights ``exp(-(S_k - min S) / lambda)``, in
        the problem's cost units.
      noise_std: std of the Gaussian perturbation of each control ``u``.
      iterations: weighted updates per control step (each with fresh noise).
      initial_iterations: updates of the first step's cold start, run before that
        step's ``iterations``.
      shift_fill: as :class:`MPCConfig`.
    """

    horizon: int | None = None
    num_samples: int = 128
    temperature: float = 1.0
    noise_std: float = 0.3
    iterations: int = 1
    initial_iterations: int = 10
    shift_fill: str = "last"

    def __post_init__(self):
        if self.horizon is not None:
            _check_count("MPPIConfig", 1, horizon=self.horizon)
        _check_count("MPPIConfig", 2, num_samples=self.num_samples)
        _check_count("MPPIConfig", 1, iterations=self.iterations)
        _check_count("MPPIConfig", 0, initial_iterations=self.initial_iterations)
        _check_positive("MPPIConfig", temperature=self.temperature, noise_std=self.noise_std)
        _check_fill("MPPIConfig", self.shift_fill)


class PlanState(NamedTuple):
    """What a controller carries between steps.

    Attributes:
      us: ``[H, U]`` the warm start of the next step's plan (the last plan,
        shifted by one step; after ``init``, the cold-start plan itself).
    """

    us: jax.Array


class StepInfo(NamedTuple):
    """Diagnostics of one control step.

    Attributes:
      plan_cost: ``[]`` the model's total cost of the plan whose first action was
        applied (``H`` running costs plus the terminal cost).
      warm_cost: ``[]`` the model's cost of the warm start before this step's
        optimisation; ``plan_cost <= warm_cost`` (iLQR accepts only improving
        steps, MPPI keeps its cheapest sample when the average costs more).
      improved: ``[]`` iLQR: iterations whose step was accepted; MPPI: the
        effective sample size ``1 / sum_k w_k^2`` of the last update.
    """

    plan_cost: jax.Array
    warm_cost: jax.Array
    improved: jax.Array


class Controller(NamedTuple):
    """A receding-horizon controller of one system (vmap both functions for a batch).

    Attributes:
      init: ``(x0 [X], us_init [H, U], key) -> PlanState``, the cold start.
      step: ``(state, x [X], key) -> (u [U], state, StepInfo)``: plan from ``x``,
        return the first action and the shifted plan.
      horizon: ``H``.
    """

    init: Callable
    step: Callable
    horizon: int


class ClosedLoop(NamedTuple):
    """A closed-loop run of ``N`` steps.

    Attributes:
      xs: ``[N + 1, X]`` states visited (``xs[0] = x0``).
      us: ``[N, U]`` actions applied.
      step_costs: ``[N]`` running cost ``cost(x_t, u_t, t)`` of each step.
      cost: ``[]`` ``sum(step_costs) + final_cost(xs[N])``.
      info: :class:`StepInfo` with leading ``N``.
    """

    xs: jax.Array
    us: jax.Array
    step_costs: jax.Array
    cost: jax.Array
    info: StepInfo


def shift_plan(us: jax.Array, fill: str = "last") -> jax.Array:
    """``us [H, U]`` advanced by one step: ``us[1:]`` and then the last action again
    (``fill="last"``) or zeros (``"zero"``)."""
    _check_fill("shift_plan", fill)
    tail = us[-1:] if fill == "last" else jnp.zeros_like(us[-1:])
    return jnp.concatenate([us[1:], tail], axis=0)


def rollout_cost(problem: ControlProblem, x0: jax.Array, us: jax.Array) -> jax.Array:
    """The model's total cost of the open-loop actions ``us [H, U]`` from ``x0 [X]``."""

    def step(x, inputs):
        u, t = inputs
        return problem.dynamics(x, u, t), problem.cost(x, u, t)

    x_last, costs = lax.scan(step, x0, (us, jnp.arange(us.shape[0])))
    return jnp.sum(costs) + problem.final_cost(x_last)


def _horizon(problem: ControlProblem, horizon: int | None) -> int:
    return int(problem.horizon if horizon is None else horizon)


def _check_inputs(problem: ControlProblem, horizon: int, x: jax.Array, us: jax.Array | None = None) -> None:
    """Shape checks at trace time, one-line ValueErrors (vmap strips the batch before these run)."""
    if tuple(jnp.shape(x)) != (problem.state_size,):
        raise ValueError(f"state must have shape ({problem.state_size},), got {tuple(jnp.shape(x))}")
    if us is not None and tuple(jnp.shape(us)) != (horizon, problem.action_size):
        raise ValueError(f"actions must have shape ({horizon}, {problem.action_size}) (horizon, action size), "
                         f"got {tuple(jnp.shape(us))}")


def make_ilqr_mpc(problem: ControlProblem, config: MPCConfig = MPCConfig()) -> Controller:
    """Receding-horizon iLQR.

    ``step(state, x, key)`` runs ``config.iterations`` iterations of
    :func:`mpo_jax.control.ilqr.make_ilqr` from ``x`` with ``state.us`` as the
    initial actions, applies the first optimised action and keeps the optimised
    plan shifted by one step; ``key`` is unused (the signature is shared with
    MPPI). On a linear system with quadratic cost one iteration is exact, so every
    step applies the finite-horizon LQR feedback of horizon ``H``
    (``tests/control/test_mpc.py``).

    With ``config.restarts = R > 0`` the step also solves ``R`` cold plans from the
    state (``restart_iterations`` each, from fixed random controls) and applies the
    first action of the cheapest of the ``R + 1`` plans; ``plan_cost <= warm_cost``
    still holds. On the builtin cart-pole swing-up a warm-started plan that has
    committed to a swing the pole cannot finish stays in that local minimum (model
    costs 130-1138) while cold plans from the same states cost 16-66
    (``docs/notes/2026-12-24-dagger-mpc-robustness.md``).
    """
    if not isinstance(config, MPCConfig):
        raise ValueError(f"config must be an MPCConfig, got {type(config).__name__}")
    horizon = _horizon(problem, config.horizon)

    def solver(iterations: int):
        ilqr_config = ILQRConfig(max_iterations=iterations, alphas=tuple(config.alphas),
                                 relative_tolerance=config.relative_tolerance, schedule=config.schedule)
        return make_ilqr(problem.dynamics, problem.cost, problem.final_cost, ilqr_config)

    solve = solver(config.iterations)
    solve_cold = solver(config.initial_iterations) if config.initial_iterations > 0 else None
    solve_restart = solver(config.restart_iterations)
    restart_inits = config.restart_std * jax.random.normal(
        jax.random.PRNGKey(1), (config.restarts, horizon, problem.action_size))

    def init(x0: jax.Array, us_init: jax.Array, key: jax.Array | None = None) -> PlanState:
        del key
        _check_inputs(problem, horizon, x0, us_init)
        us_init = jnp.asarray(us_init, jnp.result_type(us_init, jnp.float32))
        if solve_cold is None:
            return PlanState(us=us_init)
        return PlanState(us=solve_cold(x0, us_init).us)

    def step(state: PlanState, x: jax.Array, key: jax.Array | None = None):
        del key
        _check_inputs(problem, horizon, x, state.us)
        result = solve(x, state.us)
        us, cost = result.us, result.cost
        improved = jnp.sum(result.accepted.astype(jnp.int32))
        if config.restarts > 0:
            cold = jax.vmap(lambda u0: solve_restart(x, u0.astype(state.us.dtype)))(restart_inits)
            best = jnp.argmin(jnp.where(jnp.isfinite(cold.cost), cold.cost, jnp.inf))
            take = cold.cost[best] < cost
            us = jnp.where(take, cold.us[best], us)
            cost = jnp.where(take, cold.cost[best], cost)
            improved = jnp.where(take, jnp.sum(cold.accepted[best].astype(jnp.int32)), improved)
        info = StepInfo(plan_cost=cost, warm_cost=result.cost_history[0], improved=improved)
        return us[0], PlanState(us=shift_plan(us, config.shift_fill)), info

    return Controller(init=init, step=step, horizon=horizon)


def make_mppi(problem: ControlProblem, config: MPPIConfig = MPPIConfig()) -> Controller:
    """Receding-horizon MPPI.

    One update from the nominal ``ū [H, U]`` at state ``x``: draw
    ``eps_k ~ N(0, noise_std^2 I)`` for ``k = 1..K-1`` (``eps_0 = 0``, the nominal
    itself), roll every ``ū + eps_k`` out through the model (vmapped) to its total
    cost ``S_k``, and set ``ū <- ū + sum_k w_k eps_k`` with
    ``w = softmax(-(S - min S) / lambda)``. Through nonlinear dynamics the
    average of good sequences can be a bad one (on the cart-pole swing-up it
    cost 3x its warm start): the average is rolled out too (one more rollout)
    and, if it costs more than the cheapest sample, that sample is kept instead,
    so a plan never costs the model more than its warm start
    (``plan_cost <= warm_cost``). Non-finite sample costs get weight 0.

    Measured with the defaults (``docs/notes/2026-12-24-mpc.md``): it swings the
    builtin pendulum up and holds it within a few degrees of upright (iLQR-MPC
    holds it exactly); no setting tried there (up to 512 samples) swung the
    builtin cart-pole up.
    """
    if not isinstance(config, MPPIConfig):
        raise ValueError(f"config must be an MPPIConfig, got {type(config).__name__}")
    horizon = _horizon(problem, config.horizon)
    K, U = config.num_samples, problem.action_size
    lam = float(config.temperature)

    def update(x, us, key):
        eps = config.noise_std * jax.random.normal(key, (K, horizon, U), us.dtype)
        eps = eps.at[0].set(0.0)
        costs = jax.vmap(lambda e: rollout_cost(problem, x, us + e))(eps)
        costs = jnp.where(jnp.isfinite(costs), costs, jnp.inf)
        w = jax.nn.softmax(-(costs - jnp.min(costs)) / lam)
        average = us + jnp.einsum("k,khu->hu", w, eps)
        average_cost = rollout_cost(problem, x, average)
        best = jnp.argmin(costs)
        keep_average = average_cost <= costs[best]
        new = jnp.where(keep_average, average, us + eps[best])
        return new, jnp.where(keep_average, average_cost, costs[best]), costs[0], 1.0 / jnp.sum(jnp.square(w))

    def optimise(x, us, key, iterations):
        def body(us, k):
            us, cost, warm_cost, ess = update(x, us, k)
            return us, (cost, warm_cost, ess)

        us, (cost, warm_cost, ess) = lax.scan(body, us, jax.random.split(key, iterations))
        return us, cost[-1], warm_cost[0], ess[-1]

    def init(x0: jax.Array, us_init: jax.Array, key: jax.Array) -> PlanState:
        _check_inputs(problem, horizon, x0, us_init)
        us_init = jnp.asarray(us_init, jnp.result_type(us_init, jnp.float32))
        if config.initial_iterations == 0:
            return PlanState(us=us_init)
        return PlanState(us=optimise(x0, us_init, key, config.initial_iterations)[0])

    def step(state: PlanState, x: jax.Array, key: jax.Array):
        _check_inputs(problem, horizon, x, state.us)
        us, plan_cost, warm_cost, ess = optimise(x, state.us, key, config.iterations)
        info = StepInfo(plan_cost=plan_cost, warm_cost=warm_cost, improved=ess)
        return us[0], PlanState(us=shift_plan(us, config.shift_fill)), info

    return Controller(init=init, step=step, horizon=horizon)


def make_closed_loop(problem: ControlProblem, controller: Controller, num_steps: int,
                     plant: Callable | None = None) -> Callable:
    """Builds ``run(x0 [X], us_init [H, U], key) -> ClosedLoop``: ``num_steps`` control steps.

    Step ``t`` asks the controller for ``u_t`` at ``x_t``, charges
    ``problem.cost(x_t, u_t, t)`` and moves to ``plant(x_t, u_t, t)``; the plant is
    ``problem.dynamics`` (the model is exact) unless given. ``run`` is jittable and
    vmappable over ``x0``, ``us_init`` and ``key``.
    """
    _check_count("make_closed_loop", 1, num_steps=num_steps)
    plant = problem.dynamics if plant is None else plant

    def run(x0: jax.Array, us_init: jax.Array, key: jax.Array) -> ClosedLoop:
        k_init, k_steps = jax.random.split(key)
        state = controller.init(x0, us_init, k_init)

        def body(carry, inputs):
            x, state = carry
            t, k = inputs
            u, state, info = controller.step(state, x, k)
            return (plant(x, u, t), state), (x, u, problem.cost(x, u, t), info)

        (x_last, _), (xs, us, step_costs, info) = lax.scan(
            body, (jnp.asarray(x0, us_init.dtype), state),
            (jnp.arange(num_steps), jax.random.split(k_steps, num_steps)))
        xs = jnp.concatenate([xs, x_last[None]], axis=0)
        cost = jnp.sum(step_costs) + problem.final_cost(x_last)
        return ClosedLoop(xs=xs, us=us, step_costs=step_costs, cost=cost, info=info)

    return run
