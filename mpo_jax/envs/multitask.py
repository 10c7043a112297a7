"""Several tasks stepped together in one program: :class:`MultiTaskVecEnv`.

Legend: ``n`` tasks, ``E`` envs in all (``E / n`` per task, task ``i``'s envs the
``i``-th contiguous block), ``O_i`` / ``A_i`` / ``K_i`` task ``i``'s observation size,
action size and number of discrete actions, ``O``, ``A``, ``K`` their maxima.

Different tasks cannot share one ``vmap`` (their states and dynamics differ), so each
task keeps its own :class:`~mpo_jax.envs.wrappers.VecEnv` over its block of envs and
``step`` steps each of them (one vmapped call per task, all inside the same traced
program) and concatenates the results along the env axis.

Padding and masks (how tasks of different sizes share one agent):

* Observations are zero-padded to ``O`` columns: task ``i``'s values in columns
  ``0 .. O_i - 1``, zeros after. :meth:`MultiTaskVecEnv.normalize` standardises each
  task's rows with that task's own running statistics (``VecEnvState.obs_stats`` of
  its ``VecEnv``), leaves the padding at 0 and appends the one-hot task id, so the
  agent's input has ``O + n`` columns.
* Continuous actions: the agent acts in the normalised box ``[-1, 1]^A`` (the spec's
  bounds); task ``i`` reads the first ``A_i`` columns, mapped to its own bounds, and
  ignores the rest. :attr:`MultiTaskVecEnv.action_mask` (``[n, A]``) marks the
  columns each task uses; the agent fixes the unused ones to constants so that they
  carry no log-likelihood gradient and no KL.
* Discrete actions: indices in ``0 .. K - 1``; :attr:`MultiTaskVecEnv.action_mask`
  (``[n, K]``) marks the actions each task has, and the agent gives the others a
  logit of -1e9 (probability 0). All tasks must be discrete, or all continuous.

Transitions are concatenated over tasks (``obs`` and ``next_obs`` padded raw
observations); ``spec.episode_length`` is the longest task's time limit (each task
keeps its own).
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mpo_jax.envs.core import EnvSpec, Transition
from mpo_jax.envs.wrappers import VecEnv
from mpo_jax.running_stats import normalize as normalize_stats

# Separates the task strings of a multi-task env: "builtin:pendulum,builtin:cartpole_swingup".
SEPARATOR = ","


class MultiTaskState(NamedTuple):
    """Batched state of a :class:`MultiTaskVecEnv`: one ``VecEnvState`` per task."""

    tasks: tuple


def split_tasks(task: str) -> list[str]:
    """The task strings of ``"a,b,..."`` (stripped); one element for a single task."""
    return [t.strip() for t in task.split(SEPARATOR)]


def task_label(task: str) -> str:
    """The metric label of a task string: its name without the prefix (``builtin:pendulum``
    -> ``pendulum``), used in keys such as ``eval/pendulum/return_mean``."""
    return task.split(":", 1)[-1]


class MultiTaskVecEnv:
    """``n`` tasks, each a :class:`VecEnv` of ``E / n`` envs, stepped as one env of ``E``.

    Attributes:
      envs: the per-task ``VecEnv`` s, in task order.
      num_tasks: ``n``.
      num_envs: ``E`` (all tasks).
      task_names: the task strings.
      task_labels: the metric labels (:func:`task_label`), distinct.
      task_ids: ``[E]`` numpy int32, the task of each env (block layout).
      spec: :class:`EnvSpec` of the padded env (``obs_size = O``, continuous bounds
        ``[-1, 1]^A``, discrete ``num_actions = K``, the longest episode length).
      agent_obs_size: ``O + n``, the width of :meth:`normalize`'s output.
      action_mask: ``[n, A]`` (continuous) or ``[n, K]`` (discrete) numpy bool.
    """

    def __init__(self, envs: Sequence[VecEnv]):
        envs = tuple(envs)
        if len(envs) < 2:
            raise ValueError(f"MultiTaskVecEnv needs at least 2 tasks, got {len(envs)}")
        names = [e.spec.name for e in envs]
        labels = [task_label(n) for n in names]
        if len(set(labels)) != len(labels):
            raise ValueError(f"multi-task env: tasks must be distinct (by name), got {', '.join(names)}")
        discrete = {e.spec.discrete for e in envs}
        if len(discrete) != 1:
            raise ValueError(f"multi-task env: tasks must be all discrete or all continuous, got {', '.join(names)}")
        sizes = {e.num_envs for e in envs}
        if len(sizes) != 1:
            raise ValueError(f"multi-task env: every task needs the same number of envs, got {sorted(sizes)}")
        self.envs = envs
        self.num_tasks = len(envs)
        self.envs_per_task = envs[0].num_envs
        self.num_envs = self.num_tasks * self.envs_per_task
        self.task_names = tuple(names)
        self.task_labels = tuple(labels)
        self.task_ids = np.repeat(np.arange(self.num_tasks, dtype=np.int32), self.envs_per_task)
        self.obs_sizes = tuple(e.spec.obs_size for e in envs)
        obs_size = max(self.obs_sizes)
        self.agent_obs_size = obs_size + self.num_tasks
        self.discrete = discrete.pop()
        if self.discrete:
            self.action_sizes = tuple(int(e.spec.num_actions) for e in envs)
            width = max(self.action_sizes)
            spec_actions = dict(action_size=1, action_low=np.zeros(1), action_high=np.full(1, width - 1.0),
                                discrete=True, num_actions=width)
        else:
            self.action_sizes = tuple(e.spec.action_size for e in envs)
            width = max(self.action_sizes)
            spec_actions = dict(action_size=width, action_low=-np.ones(width), action_high=np.ones(width))
        self.action_mask = np.arange(width)[None, :] < np.asarray(self.action_sizes)[:, None]
        self.spec = EnvSpec(
            name=SEPARATOR.join(names), obs_size=obs_size,
            episode_length=max(e.spec.episode_length for e in envs), **spec_actions,
        )

    def __repr__(self) -> str:
        return f"MultiTaskVecEnv({list(self.task_names)!r}, {self.envs_per_task} envs per task)"

    def _block(self, i: int) -> slice:
        return slice(i * self.envs_per_task, (i + 1) * self.envs_per_task)

    def _pad(self, x: jax.Array) -> jax.Array:
        return jnp.pad(x, [(0, 0)] * (x.ndim - 1) + [(0, self.spec.obs_size - x.shape[-1])])

    def reset(self, key: jax.Array) -> MultiTaskState:
        keys = jax.random.split(key, self.num_tasks)
        return MultiTaskState(tuple(env.reset(k) for env, k in zip(self.envs, keys)))

    def raw_obs(self, state: MultiTaskState) -> jax.Array:
        """``[E, O]`` the current raw observations, zero-padded."""
        return jnp.concatenate([self._pad(s.obs) for s in state.tasks], axis=0)

    def task_obs(self, i: int, obs_stats, obs: jax.Array) -> jax.Array:
        """Task ``i``'s raw observations ``[..., O_i]`` (or padded ``[..., O]``) -> the agent's
        input ``[..., O + n]``: standardised with ``obs_stats`` (task ``i``'s), zero-padded,
        the one-hot task id appended."""
        z = self._pad(normalize_stats(obs_stats, obs[..., : self.obs_sizes[i]]))
        one_hot = jnp.zeros(z.shape[:-1] + (self.num_tasks,), jnp.float32).at[..., i].set(1.0)
        return jnp.concatenate([z, one_hot], axis=-1)

    def normalize(self, state: MultiTaskState, obs: jax.Array, env_axis: int = -2) -> jax.Array:
        """Raw padded observations ``[..., E, O]`` (env axis ``env_axis``) -> the agent's
        input ``[..., E, O + n]``: each task's rows through :meth:`task_obs` with its own
        running statistics."""
        axis = env_axis % obs.ndim
        parts = []
        for i, s in enumerate(state.tasks):
            rows = jax.lax.slice_in_dim(obs, i * self.envs_per_task, (i + 1) * self.envs_per_task, axis=axis)
            parts.append(self.task_obs(i, s.obs_stats, rows))
        return jnp.concatenate(parts, axis=axis)

    def task_action(self, i: int, action: jax.Array) -> jax.Array:
        """Task ``i``'s env action from its block's padded agent action (see the module
        docstring): the first ``A_i`` columns mapped from ``[-1, 1]`` to its bounds, or the
        index itself."""
        if self.discrete:
            return action
        spec = self.envs[i].spec
        low, high = jnp.asarray(spec.action_low), jnp.asarray(spec.action_high)
        a = jnp.clip(action[..., : spec.action_size], -1.0, 1.0)
        return low + (a + 1.0) * 0.5 * (high - low)

    def step(self, state: MultiTaskState, action: jax.Array) -> tuple[MultiTaskState, Transition]:
        """Steps every task's envs with its rows of ``action`` (``[E, A]`` in ``[-1, 1]``,
        or ``[E]`` indices) and concatenates the transitions (observations padded)."""
        expected = self.spec.action_shape(self.num_envs)
        if tuple(np.shape(action)) != expected:
            raise ValueError(f"MultiTaskVecEnv.step({self.spec.name}): action must have shape {expected}, "
                             f"got {tuple(np.shape(action))}")
        states, transitions = [], []
        for i, (env, s) in enumerate(zip(self.envs, state.tasks)):
            s, tr = env.step(s, self.task_action(i, action[self._block(i)]))
            states.append(s)
            transitions.append(tr._replace(obs=self._pad(tr.obs), next_obs=self._pad(tr.next_obs),
                                           action=action[self._block(i)]))
        merged = jax.tree.map(lambda *xs: jnp.concatenate(xs, axis=0), *transitions)
        return MultiTaskState(tuple(states)), merged
