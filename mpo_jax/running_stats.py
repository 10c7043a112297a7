"""Running mean / variance of observations, merged batch by batch on device.

Legend: ``O`` observation size, ``...`` any leading batch dimensions.

The statistics are a pytree (:class:`RunningStats`) so they live inside the
environment state and the train state and are updated inside the compiled
program. Batches are merged with the parallel form of Welford's algorithm
(Chan, Golub & LeVeque 1979): each batch's mean and centred second moment are
computed in two passes and combined with the running ones, which avoids the
catastrophic cancellation of the naive ``E[x^2] - E[x]^2`` formula.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

# Added to the variance before the square root in :func:`normalize`.
VARIANCE_EPSILON = 1e-8


class RunningStats(NamedTuple):
    """Running moments of a stream of vectors.

    Attributes:
      mean: ``[O]`` float32 running mean.
      var: ``[O]`` float32 running (population) variance.
      count: scalar float32, number of vectors merged so far. Zero means "no data"
        (always the case when normalisation is off): ``mean`` is then 0, ``var`` 1,
        and :func:`normalize` returns its input unchanged, unclipped.
    """

    mean: jax.Array
    var: jax.Array
    count: jax.Array


def init_stats(size: int) -> RunningStats:
    """Identity statistics for vectors of length ``size``.

    Args:
      size: observation size ``O`` (a positive Python int).

    Returns:
      ``RunningStats`` with mean 0, var 1 and count 0.
    """
    if not isinstance(size, int) or isinstance(size, bool) or size < 1:
        raise ValueError(f"init_stats: size must be a positive int, got {size!r}")
    return RunningStats(
        mean=jnp.zeros((size,), jnp.float32),
        var=jnp.ones((size,), jnp.float32),
        count=jnp.zeros((), jnp.float32),
    )


def update_stats(stats: RunningStats, batch: jax.Array, axis_name=None) -> RunningStats:
    """Merges a batch of vectors into the running statistics.

    Args:
      stats: current statistics, ``mean``/``var`` of shape ``[O]``.
      batch: ``[..., O]`` new vectors; all leading dimensions are flattened. An
        empty batch leaves the statistics unchanged.
      axis_name: optional name of a mapped device axis (``shard_map``) over which
        equal-sized shares of the batch are spread; the merged batch is then the
        union of all devices' shares (same two-pass moments, reduced with
        ``pmean`` / ``psum``), and the result is the same on every device.

    Returns:
      Statistics of the union of the data seen before and ``batch``.
    """
    size = stats.mean.shape[-1]
    if batch.ndim < 1 or batch.shape[-1] != size:
        raise ValueError(
            f"update_stats: batch must have shape [..., {size}], got {batch.shape}"
        )
    flat = jnp.reshape(batch, (-1, size)).astype(jnp.float32)
    batch_count = flat.shape[0]
    if batch_count == 0:
        return stats
    batch_mean = jnp.mean(flat, axis=0)
    if axis_name is not None:
        batch_mean = jax.lax.pmean(batch_mean, axis_name)
    # Second pass around the batch mean (stable even when |mean| >> std).
    batch_m2 = jnp.sum(jnp.square(flat - batch_mean), axis=0)
    if axis_name is not None:
        batch_m2 = jax.lax.psum(batch_m2, axis_name)
        batch_count = batch_count * jax.lax.axis_size(axis_name)

    count = stats.count
    total = count + batch_count
    delta = batch_mean - stats.mean
    # Weight of the batch in the merged mean; count == 0 gives weight 1, so the
    # identity prior (mean 0, var 1) is discarded exactly on the first update.
    batch_weight = batch_count / total
    mean = stats.mean + delta * batch_weight
    m2 = stats.var * count + batch_m2 + jnp.square(delta) * count * batch_weight
    var = m2 / total
    return RunningStats(mean=mean, var=var, count=total)


def normalize(stats: RunningStats, x: jax.Array, clip: float | None = 10.0) -> jax.Array:
    """Standardises ``x`` with the running statistics.

    Args:
      stats: statistics with ``mean``/``var`` of shape ``[O]``.
      x: ``[..., O]`` vectors (raw observations).
      clip: the result is clipped into ``[-clip, clip]``; ``None`` disables it.

    Returns:
      ``clip((x - mean) / sqrt(var + 1e-8))``, same shape as ``x``, float32; ``x``
      itself (as float32, not clipped) while ``stats.count`` is 0, so statistics
      that never saw data (``normalize_observations=False``) leave observations raw.
    """
    x = jnp.asarray(x, jnp.float32)
    z = (x - stats.mean) / jnp.sqrt(stats.var + VARIANCE_EPSILON)
    if clip is not None:
        z = jnp.clip(z, -clip, clip)
    return jnp.where(stats.count > 0, z, x).astype(jnp.float32)
