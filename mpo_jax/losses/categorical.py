"""Categorical (distributional) critics: a return distribution on a fixed support of atoms.

Bellemare, Dabney & Munos 2017, "A Distributional Perspective on Reinforcement Learning"
(C51): the critic outputs probabilities ``p_i`` on atoms ``z_1 < ... < z_K`` spaced
evenly on ``[v_min, v_max]``; a Bellman target ``r + gamma z_j`` of a next-state
distribution generally falls between atoms, so its mass is split between the two
nearest atoms in proportion to the distance (the projection ``Phi`` of C51's
Algorithm 1); the critic then minimises the cross-entropy to the projected target.
Acme's DMPO uses this critic inside MPO: the E-step reads the mean ``sum_i p_i z_i``.

Shape legend: ``K`` atoms; leading axes ``...`` are any batch shape.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp

Array = chex.Array


def atoms(v_min: float, v_max: float, num_atoms: int) -> Array:
    """``[K]`` evenly spaced support from ``v_min`` to ``v_max`` (both included)."""
    if not num_atoms >= 2 or not v_max > v_min:
        raise ValueError(f"need num_atoms >= 2 and v_max > v_min, got {num_atoms}, [{v_min}, {v_max}]")
    return jnp.linspace(v_min, v_max, num_atoms)


def categorical_projection(values: Array, probs: Array, support: Array) -> Array:
    """Projects the distribution with mass ``probs`` at ``values`` onto ``support`` (C51's Phi).

    Each value is clipped to ``[z_1, z_K]`` and its mass split between the two atoms
    around it, linearly in the distance (a value on an atom gives it all the mass).
    The result has the same mean as the clipped input distribution.

    Args:
      values: ``[..., M]`` positions of the input distribution's masses (e.g.
        ``r + gamma * z`` for the next state's atoms).
      probs: ``[..., M]`` their masses (each row sums to one).
      support: ``[K]`` evenly spaced atoms.

    Returns:
      ``[..., K]`` probabilities on ``support`` (rows sum to one).
    """
    chex.assert_equal_shape([values, probs])
    chex.assert_rank(support, 1)
    v_min, v_max = support[0], support[-1]
    delta = (v_max - v_min) / (support.shape[0] - 1)
    b = (jnp.clip(values, v_min, v_max) - v_min) / delta  # fractional atom index, [..., M]
    # Weight of atom k from a mass at index b: max(0, 1 - |b - k|) (the hat function).
    k = jnp.arange(support.shape[0], dtype=values.dtype)
    hat = jnp.maximum(0.0, 1.0 - jnp.abs(b[..., :, None] - k))  # [..., M, K]
    return jnp.sum(probs[..., :, None] * hat, axis=-2)


def categorical_mean(logits: Array, support: Array) -> Array:
    """``[...]`` mean ``sum_k softmax(logits)_k z_k`` of ``[..., K]`` logits."""
    return jnp.sum(jax.nn.softmax(logits, axis=-1) * support, axis=-1)


def categorical_td_targets(
    reward: Array, discount: Array, next_probs: Array, support: Array, gamma: float | Array
) -> Array:
    """One-step distributional targets ``Phi(r + gamma d Z')``.

    Args:
      reward: ``[...]`` rewards ``r_t``.
      discount: ``[...]`` env discounts ``d_t`` (0 at a termination, 1 otherwise).
      next_probs: ``[..., K]`` the next state's return distribution (e.g. the target
        critic's at ``a' ~ pi``, averaged over the sampled ``a'``). Stop-gradiented.
      support: ``[K]``.
      gamma: the agent's discount.

    Returns:
      ``[..., K]`` target probabilities (stop-gradiented).
    """
    chex.assert_equal_shape([reward, discount])
    chex.assert_equal_shape_prefix([reward, next_probs], reward.ndim)
    values = reward[..., None] + (gamma * discount)[..., None] * support  # [..., K]
    return jax.lax.stop_gradient(categorical_projection(values, jax.lax.stop_gradient(next_probs), support))


def categorical_cross_entropy(logits: Array, target_probs: Array) -> Array:
    """``[...]`` cross-entropy ``-sum_k p_k log softmax(logits)_k`` (the critic's loss per sample)."""
    chex.assert_equal_shape([logits, target_probs])
    return -jnp.sum(jax.lax.stop_gradient(target_probs) * jax.nn.log_softmax(logits, axis=-1), axis=-1)
