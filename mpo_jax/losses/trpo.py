"""TRPO's objective: the importance-sampled surrogate and the mean KL of its trust region.

TRPO: Schulman, Levine, Moritz, Jordan, Abbeel 2015, "Trust Region Policy
Optimization" (ICML); the project's summary is the trust-region half of
``shared/seeds/004_*.txt`` (slides "Surrogate Loss Function", "Improvement
Theorem", "Trust Region Policy Optimization"). Equations are labelled (T1)-(T6)
and cited by label in the code; (T3)-(T6), the natural-gradient optimiser that
minimises (T1) under (T2), are in :mod:`mpo_jax.agents.trpo.natural_gradient`.

(T1) Importance-sampled surrogate (paper eq. 14, single-path estimator), minimised:
     ``L(theta) = - mean_B [ pi_theta(a|s) / pi_old(a|s) * A(s, a) ]``.

(T2) Trust region: ``KLbar(theta) = mean_B KL(pi_old(.|s) || pi_theta(.|s)) <= delta``.

Advantages are GAE(gamma, lambda) (:func:`mpo_jax.losses.returns.gae_advantages`).

Shape legend:
  ``B``  flattened batch of samples (time x environments)
  ``D``  action dimensions (diagonal Gaussian), ``K`` discrete actions

Every function here is wrapped in ``jax.jit``.
"""

from __future__ import annotations

from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp

from mpo_jax.losses.kl import categorical_kl, gaussian_kl

Array = chex.Array

sg = jax.lax.stop_gradient


class SurrogateExtras(NamedTuple):
    """``ratio_mean``: mean importance ratio pi / pi_old (1 at theta_old)."""

    ratio_mean: Array


@jax.jit
def surrogate_loss(log_prob: Array, old_log_prob: Array, advantages: Array) -> tuple[Array, SurrogateExtras]:
    """(T1) ``- mean_B [exp(log pi - log pi_old) A]``.

    Args:
      log_prob: ``[B]`` ``log pi_theta(a|s)`` (differentiated).
      old_log_prob: ``[B]`` ``log pi_old(a|s)`` (stop-gradiented here).
      advantages: ``[B]`` advantages (stop-gradiented here).

    Returns:
      ``(loss, SurrogateExtras)``; the loss is a scalar.
    """
    chex.assert_rank(log_prob, 1)
    chex.assert_equal_shape([log_prob, old_log_prob, advantages])
    ratio = jnp.exp(log_prob - sg(old_log_prob))
    return -jnp.mean(ratio * sg(advantages)), SurrogateExtras(sg(jnp.mean(ratio)))


@jax.jit
def categorical_mean_kl(old_logits: Array, logits: Array) -> Array:
    """(T2) ``mean_B KL(pi_old || pi)`` for categoricals; ``[B, K]`` logits in, scalar out.

    The old logits are stop-gradiented, so derivatives are with respect to ``pi`` only.
    """
    chex.assert_rank(logits, 2)
    return jnp.mean(categorical_kl(sg(old_logits), logits))


@jax.jit
def gaussian_mean_kl(old_mean: Array, old_std: Array, mean: Array, std: Array) -> Array:
    """(T2) ``mean_B KL(pi_old || pi)`` for diagonal Gaussians; ``[B, D]`` in, scalar out.

    The old statistics are stop-gradiented.
    """
    chex.assert_rank(mean, 2)
    return jnp.mean(gaussian_kl(sg(old_mean), sg(old_std), mean, std))
