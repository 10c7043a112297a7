"""``mpo-jax control``: trajectory optimisation runs (iLQR, LQR with fitted local models,
guided policy search, DAgger and PLATO with iLQR experts, DAgger with an MPC expert) and receding-horizon control
(iLQR-MPC, MPPI), iLQR-MPC on a learned dynamics model (mbmpc), and model-based RL on any
environment task (mbrl).

A run directory holds ``config.json``, ``metrics.jsonl`` (one record per
iteration: ``control/cost`` and the method's own diagnostics), ``cost_curve.png``
and ``summary.json``, like a training run. ``env_steps`` counts real environment
transitions sampled (LQR-FLM: iterations x rollouts x horizon; GPS: iterations x
conditions x rollouts x horizon); iLQR plans through the known model and samples
none, so there it counts iterations. GPS's ``control/cost`` is its global policy's
(the mean over conditions of the deterministic policy's total cost), its local
controllers' is ``control/local_cost``; so is DAgger's and PLATO's learner's (the
experts' is ``control/expert_cost``), and their ``env_steps`` count iterations x
conditions x rollouts x horizon as GPS's do.
``--expert mpc`` gives DAgger the receding-horizon iLQR expert of
:mod:`mpo_jax.control.dagger` (``--plan-horizon``, ``--plan-iterations``, ``--plan-restarts``,
``--cold-plans``, ``--policy-start``, ``--compare-plans``); ``--observe positions``, ``--stack K``,
``--frame-rates`` and ``--obs-noise STD`` change what its learner sees (the expert plans on the state,
and the learner's evaluation rollouts observe as its training rollouts did); ``--keep best`` reports the iteration whose worst cost
ratio to the expert over the conditions and 8 validation starts is lowest. A DAgger summary also
holds the learner's and the expert's costs from 8 fresh starts drawn around x0 as the conditions
are, and ``expert_labels``, the labels trained on.

``mpc`` and ``mppi`` (:mod:`mpo_jax.control.mpc`) run the closed loop instead: every
control step plans ``--horizon`` steps ahead from the current state and applies the
first action; ``--iterations`` is the number of control steps, each one record
(``control/cost`` that step's running cost, mean over the ``conditions`` starts run
as one vmapped batch; ``env_steps`` the transitions so far, steps x starts). The
summary holds the closed loop's total cost, the builtin task's return (its own
reward summed along the closed loop; ``mjx:`` tasks have none) and the control
steps per second of the compiled batch (compilation timed apart).

``mbmpc`` (:mod:`mpo_jax.control.model_based_mpc`) fits an ensemble dynamics model to
``--samples`` random-control rollouts on the task, then for ``--iterations`` rounds
runs iLQR-MPC planning ``--horizon`` steps on the model against the task from
``--conditions`` starts and refits on all transitions so far; one record per round
(``control/cost`` the mean total cost of the round's closed loops, ``env_steps`` the
transitions the model was fitted on plus the round's own).

``mbrl`` (:mod:`mpo_jax.control.model_based_rl`) runs on any ``--env`` of ``mpo-jax
list-envs`` with continuous actions (``dmc:CartpoleSwingup``, ``brax:...``, ``builtin:...``):
for ``--iterations`` rounds, ``--conditions`` episodes side by side, the first round at
random and every later one planning ``--plan-horizon`` steps of ``--action-repeat`` env steps
with MPPI (``--samples`` plans an update) on an ensemble model of observations and rewards
refitted to all transitions so far. One record per round: ``eval/return_mean`` (and min / max)
of the round's episodes, ``control/cost`` its negative, ``env_steps`` so far and
``train/wall_s``, the model's ``control/model_loss`` and ``control/plan_cost`` once it plans.
``--distill N`` then runs N DAgger iterations (:func:`mpo_jax.control.model_based_rl.distill`):
a policy network fitted to the planner's actions on the last two planned rounds' states acts,
MPPI on the last round's model labels the states it visits (each with a plan from a cold start),
and the policy is refitted on all labels. Records ``--iterations + 1`` on are those iterations:
``eval/policy_return_mean`` (min, max) of the policy's episodes, ``control/cost`` its negative,
``control/distill_labels``, ``_fit_loss`` and ``_label_error`` (the policy's squared distance to
the planner's actions on its own states).
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from pathlib import Path
from typing import Any

from mpo_jax.runs.errors import EXIT_NAN, EXIT_OK, UsageError
from mpo_jax.runs.metrics import MetricsWriter, first_non_finite
from mpo_jax.runs.run_dir import RunPaths, check_new_run_dir, claim_run_dir, default_run_dir, versions, write_json

METHODS = ("ilqr", "lqr-flm", "gps", "dagger", "plato", "mpc", "mppi", "mbmpc", "mbrl")
ENV_METHODS = ("mbrl",)  # methods on an environment task of mpo_jax.envs (any make_env name), not a control problem
DISTILL_ROUNDS = 2  # mbrl --distill: the planned rounds whose (state, planner action) pairs start the distillation
FRESH_STARTS = 8  # dagger: starts besides the conditions its summary compares learner and expert on
VALIDATION_STARTS = 8  # dagger --keep best: starts (neither conditions nor fresh) the kept iteration is chosen on
KEEPS = ("last", "best")
SAMPLED = ("lqr-flm", "gps")  # methods that fit dynamics to rollouts
RECEDING = ("mpc", "mppi")  # closed-loop receding-horizon control
# --env name -> (module of mpo_jax.control, problem constructor). ``mjx:`` problems
# step a small MuJoCo MJX model (``mpo_jax.control.mjx_tasks``; compiling them takes
# tens of seconds on a CPU).
TASKS = {
    "builtin:pendulum": ("tasks", "pendulum_swingup"),
    "builtin:cartpole_swingup": ("tasks", "cartpole_swingup"),
    "builtin:point_mass": ("tasks", "point_mass"),
    "mjx:pendulum": ("mjx_tasks", "pendulum_swingup"),
    "mjx:cartpole_swingup": ("mjx_tasks", "cartpole_swingup"),
}
# dagger --observe positions: the state dimensions that are positions (no velocities).
POSITION_DIMS = {"builtin:pendulum": (0,), "builtin:cartpole_swingup": (0, 1), "builtin:point_mass": (0, 1),
                 "mjx:pendulum": (0,), "mjx:cartpole_swingup": (0, 1)}
OBSERVES = ("state", "positions")
# dagger --frame-rates: the control interval (s) of each task's default construction.
CONTROL_INTERVALS = {"builtin:pendulum": 0.05, "builtin:cartpole_swingup": 0.05, "builtin:point_mass": 0.05,
                     "mjx:pendulum": 0.05, "mjx:cartpole_swingup": 0.05}
# mbmpc: the state dimensions its model sees as (sin, cos).
ANGLE_DIMS = {"builtin:pendulum": (0,), "builtin:cartpole_swingup": (1,), "mjx:pendulum": (0,),
              "mjx:cartpole_swingup": (1,)}


@dataclasses.dataclass(frozen=True)
class ControlRunConfig:
    method: str = "ilqr"
    env: str = "builtin:pendulum"
    iterations: int = 50
    horizon: int = 100
    seed: int = 0
    epsilon: float = 1.0  # lqr-flm, gps: KL bound per iteration (gps: of each local controller to the policy)
    # lqr-flm, gps, dagger, plato: rollouts per iteration (per condition but for lqr-flm); mbmpc: random
    # rollouts before the first fit; None = the method's library default (LQRFLMConfig 8, GPSConfig 5,
    # DAggerConfig 4, ModelBasedMPCConfig 16), resolved in __post_init__.
    num_samples: int | None = None
    adapt_epsilon: bool = True  # lqr-flm: adapt the bound from predicted vs actual improvement
    action_std: float = 0.3  # lqr-flm, gps: std of the initial (local) controller
    # gps, dagger, plato: initial states the one policy is trained from (x0 and draws around it); mpc, mppi:
    # starts run as one vmapped batch; mbmpc: closed-loop starts per round. None = 4 (mpc, mppi: 1),
    # resolved in __post_init__.
    conditions: int | None = None
    condition_spread: float = 0.3  # gps, dagger, plato, mpc, mppi, mbmpc: std of those draws around the task's x0
    # dagger: "ilqr" (one iLQR controller per condition) or "mpc" (receding-horizon iLQR labelling every
    # visited state); plan_horizon / plan_iterations: that MPC's horizon (None = --horizon) and iLQR
    # iterations a step; warm_start: whether it warm-starts from its shifted plan.
    expert: str = "ilqr"
    plan_horizon: int | None = None
    plan_iterations: int = 2
    warm_start: bool = True
    policy_start: bool = False  # dagger --expert mpc: see DAggerConfig.mpc_policy_start
    compare_plans: bool = False  # dagger --expert mpc --policy-start: see DAggerConfig.mpc_compare_after
    # mpc, dagger --expert mpc: cold iLQR plans per control step besides the warm-started one (MPCConfig.restarts)
    plan_restarts: int = 0
    # dagger: the policy the summary reports: the last iteration's, or ("best") the iteration's whose worst
    # cost ratio to the expert over the conditions and VALIDATION_STARTS more starts is lowest.
    keep: str = "last"
    angle_inputs: bool = False  # dagger, plato: the learner sees (sin, cos) of the task's angles
    # dagger --expert mpc: what the learner observes ("state" or "positions"), observation frames stacked into
    # its input, and the std of the noise on them; the expert plans on the state.
    observe: str = "state"
    stack: int = 1
    obs_noise: float = 0.0
    frame_rates: bool = False  # dagger --stack K > 1: the learner sees the latest frame and finite-difference rates
    hidden_sizes: tuple[int, ...] = (32, 32)  # dagger, plato: the learner's hidden layers
    sgd_steps: int = 300  # dagger, plato: Adam steps per iteration
    beta_decay: float = 0.5  # dagger: the expert's probability in iteration k is beta_decay^k
    initial_state_std: float = 0.05  # dagger, plato: std of each rollout's start around its condition
    action_repeat: int = 8  # mbrl: env steps each planned action is held for
    # mbrl: DAgger iterations after the rounds distilling the planner into a policy (model_based_rl.distill)
    distill: int = 0

    def __post_init__(self):
        if self.method not in METHODS:
            raise UsageError(f"unknown method {self.method!r}; allowed: {', '.join(METHODS)}")
        if self.method in ENV_METHODS:
            from mpo_jax.envs import check_task

            if "," in self.env:
                raise UsageError(f"--method {self.method} runs one task, got {self.env!r}")
            try:
                check_task(self.env)
            except ValueError as e:
                raise UsageError(str(e)) from None
            from mpo_jax.envs.builtin import BUILTIN_TASKS

            name = self.env.split(":", 1)[1] if self.env.startswith("builtin:") else None
            if name in BUILTIN_TASKS and getattr(BUILTIN_TASKS[name], "discrete", False):
                raise UsageError(f"model-based RL plans continuous actions; {self.env} is discrete")
        elif self.env not in TASKS:
            raise UsageError(f"control task {self.env!r} is not available; allowed: {', '.join(TASKS)}"
                             f" (--method mbrl: any task of mpo-jax list-envs)")
        if self.num_samples is None:
            object.__setattr__(self, "num_samples", default_num_samples(self.method))
        if self.conditions is None:
            object.__setattr__(self, "conditions", 1 if self.method in RECEDING else 4)
        for name in ("iterations", "horizon", "num_samples", "conditions"):
            if getattr(self, name) < 1:
                raise UsageError(f"{name}={getattr(self, name)} is invalid; allowed: >= 1")
        if self.method in SAMPLED and self.num_samples < 2:
            raise UsageError(f"num_samples must be >= 2 for {self.method} (the dynamics fit needs several rollouts)")
        for name in ("epsilon", "action_std", "condition_spread"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise UsageError(f"{name}={value!r} is invalid; allowed: finite and > 0")
        if not 0 <= self.seed < 2**32:
            raise UsageError(f"seed={self.seed} is invalid; allowed: 0 to {2**32 - 1}")
        if self.method in SAMPLED:
            from mpo_jax.control.lqr_flm import LQRFLMConfig

            components = LQRFLMConfig().num_components
            if self.num_samples * self.horizon < components:
                raise UsageError(f"samples x horizon = {self.num_samples} x {self.horizon} transitions are fewer than "
                                 f"the {components} mixture components of {self.method}'s dynamics prior; allowed: "
                                 f"samples x horizon >= {components}")
        if self.expert not in ("ilqr", "mpc"):
            raise UsageError(f"unknown expert {self.expert!r}; allowed: ilqr, mpc")
        if self.expert == "mpc" and self.method != "dagger":
            raise UsageError(f"--expert mpc is for --method dagger only, got --method {self.method}")
        if self.keep not in KEEPS:
            raise UsageError(f"keep={self.keep!r} is invalid; allowed: {', '.join(KEEPS)}")
        if isinstance(self.plan_restarts, bool) or not isinstance(self.plan_restarts, int) or self.plan_restarts < 0:
            raise UsageError(f"plan_restarts={self.plan_restarts!r} is invalid; allowed: an integer >= 0")
        if self.plan_restarts and not (self.method == "mpc" or self.expert == "mpc"):
            raise UsageError("--plan-restarts is for --method mpc and --method dagger --expert mpc only")
        if self.observe not in OBSERVES:
            raise UsageError(f"observe={self.observe!r} is invalid; allowed: {', '.join(OBSERVES)}")
        if isinstance(self.stack, bool) or not isinstance(self.stack, int) or self.stack < 1:
            raise UsageError(f"stack={self.stack!r} is invalid; allowed: an integer >= 1")
        if not (isinstance(self.obs_noise, (int, float)) and math.isfinite(self.obs_noise) and self.obs_noise >= 0):
            raise UsageError(f"obs_noise={self.obs_noise!r} is invalid; allowed: finite and >= 0")
        if (self.observe != "state" or self.stack != 1 or self.obs_noise != 0) and not (
                self.method == "dagger" and self.expert == "mpc"):
            raise UsageError("--observe, --stack and --obs-noise are for --method dagger --expert mpc only")
        if self.frame_rates and self.stack < 2:
            raise UsageError("--frame-rates needs --stack 2 or more (it differences consecutive frames)")
        if self.compare_plans and not (self.expert == "mpc" and self.policy_start):
            raise UsageError("--compare-plans needs --expert mpc and --policy-start (it compares the two warm starts)")
        if self.method in ("dagger", "plato"):
            try:
                dagger_config(self)
            except ValueError as e:
                raise UsageError(str(e)) from None
        if self.method in RECEDING:
            try:
                planner_config(self)
            except ValueError as e:
                raise UsageError(str(e)) from None
        if self.method == "mbmpc":
            try:
                model_based_config(self)
            except ValueError as e:
                raise UsageError(str(e)) from None
        if self.method == "mbrl":
            try:
                mbrl = model_based_rl_config(self)
            except ValueError as e:
                raise UsageError(str(e)) from None
            if isinstance(self.distill, bool) or not isinstance(self.distill, int) or self.distill < 0:
                raise UsageError(f"distill={self.distill!r} is invalid; allowed: an integer >= 0")
            if self.distill and mbrl.rounds <= mbrl.random_rounds:
                raise UsageError(f"--distill needs a round that plans: --iterations {self.iterations} rounds are "
                                 f"all random-action rounds ({mbrl.random_rounds}); allowed: --iterations >= "
                                 f"{mbrl.random_rounds + 1}")
        elif self.distill:
            raise UsageError("--distill is for --method mbrl only")


def default_num_samples(method: str) -> int:
    """The rollouts per iteration that ``method``'s own config class defaults to (the CLI's
    default, so ``mpo-jax control`` and the library agree); ilqr samples nothing (1)."""
    if method == "lqr-flm":
        from mpo_jax.control.lqr_flm import LQRFLMConfig

        return LQRFLMConfig().num_samples
    if method == "gps":
        from mpo_jax.control.gps import GPSConfig

        return GPSConfig().num_samples
    if method in ("dagger", "plato"):
        from mpo_jax.control.dagger import DAggerConfig

        return DAggerConfig().num_samples
    if method == "mppi":
        from mpo_jax.control.mpc import MPPIConfig

        return MPPIConfig().num_samples
    if method == "mbmpc":
        from mpo_jax.control.model_based_mpc import ModelBasedMPCConfig

        return ModelBasedMPCConfig().random_rollouts
    if method == "mbrl":
        from mpo_jax.control.model_based_rl import ModelBasedRLConfig

        return ModelBasedRLConfig().planner.num_samples
    return 1


def model_based_config(config: ControlRunConfig):
    """The :class:`mpo_jax.control.model_based_mpc.ModelBasedMPCConfig` of an ``mbmpc`` run: its
    library defaults but for the rounds (``--iterations``), random rollouts (``--samples``),
    starts (``--conditions``), their spread, the planning horizon and the task's angles."""
    from mpo_jax.control import dynamics_model, model_based_mpc, mpc

    return model_based_mpc.ModelBasedMPCConfig(
        rounds=config.iterations, random_rollouts=config.num_samples, starts=config.conditions,
        initial_state_std=config.condition_spread, mpc=mpc.MPCConfig(horizon=config.horizon),
        model=dynamics_model.ModelConfig(angle_dims=ANGLE_DIMS.get(config.env, ())))


