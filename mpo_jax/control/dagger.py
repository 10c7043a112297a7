"""Imitating local controllers: DAgger and PLATO with iLQR experts, DAgger with an MPC expert.

Shape legend:
  M  conditions (initial states);  N  rollouts per condition;  T  horizon;
  X  state;  U  action;  Z  X + U;  B  dataset rows

Seed 004 ("Imitating local controllers with DAgger", "Imitating MPC: PLATO").
The expert of condition ``i`` is iLQR's time-varying feedback controller around
its optimised trajectory, ``u* = K_t (x - x̂_t) + û_t``, solved once with the
task's exact dynamics; it labels any state the rollouts visit. The learner is one
time-invariant MLP ``u = μ_θ(x)`` for all conditions, fitted by squared error to
the labels of the aggregated dataset ``D <- D ∪ D_π``. Iteration 0 rolls out the
experts (behaviour cloning data); later iterations roll out:

- ``method="dagger"`` (Ross et al. 2011): the mixture that takes the expert's
  action with probability ``β_k = beta_decay^k`` and the learner's otherwise —
  the learner has to be run, partially trained, on the system;
- ``method="plato"`` (Kahn et al. 2017): the adaptive teacher
  ``π̂ = argmin_π̂  sum_t E_π̂[c] + λ KL(π̂(u|x) || π_θ(u|x))``, solved as the
  maximum-entropy LQR of :func:`kl_lqr.solve_for_eta` with ``eta = λ`` on the
  dynamics and cost expanded around the expert's trajectory and the learner
  linearised there (``π_θ = N(μ_θ(x), σ² I)``): it stays near what the
  learner would do (so the visited states are the learner's) while still
  heading for low cost, and it is the teacher, not the learner, that runs.
  Labels are still the unregularised expert's.

``expert="mpc"`` replaces the per-condition iLQR controllers with one
receding-horizon iLQR controller (:func:`mpc.make_ilqr_mpc`) for all states: in
every rollout it runs "in the shadow" of the policy that drives the system (the
β-mixture above), replanning from each visited state, warm-started from its own
shifted plan, and its first action is that state's label. An iLQR expert's
label depends on the time step and on which condition's trajectory it was
solved around, so on the pendulum swing-up the same state gets different labels
and no function of the state fits them all; MPC's depends (up to its warm
start) on the state alone. Only ``method="dagger"`` takes it.

With the MPC expert the learner can also see less than the expert: an
:class:`Observer` (:func:`make_observer`) maps the state to what the learner
gets, some state dimensions (``observed_dims``, e.g. the positions alone) with
optional Gaussian noise, and stacks the last ``stack`` of those frames (after a
reset the first frame fills the stack), so that velocities can be inferred from
positions. The expert still plans on the full state; the dataset holds the
learner's inputs; the learner's evaluation rollouts (:func:`observed_rollout_cost`)
observe through the same :class:`Observer`.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Sequence

import chex
import jax
import jax.numpy as jnp
import optax
from jax import lax

from mpo_jax.control import kl_lqr
from mpo_jax.control import linear_gaussian as lg
from mpo_jax.control import mpc
from mpo_jax.control.gps import PolicyMean, linearise_policy, policy_rollout_cost
from mpo_jax.control.ilqr import ILQRConfig, make_ilqr
from mpo_jax.control.lqr_flm import quadratise_cost, to_linear_gaussian
from mpo_jax.control.tasks import ControlProblem, trajectory_cost

METHODS = ("dagger", "plato")
EXPERTS = ("ilqr", "mpc")


class Observer(NamedTuple):
    """What the learner sees of the state ``x [X]``: ``stack`` frames of ``len(dims)`` values each.

    A frame is ``x[dims] + noise_std * n_t`` with ``n_t ~ N(0, I)`` drawn from
    ``fold_in(key, t)``, so one key fixes a rollout's whole noise sequence (``key=None``
    observes without noise). The learner's input is the flat ``[size]``
    history, oldest frame first.

    Attributes:
      dims: the state dimensions a frame holds, in that order.
      stack: frames in the input.
      noise_std: std of the noise on every observed value.
      size: ``stack * len(dims)``.
    """

    dims: tuple[int, ...]
    stack: int
    noise_std: float
    size: int

    def frame(self, x: jax.Array, t, key: jax.Array | None = None) -> jax.Array:
        o = x[jnp.array(self.dims, jnp.int32)]
        if key is None or self.noise_std == 0:
            return o
        return o + self.noise_std * jax.random.normal(jax.random.fold_in(key, t), o.shape, o.dtype)

    def first(self, x0: jax.Array, key: jax.Array | None = None) -> jax.Array:
        """The input at a reset: the first frame repeated ``stack`` times."""
        return jnp.tile(self.frame(x0, 0, key), self.stack)

    def push(self, history: jax.Array, x: jax.Array, t, key: jax.Array | None = None) -> jax.Array:
        """The input after moving to ``x`` at step ``t``: the oldest frame out, ``x``'s frame in."""
        return jnp.concatenate([history[len(self.dims):], self.frame(x, t, key)])

    def along(self, xs: jax.Array, key: jax.Array | None = None) -> jax.Array:
        """``[T, size]`` the inputs at the states ``xs [T, X]`` of one rollout from its reset."""

        def body(history, inputs):
            x, t = inputs
            history = self.push(history, x, t, key)
            return history, history

        first = self.first(xs[0], key)
        rest = lax.scan(body, first, (xs[1:], jnp.arange(1, xs.shape[0])))[1]
        return jnp.concatenate([first[None], rest])


