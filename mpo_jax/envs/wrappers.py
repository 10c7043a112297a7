"""The batched, auto-resetting, time-limited environment every agent talks to.

Legend: ``E`` number of parallel envs, ``O`` observation size, ``A`` action size,
``K`` action repeat.

:class:`VecEnv` vmaps one unbatched :class:`mpo_jax.envs.core.Task` over ``E``
envs and adds, in this order inside ``step``: action checking and clipping,
action repeat, replacement of a diverged (non-finite) step by a termination,
time-limit truncation, episode bookkeeping, auto-reset and the running
observation statistics. Termination (the simulator's own ``done``) and
truncation (the time limit) are kept apart: only termination zeroes the
discount, a time-out bootstraps from ``Transition.next_obs``.
"""

from __future__ import annotations

import copy
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mpo_jax.envs.core import EnvSpec, Task, Transition, VecEnvState
from mpo_jax.running_stats import RunningStats, init_stats, update_stats

RESET_MODES = ("fresh", "cached")


def _select(mask: jax.Array, on_true: Any, on_false: Any) -> Any:
    """Per-env ``where`` over two batched pytrees; ``mask`` is ``[E]`` bool."""

    def pick(a, b):
        m = jnp.reshape(mask, mask.shape + (1,) * (a.ndim - mask.ndim))
        return jnp.where(m, a, b)

    return jax.tree.map(pick, on_true, on_false)


def _strong_types(tree: Any) -> Any:
    """The same pytree with every weakly typed leaf made strong (same dtype).

    Simulators build some reset fields from Python scalars (MJX's ``data.time``), which
    JAX types weakly, while the stepped state is strongly typed. A jitted chunk that takes
    the reset state and returns a stepped one would then compile twice, once for each
    kind; canonicalising both sides makes the env state's avals the same before and after
    a step (free in XLA: only the abstract type changes).
    """
    return jax.tree.map(lambda x: jnp.asarray(x, x.dtype), tree)


