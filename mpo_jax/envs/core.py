"""Types shared by every environment: the spec, the batched state, the transition.

Legend: ``E`` number of parallel envs, ``O`` observation size, ``A`` action size.

Every simulator (built-in pure-JAX task, Brax, MuJoCo Playground) is wrapped as a
:class:`Task`: an *unbatched* pair ``reset(key) -> (state, obs)`` and
``step(state, action) -> (state, obs, reward, terminated)``. The batched,
auto-resetting, time-limited :class:`mpo_jax.envs.VecEnv` is built on top of that
one protocol, so the episode bookkeeping is written (and tested) once.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple, Protocol

import jax
import numpy as np

from mpo_jax.running_stats import RunningStats


@dataclasses.dataclass(frozen=True, eq=False)
class EnvSpec:
    """Static description of a task, as the agent sees it.

    Attributes:
      name: the task string, e.g. ``"builtin:pendulum"``.
      obs_size: length ``O`` of the flat observation vector.
      action_size: ``A``; for a discrete task this is 1 (one index per env).
      action_low: ``[A]`` float32 lower action bounds (``[0]`` for discrete).
      action_high: ``[A]`` float32 upper action bounds (``[num_actions - 1]`` for
        discrete).
      episode_length: time limit in *agent* steps (one agent step is
        ``action_repeat`` simulator steps).
      discrete: whether actions are integer indices.
      num_actions: number of discrete actions; ``None`` for continuous tasks.
    """

    name: str
    obs_size: int
    action_size: int
    action_low: np.ndarray
    action_high: np.ndarray
    episode_length: int
    discrete: bool = False
    num_actions: int | None = None

    def __post_init__(self):
        low = np.asarray(self.action_low, np.float32).reshape(-1).copy()
        high = np.asarray(self.action_high, np.float32).reshape(-1).copy()
        low.setflags(write=False)
        high.setflags(write=False)
        object.__setattr__(self, "action_low", low)
        object.__setattr__(self, "action_high", high)
        for field in ("obs_size", "action_size", "episode_length"):
            value = getattr(self, field)
            if not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"EnvSpec.{field} must be a positive int, got {value!r}")
            object.__setattr__(self, field, int(value))
        if low.shape != (self.action_size,) or high.shape != (self.action_size,):
            raise ValueError(
                f"EnvSpec: action_low/action_high must have shape ({self.action_size},), "
                f"got {low.shape} and {high.shape}"
            )
        if np.any(low > high):
            raise ValueError(f"EnvSpec: action_low {low} exceeds action_high {high}")
        if self.discrete:
            if self.num_actions is None or self.num_actions < 2:
                raise ValueError(
                    f"EnvSpec: a discrete task needs num_actions >= 2, got {self.num_actions!r}"
                )
            if self.action_size != 1:
                raise ValueError("EnvSpec: a discrete task has action_size 1 (one index per env)")
        elif self.num_actions is not None:
            raise ValueError("EnvSpec: num_actions is only meaningful for discrete tasks")

    def action_shape(self, num_envs: int) -> tuple[int, ...]:
        """Shape of the batched action ``VecEnv.step`` expects: ``(E, A)``, or ``(E,)``
        for a discrete task."""
        return (num_envs,) if self.discrete else (num_envs, self.action_size)

    def _key(self):
        return (
            self.name,
            self.obs_size,
            self.action_size,
            tuple(self.action_low.tolist()),
            tuple(self.action_high.tolist()),
            self.episode_length,
            self.discrete,
            self.num_actions,
        )

    # Hashable (arrays compared by value) so a spec may be a static jit argument.
    def __eq__(self, other):
        return isinstance(other, EnvSpec) and self._key() == other._key()

    def __hash__(self):
        return hash(self._key())

    def replace(self, **changes) -> "EnvSpec":
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)


class Task(Protocol):
    """One unbatched simulator instance; ``VecEnv`` vmaps it.

    Attributes:
      name: the task string.
      obs_size, action_size: ``O`` and ``A``.
      action_low, action_high: ``[A]`` numpy bounds.
      default_episode_length: time limit in simulator steps (before action repeat).
      discrete, num_actions: as in :class:`EnvSpec`.
      default_reset_mode: ``"fresh"`` or ``"cached"`` (see ``VecEnv``).
    """

    name: str
    obs_size: int
    action_size: int
    action_low: np.ndarray
    action_high: np.ndarray
    default_episode_length: int
    discrete: bool
    num_actions: int | None
    default_reset_mode: str

    def reset(self, key: jax.Array) -> tuple[Any, jax.Array]:
        """``key -> (state, obs [O])``."""

    def step(self, state: Any, action: jax.Array) -> tuple[Any, jax.Array, jax.Array, jax.Array]:
        """``(state, action [A]) -> (state, obs [O], reward [], terminated [] bool)``."""


class VecEnvState(NamedTuple):
    """Batched environment state, a pytree carried through ``lax.scan``.

    Attributes:
      task_state: batched inner simulator state (leading dimension ``E``).
      obs: ``[E, O]`` raw current observation (already reset where an episode ended).
      episode_return: ``[E]`` float32 return of the running episode so far.
      episode_length: ``[E]`` int32 agent steps taken in the running episode.
      obs_stats: running observation statistics (identity when normalisation is off).
      key: PRNG key for fresh resets.
      reset_cache: in ``reset_mode="cached"``, the ``(task_state, obs)`` each env
        started from, swapped in when it finishes an episode; ``None`` in
        ``"fresh"`` mode (an empty pytree).
    """

    task_state: Any
    obs: jax.Array
    episode_return: jax.Array
    episode_length: jax.Array
    obs_stats: RunningStats
    key: jax.Array
    reset_cache: Any = None


class Transition(NamedTuple):
    """One agent step of every env; all fields have leading dimension ``E``.

    Attributes:
      obs: ``[E, O]`` raw observation at time t.
      action: ``[E, A]`` action applied (after clipping into the bounds); ``[E]``
        int32 for discrete tasks.
      reward: ``[E]`` float32, summed over the action repeats.
      discount: ``[E]`` float32, 0.0 where the episode terminated at this step,
        else 1.0 (not multiplied by gamma; a time-out keeps 1.0 and bootstraps).
      next_obs: ``[E, O]`` raw observation reached by this step, *before* any
        auto-reset (what a truncated step bootstraps from).
      done: ``[E]`` float32, 1.0 where terminated or truncated (``state.obs`` is
        then a reset observation).
      truncated: ``[E]`` float32, 1.0 where the time limit was hit without
        termination.
      episode_return: ``[E]`` return of the episode that ended here, 0 elsewhere.
      episode_length: ``[E]`` int32 length of that episode, 0 elsewhere.
      diverged: ``[E]`` float32, 1.0 where the simulator returned a non-finite
        observation or reward for a finite action (its physics diverged). Such a
        step is a termination with reward 0 whose ``next_obs`` is ``obs``, so no
        NaN or inf reaches returns, value targets or the observation statistics.
        A non-finite action's step is passed on as the simulator returned it.
    """

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    discount: jax.Array
    next_obs: jax.Array
    done: jax.Array
    truncated: jax.Array
    episode_return: jax.Array
    episode_length: jax.Array
    diverged: jax.Array