def make_observer(state_size: int, observed_dims: Sequence[int] | None = None, stack: int = 1,
                  noise_std: float = 0.0) -> Observer:
    """An :class:`Observer` of ``observed_dims`` (None: the whole state) stacked ``stack`` deep."""
    dims = tuple(range(state_size)) if observed_dims is None else tuple(int(d) for d in observed_dims)
    if not dims or any(not 0 <= d < state_size for d in dims) or len(set(dims)) != len(dims):
        raise ValueError(f"observed_dims={observed_dims!r} is invalid; allowed: distinct state dimensions in "
                         f"[0, {state_size})")
    if isinstance(stack, bool) or not isinstance(stack, int) or stack < 1:
        raise ValueError(f"stack={stack!r} is invalid; allowed: an integer >= 1")
    if not (isinstance(noise_std, (int, float)) and noise_std >= 0 and noise_std < float("inf")):
        raise ValueError(f"obs_noise={noise_std!r} is invalid; allowed: finite and >= 0")
    return Observer(dims=dims, stack=stack, noise_std=float(noise_std), size=stack * len(dims))


def observed_rollout_cost(problem: ControlProblem, observer: Observer, policy, x0: jax.Array,
                          key: jax.Array | None = None) -> jax.Array:
    """Total cost over ``problem.horizon`` steps of ``u = policy(input)``, the input from ``observer``
    (noise from ``key``; None observes without noise). With the whole state, one frame and no noise
    it is :func:`mpo_jax.control.gps.policy_rollout_cost`."""

    def step(carry, t):
        x, history = carry
        u = policy(history)
        x_next = problem.dynamics(x, u, t)
        return (x_next, observer.push(history, x_next, t + 1, key)), problem.cost(x, u, t)

    (x_final, _), costs = lax.scan(step, (x0, observer.first(x0, key)), jnp.arange(problem.horizon))
    return jnp.sum(costs) + problem.final_cost(x_final)


