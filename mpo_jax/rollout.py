"""Vmapped rollouts shared by the agents (pure, jittable).

Legend: ``T`` steps of the unroll, ``E`` envs.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp


class Unroll(NamedTuple):
    """``T`` steps of all envs, time-major ``[T, E, ...]``.

    ``action`` is what the agent chose (e.g. the raw Gaussian sample), which may
    differ from what the env received (clipped and rescaled); ``aux`` holds whatever
    the acting function returned besides (behaviour log-probabilities, ...).
    """

    obs: jax.Array
    action: jax.Array
    reward: jax.Array
    discount: jax.Array
    done: jax.Array
    next_obs: jax.Array
    aux: Any


class EpisodeStats(NamedTuple):
    """Sum and count of the returns of episodes that ended during the unroll, and the
    number of env steps whose simulator diverged (``Transition.diverged``)."""

    return_sum: jax.Array
    count: jax.Array
    diverged: jax.Array | float = 0.0


def unroll(env, act_fn: Callable[[Any, jax.Array], tuple[jax.Array, jax.Array, Any]],
           env_state, key: jax.Array, num_steps: int) -> tuple[Any, Unroll, EpisodeStats]:
    """Runs ``num_steps`` steps of the vmapped ``env`` under ``lax.scan``.

    Args:
      env: a :class:`mpo_jax.envs.VecEnv`.
      act_fn: ``(env_state, key) -> (agent_action, env_action, aux)``; it reads the
        current observation (and, to normalise it, the statistics) from ``env_state``.
      env_state: the env's state.
      key: PRNG key, split into one key per step.
      num_steps: ``T``.

    Returns:
      ``(env_state, Unroll, EpisodeStats)``.
    """

    def one_step(state, step_key):
        agent_action, env_action, aux = act_fn(state, step_key)
        state, tr = env.step(state, env_action)
        row = Unroll(tr.obs, agent_action, tr.reward, tr.discount, tr.done, tr.next_obs, aux)
        return state, (row, jnp.sum(tr.episode_return * tr.done), jnp.sum(tr.done), jnp.sum(tr.diverged))

    env_state, (rows, ret_sum, count, diverged) = jax.lax.scan(
        one_step, env_state, jax.random.split(key, num_steps))
    return env_state, rows, EpisodeStats(jnp.sum(ret_sum), jnp.sum(count), jnp.sum(diverged))


def mean_episode_return(stats: EpisodeStats, previous: jax.Array) -> jax.Array:
    """Mean return of the episodes in ``stats``, or ``previous`` when none ended."""
    return jnp.where(stats.count > 0, stats.return_sum / jnp.maximum(stats.count, 1.0), previous)


_RETURN_SUM = "train/episode_return_sum"
_EPISODES = "train/episodes"
DIVERGED = "train/diverged_steps"


def iteration_episode_metrics(stats: EpisodeStats) -> dict[str, jax.Array]:
    """Per-iteration episode sums, to be reduced over a chunk by :func:`chunk_metrics`."""
    return {_RETURN_SUM: stats.return_sum, _EPISODES: stats.count,
            DIVERGED: jnp.asarray(stats.diverged, jnp.float32)}


def chunk_metrics(metrics: dict[str, jax.Array], previous_return: jax.Array):
    """Reduces the ``[iterations]`` metrics of a chunk.

    Losses and duals are averaged; the episode sums become ``train/episode_return``
    (mean return of the episodes that ended in the chunk, or ``previous_return``
    when none did, so the metric never turns NaN), ``train/episodes`` and
    ``train/diverged_steps`` (env steps of the chunk whose simulator diverged).

    Returns:
      ``(metrics, latest_return)``.
    """
    metrics = dict(metrics)
    episodes = EpisodeStats(jnp.sum(metrics.pop(_RETURN_SUM)), jnp.sum(metrics.pop(_EPISODES)))
    diverged = jnp.sum(metrics.pop(DIVERGED))
    metrics = jax.tree.map(jnp.mean, metrics)
    metrics[DIVERGED] = diverged
    latest = mean_episode_return(episodes, previous_return)
    metrics["train/episode_return"] = latest
    metrics["train/episodes"] = episodes.count
    return metrics, latest