class VecEnv:
    """``num_envs`` copies of a task, stepped in lock-step, with auto-reset.

    Its methods are pure functions of their arguments (the object only holds
    static configuration), so they can be called inside ``jax.jit``,
    ``lax.scan`` and ``jax.vmap``.

    Reset modes (what replaces an env's state when its episode ends):

    * ``"cached"`` (default for Brax and Playground tasks): the state each env
      started from at :meth:`reset` is kept in ``VecEnvState.reset_cache`` and
      swapped in on done, like Brax's auto-reset wrapper. The step then costs no
      reset computation (an MJX reset runs forward kinematics), at the price of
      memory for a second copy of the simulator state and of less start-state
      diversity: env ``i`` always restarts from the same state until the next
      call to :meth:`reset`. Use many envs, or call
      ``reset(key, obs_stats=state.obs_stats)`` now and then (passing the
      statistics on keeps the normaliser; running episodes are abandoned).
    * ``"fresh"`` (default for built-in tasks): every episode starts from a new
      random initial state drawn with a fresh key. The reset is computed for
      all envs and selected where done, skipped with ``lax.cond`` when no env is
      done (under an outer ``vmap`` the cond becomes a select and the reset runs
      every step). Cheap for the built-in tasks, expensive for MJX.

    Attributes:
      task: the unbatched task.
      spec: :class:`EnvSpec` as the agent sees it (episode length in agent steps).
      num_envs: ``E``.
      action_repeat: ``K`` simulator steps per agent step.
      normalize_observations: whether ``step`` updates ``state.obs_stats``.
      reset_mode: ``"fresh"`` or ``"cached"``.
    """

    def __init__(
        self,
        task: Task,
        num_envs: int,
        *,
        action_repeat: int = 1,
        episode_length: int | None = None,
        normalize_observations: bool = True,
        reset_mode: str | None = None,
    ):
        """Args:
          task: an unbatched task.
          num_envs: number of parallel envs ``E`` (>= 1).
          action_repeat: ``K`` >= 1; the action is applied ``K`` times and the
            rewards summed, stopping at a termination inside the repeat.
          episode_length: time limit in agent steps; ``None`` takes the task's
            default simulator-step limit divided by ``K`` (rounded up), so an
            episode covers the same simulated time whatever the repeat.
          normalize_observations: update running statistics of the observations
            acted on (``state.obs``, reset observations included).
          reset_mode: ``"fresh"``, ``"cached"`` or ``None`` for the task's default.
        """
        _check_int("num_envs", num_envs)
        _check_int("action_repeat", action_repeat)
        if episode_length is None:
            episode_length = max(1, math.ceil(task.default_episode_length / action_repeat))
        _check_int("episode_length", episode_length)
        if reset_mode is None:
            reset_mode = getattr(task, "default_reset_mode", "cached")
        if reset_mode not in RESET_MODES:
            raise ValueError(f"reset_mode must be one of {RESET_MODES}, got {reset_mode!r}")
        self.task = task
        self.num_envs = int(num_envs)
        self.action_repeat = int(action_repeat)
        self.normalize_observations = bool(normalize_observations)
        self.reset_mode = reset_mode
        self.spec = EnvSpec(
            name=task.name,
            obs_size=task.obs_size,
            action_size=task.action_size,
            action_low=np.asarray(task.action_low, np.float32),
            action_high=np.asarray(task.action_high, np.float32),
            episode_length=int(episode_length),
            discrete=bool(getattr(task, "discrete", False)),
            num_actions=getattr(task, "num_actions", None),
        )

    def __repr__(self) -> str:
        return (
            f"VecEnv({self.spec.name!r}, num_envs={self.num_envs}, "
            f"action_repeat={self.action_repeat}, episode_length={self.spec.episode_length}, "
            f"reset_mode={self.reset_mode!r}, normalize_observations={self.normalize_observations})"
        )

    def _reset_tasks(self, key: jax.Array) -> tuple[Any, jax.Array]:
        task_state, obs = jax.vmap(self.task.reset)(jax.random.split(key, self.num_envs))
        return _strong_types(task_state), jnp.asarray(obs, jnp.float32)

    def reset(self, key: jax.Array, obs_stats: RunningStats | None = None) -> VecEnvState:
        """Starts a new episode in every env.

        Args:
          key: PRNG key.
          obs_stats: observation statistics to carry into the new state (e.g. the
            running ones of a training run); ``None`` starts from identity.

        Returns:
          ``VecEnvState`` with zero episode counters and ``obs_stats`` (identity
          when not given).
        """
        reset_key, state_key = jax.random.split(key)
        task_state, obs = self._reset_tasks(reset_key)
        cache = (task_state, obs) if self.reset_mode == "cached" else None
        return VecEnvState(
            task_state=task_state,
            obs=obs,
            episode_return=jnp.zeros((self.num_envs,), jnp.float32),
            episode_length=jnp.zeros((self.num_envs,), jnp.int32),
            obs_stats=init_stats(self.spec.obs_size) if obs_stats is None else obs_stats,
            key=state_key,
            reset_cache=cache,
        )

    def tiled(self, copies: int) -> "VecEnv":
        """The same env with ``copies * num_envs`` envs, for stepping several copies of one
        batch side by side (see :meth:`tile_state`): env ``i`` of copy ``c`` is row
        ``c * num_envs + i``.

        The copies start from the same states and follow the same dynamics, so until their
        first ``done`` each row evolves exactly as its env in the original batch would
        under the same actions. Fresh resets after that draw keys for the wider batch, so
        later episodes differ from the original ones.
        """
        _check_int("copies", copies)
        wide = copy.copy(self)  # a VecEnv holds only static configuration
        wide.num_envs = self.num_envs * int(copies)
        return wide

    def tile_state(self, state: VecEnvState, copies: int) -> VecEnvState:
        """A state of this env (``E`` rows) as the state of :meth:`tiled` ``(copies)``:
        every per-env leaf repeated ``copies`` times along the env axis; the observation
        statistics and the reset key, shared by all envs, kept as they are."""
        _check_int("copies", copies)
        tile = lambda tree: jax.tree.map(lambda x: jnp.concatenate([x] * int(copies), axis=0), tree)
        return state._replace(task_state=tile(state.task_state), obs=tile(state.obs),
                              episode_return=tile(state.episode_return),
                              episode_length=tile(state.episode_length), reset_cache=tile(state.reset_cache))

    def _prepare_action(self, action: jax.Array) -> jax.Array:
        expected = self.spec.action_shape(self.num_envs)
        shape = tuple(np.shape(action))
        if shape != expected:
            what = "(num_envs,) of int indices" if self.spec.discrete else "(num_envs, action_size)"
            raise ValueError(
                f"VecEnv.step({self.spec.name}): action must have shape {expected} "
                f"{what}, got {shape}"
            )
        if self.spec.discrete:
            action = jnp.asarray(action)
            if not jnp.issubdtype(action.dtype, jnp.integer):
                raise ValueError(
                    f"VecEnv.step({self.spec.name}): a discrete task takes integer action "
                    f"indices in [0, {self.spec.num_actions - 1}], got dtype {action.dtype}"
                )
            return jnp.clip(action.astype(jnp.int32), 0, self.spec.num_actions - 1)
        action = jnp.asarray(action, jnp.float32)
        return jnp.clip(action, self.spec.action_low, self.spec.action_high)

    def _repeated_step(self, task_state: Any, action: jax.Array):
        """One agent step of one env: ``K`` simulator steps with the same action."""
        if self.action_repeat == 1:
            task_state, obs, reward, terminated = self.task.step(task_state, action)
            return task_state, obs, jnp.asarray(reward, jnp.float32), jnp.asarray(terminated) > 0

        def repeat(carry, _):
            state, obs, total, term = carry
            new_state, new_obs, r, t = self.task.step(state, action)
            # After a termination inside the repeat the env is frozen at the
            # terminal state: no more reward, and next_obs is the terminal obs.
            keep = jnp.logical_not(term)
            state = jax.tree.map(lambda a, b: jnp.where(keep, a, b), new_state, state)
            obs = jnp.where(keep, jnp.asarray(new_obs, jnp.float32), obs)
            total = total + jnp.where(keep, jnp.asarray(r, jnp.float32), 0.0)
            term = jnp.logical_or(term, jnp.logical_and(keep, jnp.asarray(t) > 0))
            return (state, obs, total, term), None

        # All K steps inside one scan, so the simulator step is traced and
        # compiled once; the placeholder obs is overwritten by the first step.
        carry = (
            task_state,
            jnp.zeros((self.spec.obs_size,), jnp.float32),
            jnp.zeros((), jnp.float32),
            jnp.zeros((), bool),
        )
        carry, _ = jax.lax.scan(repeat, carry, None, length=self.action_repeat)
        return carry

    def step(self, state: VecEnvState, action: jax.Array) -> tuple[VecEnvState, Transition]:
        """Advances every env by one agent step and auto-resets finished episodes.

        Args:
          state: current batched state.
          action: ``[E, A]`` (``[E]`` ints for a discrete task); clipped into the
            action bounds. A wrong shape, or a non-integer dtype for a discrete
            task, raises ``ValueError`` at trace time.

        Returns:
          ``(next_state, transition)``. ``next_state.obs`` is the reset
          observation where ``transition.done``; ``transition.next_obs`` is the
          observation actually reached.
        """
        action = self._prepare_action(action)
        task_state, next_obs, reward, terminated = jax.vmap(self._repeated_step)(
            state.task_state, action
        )
        task_state = _strong_types(task_state)
        next_obs = jnp.asarray(next_obs, jnp.float32)
        # A diverged simulator (MJX physics blowing up under some finite action) returns NaN/inf;
        # Playground flags it as done, other tasks may not. The step becomes a termination
        # with reward 0 and next_obs = obs, the env resets, and Transition.diverged counts it.
        # A non-finite action is the agent's fault, not the simulator's: its NaNs pass on, for
        # the run's NaN check to stop it.
        finite = lambda x: jnp.all(jnp.isfinite(x.reshape(self.num_envs, -1)), axis=-1)
        diverged = jnp.logical_not(finite(next_obs) & jnp.isfinite(reward)) & finite(action)
        next_obs = _select(diverged, state.obs, next_obs)
        reward = jnp.where(diverged, 0.0, reward)
        terminated = jnp.logical_or(terminated, diverged)
        length = state.episode_length + 1
        ret = state.episode_return + reward
        truncated = jnp.logical_and(length >= self.spec.episode_length, jnp.logical_not(terminated))
        done = jnp.logical_or(terminated, truncated)

        key = state.key
        if self.reset_mode == "cached":
            reset_state, reset_obs = state.reset_cache
            task_state = _select(done, reset_state, task_state)
            obs = _select(done, reset_obs, next_obs)
        else:
            key, reset_key = jax.random.split(key)

            def fresh(operands):
                stepped_state, stepped_obs = operands
                new_state, new_obs = self._reset_tasks(reset_key)
                merged = (_select(done, new_state, stepped_state), _select(done, new_obs, stepped_obs))
                # Both cond branches must agree on dtypes exactly (weak types included).
                return jax.tree.map(lambda m, o: m.astype(o.dtype), merged, operands)

            task_state, obs = jax.lax.cond(
                jnp.any(done), fresh, lambda operands: operands, (task_state, next_obs)
            )

        # The statistics follow the observations the policy acts on (``state.obs``,
        # reset observations included, as in Brax's trainers); terminal
        # observations, never acted on, are left out.
        obs_stats = state.obs_stats
        if self.normalize_observations:
            obs_stats = update_stats(obs_stats, state.obs)

        done_f = done.astype(jnp.float32)
        transition = Transition(
            obs=state.obs,
            action=action,
            reward=reward,
            discount=1.0 - terminated.astype(jnp.float32),
            next_obs=next_obs,
            done=done_f,
            truncated=truncated.astype(jnp.float32),
            episode_return=jnp.where(done, ret, 0.0),
            episode_length=jnp.where(done, length, 0).astype(jnp.int32),
            diverged=diverged.astype(jnp.float32),
        )
        new_state = VecEnvState(
            task_state=task_state,
            obs=obs,
            episode_return=jnp.where(done, 0.0, ret),
            episode_length=jnp.where(done, 0, length).astype(jnp.int32),
            obs_stats=obs_stats,
            key=key,
            reset_cache=state.reset_cache,
        )
        return new_state, transition


def _check_int(name: str, value: Any) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
