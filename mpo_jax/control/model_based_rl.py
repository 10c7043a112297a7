"""Model-based RL on an environment task: a learned model of observations and rewards, MPPI on it.

Shape legend:
  E  envs run side by side (episodes per round);  P  planning steps per episode
  R  env steps per planning step (``action_repeat``);  H  planning horizon
  O  observation size;  A  action size;  M  transitions

The loop of seed 004's global-model recipe, on any task of :func:`mpo_jax.envs.make_env`
(``builtin:``, ``brax:``, ``dmc:``), with the reward learnt beside the dynamics:

1. ``random_rounds`` rounds of ``E`` episodes under uniform random actions;
2. fit a fresh ensemble (:mod:`mpo_jax.control.dynamics_model`) on all transitions
   so far. A transition is one planning step: the observation, the action held for
   ``R`` env steps, the observation after them and the ``R`` rewards summed. The
   model's state is ``[obs, r]`` with ``r`` fed as 0, so the member that predicts
   the state change predicts ``[obs' - obs, r]``: one network gives both;
3. run ``E`` episodes in which every planning step plans ``H`` steps ahead with
   MPPI (:func:`mpo_jax.control.mpc.make_mppi`) on the ensemble mean, cost = minus
   the predicted reward, and applies the first action for ``R`` env steps;
4. add those transitions (aggregation: the model is refitted where the planner
   goes) and go to 2.

Each round's episodes are its evaluation: their return is the task's own reward
summed over the episode (all ``E x P x R`` env steps). An episode is one jitted
program (planning and env steps fused; the model is an argument, so every round
reuses it). A task that terminates stops collecting at termination (the rest of the
episode earns nothing and adds no transitions); the model does not learn
termination, so the planner does not avoid it: DM Control tasks never terminate.

:func:`distill` then turns the planner into a policy network by DAgger: the policy acts,
MPPI on the last model plans in its shadow from every state it visits, and the policy is
refitted on all (state, planner action) pairs so far.
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable, Iterator, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax import lax

from mpo_jax.control import dynamics_model as dm
from mpo_jax.control import mpc
from mpo_jax.control.tasks import ControlProblem


@dataclasses.dataclass(frozen=True)
class ModelBasedRLConfig:
    """Settings of :func:`run` (all static).

    Attributes:
      rounds: rounds in all, the random ones included.
      random_rounds: leading rounds of uniform random actions (>= 1: the first fit needs data).
      num_envs: ``E`` episodes side by side per round.
      action_repeat: ``R`` env steps each planned action is held for.
      episode_length: env steps per episode; None = the task's own time limit.
      planner: MPPI settings (``horizon`` in planning steps, ``temperature`` in
        units of summed reward).
      model: the ensemble's settings; its ``epochs`` is a floor: a fit runs at least
        ``min_sgd_steps`` minibatch steps (an epoch of few rows is a few steps, and an
        undertrained model is one the planner exploits).
      min_sgd_steps: the floor on each fit's minibatch steps per member.
      disagreement_penalty: reward units taken off a predicted step per unit of the members'
        disagreement (:func:`model_problem`); 0 plans on the ensemble mean alone.
    """

    rounds: int = 10
    random_rounds: int = 1
    num_envs: int = 4
    action_repeat: int = 4
    episode_length: int | None = None
    planner: mpc.MPPIConfig = mpc.MPPIConfig(horizon=25, num_samples=256, temperature=0.5, noise_std=0.5,
                                             iterations=2, initial_iterations=6)
    model: dm.ModelConfig = dm.ModelConfig(ensemble_size=3, hidden_sizes=(128, 128), epochs=40)
    min_sgd_steps: int = 2000
    disagreement_penalty: float = 0.0

    def __post_init__(self):
        for name in ("rounds", "random_rounds", "num_envs", "action_repeat", "min_sgd_steps"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"ModelBasedRLConfig.{name}={value!r} is invalid; allowed: an integer >= 1")
        if self.random_rounds > self.rounds:
            raise ValueError(f"ModelBasedRLConfig.random_rounds={self.random_rounds} exceeds rounds={self.rounds}; "
                             "allowed: 1 <= random_rounds <= rounds")
        if self.episode_length is not None and (isinstance(self.episode_length, bool)
                                                or not isinstance(self.episode_length, int)
                                                or self.episode_length < self.action_repeat):
            raise ValueError(f"ModelBasedRLConfig.episode_length={self.episode_length!r} is invalid; allowed: None "
                             f"or an integer >= action_repeat ({self.action_repeat})")
        if not (isinstance(self.disagreement_penalty, (int, float)) and np.isfinite(self.disagreement_penalty)
                and self.disagreement_penalty >= 0):
            raise ValueError(f"ModelBasedRLConfig.disagreement_penalty={self.disagreement_penalty!r} is invalid; "
                             "allowed: finite and >= 0")
        if not isinstance(self.planner, mpc.MPPIConfig) or self.planner.horizon is None:
            raise ValueError("ModelBasedRLConfig.planner must be an MPPIConfig with a horizon (planning steps)")
        if not isinstance(self.model, dm.ModelConfig):
            raise ValueError(f"ModelBasedRLConfig.model must be a ModelConfig, got {type(self.model).__name__}")
        if self.model.angle_dims:
            raise ValueError("ModelBasedRLConfig.model.angle_dims must be empty: the model sees observations, "
                             "whose angles the tasks already give as (cos, sin)")


class Episodes(NamedTuple):
    """One round's episodes (host arrays).

    Attributes:
      obs, actions, next_obs, rewards: ``[M, O]``, ``[M, A]``, ``[M, O]``, ``[M]``:
        the valid planning-step transitions (rewards summed over ``R`` env steps).
      returns: ``[E]`` each episode's return (the task's reward over all its env steps).
      env_steps: env steps the round ran (``E x P x R``).
      plan_cost: ``[E]`` the model's mean plan cost per planning step (NaN for random rounds).
      labels: ``[M, A]`` the planner's action at each state (NaN for random rounds).
    """

    obs: np.ndarray
    actions: np.ndarray
    next_obs: np.ndarray
    rewards: np.ndarray
    returns: np.ndarray
    env_steps: int
    plan_cost: np.ndarray
    labels: np.ndarray


class RoundRecord(NamedTuple):
    """What :func:`run` reports after each round (``on_round``'s argument)."""

    round: int
    env_steps: int  # cumulative
    wall_s: float  # since run started (compilation included)
    returns: np.ndarray  # [E]
    transitions: int  # model data after this round
    model_loss: float  # last epoch's normalised squared error of the fit this round used (NaN: random round)
    plan_cost: float  # mean over envs (NaN: random round)
    model: dm.DynamicsModel | None = None  # the model this round planned on (None: random round)
    episodes: Episodes | None = None  # the round's transitions


def model_problem(model: dm.DynamicsModel, obs_size: int, action_size: int, low: jax.Array, high: jax.Array,
                  horizon: int, disagreement_penalty: float = 0.0) -> ControlProblem:
    """The planning problem on a fitted model: state ``[obs, r]`` (``r`` the reward of the step
    that led there), ``dynamics`` the ensemble mean fed ``[obs, 0]`` and the clipped action,
    ``cost = -r`` (running and terminal: the plan pays for its ``H`` predicted rewards, the
    first one from the state it starts in being a constant).

    ``disagreement_penalty`` ``k > 0`` plans pessimistically: ``r`` is the mean predicted reward
    minus ``k`` times the members' disagreement on the next observation (the root mean over
    observation dimensions of the members' variance, each in units of the data's std of that
    dimension's change), so plans avoid where the model does not know."""
    O = obs_size
    k = float(disagreement_penalty)

    def action(u):
        return jnp.clip(u, low, high)

    def dynamics(x, u, t):
        del t
        z = jnp.concatenate([x[:O], jnp.zeros((1,), x.dtype)])
        if k == 0.0:
            return dm.predict(model, z, action(u))
        members = dm.predict_members(model, z, action(u))
        mean = jnp.mean(members, axis=0)
        spread = jnp.sqrt(jnp.mean(jnp.var(members[:, :O], axis=0) / jnp.square(model.out_std[:O])))
        return mean.at[O].add(-k * spread)

    return ControlProblem(dynamics=dynamics, cost=lambda x, u, t: -x[O], final_cost=lambda x: -x[O],
                          x0=jnp.zeros((O + 1,), jnp.float32), horizon=horizon, state_size=O + 1,
                          action_size=action_size, action=action)


ACTORS = ("random", "plan", "policy")


def cold_plan(controller: mpc.Controller, x: jax.Array, key: jax.Array, horizon: int, action_size: int):
    """``controller.step``'s ``(u, state, info)`` for a plan made at ``x`` from zero controls:
    ``controller.init``'s cold start (``initial_iterations`` updates), then one step."""
    k_init, k_step = jax.random.split(key)
    state = controller.init(x, jnp.zeros((horizon, action_size), jnp.float32), k_init)
    return controller.step(state, x, k_step)


def make_episodes(task, config: ModelBasedRLConfig, episode_length: int, low: np.ndarray, high: np.ndarray,
                  actor: str, cold_labels: bool = False) -> Callable:
    """Builds the jitted ``episodes(model, key, policy=None) -> (obs, actions, next_obs, rewards, valid,
    returns, plan_cost, labels)`` of ``E`` envs (leading axes ``[E, P]`` on the transitions).

    ``actor``: who acts. ``"random"``: uniform random actions in the box (``model`` is
    ignored; pass None). ``"plan"``: MPPI on ``model``. ``"policy"``: the deterministic
    policy ``policy`` (a :class:`Policy`) acts while MPPI plans in its shadow from every state
    visited (warm-started from its own shifted plan, or cold: see ``cold_labels``), its actions
    the ``labels`` (DAgger's expert).
    ``labels`` are the planner's actions (equal to ``actions`` with ``"plan"``; NaN for random).
    ``cold_labels`` (``"policy"`` only): label every visited state with a plan of its own from a
    cold start (``planner.initial_iterations`` + ``planner.iterations`` updates from zero
    controls) instead of the shadow plan's warm start, which was made for a trajectory the
    policy did not follow.
    """
    if actor not in ACTORS:
        raise ValueError(f"make_episodes: actor={actor!r} is invalid; allowed: {', '.join(ACTORS)}")
    if cold_labels and actor != "policy":
        raise ValueError(f"make_episodes: cold_labels is for actor='policy', not {actor!r}")
    plans = actor != "random"
    E, R = config.num_envs, config.action_repeat
    P = episode_length // R
    H = int(config.planner.horizon)
    O, A = int(task.obs_size), int(task.action_size)
    low_j, high_j = jnp.asarray(low, jnp.float32), jnp.asarray(high, jnp.float32)

    def hold(carry, a):
        """``R`` env steps under action ``a``; the episode ends (no more reward or data) at termination."""
        def body(c, _):
            state, obs, done, total = c
            new_state, new_obs, r, terminated = task.step(state, a)
            keep = lambda new, old: jnp.where(done, old, new)  # noqa: E731
            state = jax.tree_util.tree_map(keep, new_state, state)
            obs = keep(new_obs, obs)
            total = total + jnp.where(done, 0.0, r)
            return (state, obs, done | terminated, total), None

        state, obs, done = carry
        (state, obs, done_after, total), _ = lax.scan(body, (state, obs, done, jnp.zeros((), jnp.float32)), None,
                                                      length=R)
        return (state, obs, done_after), total

    def one_env(model, key, policy):
        k_reset, k_init, k_steps = jax.random.split(key, 3)
        state, obs = task.reset(k_reset)
        obs = obs.astype(jnp.float32)
        keys = jax.random.split(k_steps, P)
        if plans:
            problem = model_problem(model, O, A, low_j, high_j, H, config.disagreement_penalty)
            controller = mpc.make_mppi(problem, config.planner)
            x0 = jnp.concatenate([obs, jnp.zeros((1,), jnp.float32)])
            plan_state = controller.init(x0, jnp.zeros((H, A), jnp.float32), k_init)
        else:
            plan_state = None

        def body(carry, k):
            state, obs, done, plan_state = carry
            if plans:
                x = jnp.concatenate([obs, jnp.zeros((1,), jnp.float32)])
                if cold_labels:  # a fresh plan at this state; nothing carried
                    u, _, info = cold_plan(controller, x, k, H, A)
                else:
                    u, plan_state, info = controller.step(plan_state, x, k)
                label = jnp.clip(u, low_j, high_j)
                a = policy_action(policy, obs, low_j, high_j) if actor == "policy" else label
                cost = info.plan_cost
            else:
                a = jax.random.uniform(k, (A,), jnp.float32, low_j, high_j)
                label = jnp.full((A,), jnp.nan, jnp.float32)
                cost = jnp.asarray(jnp.nan, jnp.float32)
            (state, next_obs, done_after), total = hold((state, obs, done), a)
            out = (obs, a, next_obs.astype(jnp.float32), total, ~done, cost, label)
            return (state, next_obs.astype(jnp.float32), done_after, plan_state), out

        _, (obs_t, a_t, next_t, r_t, valid, costs, labels) = lax.scan(
            body, (state, obs, jnp.array(False), plan_state), keys)
        return obs_t, a_t, next_t, r_t, valid, jnp.sum(r_t), jnp.mean(costs), labels

    @jax.jit
    def episodes(model, key, policy=None):
        return jax.vmap(one_env, in_axes=(None, 0, None))(model, jax.random.split(key, E), policy)

    return episodes


def _collect(episodes_fn, model, key, config: ModelBasedRLConfig, P: int, policy=None) -> Episodes:
    obs, a, nxt, r, valid, returns, cost, labels = jax.device_get(episodes_fn(model, key, policy))
    v = np.asarray(valid, bool).reshape(-1)
    flat = lambda x: np.asarray(x).reshape((-1,) + x.shape[2:])[v]  # noqa: E731
    rewards = np.asarray(r, np.float32)
    if not (np.all(np.isfinite(rewards)) and np.all(np.isfinite(obs)) and np.all(np.isfinite(nxt))):
        raise FloatingPointError("model-based RL: the task returned a non-finite observation or reward")
    return Episodes(obs=flat(obs), actions=flat(a), next_obs=flat(nxt), rewards=flat(rewards),
                    returns=np.asarray(returns, np.float64), env_steps=config.num_envs * P * config.action_repeat,
                    plan_cost=np.asarray(cost, np.float64), labels=flat(labels))


def fit_epochs(config: dm.ModelConfig, rows: int, min_sgd_steps: int) -> int:
    """The epochs of a fit on ``rows`` transitions: ``config.epochs``, or more where that is
    fewer than ``min_sgd_steps`` minibatch steps (:func:`dm.fit` pads the rows to a power of
    two, at least one batch, and makes an epoch of ``padded rows / batch_size`` steps)."""
    padded = dm.padded_rows(rows, config.batch_size)
    batches = padded // config.batch_size
    return max(config.epochs, -(-min_sgd_steps // batches))


def fit_model(key: jax.Array, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray, rewards: np.ndarray,
              config: dm.ModelConfig) -> tuple[dm.DynamicsModel, dm.FitInfo]:
    """Fits the ensemble on the augmented states ``[obs, 0] -> [next_obs, reward]``."""
    zeros = np.zeros((obs.shape[0], 1), np.float32)
    xs = np.concatenate([obs, zeros], axis=1)
    next_xs = np.concatenate([next_obs, rewards.reshape(-1, 1)], axis=1)
    return dm.fit(key, xs, actions, next_xs, config)


def run(task_name: str, config: ModelBasedRLConfig = ModelBasedRLConfig(), seed: int = 0,
        on_round: Callable[[RoundRecord], None] | None = None, **task_kwargs) -> list[RoundRecord]:
    """Runs ``config.rounds`` rounds on ``task_name`` (a :func:`mpo_jax.envs.make_env` name).

    Returns one :class:`RoundRecord` per round (also passed to ``on_round`` as it ends).

    Raises:
      ValueError: a bad config, an unknown or discrete task, or an episode shorter than
        ``action_repeat`` (before anything compiles).
      FloatingPointError: a non-finite observation, reward or model loss.
    """
    records = []
    for record in iterate(task_name, config, seed, **task_kwargs):
        records.append(record)
        if on_round is not None:
            on_round(record)
    return records


def _task(task_name: str, config: ModelBasedRLConfig, task_kwargs: dict):
    """``(task, episode_length, P, low, high)`` of ``task_name``, checked: a continuous-action task
    whose episode holds at least one planning step."""
    from mpo_jax.envs import make_env

    if not isinstance(config, ModelBasedRLConfig):
        raise ValueError(f"config must be a ModelBasedRLConfig, got {type(config).__name__}")
    env = make_env(task_name, 1, **task_kwargs)
    if env.spec.discrete:
        raise ValueError(f"model-based RL plans continuous actions; {task_name} is discrete")
    episode_length = config.episode_length or int(env.task.default_episode_length)
    P = episode_length // config.action_repeat
    if P < 1:
        raise ValueError(f"episode_length {episode_length} is shorter than action_repeat {config.action_repeat}")
    return env.task, episode_length, P, env.spec.action_low, env.spec.action_high


def iterate(task_name: str, config: ModelBasedRLConfig = ModelBasedRLConfig(), seed: int = 0,
            **task_kwargs) -> Iterator[RoundRecord]:
    """:func:`run` as a generator: yields each round's :class:`RoundRecord` as it ends (the
    checks run at the first ``next``, before anything compiles)."""
    task, episode_length, P, low, high = _task(task_name, config, task_kwargs)
    random_episodes = make_episodes(task, config, episode_length, low, high, "random")
    planned_episodes = make_episodes(task, config, episode_length, low, high, "plan")

    start = time.perf_counter()
    key = jax.random.PRNGKey(seed)
    data: list[Episodes] = []
    env_steps = 0
    for i in range(config.rounds):
        key, k_fit, k_run = jax.random.split(key, 3)
        if i < config.random_rounds:
            episodes, loss = _collect(random_episodes, None, k_run, config, P), float("nan")
        else:
            cat = lambda f: np.concatenate([getattr(d, f) for d in data])  # noqa: E731
            obs = cat("obs")
            model_config = dataclasses.replace(
                config.model, epochs=fit_epochs(config.model, obs.shape[0], config.min_sgd_steps))
            model, info = fit_model(k_fit, obs, cat("actions"), cat("next_obs"), cat("rewards"), model_config)
            loss = float(info.losses[-1])
            if not np.isfinite(loss):
                raise FloatingPointError(f"model-based RL: the model's fit loss is {loss} in round {i}")
            episodes = _collect(planned_episodes, model, k_run, config, P)
        data.append(episodes)
        env_steps += episodes.env_steps
        record = RoundRecord(round=i, env_steps=env_steps, wall_s=time.perf_counter() - start,
                             returns=episodes.returns, transitions=sum(d.obs.shape[0] for d in data),
                             model_loss=loss, plan_cost=float(np.mean(episodes.plan_cost)),
                             model=model if i >= config.random_rounds else None, episodes=episodes)
        yield record


# --- Distillation: a policy trained by DAgger on the planner's actions ---------------------------------


class Policy(NamedTuple):
    """A deterministic MLP policy on observations (a pytree: pass it through ``jax.jit``).

    Attributes:
      params: ``[(W [in, out], b [out]), ...]``: ``tanh`` hidden layers, then a ``tanh`` output
        mapped onto the action box.
      obs_mean, obs_std: ``[O]`` input normalisation (from the data it was fitted on).
    """

    params: list
    obs_mean: jax.Array
    obs_std: jax.Array


def policy_action(policy: Policy, obs: jax.Array, low: jax.Array, high: jax.Array) -> jax.Array:
    """``a [A]`` of ``obs [O]``, inside ``[low, high]``."""
    h = (obs - policy.obs_mean) / policy.obs_std
    for W, b in policy.params[:-1]:
        h = jnp.tanh(h @ W + b)
    W, b = policy.params[-1]
    return low + (high - low) * (jnp.tanh(h @ W + b) + 1.0) / 2.0


@dataclasses.dataclass(frozen=True)
class DistillConfig:
    """Settings of :func:`distill` (all static).

    Attributes:
      iterations: DAgger iterations; each fits the policy on the labels so far, then runs
        ``episodes`` episodes with the policy acting and the planner labelling the states it visits.
      episodes: the policy's episodes per iteration (0: the run's ``num_envs``); each adds one label
        per planning step it visits.
      label_window: fit on the newest ``label_window`` labels only (0: all of them). Labels of
        earlier rounds came from earlier models, which planned otherwise.
      cold_labels: the planner labels each state the policy visits with a plan from a cold start
        (``make_episodes``' ``cold_labels``; ~``1 + initial_iterations / iterations`` times the
        planning per label) instead of its warm-started shadow plan, whose labels depend on the
        path to the state (benchmarks/RESULTS.md, "Why: the shadow plan's warm start").
      warm_start: each fit after the first starts from the previous iteration's policy (its
        weights and its input normalisation; a fresh Adam state) instead of a fresh initialisation,
        so that one iteration's policy differs from the last by what the new labels ask for.
      hidden_sizes: the policy's hidden layers.
      sgd_steps: Adam steps of each fit (minibatches drawn with replacement).
      batch_size: rows per minibatch.
      learning_rate: Adam's step size.
    """

    iterations: int = 4
    episodes: int = 0
    label_window: int = 0
    cold_labels: bool = True
    warm_start: bool = False
    hidden_sizes: tuple[int, ...] = (64, 64)
    sgd_steps: int = 2000
    batch_size: int = 256
    learning_rate: float = 1e-3

    def __post_init__(self):
        for name in ("iterations", "sgd_steps", "batch_size"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"DistillConfig.{name}={value!r} is invalid; allowed: an integer >= 1")
        for name in ("episodes", "label_window"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"DistillConfig.{name}={value!r} is invalid; allowed: an integer >= 0 (0: default)")
        for name in ("cold_labels", "warm_start"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"DistillConfig.{name}={getattr(self, name)!r} is invalid; allowed: True or False")
        if not all(isinstance(h, int) and not isinstance(h, bool) and h >= 1 for h in self.hidden_sizes):
            raise ValueError(f"DistillConfig.hidden_sizes={self.hidden_sizes!r} is invalid; allowed: integers >= 1")
        if not (np.isfinite(self.learning_rate) and self.learning_rate > 0):
            raise ValueError(f"DistillConfig.learning_rate={self.learning_rate!r} is invalid; allowed: finite and > 0")


class DistillRecord(NamedTuple):
    """One DAgger iteration of :func:`distill`."""

    iteration: int
    returns: np.ndarray  # [E] the policy's episodes (the task's reward over each)
    env_steps: int  # env steps of the policy's episodes so far
    wall_s: float  # since distill started
    labels: int  # rows the policy was fitted on
    fit_loss: float  # the fit's last minibatch loss (squared action error)
    label_error: float  # mean squared distance between the policy's and the planner's actions on its own states
    policy: Policy


_POLICY_FITS: dict = {}


def _policy_fit(config: DistillConfig, rows: int):
    """The jitted fit of ``rows`` (padded) rows, compiled once per padded size and config."""
    cache_key = (config, rows)
    if cache_key not in _POLICY_FITS:
        optimiser = optax.adam(config.learning_rate)

        @jax.jit
        def fit(params, key, count, x, y, mean, std, low, high):
            def loss(p, xb, yb):
                policy = Policy(p, mean, std)
                pred = jax.vmap(lambda o: policy_action(policy, o, low, high))(xb)
                return jnp.mean(jnp.square(pred - yb))

            def body(carry, k):
                p, opt_state = carry
                idx = jax.random.randint(k, (config.batch_size,), 0, count)
                value, grads = jax.value_and_grad(loss)(p, x[idx], y[idx])
                updates, opt_state = optimiser.update(grads, opt_state, p)
                return (optax.apply_updates(p, updates), opt_state), value

            (params, _), losses = lax.scan(body, (params, optimiser.init(params)),
                                           jax.random.split(key, config.sgd_steps))
            return params, losses

        _POLICY_FITS[cache_key] = fit
    return _POLICY_FITS[cache_key]


def fit_policy(key: jax.Array, obs: np.ndarray, labels: np.ndarray, low: np.ndarray, high: np.ndarray,
               config: DistillConfig = DistillConfig(), init: Policy | None = None,
               return_losses: bool = False):
    """Fits a :class:`Policy` to ``labels [M, A]`` at ``obs [M, O]`` (squared error); returns it
    and the last minibatch loss (with ``return_losses``, every minibatch's loss ``[sgd_steps]``).

    ``init``: start from this policy (its weights and input normalisation) instead of a fresh
    one; its layer sizes must be ``config.hidden_sizes`` between ``O`` and ``A``.
    """
    obs, labels = np.asarray(obs, np.float32), np.asarray(labels, np.float32)
    M, O = obs.shape
    A = labels.shape[1]
    rows = dm.padded_rows(M, config.batch_size)
    x = np.zeros((rows, O), np.float32)
    y = np.zeros((rows, A), np.float32)
    x[:M], y[:M] = obs, labels
    sizes = [O, *config.hidden_sizes, A]
    k_init, k_fit = jax.random.split(key)
    if init is None:
        mean, std = jnp.asarray(obs.mean(axis=0)), jnp.asarray(obs.std(axis=0) + 1e-6)
        params = [(jax.random.normal(k, (n_in, n_out), jnp.float32) * jnp.sqrt(1.0 / n_in), jnp.zeros((n_out,)))
                  for k, (n_in, n_out) in zip(jax.random.split(k_init, len(sizes) - 1), zip(sizes[:-1], sizes[1:]))]
    else:
        have = [int(w.shape[0]) for w, _ in init.params] + [int(init.params[-1][0].shape[1])]
        if have != sizes:
            raise ValueError(f"fit_policy: init has layer sizes {have}; allowed: {sizes} (obs, hidden_sizes, actions)")
        mean, std, params = init.obs_mean, init.obs_std, init.params
    fit = _policy_fit(config, rows)
    params, losses = fit(params, k_fit, jnp.asarray(M, jnp.int32), jnp.asarray(x), jnp.asarray(y), mean, std,
                         jnp.asarray(low, jnp.float32), jnp.asarray(high, jnp.float32))
    policy = Policy(params, mean, std)
    return (policy, np.asarray(losses)) if return_losses else (policy, float(losses[-1]))


def distill(task_name: str, config: ModelBasedRLConfig, distill_config: DistillConfig, model: dm.DynamicsModel,
            data: list[Episodes], seed: int = 0, **task_kwargs) -> Iterator[DistillRecord]:
    """DAgger with the planner as the expert: a policy that acts with one network call.

    Starts from the planner's own transitions in ``data`` (the rounds that planned: their states
    and the actions the planner took), then for ``distill_config.iterations`` iterations fits a
    :class:`Policy` (a fresh one; with ``warm_start`` the last one refitted) on every (state, planner
    action) so far (the newest
    ``distill_config.label_window`` where set), runs ``distill_config.episodes`` (default
    ``config.num_envs``) episodes with the policy acting while MPPI on ``model`` (the last
    round's) labels every state visited (from a cold start, or with ``cold_labels=False`` from
    its warm-started shadow plan), and adds those states with the planner's actions. The learner sees
    the observation; the planner the same observation through its model.

    Yields a :class:`DistillRecord` per iteration.
    """
    if not isinstance(distill_config, DistillConfig):
        raise ValueError(f"distill_config must be a DistillConfig, got {type(distill_config).__name__}")
    labelled = [(d.obs, d.labels) for d in data if d.labels.size and np.all(np.isfinite(d.labels))]
    if not labelled:
        raise ValueError("distill needs at least one round that planned (labels from the planner)")
    task, episode_length, P, low, high = _task(task_name, config, task_kwargs)
    if distill_config.episodes:
        config = dataclasses.replace(config, num_envs=distill_config.episodes)
    policy_episodes = make_episodes(task, config, episode_length, low, high, "policy",
                                    cold_labels=distill_config.cold_labels)
    start = time.perf_counter()
    key = jax.random.PRNGKey(seed)
    env_steps = 0
    policy = None
    for i in range(distill_config.iterations):
        key, k_fit, k_run = jax.random.split(key, 3)
        obs = np.concatenate([o for o, _ in labelled])
        labels = np.concatenate([y for _, y in labelled])
        if distill_config.label_window:
            obs, labels = obs[-distill_config.label_window:], labels[-distill_config.label_window:]
        policy, fit_loss = fit_policy(k_fit, obs, labels, low, high, distill_config,
                                      init=policy if distill_config.warm_start else None)
        if not np.isfinite(fit_loss):
            raise FloatingPointError(f"distill: the policy's fit loss is {fit_loss} in iteration {i}")
        episodes = _collect(policy_episodes, model, k_run, config, P, policy)
        env_steps += episodes.env_steps
        error = float(np.mean(np.square(episodes.actions - episodes.labels)))
        labelled.append((episodes.obs, episodes.labels))
        yield DistillRecord(iteration=i, returns=episodes.returns, env_steps=env_steps,
                            wall_s=time.perf_counter() - start, labels=obs.shape[0], fit_loss=fit_loss,
                            label_error=error, policy=policy)