def model_based_rl_config(config: ControlRunConfig):
    """The :class:`mpo_jax.control.model_based_rl.ModelBasedRLConfig` of an ``mbrl`` run: its library
    defaults but for the rounds (``--iterations``), episodes per round (``--conditions``), action
    repeat, MPPI samples (``--samples``) and planning horizon (``--plan-horizon``)."""
    from mpo_jax.control import model_based_rl

    default = model_based_rl.ModelBasedRLConfig()
    planner = dataclasses.replace(default.planner, num_samples=config.num_samples,
                                  horizon=config.plan_horizon or default.planner.horizon)
    return dataclasses.replace(default, rounds=config.iterations, num_envs=config.conditions,
                               action_repeat=config.action_repeat, planner=planner)


def _mbrl_records(config: ControlRunConfig):
    import numpy as np

    from mpo_jax.control import model_based_rl

    run_config = model_based_rl_config(config)
    last, planned, policy_returns = None, [], None
    try:
        for r in model_based_rl.iterate(config.env, run_config, seed=config.seed):
            last = r
            if r.model is not None:
                planned = (planned + [r.episodes])[-DISTILL_ROUNDS:]
            mean = float(np.mean(r.returns))
            record = {"env_steps": r.env_steps, "iteration": r.round + 1, "control/cost": -mean,
                      "eval/return_mean": mean, "eval/return_min": float(np.min(r.returns)),
                      "eval/return_max": float(np.max(r.returns)), "train/wall_s": r.wall_s,
                      "control/dataset_size": float(r.transitions)}
            if r.round >= run_config.random_rounds:  # a round that planned on a model
                record.update({"control/model_loss": r.model_loss, "control/plan_cost": r.plan_cost})
            yield record
        if config.distill and last is not None:
            distill_config = model_based_rl.DistillConfig(iterations=config.distill)
            for d in model_based_rl.distill(config.env, run_config, distill_config, last.model, planned,
                                            seed=config.seed):
                policy_returns = [float(x) for x in d.returns]
                # Iterations past the rounds are the distillation's; their cost is the policy's, acting alone.
                yield {"env_steps": last.env_steps + d.env_steps, "iteration": config.iterations + d.iteration + 1,
                       "control/cost": -float(np.mean(d.returns)),
                       "eval/policy_return_mean": float(np.mean(d.returns)),
                       "eval/policy_return_min": float(np.min(d.returns)),
                       "eval/policy_return_max": float(np.max(d.returns)),
                       "train/wall_s": last.wall_s + d.wall_s, "control/distill_labels": float(d.labels),
                       "control/distill_fit_loss": d.fit_loss, "control/distill_label_error": d.label_error}
    except ValueError as e:  # the task (discrete, too short an episode): refused before compiling
        raise UsageError(str(e)) from None
    if last is not None:
        summary = {"rounds": config.iterations, "wall_s_including_compile": last.wall_s,
                   "env_steps": last.env_steps, "returns_last_round": [float(x) for x in last.returns]}
        if policy_returns is not None:
            summary.update(distill_iterations=config.distill, policy_returns_last=policy_returns)
        yield {"summary": summary}