class DAggerConfig(NamedTuple):
    """Settings of :func:`make_dagger` (all static).

    Attributes:
      method: ``"dagger"`` or ``"plato"`` (see the module docstring).
      num_samples: ``N`` rollouts per condition per iteration.
      initial_state_std: std of the noise around each condition's initial state.
      capacity: rows the aggregated dataset keeps (the oldest are overwritten
        once it is full; DAgger proper keeps all, so make it hold every iteration).
      beta_decay: DAgger's expert probability in iteration ``k`` is ``beta_decay^k``.
      plato_lambda: PLATO's ``λ`` (KL weight of the teacher towards the learner).
      plato_policy_std: ``σ`` of the learner's Gaussian in PLATO's KL.
      hidden_sizes: the learner's hidden layers (tanh); ``()`` is a linear policy.
      learning_rate: Adam's step.
      sgd_steps: Adam steps per iteration.
      batch_size: rows per Adam step, drawn uniformly from the filled dataset.
      ilqr_iterations: iterations of each expert's iLQR solve (``expert="ilqr"``).
      expert: ``"ilqr"`` (one iLQR controller per condition, solved once) or
        ``"mpc"`` (receding-horizon iLQR run alongside every rollout; ``method="dagger"`` only).
      mpc: the receding-horizon controller's :class:`mpc.MPCConfig` (``expert="mpc"``);
        None is ``MPCConfig()`` (planning over the problem's horizon).
      mpc_warm_start: the MPC expert warm-starts every step from its shifted plan (True)
        or plans afresh from small random controls (False; see :func:`mpc_expert`).
      mpc_policy_start: from iteration 1 on, the MPC expert warm-starts each step from the
        cheaper of its shifted plan and the learner's own plan from the state
        (:func:`shadow_rollout`).
      mpc_compare_after: with ``mpc_policy_start``, plan from both warm starts and label with the
        plan that costs less after the step's iterations, instead of choosing the warm start by
        its cost before them (:func:`shadow_rollout`).
      angle_dims: state dimensions the learner sees as ``(sin, cos)`` instead of the raw
        angle (the swing-up angles are not wrapped); ``()`` feeds it the state itself.
      observed_dims: the state dimensions the learner observes (``expert="mpc"`` only); None
        observes the whole state.
      stack: observation frames the learner's input holds, the latest last (``expert="mpc"``
        only for more than 1).
      obs_noise: std of the Gaussian noise on the learner's observations (``expert="mpc"`` only
        for more than 0); rollout ``k`` draws it from its own key.
      frame_interval: with ``stack > 1``, the learner's features are the latest frame and the
        differences of consecutive frames divided by this (finite-difference rates: with the
        task's control interval, velocities); None feeds it the frames themselves.
    """

    method: str = "dagger"
    num_samples: int = 4
    initial_state_std: float = 0.05
    capacity: int = 50_000
    beta_decay: float = 0.5
    plato_lambda: float = 1.0
    plato_policy_std: float = 0.3
    hidden_sizes: Sequence[int] = (32, 32)
    learning_rate: float = 3e-3
    sgd_steps: int = 300
    batch_size: int = 512
    ilqr_iterations: int = 100
    expert: str = "ilqr"
    mpc: mpc.MPCConfig | None = None
    angle_dims: Sequence[int] = ()
    mpc_warm_start: bool = True
    mpc_policy_start: bool = False
    mpc_compare_after: bool = False
    observed_dims: Sequence[int] | None = None
    stack: int = 1
    obs_noise: float = 0.0
    frame_interval: float | None = None


class DAggerState(NamedTuple):
    """``params``/``opt_state`` of the learner; the dataset ``obs [B, X]``, ``labels [B, U]``;
    ``filled`` (rows holding data), ``cursor`` (next row written), ``iteration``."""

    params: Any
    opt_state: Any
    obs: jax.Array
    labels: jax.Array
    filled: jax.Array
    cursor: jax.Array
    iteration: jax.Array


class DAggerMetrics(NamedTuple):
    """``policy_cost`` (the learner's deterministic cost, mean over conditions),
    ``expert_cost`` (iLQR's, the same mean), ``rollout_cost`` (of the policy that
    ran this iteration), ``loss`` (squared error on the dataset after training),
    ``dataset_size``, ``beta`` (expert probability; 1 in iteration 0, 0 for PLATO
    afterwards), ``teacher_kl`` (PLATO: ``sum_t E KL(π̂ || π_θ)`` of the teacher
    on the local model; 0 otherwise)."""

    policy_cost: jax.Array
    expert_cost: jax.Array
    rollout_cost: jax.Array
    loss: jax.Array
    dataset_size: jax.Array
    beta: jax.Array
    teacher_kl: jax.Array


class Experts(NamedTuple):
    """The iLQR experts: ``controller`` (:class:`lg.LinearGaussianController`, leading ``M``),
    ``cost [M]`` and the trajectories ``xs [M, T + 1, X]``, ``us [M, T, U]``. For the MPC
    expert ``controller`` is None and the rest is its closed loop from each condition."""

    controller: lg.LinearGaussianController
    cost: jax.Array
    xs: jax.Array
    us: jax.Array


