"""Model-based control: iLQR-MPC on a learned global dynamics model, with data aggregation.

Shape legend:
  S  closed-loop starts per round;  N  closed-loop steps;  R  random rollouts
  L  steps of a random rollout;  H  planning horizon;  X  state;  U  control

Seed 004 ("fit a global model of dynamics by fitting a neural network using all
samples of all iterations and time steps ... use model predictive control with
iLQR for computing the policy at every time step"):

1. run ``R`` rollouts of ``L`` Gaussian random controls on the plant from starts
   around the problem's ``x0`` and keep their transitions;
2. fit the ensemble of :mod:`mpo_jax.control.dynamics_model` on all transitions
   so far (a fresh fit each round);
3. run iLQR-MPC (:func:`mpo_jax.control.mpc.make_ilqr_mpc`) with the model as
   its ``dynamics`` against the plant for ``N`` steps from ``S`` starts;
4. add the transitions the closed loop visited to the data (DAgger-style
   aggregation: the model is refitted where the controller actually goes) and
   go to 2, ``rounds`` times in all.

The closed loop takes the model as a jitted argument, so every round reuses one
compiled program; the model's epoch recompiles only when the data cross a power
of two in rows.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from mpo_jax.control import dynamics_model as dm
from mpo_jax.control import mpc
from mpo_jax.control.tasks import ControlProblem


@dataclasses.dataclass(frozen=True)
class ModelBasedMPCConfig:
    """Settings of :func:`run` (all static).

    Attributes:
      rounds: fit -> closed loop -> aggregate rounds.
      random_rollouts: ``R`` random-control rollouts before the first fit.
      random_steps: ``L`` steps of each.
      random_control_std: std of the Gaussian random controls (before the
        problem's ``action`` map).
      starts: ``S`` closed-loop runs per round (the first from ``x0``, the rest
        from draws around it with ``initial_state_std``).
      steps: ``N`` closed-loop steps per run.
      initial_state_std: std of the starts around ``x0`` (random rollouts too).
      mpc: the planner's :class:`mpc.MPCConfig` (its ``horizon`` is ``H``).
      model: the model's :class:`dm.ModelConfig`.
    """

    rounds: int = 3
    random_rollouts: int = 16
    random_steps: int = 100
    random_control_std: float = 1.0
    starts: int = 4
    steps: int = 120
    initial_state_std: float = 0.3
    mpc: mpc.MPCConfig = mpc.MPCConfig(horizon=40)
    model: dm.ModelConfig = dm.ModelConfig()

    def __post_init__(self):
        for name in ("rounds", "random_rollouts", "random_steps", "starts", "steps"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"ModelBasedMPCConfig.{name}={value!r} is invalid; allowed: an integer >= 1")
        for name in ("random_control_std", "initial_state_std"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value >= 0):
                raise ValueError(f"ModelBasedMPCConfig.{name}={value!r} is invalid; allowed: finite and >= 0")
        if not isinstance(self.mpc, mpc.MPCConfig):
            raise ValueError(f"ModelBasedMPCConfig.mpc must be an MPCConfig, got {type(self.mpc).__name__}")
        if not isinstance(self.model, dm.ModelConfig):
            raise ValueError(f"ModelBasedMPCConfig.model must be a ModelConfig, got {type(self.model).__name__}")


class RoundResult(NamedTuple):
    """One round: the data it was fitted on, the model, and its closed loop on the plant.

    Attributes:
      transitions: rows of data the round's model was fitted on.
      model: the fitted :class:`dm.DynamicsModel`.
      closed_loop: :class:`mpc.ClosedLoop` with leading ``S`` (costs are the
        problem's, on the plant's states).
      model_error: ``[]`` RMS one-step error of the model on the transitions this
        round's closed loop visited (before they join the data).
    """

    transitions: int
    model: dm.DynamicsModel
    closed_loop: mpc.ClosedLoop
    model_error: float


def model_problem(problem: ControlProblem, model: dm.DynamicsModel, config: dm.ModelConfig) -> ControlProblem:
    """``problem`` with its dynamics replaced by the model's ensemble mean."""
    return problem._replace(dynamics=dm.make_dynamics(model, config, problem.action))


def make_model_closed_loop(problem: ControlProblem, config: ModelBasedMPCConfig, plant: Callable | None = None,
                           num_steps: int | None = None) -> Callable:
    """``run(model, x0s [S, X], us_init [S, H, U], keys [S]) -> ClosedLoop`` (leading ``S``), jitted:
    iLQR-MPC planning on ``model`` against ``plant`` (the problem's own dynamics unless given)."""
    plant = problem.dynamics if plant is None else plant
    steps = config.steps if num_steps is None else num_steps

    @jax.jit
    def run(model, x0s, us_init, keys):
        planned = model_problem(problem, model, config.model)
        controller = mpc.make_ilqr_mpc(planned, config.mpc)
        loop = mpc.make_closed_loop(planned, controller, steps, plant=plant)
        return jax.vmap(loop)(x0s, us_init, keys)

    return run


def random_transitions(key: jax.Array, problem: ControlProblem, config: ModelBasedMPCConfig,
                       plant: Callable | None = None):
    """``(xs, us, next_xs)`` of ``R`` rollouts of ``L`` random controls on the plant, flattened to rows."""
    plant = problem.dynamics if plant is None else plant
    R, L = config.random_rollouts, config.random_steps
    k_x, k_u = jax.random.split(key)
    x0s = problem.x0 + config.initial_state_std * jax.random.normal(k_x, (R, problem.state_size))
    us = config.random_control_std * jax.random.normal(k_u, (R, L, problem.action_size))

    def one(x0, us):
        def step(x, inputs):
            u, t = inputs
            x_next = plant(x, u, t)
            return x_next, (x, x_next)

        _, (xs, nxs) = lax.scan(step, x0, (us, jnp.arange(L)))
        return xs, nxs

    xs, nxs = jax.jit(jax.vmap(one))(x0s, us)
    return (np.asarray(xs).reshape(R * L, -1), np.asarray(us).reshape(R * L, -1), np.asarray(nxs).reshape(R * L, -1))


def closed_loop_transitions(result: mpc.ClosedLoop):
    """``(xs, us, next_xs)`` rows of a batched :class:`mpc.ClosedLoop`."""
    xs, us = np.asarray(result.xs), np.asarray(result.us)
    X, U = xs.shape[-1], us.shape[-1]
    return xs[:, :-1].reshape(-1, X), us.reshape(-1, U), xs[:, 1:].reshape(-1, X)


def starts(key: jax.Array, problem: ControlProblem, num: int, std: float) -> jax.Array:
    """``[num, X]``: ``x0`` first, then draws around it with ``std``."""
    noise = std * jax.random.normal(key, (num, problem.state_size))
    return problem.x0 + noise.at[0].set(0.0)


def run(key: jax.Array, problem: ControlProblem, config: ModelBasedMPCConfig = ModelBasedMPCConfig(),
        plant: Callable | None = None, callback: Callable | None = None) -> list[RoundResult]:
    """Random data -> ``rounds`` x (fit, closed loop on the plant, aggregate); see the module docstring.

    Args:
      key: PRNG key.
      problem: its cost is the planner's and the closed loop's; its dynamics are
        the plant unless ``plant`` is given (they are never given to the planner).
      config: :class:`ModelBasedMPCConfig`.
      plant: ``(x, u, t) -> x_next``, the system the closed loop runs on.
      callback: called with each :class:`RoundResult` as it finishes.

    Returns:
      the rounds' :class:`RoundResult`, in order.
    """
    if not isinstance(config, ModelBasedMPCConfig):
        raise ValueError(f"config must be a ModelBasedMPCConfig, got {type(config).__name__}")
    plant = problem.dynamics if plant is None else plant
    H = int(problem.horizon if config.mpc.horizon is None else config.mpc.horizon)
    closed_loop = make_model_closed_loop(problem, config, plant)
    one_step = jax.jit(jax.vmap(lambda model, x, u: dm.predict(model, x, u, problem.action,
                                                               tuple(config.model.angle_dims)),
                                in_axes=(None, 0, 0)))
    k_random, key = jax.random.split(key)
    data = random_transitions(k_random, problem, config, plant)
    results = []
    for _ in range(config.rounds):
        key, k_fit, k_x0, k_us, k_loop = jax.random.split(key, 5)
        model, _ = dm.fit(k_fit, *data, config.model, action=problem.action)
        x0s = starts(k_x0, problem, config.starts, config.initial_state_std)
        us_init = 0.1 * jax.random.normal(k_us, (config.starts, H, problem.action_size))
        result = closed_loop(model, x0s, us_init, jax.random.split(k_loop, config.starts))
        visited = closed_loop_transitions(result)
        error = float(np.sqrt(np.mean(np.square(np.asarray(one_step(model, visited[0], visited[1])) - visited[2]))))
        results.append(RoundResult(transitions=int(data[0].shape[0]), model=model, closed_loop=result,
                                   model_error=error))
        if callback is not None:
            callback(results[-1])
        data = tuple(np.concatenate([a, b]) for a, b in zip(data, visited))
    return results