def dagger_config(config: ControlRunConfig):
    """The :class:`mpo_jax.control.dagger.DAggerConfig` of a ``dagger`` / ``plato`` run."""
    from mpo_jax.control import dagger, mpc

    per_iteration = config.conditions * config.num_samples * config.horizon
    planner = (mpc.MPCConfig(horizon=config.plan_horizon, iterations=config.plan_iterations,
                             restarts=config.plan_restarts)
               if config.expert == "mpc" else None)
    if not 0 <= config.beta_decay <= 1 or not config.initial_state_std >= 0 or config.sgd_steps < 1:
        raise ValueError("beta_decay must be in [0, 1], initial_state_std >= 0 and sgd_steps >= 1")
    return dagger.DAggerConfig(method=config.method, num_samples=config.num_samples,
                               capacity=max(dagger.DAggerConfig().capacity, per_iteration * config.iterations),
                               expert=config.expert, mpc=planner, mpc_warm_start=config.warm_start,
                               mpc_policy_start=config.policy_start, mpc_compare_after=config.compare_plans,
                               angle_dims=ANGLE_DIMS.get(config.env, ()) if config.angle_inputs else (),
                               observed_dims=POSITION_DIMS[config.env] if config.observe == "positions" else None,
                               stack=config.stack, obs_noise=float(config.obs_noise),
                               frame_interval=CONTROL_INTERVALS[config.env] if config.frame_rates else None,
                               hidden_sizes=tuple(config.hidden_sizes), sgd_steps=config.sgd_steps,
                               beta_decay=config.beta_decay, initial_state_std=config.initial_state_std)