def solve_experts(problem: ControlProblem, conditions: jax.Array, iterations: int = 100,
                  key: jax.Array | None = None) -> Experts:
    """iLQR from every condition (vmapped), with the task's exact dynamics.

    Started from small random controls (hanging down with zero controls is a
    stationary point of the swing-up costs).
    """
    solve = make_ilqr(problem.dynamics, problem.cost, problem.final_cost, ILQRConfig(max_iterations=iterations))
    key = jax.random.PRNGKey(0) if key is None else key
    us_init = 0.1 * jax.random.normal(key, (problem.horizon, problem.action_size))
    result = jax.jit(jax.vmap(lambda x0: solve(x0, us_init)))(conditions)
    controller = jax.vmap(lg.controller_from_ilqr)(result)
    return Experts(controller=controller, cost=result.cost, xs=result.xs, us=result.us)


def mpc_expert(problem: ControlProblem, config: mpc.MPCConfig | None = None, key: jax.Array | None = None,
               warm_start: bool = True) -> tuple[mpc.Controller, jax.Array]:
    """The receding-horizon iLQR expert: ``(controller, us_init [H, U])``, the cold start
    of every rollout's plan (small random controls, as :func:`solve_experts`).

    ``warm_start=False`` plans every step afresh from ``us_init`` (``initial_iterations``
    then ``iterations`` iLQR iterations), so its action is a function of the state alone;
    a warm-started plan also remembers the way it meant to go.
    """
    controller = mpc.make_ilqr_mpc(problem, mpc.MPCConfig() if config is None else config)
    key = jax.random.PRNGKey(0) if key is None else key
    us_init = 0.1 * jax.random.normal(key, (controller.horizon, problem.action_size))
    if warm_start:
        return controller, us_init

    def step(state, x, key=None):
        return controller.step(controller.init(x, us_init, key), x, key)

    return mpc.Controller(init=lambda x0, us, key=None: mpc.PlanState(us=us), step=step,
                          horizon=controller.horizon), us_init


def solve_mpc_experts(problem: ControlProblem, conditions: jax.Array, config: mpc.MPCConfig | None = None,
                      key: jax.Array | None = None, warm_start: bool = True) -> Experts:
    """The MPC expert's own closed loop of ``problem.horizon`` steps from every condition
    (vmapped); ``controller`` is None."""
    controller, us_init = mpc_expert(problem, config, key, warm_start)
    run = mpc.make_closed_loop(problem, controller, problem.horizon)
    result = jax.jit(jax.vmap(lambda x0: run(x0, us_init, jax.random.PRNGKey(0))))(conditions)
    return Experts(controller=None, cost=result.cost, xs=result.xs, us=result.us)


def policy_plan(problem: ControlProblem, policy, x: jax.Array, horizon: int, observer: Observer | None = None,
                history: jax.Array | None = None) -> jax.Array:
    """The actions ``[H, U]`` of ``policy`` run for ``horizon`` steps on the model from ``x``.

    With an ``observer`` the policy acts on its inputs, starting from ``history`` (the input at
    ``x``) and observing the model's states without noise."""
    if observer is None:
        def step(x, t):
            u = policy(x)
            return problem.dynamics(x, u, t), u

        return lax.scan(step, x, jnp.arange(horizon))[1]

    def step_observed(carry, t):
        x, h = carry
        u = policy(h)
        x_next = problem.dynamics(x, u, t)
        return (x_next, observer.push(h, x_next, t + 1)), u

    return lax.scan(step_observed, (x, history), jnp.arange(horizon))[1]


