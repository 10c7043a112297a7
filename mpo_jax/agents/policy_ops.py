"""Action-space plumbing shared by the agents: one place that knows how a policy's
output becomes an env action, a sample, a log-density and a deterministic action.

A policy output is ``(mean, std)`` of a diagonal Gaussian in the normalised box
``[-1, 1]^D`` for continuous tasks, or ``logits [..., K]`` for discrete ones.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp

from mpo_jax.configs import ACTION_SQUASHES
from mpo_jax.distributions import categorical_log_prob, gaussian_log_prob, gaussian_sample
from mpo_jax.envs import evaluate_episodes
from mpo_jax.running_stats import normalize


class PolicyOps(NamedTuple):
    """Pure functions for one env spec.

    Attributes:
      to_env_action: agent action (raw Gaussian sample or index) -> what ``env.step`` takes;
        continuous samples are clipped (or tanh-squashed) to ``[-1, 1]`` and mapped to the env's bounds.
      sample: ``(policy_out, key) -> action``.
      log_prob: ``(policy_out, action) -> [...]``.
      mode: ``policy_out -> action`` (mean or argmax), for evaluation.
      to_box: continuous agent action -> the normalised box ``[-1, 1]`` (clip or tanh), before
        the env's bounds; the identity for discrete tasks.
    """

    to_env_action: Callable[[jax.Array], jax.Array]
    sample: Callable[[Any, jax.Array], jax.Array]
    log_prob: Callable[[Any, jax.Array], jax.Array]
    mode: Callable[[Any], jax.Array]
    to_box: Callable[[jax.Array], jax.Array]


def make_policy_ops(spec, squash: str = "clip") -> PolicyOps:
    """:class:`PolicyOps` for an :class:`mpo_jax.envs.EnvSpec`.

    ``squash`` (continuous tasks) says how an agent action ``u`` (a Gaussian sample, or the
    mean for evaluation) reaches the box: ``"clip"`` clips it to ``[-1, 1]``; ``"tanh"`` maps
    it through ``tanh`` (a tanh-squashed Gaussian: the agent keeps ``u``, so its log-density
    and KLs stay those of the Gaussian, and the evaluation action ``tanh(mean)`` is the
    median of the squashed distribution that is trained)."""
    if squash not in ACTION_SQUASHES:
        raise ValueError(f"squash={squash!r}: allowed {', '.join(ACTION_SQUASHES)}")
    if spec.discrete:
        return PolicyOps(
            to_env_action=lambda a: a,
            sample=lambda logits, key: jax.random.categorical(key, logits),
            log_prob=categorical_log_prob,
            mode=lambda logits: jnp.argmax(logits, axis=-1),
            to_box=lambda a: a,
        )
    low = jnp.asarray(spec.action_low, jnp.float32)
    high = jnp.asarray(spec.action_high, jnp.float32)
    to_box = jnp.tanh if squash == "tanh" else (lambda a: jnp.clip(a, -1.0, 1.0))
    return PolicyOps(
        to_env_action=lambda a: low + (to_box(a) + 1.0) * 0.5 * (high - low),
        sample=lambda out, key: gaussian_sample(key, out[0], out[1]),
        log_prob=lambda out, a: gaussian_log_prob(a, out[0], out[1]),
        mode=lambda out: out[0],
        to_box=to_box,
    )


def evaluate_policy(eval_env, ops: PolicyOps, policy_fn: Callable[[jax.Array], Any], obs_stats, key) -> dict:
    """Full evaluation episodes with the deterministic action ``ops.mode``.

    Args:
      eval_env: the separate evaluation :class:`VecEnv`.
      ops: the :class:`PolicyOps` of the task.
      policy_fn: normalised observations ``[E, O]`` -> policy output.
      obs_stats: the *training* env's running statistics (the policy was trained on them).
      key: PRNG key for the evaluation resets.

    Returns:
      ``{"eval/return_mean", "eval/return_std", "eval/return_min", "eval/return_max",
      "eval/length_mean"}`` (min and max over the episodes: the learning curve's band).
    """

    def act_fn(obs, _key):
        return ops.to_env_action(ops.mode(policy_fn(normalize(obs_stats, obs))))

    return mode_metrics(evaluate_episodes(eval_env, act_fn, key))


def evaluate_policy_alongside(eval_env, ops: PolicyOps, policy_fn: Callable[[jax.Array], Any], obs_stats, key,
                              others: Sequence[Callable[[jax.Array, Any, jax.Array], jax.Array]]
                              ) -> tuple[dict, list[dict]]:
    """:func:`evaluate_policy` together with other ways of acting, in one episode loop.

    Every evaluation episode is run ``1 + len(others)`` times side by side from the same
    reset (copies of :func:`mpo_jax.envs.evaluate_episodes`): the first copy acts with
    ``ops.mode``, copy ``i + 1`` with ``others[i]``, and the policy is applied once to the
    observations of all. Each copy's episodes equal those of a separate evaluation with the
    same key. ``others[0]`` gets the step's key, ``others[i]`` for ``i >= 1`` that key folded
    with ``i``, so no two copies draw the same noise.

    Args:
      eval_env, ops, policy_fn, obs_stats, key: as in :func:`evaluate_policy`.
      others: each ``(normalised obs [E, O], policy output for those rows, step key) -> agent
        action`` (what ``ops.to_env_action`` takes), e.g. a sample of the policy.

    Returns:
      ``(metrics, results)``: :func:`evaluate_policy`'s metrics of the mode, and for each of
      ``others`` its copy's ``{"return_mean", "return_std", "length_mean", "returns" [E],
      "lengths" [E]}``.
    """
    num_envs = eval_env.num_envs
    copies = 1 + len(others)

    def act_fn(obs, step_key):
        obs = normalize(obs_stats, obs)
        out = policy_fn(obs)
        rows = lambda c: jax.tree.map(lambda x: x[c * num_envs:(c + 1) * num_envs], out)
        actions = [ops.mode(rows(0))]
        for i, act in enumerate(others):
            k = step_key if i == 0 else jax.random.fold_in(step_key, i)
            actions.append(act(obs[(i + 1) * num_envs:(i + 2) * num_envs], rows(i + 1), k))
        return ops.to_env_action(jnp.concatenate(actions, axis=0))

    results = evaluate_episodes(eval_env, act_fn, key, copies=copies)
    per_copy = [{name: value[c] for name, value in results.items()} for c in range(copies)]
    return mode_metrics(per_copy[0]), per_copy[1:]


def mode_metrics(episodes: dict) -> dict:
    """The ``eval/...`` metrics of :func:`evaluate_policy` from the result of
    :func:`mpo_jax.envs.evaluate_episodes` for one batch."""
    returns = episodes["returns"]
    return {"eval/return_mean": episodes["return_mean"], "eval/return_std": episodes["return_std"],
            "eval/return_min": jnp.min(returns), "eval/return_max": jnp.max(returns),
            "eval/length_mean": episodes["length_mean"]}