def planner_config(config: ControlRunConfig):
    """The :mod:`mpo_jax.control.mpc` config of an ``mpc`` / ``mppi`` run: its library defaults
    but for the horizon (``--horizon``) and MPPI's sample count (``num_samples``)."""
    from mpo_jax.control import mpc

    if config.method == "mppi":
        return mpc.MPPIConfig(horizon=config.horizon, num_samples=config.num_samples)
    return mpc.MPCConfig(horizon=config.horizon, restarts=config.plan_restarts)


def _problem(config: ControlRunConfig):
    import importlib

    module, constructor = TASKS[config.env]
    return getattr(importlib.import_module(f"mpo_jax.control.{module}"), constructor)(horizon=config.horizon)


def _ilqr_records(config: ControlRunConfig):
    import jax

    from mpo_jax.control.ilqr import ILQRConfig, make_ilqr

    problem = _problem(config)
    solve = jax.jit(make_ilqr(problem.dynamics, problem.cost, problem.final_cost,
                              ILQRConfig(max_iterations=config.iterations)))
    # Exactly hanging down with zero controls is a stationary point of the swing-up
    # costs (every gradient vanishes), so start from small random controls.
    us_init = 0.1 * jax.random.normal(jax.random.PRNGKey(config.seed), (problem.horizon, problem.action_size))
    start = time.perf_counter()
    result = jax.block_until_ready(solve(problem.x0, us_init))
    wall = time.perf_counter() - start
    history = [float(c) for c in jax.device_get(result.cost_history)]
    accepted = [bool(a) for a in jax.device_get(result.accepted)]
    used = int(result.num_iterations)
    for i in range(used + 1):
        record = {"env_steps": i, "iteration": i, "control/cost": history[i]}
        if i > 0:
            record["control/accepted"] = float(accepted[i - 1])
        yield record
    yield {"summary": {"final_cost": float(result.cost), "iterations": used, "converged": bool(result.converged),
                       "solve_s_including_compile": wall, "final_state": [float(v) for v in result.xs[-1]]}}