def shadow_rollout(problem: ControlProblem, controller: mpc.Controller, us_init: jax.Array, policy, x0: jax.Array,
                   beta: float | jax.Array, key: jax.Array, policy_start: bool | jax.Array = False,
                   compare_after: bool = False, observer: Observer | None = None, obs_key: jax.Array | None = None):
    """One rollout of the β-mixture of the MPC expert and ``policy(x)``, labelled by the expert.

    The expert plans from every visited state (warm-started from its own shifted plan,
    whichever action was applied); with probability ``β`` its first action drives the
    system, else the policy's. Returns ``(xs [T + 1, X], us [T, U] applied, labels [T, U])``,
    ``labels[t]`` the expert's action at ``xs[t]``. ``policy_start`` warm-starts each step
    from the policy's own plan from the state instead where that costs the model less (the
    expert then refines the way the policy goes rather than the way it meant to go itself).
    ``compare_after`` (static) plans from both warm starts and keeps the plan, and its first
    action as the label, that costs the model less after the step's iLQR iterations (twice the
    planning per step): two warm starts can be equally cheap before the iterations and lead to
    different swings after them. With an ``observer`` the policy acts on its inputs
    (:class:`Observer`, noise from ``obs_key``; ``observer.along(xs[:-1], obs_key)`` gives them
    again) while the expert plans from the states.
    """
    if observer is None:
        observer = Observer(dims=(), stack=0, noise_std=0.0, size=0)  # unused: the policy sees x

    def one_step(carry, inputs):
        x, plan, h = carry
        t, k = inputs
        seen = x if observer.stack == 0 else h
        if policy_start is not False and compare_after:  # plan from both, keep the cheaper result
            own = policy_plan(problem, policy, x, controller.horizon, *((observer, h) if observer.stack else ()))
            label, plan_shadow, info_shadow = controller.step(plan, x, None)
            label_own, plan_own, info_own = controller.step(mpc.PlanState(us=own), x, None)
            keep = jnp.logical_or(jnp.logical_not(policy_start), info_shadow.plan_cost <= info_own.plan_cost)
            label = jnp.where(keep, label, label_own)
            plan = mpc.PlanState(us=jnp.where(keep, plan_shadow.us, plan_own.us))
        else:
            if policy_start is not False:  # the cheaper of the expert's shifted plan and the policy's own plan
                own = policy_plan(problem, policy, x, controller.horizon, *((observer, h) if observer.stack else ()))
                keep = jnp.logical_or(jnp.logical_not(policy_start),
                                      mpc.rollout_cost(problem, x, plan.us) <= mpc.rollout_cost(problem, x, own))
                plan = mpc.PlanState(us=jnp.where(keep, plan.us, own))
            label, plan, _ = controller.step(plan, x, None)
        u = jnp.where(jax.random.uniform(k) < beta, label, policy(seen))
        x_next = problem.dynamics(x, u, t)
        h_next = observer.push(h, x_next, t + 1, obs_key) if observer.stack else h
        return (x_next, plan, h_next), (x, u, label)

    T = problem.horizon
    h0 = observer.first(x0, obs_key) if observer.stack else jnp.zeros((0,), x0.dtype)
    (x_last, _, _), (xs, us, labels) = lax.scan(one_step, (x0, controller.init(x0, us_init, None), h0),
                                                (jnp.arange(T), jax.random.split(key, T)))
    return jnp.concatenate([xs, x_last[None]]), us, labels


def expert_labels(controller: lg.LinearGaussianController, xs: jax.Array) -> jax.Array:
    """The expert's action ``[T, U]`` at each visited state ``xs [T, X]`` (step ``t`` at row ``t``)."""
    return jax.vmap(lambda t, x: lg.controller_mean(controller, t, x))(jnp.arange(xs.shape[0]), xs)


def local_model(problem: ControlProblem, xs: jax.Array, us: jax.Array, noise: float = 1e-6):
    """Exact first-order dynamics and second-order cost around ``(xs [T + 1, X], us [T, U])``.

    Returns ``(LinearGaussianDynamics, C, c, V_final, v_final)`` in absolute coordinates.
    """
    X = problem.state_size
    ts = jnp.arange(us.shape[0])
    z = jnp.concatenate([xs[:-1], us], -1)
    F = jax.vmap(jax.jacfwd(lambda z, t: problem.dynamics(z[:X], z[X:], t)))(z, ts)
    f = xs[1:] - jnp.einsum("txz,tz->tx", F, z)
    dyn = lg.LinearGaussianDynamics(F=F, f=f, cov=jnp.broadcast_to(noise * jnp.eye(X), (us.shape[0], X, X)))
    C, c, V, v, _ = quadratise_cost(problem, z, xs[-1])
    return dyn, C, c, V, v


def plato_teacher(problem: ControlProblem, expert_xs: jax.Array, model, mean_fn, policy_std: float,
                  lam: float | jax.Array, x0_cov: jax.Array) -> tuple[kl_lqr.AffineGaussianController, jax.Array]:
    """PLATO's teacher ``argmin E[c] + λ KL(π̂ || π_θ)`` on the model around the expert's trajectory.

    ``model`` is :func:`local_model` of the expert's trajectory ``(expert_xs, us)``; it does
    not change between iterations, so :func:`make_dagger` computes it once.
    Returns ``(teacher, KL(π̂(τ) || π_θ(τ)))`` with the learner ``N(μ_θ(x), policy_std² I)``
    linearised at the expert's states. ``λ -> 0`` gives the expert's LQR
    controller, ``λ -> ∞`` the linearised learner.
    """
    dyn, C, c, V, v = model
    U = problem.action_size
    learner = linearise_policy(mean_fn, jnp.full((U,), jnp.log(policy_std)), expert_xs[:-1])
    res = kl_lqr.solve_for_eta(jnp.asarray(lam, jnp.float32), dyn, C, c, learner, expert_xs[0], x0_cov, V, v)
    return res.controller, res.kl


