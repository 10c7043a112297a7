"""Jittable evaluation: one full episode in each env of a batch."""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp

from mpo_jax.envs.wrappers import VecEnv
from mpo_jax.running_stats import RunningStats, normalize


def evaluate_episodes(
    env: VecEnv,
    act_fn: Callable[[jax.Array, jax.Array], jax.Array],
    key: jax.Array,
    *,
    obs_stats: RunningStats | None = None,
    policy_state: Any = None,
    observe: Callable[[Any, Any], Any] | None = None,
    copies: int | None = None,
) -> dict[str, jax.Array]:
    """Runs the first episode of every env in ``env`` and reports its return.

    The batch is reset and stepped ``env.spec.episode_length`` times under
    ``lax.scan``, so every env finishes at least one episode (the time limit
    truncates it at the last step at the latest). Each env's return and length
    count only up to its first ``done``; steps after an auto-reset are masked out.

    Args:
      env: the batched environment (``E = env.num_envs`` episodes are run).
      act_fn: ``(obs [E, O], key) -> action [E, A]``; e.g. the deterministic
        policy with its parameters closed over.
      key: PRNG key, split for the reset and for every ``act_fn`` call.
      obs_stats: if given, ``act_fn`` receives ``normalize(obs_stats, obs)``
        (e.g. the training normaliser, which is not updated here); if ``None``
        it receives the raw observation.
      policy_state: for a policy that carries state across steps (a recurrent core):
        its initial value. ``act_fn`` is then ``(obs, key, policy_state) -> (action,
        pending)`` and ``observe(pending, transition) -> policy_state`` gives the state
        of the next step (e.g. reset where ``transition.done``).
      observe: required with ``policy_state``.
      copies: if given (``C >= 1``), every episode is run ``C`` times side by side in the
        same loop, each copy from the same reset (the same ``key``), so ``C`` policies
        are compared on the same start states for the cost of one wider batch rather
        than ``C`` loops. ``act_fn`` then sees all ``C * E`` rows at once, copy-major
        (row ``c * E + i`` is env ``i`` of copy ``c``), with the same step key for every
        copy, and ``policy_state`` has ``C * E`` rows too. Up to its first ``done`` a
        copy's episodes are those a separate call with the same key and its actions
        would give.

    Returns:
      ``{"return_mean": [], "return_std": [], "length_mean": [], "returns": [E],
      "lengths": [E]}`` (float32; ``lengths`` int32); with ``copies``, every entry has a
      leading axis ``C`` (``returns`` ``[C, E]``, ``return_mean`` ``[C]``, ...).
    """
    if (policy_state is None) != (observe is None):
        raise ValueError("evaluate_episodes: policy_state and observe go together (a stateful policy needs both)")
    reset_key, act_key = jax.random.split(key)
    state = env.reset(reset_key)
    if copies is not None:
        state = env.tile_state(state, copies)
        env = env.tiled(copies)
    num_envs = env.num_envs

    def one_step(carry, step_key):
        state, pstate, returns, lengths, running = carry
        obs = state.obs if obs_stats is None else normalize(obs_stats, state.obs)
        if observe is None:
            action = act_fn(obs, step_key)
        else:
            action, pending = act_fn(obs, step_key, pstate)
        state, transition = env.step(state, action)
        if observe is not None:
            pstate = observe(pending, transition)
        returns = returns + jnp.where(running, transition.reward, 0.0)
        lengths = lengths + running.astype(jnp.int32)
        running = jnp.logical_and(running, transition.done < 0.5)
        return (state, pstate, returns, lengths, running), None

    carry = (
        state,
        policy_state,
        jnp.zeros((num_envs,), jnp.float32),
        jnp.zeros((num_envs,), jnp.int32),
        jnp.ones((num_envs,), bool),
    )
    step_keys = jax.random.split(act_key, env.spec.episode_length)
    (_, _, returns, lengths, _), _ = jax.lax.scan(one_step, carry, step_keys)
    if copies is not None:
        returns = returns.reshape(copies, -1)
        lengths = lengths.reshape(copies, -1)
    return {
        "return_mean": jnp.mean(returns, axis=-1),
        "return_std": jnp.std(returns, axis=-1),
        "length_mean": jnp.mean(lengths.astype(jnp.float32), axis=-1),
        "returns": returns,
        "lengths": lengths,
    }