def _lqr_flm_records(config: ControlRunConfig):
    import jax

    from mpo_jax.control import lqr_flm

    problem = _problem(config)
    flm_config = lqr_flm.LQRFLMConfig(num_samples=config.num_samples, epsilon=config.epsilon,
                                      adapt_epsilon=config.adapt_epsilon)
    step = jax.jit(lqr_flm.make_lqr_flm_step(problem, flm_config))
    state = lqr_flm.initial_state(problem, config.action_std, flm_config)
    key = jax.random.PRNGKey(config.seed)
    for i in range(config.iterations):
        key, sub = jax.random.split(key)
        state, m = step(sub, state)
        m = jax.device_get(m)
        yield {"env_steps": (i + 1) * config.num_samples * problem.horizon, "iteration": i + 1,
               "control/cost": float(m.sample_cost), "control/kl": float(m.kl),
               "control/eta": float(m.eta), "control/epsilon": float(m.epsilon),
               "control/predicted_cost": float(m.predicted_cost), "control/success": float(m.success),
               "control/samples": (i + 1) * config.num_samples}
    yield {"summary": {"iterations": config.iterations, "samples": config.iterations * config.num_samples}}


def _conditions(config: ControlRunConfig):
    """``(problem, conditions [M, X], init key, loop key)`` of a run that trains one policy from
    several initial states (gps, dagger, plato): the task's x0 and draws around it."""
    import jax

    from mpo_jax.control.gps import default_conditions

    problem = _problem(config)
    k_cond, k_init, key = jax.random.split(jax.random.PRNGKey(config.seed), 3)
    return problem, default_conditions(problem, config.conditions, config.condition_spread, k_cond), k_init, key