def observes_less(config: DAggerConfig) -> bool:
    """Whether the learner of ``config`` sees other than the state itself."""
    return config.observed_dims is not None or config.stack != 1 or config.obs_noise != 0


def learner_observer(problem: ControlProblem, config: DAggerConfig) -> Observer:
    """The :class:`Observer` of the learner of ``config`` on ``problem``."""
    return make_observer(problem.state_size, config.observed_dims, config.stack, config.obs_noise)


def evaluation_keys(num_starts: int) -> jax.Array:
    """``[S]`` keys of the observation noise of the learner's evaluation rollouts, one a start
    (fixed, so that evaluations of different iterations see the same noise)."""
    return jax.random.split(jax.random.PRNGKey(0), num_starts)


def make_dagger(problem: ControlProblem, conditions: jax.Array, config: DAggerConfig = DAggerConfig()):
    """Builds ``(init(key) -> DAggerState, step(key, state) -> (DAggerState, DAggerMetrics), mean_fn, experts)``.

    ``mean_fn(params, inputs)`` takes the learner's input: the state, or with
    ``observed_dims`` / ``stack`` / ``obs_noise`` the :func:`learner_observer` history
    (evaluate it with :func:`observed_rollout_cost` and :func:`evaluation_keys`).

    The experts are solved here, once (jitted, vmapped over conditions); ``step``
    is jittable and does one whole iteration: rollouts, labels, aggregation, training.
    """
    if config.method not in METHODS:
        raise ValueError(f"DAggerConfig.method {config.method!r} is unknown; allowed: {', '.join(METHODS)}")
    if config.expert not in EXPERTS:
        raise ValueError(f"DAggerConfig.expert {config.expert!r} is unknown; allowed: {', '.join(EXPERTS)}")
    if config.expert == "mpc" and config.method != "dagger":
        raise ValueError(f"DAggerConfig.expert='mpc' is for method='dagger' only, got method={config.method!r}")
    if config.mpc is not None and not isinstance(config.mpc, mpc.MPCConfig):
        raise ValueError(f"DAggerConfig.mpc must be an MPCConfig or None, got {type(config.mpc).__name__}")
    conditions = jnp.asarray(conditions, jnp.float32)
    if conditions.ndim != 2 or conditions.shape[1] != problem.state_size:
        raise ValueError(f"conditions must have shape [M, {problem.state_size}] (initial states), "
                         f"got {tuple(conditions.shape)}")
    M, N, T, X, U = conditions.shape[0], config.num_samples, problem.horizon, problem.state_size, problem.action_size
    rows = M * N * T
    if config.num_samples < 1 or config.sgd_steps < 1 or config.batch_size < 1:
        raise ValueError("DAggerConfig.num_samples, sgd_steps and batch_size must be >= 1")
    if config.capacity < rows:
        raise ValueError(f"DAggerConfig.capacity={config.capacity} cannot hold one iteration's {rows} rows "
                         f"(conditions x samples x horizon = {M} x {N} x {T})")
    if not 0 <= config.beta_decay <= 1:
        raise ValueError(f"DAggerConfig.beta_decay must be in [0, 1], got {config.beta_decay}")
    for name in ("plato_lambda", "plato_policy_std", "learning_rate"):
        if not getattr(config, name) > 0:
            raise ValueError(f"DAggerConfig.{name} must be > 0, got {getattr(config, name)}")
    angle_dims = tuple(int(d) for d in config.angle_dims)
    if any(not 0 <= d < X for d in angle_dims) or len(set(angle_dims)) != len(angle_dims):
        raise ValueError(f"DAggerConfig.angle_dims={config.angle_dims!r} must be distinct state dimensions in [0, {X})")
    try:
        observer = learner_observer(problem, config)
    except ValueError as e:
        raise ValueError(f"DAggerConfig.{e}") from None
    observing = observes_less(config)
    if observing and config.expert != "mpc":
        raise ValueError("DAggerConfig.observed_dims, stack and obs_noise are for expert='mpc' only")
    D = observer.size
    # Positions in a frame of the observed angles; the learner sees each frame's angles as (sin, cos).
    frame_angles = tuple(i for i, d in enumerate(observer.dims) if d in angle_dims)
    frame_others = tuple(i for i in range(len(observer.dims)) if i not in frame_angles)

    if config.frame_interval is not None and not (config.frame_interval > 0 and config.stack > 1):
        raise ValueError(f"DAggerConfig.frame_interval={config.frame_interval!r} is invalid; allowed: None, or "
                         "> 0 with stack > 1")

    # Every check above runs before the experts are solved (the first compilation).
    if config.expert == "mpc":
        controller, us_init = mpc_expert(problem, config.mpc, warm_start=config.mpc_warm_start)
        experts = solve_mpc_experts(problem, conditions, config.mpc, warm_start=config.mpc_warm_start)
    else:
        experts = solve_experts(problem, conditions, config.ilqr_iterations)
    if config.method == "plato":  # the exact local models around the (fixed) expert trajectories
        expert_models = jax.jit(jax.vmap(lambda xs, us: local_model(problem, xs, us)))(experts.xs, experts.us)
    net = PolicyMean(tuple(config.hidden_sizes), U)
    optimiser = optax.adam(config.learning_rate)

    def frame_features(frames):  # [K, O] -> [K, F]: each frame's angles as (sin, cos)
        if not frame_angles:
            return frames
        angles = frames[:, jnp.array(frame_angles)]
        return jnp.concatenate([frames[:, jnp.array(frame_others, jnp.int32)], jnp.sin(angles), jnp.cos(angles)], -1)

    def features(inputs):
        if config.frame_interval is None:
            return frame_features(inputs.reshape(observer.stack, len(observer.dims))).reshape(-1) if frame_angles \
                else inputs
        frames = inputs.reshape(observer.stack, len(observer.dims))
        rates = (frames[1:] - frames[:-1]) / config.frame_interval
        return jnp.concatenate([frame_features(frames[-1:]).reshape(-1), rates[::-1].reshape(-1)])

    def mean_fn(params, inputs):
        return net.apply(params, features(inputs))

    def init(key) -> DAggerState:
        params = net.init(key, features(jnp.zeros((D,))))
        return DAggerState(params=params, opt_state=optimiser.init(params),
                           obs=jnp.zeros((config.capacity, D)), labels=jnp.zeros((config.capacity, U)),
                           filled=jnp.zeros((), jnp.int32), cursor=jnp.zeros((), jnp.int32),
                           iteration=jnp.zeros((), jnp.int32))

    def mixture_rollout(key, params, expert, x0, beta):
        def one_step(x, inputs):
            t, k = inputs
            u = jnp.where(jax.random.uniform(k) < beta, lg.controller_mean(expert, t, x), mean_fn(params, x))
            return problem.dynamics(x, u, t), (x, u)

        x_last, (xs, us) = lax.scan(one_step, x0, (jnp.arange(T), jax.random.split(key, T)))
        return jnp.concatenate([xs, x_last[None]]), us

    def loss_fn(params, obs, labels):
        return jnp.mean(jnp.sum(jnp.square(jax.vmap(lambda x: mean_fn(params, x))(obs) - labels), -1))

    def step(key, state: DAggerState):
        chex.assert_shape(state.obs, (config.capacity, D))
        k_x0, k_roll, k_sgd = jax.random.split(key, 3)
        x0s = conditions[:, None] + config.initial_state_std * jax.random.normal(k_x0, (M, N, X))
        first = state.iteration == 0
        beta = jnp.where(first, 1.0, config.beta_decay ** state.iteration.astype(jnp.float32))
        roll_keys = jax.random.split(k_roll, M * N).reshape(M, N, -1)
        labels = inputs = None
        if config.expert == "mpc":
            xs, us, labels = jax.vmap(lambda ks, x0s_i: jax.vmap(lambda k, x0: shadow_rollout(
                problem, controller, us_init, lambda x: mean_fn(state.params, x), x0, beta, k,
                jnp.logical_not(first) if config.mpc_policy_start else False,
                config.mpc_compare_after, observer if observing else None, jax.random.fold_in(k, 1)))(ks, x0s_i))(
                roll_keys, x0s)
            if observing:  # the learner's inputs along each rollout, with the noise it acted on
                inputs = jax.vmap(jax.vmap(lambda k, xs_n: observer.along(xs_n, jax.random.fold_in(k, 1))))(
                    roll_keys, xs[:, :, :-1])
            teacher_kl = jnp.zeros(())
        elif config.method == "dagger":
            xs, us = jax.vmap(lambda ks, e, x0s_i: jax.vmap(
                lambda k, x0: mixture_rollout(k, state.params, e, x0, beta))(ks, x0s_i))(
                roll_keys, experts.controller, x0s)
            teacher_kl = jnp.zeros(())
        else:
            x0_cov = config.initial_state_std ** 2 * jnp.eye(X) + 1e-6 * jnp.eye(X)
            teachers, kls = jax.vmap(lambda exs, model: plato_teacher(
                problem, exs, model, lambda x: mean_fn(state.params, x), config.plato_policy_std,
                config.plato_lambda, x0_cov))(experts.xs, expert_models)
            teacher_kl = jnp.mean(kls)

            def run_experts(_):
                return jax.vmap(lambda ks, e, x0s_i: jax.vmap(
                    lambda k, x0: mixture_rollout(k, state.params, e, x0, 1.0))(ks, x0s_i))(
                    roll_keys, experts.controller, x0s)

            def run_teachers(_):
                samples = jax.vmap(lambda ks, teacher, x0s_i: lg.sample_rollouts(
                    ks[0], to_linear_gaussian(teacher), problem.dynamics, x0s_i))(roll_keys, teachers, x0s)
                return samples.xs, samples.us

            # Iteration 0 runs the experts themselves (as DAgger does): there is no learner to stay near yet.
            # One branch runs (state.iteration is a scalar, not batched).
            xs, us = lax.cond(first, run_experts, run_teachers, None)
            beta = jnp.where(first, 1.0, 0.0)
        rollout_cost = jnp.mean(jax.vmap(jax.vmap(lambda xs_n, us_n: trajectory_cost(problem, xs_n, us_n)))(xs, us))
        if labels is None:
            labels = jax.vmap(lambda e, xs_i: jax.vmap(lambda x: expert_labels(e, x))(xs_i))(
                experts.controller, xs[:, :, :-1])
        # Aggregate: write this iteration's rows at the cursor (wrapping once the dataset is full).
        idx = (state.cursor + jnp.arange(rows)) % config.capacity
        obs = state.obs.at[idx].set((xs[:, :, :-1] if inputs is None else inputs).reshape(rows, D))
        all_labels = state.labels.at[idx].set(labels.reshape(rows, U))
        filled = jnp.minimum(state.filled + rows, config.capacity)

        def sgd(carry, k):
            params, opt_state = carry
            batch = jax.random.randint(k, (config.batch_size,), 0, filled)
            grads = jax.grad(loss_fn)(params, obs[batch], all_labels[batch])
            updates, opt_state = optimiser.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), None

        (params, opt_state), _ = lax.scan(sgd, (state.params, state.opt_state),
                                          jax.random.split(k_sgd, config.sgd_steps))
        valid = (jnp.arange(config.capacity) < filled).astype(jnp.float32)
        err = jnp.sum(jnp.square(jax.vmap(lambda x: mean_fn(params, x))(obs) - all_labels), -1)
        loss = jnp.sum(err * valid) / filled
        if observing:
            policy_cost = jnp.mean(jax.vmap(lambda x0, k: observed_rollout_cost(
                problem, observer, lambda h: mean_fn(params, h), x0, k))(conditions, evaluation_keys(M)))
        else:
            policy_cost = jnp.mean(jax.vmap(lambda x0: policy_rollout_cost(
                problem, lambda x: mean_fn(params, x), x0))(conditions))
        new_state = DAggerState(params=params, opt_state=opt_state, obs=obs, labels=all_labels, filled=filled,
                                cursor=(state.cursor + rows) % config.capacity, iteration=state.iteration + 1)
        metrics = DAggerMetrics(policy_cost=policy_cost, expert_cost=jnp.mean(experts.cost),
                                rollout_cost=rollout_cost, loss=loss, dataset_size=filled, beta=beta,
                                teacher_kl=teacher_kl)
        return new_state, metrics

    return init, step, mean_fn, experts
