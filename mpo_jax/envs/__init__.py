"""Environments: built-in pure-JAX tasks and adapters for Brax and MuJoCo Playground.

Usage::

    env = make_env("builtin:pendulum", num_envs=256)
    state = env.reset(key)
    state, transition = env.step(state, action)   # action [E, A]; jittable

See :func:`make_env` for task strings and options, :class:`VecEnv` for the
auto-reset and time-limit semantics, and :class:`Transition` for the fields.
Task strings joined by commas (``make_env("builtin:pendulum,builtin:point_mass",
64)``) give a :class:`MultiTaskVecEnv`: every task's envs stepped in the same
program, observations zero-padded, actions and task ids as in
:mod:`mpo_jax.envs.multitask`.
"""

from mpo_jax.envs.core import EnvSpec, Task, Transition, VecEnvState
from mpo_jax.envs.evaluation import evaluate_episodes
from mpo_jax.envs.multitask import MultiTaskState, MultiTaskVecEnv
from mpo_jax.envs.registry import check_task, list_envs, make_env, print_env_list
from mpo_jax.envs.wrappers import VecEnv

__all__ = [
    "EnvSpec",
    "MultiTaskState",
    "MultiTaskVecEnv",
    "Task",
    "Transition",
    "VecEnv",
    "VecEnvState",
    "check_task",
    "evaluate_episodes",
    "list_envs",
    "make_env",
    "print_env_list",
]