def _gps_records(config: ControlRunConfig):
    import jax

    from mpo_jax.control import gps

    problem, conditions, k_init, key = _conditions(config)
    gps_config = gps.GPSConfig(num_samples=config.num_samples, epsilon=config.epsilon,
                               initial_controller_std=config.action_std)
    init, step, mean_fn = gps.make_gps(problem, conditions, gps_config)
    step = jax.jit(step)
    state = init(k_init)
    per_iteration = config.conditions * config.num_samples * problem.horizon
    for i in range(config.iterations):
        key, sub = jax.random.split(key)
        state, m = step(sub, state)
        m = jax.device_get(m)
        yield {"env_steps": (i + 1) * per_iteration, "iteration": i + 1, "control/cost": float(m.policy_cost),
               "control/local_cost": float(m.local_cost), "control/kl": float(m.kl), "control/eta": float(m.eta),
               "control/success": float(m.success), "control/s_loss": float(m.s_loss_after),
               "control/policy_std": float(m.policy_std)}
    yield _policy_summary(config, problem, conditions, lambda x: mean_fn(state.params, x))


def _policy_summary(config: ControlRunConfig, problem, conditions, policy, costs=None) -> dict:
    import jax

    from mpo_jax.control.gps import policy_rollout_cost

    if costs is None:
        per_condition = jax.vmap(lambda x0: policy_rollout_cost(problem, policy, x0))(conditions)
    else:
        per_condition = costs(policy, conditions)
    return {"summary": {"iterations": config.iterations, "conditions": [[float(v) for v in c] for c in conditions],
                        "policy_cost_per_condition": [float(c) for c in jax.device_get(per_condition)]}}


def _dagger_records(config: ControlRunConfig):
    import jax

    from mpo_jax.control import dagger

    problem, conditions, k_init, key = _conditions(config)
    per_iteration = config.conditions * config.num_samples * problem.horizon
    run_config = dagger_config(config)
    init, step, mean_fn, experts = dagger.make_dagger(problem, conditions, run_config)
    step = jax.jit(step)
    state = init(k_init)
    observer = dagger.learner_observer(problem, run_config)

    def learner_costs(policy, starts):  # [S] the learner's cost from each start, observing as it trained
        return jax.vmap(lambda x0, k: dagger.observed_rollout_cost(problem, observer, policy, x0, k))(
            starts, dagger.evaluation_keys(starts.shape[0]))

    if config.keep == "best":  # the learner's worst cost ratio to the expert over conditions and validation starts
        import jax.numpy as jnp
        from mpo_jax.control.gps import default_conditions

        validation = default_conditions(problem, VALIDATION_STARTS + 1, config.condition_spread,
                                        jax.random.fold_in(jax.random.PRNGKey(config.seed), 2))[1:]
        judged = jnp.concatenate([conditions, validation])
        judged_expert = jnp.concatenate([experts.cost, _expert_costs(config, problem, validation, run_config)])
        worst_ratio = jax.jit(lambda params: jnp.max(learner_costs(lambda h: mean_fn(params, h), judged)
                                                     / judged_expert))
        kept, kept_ratio, kept_iteration = state.params, math.inf, 0
    for i in range(config.iterations):
        key, sub = jax.random.split(key)
        state, m = step(sub, state)
        m = jax.device_get(m)
        record = {"env_steps": (i + 1) * per_iteration, "iteration": i + 1, "control/cost": float(m.policy_cost),
                  "control/expert_cost": float(m.expert_cost), "control/rollout_cost": float(m.rollout_cost),
                  "control/loss": float(m.loss), "control/dataset_size": float(m.dataset_size),
                  "control/beta": float(m.beta), "control/teacher_kl": float(m.teacher_kl)}
        if config.keep == "best":
            ratio = float(worst_ratio(state.params))
            record["control/worst_ratio"] = ratio
            if ratio < kept_ratio:  # NaN never is
                kept, kept_ratio, kept_iteration = state.params, ratio, i + 1
        yield record
    params = state.params if config.keep == "last" or kept_iteration == 0 else kept
    policy = lambda x: mean_fn(params, x)  # noqa: E731
    summary = _policy_summary(config, problem, conditions, policy, learner_costs)
    if config.keep == "best":
        summary["summary"].update(kept_iteration=kept_iteration, kept_worst_ratio=kept_ratio,
                                  validation_starts=[[float(v) for v in c] for c in jax.device_get(validation)])
    summary["summary"]["expert_cost_per_condition"] = [float(c) for c in jax.device_get(experts.cost)]
    summary["summary"]["expert_labels"] = config.iterations * per_iteration
    if config.method == "dagger":  # fresh starts: drawn around x0 as the conditions are, with another key
        from mpo_jax.control.gps import default_conditions

        fresh = default_conditions(problem, FRESH_STARTS + 1, config.condition_spread,
                                   jax.random.fold_in(jax.random.PRNGKey(config.seed), 1))[1:]
        summary["summary"].update(
            fresh_starts=[[float(v) for v in c] for c in jax.device_get(fresh)],
            policy_cost_per_fresh_start=[float(c) for c in jax.device_get(learner_costs(policy, fresh))],
            expert_cost_per_fresh_start=[float(c) for c in jax.device_get(
                _expert_costs(config, problem, fresh, run_config))])
    yield summary


def _expert_costs(config: ControlRunConfig, problem, starts, run_config):
    """``[S]`` the DAgger expert's own cost from each start: the MPC expert's closed loop, or iLQR's plan."""
    from mpo_jax.control import dagger

    if config.expert == "mpc":
        return dagger.solve_mpc_experts(problem, starts, run_config.mpc, warm_start=run_config.mpc_warm_start).cost
    return dagger.solve_experts(problem, starts, run_config.ilqr_iterations).cost


def _mbmpc_records(config: ControlRunConfig):
    import jax
    import numpy as np

    from mpo_jax.control import model_based_mpc

    start = time.perf_counter()
    results = model_based_mpc.run(jax.random.PRNGKey(config.seed), _problem(config), model_based_config(config))
    wall = time.perf_counter() - start
    for i, r in enumerate(results):
        costs = np.asarray(jax.device_get(r.closed_loop.cost))
        visited = int(np.prod(r.closed_loop.us.shape[:2]))
        yield {"env_steps": r.transitions + visited, "iteration": i + 1, "control/cost": float(np.mean(costs)),
               "control/model_error": r.model_error, "control/dataset_size": float(r.transitions)}
    last = results[-1].closed_loop
    yield {"summary": {"rounds": config.iterations, "wall_s_including_compile": wall,
                       "cost_per_start": [float(c) for c in np.asarray(last.cost)],
                       "final_states": [[float(v) for v in x] for x in np.asarray(last.xs[:, -1])]}}


def _builtin_rewards(env: str):
    """``reward(x [X], u [U]) -> []`` of a builtin task at the flat state of its control problem
    (:mod:`mpo_jax.control.tasks`; the task's action is ``tanh(u)``), or None for tasks without one."""
    import jax.numpy as jnp

    from mpo_jax.envs import builtin

    states = {
        "builtin:pendulum": (builtin.Pendulum, lambda x: builtin.PendulumState(theta=x[0], theta_dot=x[1])),
        "builtin:cartpole_swingup": (builtin.CartpoleSwingup, lambda x: builtin.CartpoleState(
            x=x[0], theta=x[1], x_dot=x[2], theta_dot=x[3])),
        "builtin:point_mass": (builtin.PointMass, lambda x: builtin.PointMassState(pos=x[:2], vel=x[2:])),
    }
    if env not in states:
        return None
    task_class, state = states[env]
    task = task_class()
    return lambda x, u: task.step(state(x), jnp.tanh(u))[2]


def _receding_records(config: ControlRunConfig):
    import jax
    import numpy as np

    from mpo_jax.control import mpc
    from mpo_jax.control.gps import default_conditions

    problem = _problem(config)
    planner = planner_config(config)
    controller = (mpc.make_mppi if config.method == "mppi" else mpc.make_ilqr_mpc)(problem, planner)
    closed_loop = mpc.make_closed_loop(problem, controller, config.iterations)
    reward = _builtin_rewards(config.env)

    def run(x0, us_init, key):
        result = closed_loop(x0, us_init, key)
        rewards = None if reward is None else jax.vmap(reward)(result.xs[:-1], result.us)
        return result, rewards

    k_starts, k_init, k_run = jax.random.split(jax.random.PRNGKey(config.seed), 3)
    B = config.conditions
    x0s = default_conditions(problem, B, config.condition_spread, k_starts)
    # Small random controls: hanging still with zero controls is a stationary point of the swing-up costs.
    us_init = 0.1 * jax.random.normal(k_init, (B, controller.horizon, problem.action_size))
    keys = jax.random.split(k_run, B)
    start = time.perf_counter()
    compiled = jax.jit(jax.vmap(run)).lower(x0s, us_init, keys).compile()
    compile_s = time.perf_counter() - start
    start = time.perf_counter()
    result, rewards = jax.block_until_ready(compiled(x0s, us_init, keys))
    wall = time.perf_counter() - start
    result, rewards = jax.device_get((result, rewards))
    step_costs = np.mean(result.step_costs, axis=0)
    plan_costs = np.mean(result.info.plan_cost, axis=0)
    improved = np.mean(result.info.improved, axis=0)
    improved_key = "control/ess" if config.method == "mppi" else "control/accepted"
    for t in range(config.iterations):
        record = {"env_steps": (t + 1) * B, "iteration": t + 1, "control/cost": float(step_costs[t]),
                  "control/plan_cost": float(plan_costs[t]), improved_key: float(improved[t])}
        if rewards is not None:
            record["control/reward"] = float(np.mean(rewards[:, t]))
        yield record
    summary = {"control_steps": config.iterations, "starts": B, "horizon": controller.horizon,
               "steps_per_s": config.iterations / wall, "env_steps_per_s": B * config.iterations / wall,
               "compile_s": compile_s, "final_cost": float(np.mean(result.cost)),
               "cost_per_start": [float(c) for c in result.cost],
               "final_states": [[float(v) for v in x] for x in result.xs[:, -1]]}
    if rewards is not None:
        returns = np.sum(rewards, axis=1)
        summary.update(task_return=float(np.mean(returns)), return_per_start=[float(r) for r in returns])
    yield {"summary": summary}


def _plot(records: list[dict[str, Any]], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot([r["iteration"] for r in records], [r["control/cost"] for r in records], marker=".")
    ax.set_xlabel("iteration")
    ax.set_ylabel("cost")
    ax.set_yscale("log" if all(r["control/cost"] > 0 for r in records) else "linear")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def run_control(config: ControlRunConfig, out: str | None = None, quiet: bool = False) -> int:
    """Runs a control job into a new run directory; returns the exit code."""
    root = Path(out) if out else default_run_dir(config.method, config.env)
    if out:  # a generated name that is taken gets a suffix instead
        check_new_run_dir(root, resumable=False)
    root = claim_run_dir(root, unique=not out)
    paths = RunPaths(root)
    write_json(paths.config, {"kind": "control", "control_config": dataclasses.asdict(config), "versions": versions()})
    records: list[dict[str, Any]] = []
    summary: dict[str, Any] = {"status": "done"}
    generator = {"ilqr": _ilqr_records, "lqr-flm": _lqr_flm_records, "gps": _gps_records,
                 "dagger": _dagger_records, "plato": _dagger_records, "mpc": _receding_records,
                 "mppi": _receding_records, "mbmpc": _mbmpc_records, "mbrl": _mbrl_records}[config.method](config)
    # The closed loop has a record per control step: print about 20 of them.
    print_every = max(1, config.iterations // 20) if config.method in RECEDING else 1
    exit_code = EXIT_OK
    with MetricsWriter(paths.metrics) as writer:
        try:
            for record in generator:
                if "summary" in record:
                    summary.update(record["summary"])
                    continue
                bad = first_non_finite(record)
                if bad is not None:
                    kind = "NaN" if math.isnan(bad[1]) else "Inf"
                    summary.update(status="nan",
                                   message=f"{kind} detected in metric {bad[0]!r} at iteration {record['iteration']}")
                    exit_code = EXIT_NAN
                    break
                writer.write(record)
                records.append(record)
                if not quiet and (record["iteration"] % print_every == 0 or record["iteration"] == config.iterations):
                    extra = "  ".join(f"{k.split('/')[-1]} {v:.4g}" for k, v in record.items()
                                      if k.startswith("control/") and k != "control/cost")
                    print(f"iteration {record['iteration']:>4}  cost {record['control/cost']:.6g}  {extra}", flush=True)
        except BaseException as e:  # the run directory says how it ended, then the error goes on up
            from mpo_jax.runs.errors import one_line

            interrupted = isinstance(e, KeyboardInterrupt)
            summary.update(status="interrupted" if interrupted else "error",
                           message="" if interrupted else f"{type(e).__name__}: {one_line(e)}")
            write_json(paths.summary, summary)
            raise
    if records:
        summary["final_cost"] = summary.get("final_cost", records[-1]["control/cost"])
        summary["initial_cost"] = records[0]["control/cost"]
        _plot(records, root / "cost_curve.png", f"{config.method} on {config.env}")
    write_json(paths.summary, summary)
    if not quiet and "steps_per_s" in summary:
        task_return = f", task return {summary['task_return']:.4g}" if "task_return" in summary else ""
        print(f"{summary['status']}: {summary['control_steps']} control steps x {summary['starts']} start(s) at "
              f"{summary['steps_per_s']:.1f} steps/s ({summary['env_steps_per_s']:.1f} env steps/s; compile "
              f"{summary['compile_s']:.1f} s); closed-loop cost {summary['final_cost']:.6g}{task_return}; "
              f"run dir {root}")
    elif not quiet:
        print(f"{summary['status']}: cost {summary.get('initial_cost', math.nan):.6g} -> "
              f"{summary.get('final_cost', math.nan):.6g}; run dir {root}")
    if summary.get("message"):
        print(f"mpo-jax: {summary['message']}", file=sys.stderr)
    return exit_code
