"""PopArt (van Hasselt et al. 2016, "Learning values across many orders of magnitude"):
value-target statistics and the value-head rescaling that preserves the outputs.

V-MPO (``popart=True``) regresses the value head on targets normalised by
:class:`PopArtStats` and, after each update of the statistics, rescales the Dense
layer named ``head`` of its network (:class:`mpo_jax.agents.vmpo.networks.VMPONet`,
:class:`mpo_jax.agents.vmpo.recurrent.RecurrentVMPONet`) so that the denormalised
values are unchanged.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


class PopArtStats(NamedTuple):
    mean: jax.Array
    variance: jax.Array  # tracked directly: second_moment - mean**2 cancels in float32 for large returns
    count: jax.Array  # updates so far (int32): the first ones average exactly

    @property
    def std(self):
        return jnp.sqrt(jnp.maximum(self.variance, 1e-4))


def popart_update(params, popart: PopArtStats, targets: jax.Array, step_size: float, axis_name=None,
                  task_ids: jax.Array | None = None):
    """Moves the value-target statistics and rescales the value head so that the
    denormalised outputs ``v * std + mean`` are unchanged ("preserving outputs
    precisely", van Hasselt et al. 2016, eq. 6-7).

    The paper averages the first and second moments, ``std = sqrt(nu - mu^2)``. In
    float32 that difference loses the variance once ``|mean| >> std`` (targets of
    mean 1e4 and std 5: ``nu ~ 1e8``, whose float32 spacing is 8, so the std came out
    at the 1e-2 floor). Here the mean and the variance are averaged instead, as the
    moments of the same mixture: with ``d = m_batch - m``,

        m'   = m + beta d
        var' = (1 - beta) var + beta var_batch + beta (1 - beta) d^2,

    which equals ``nu' - m'^2`` of the paper's update exactly in real arithmetic, and
    ``var_batch`` is taken about the batch mean.

    Args:
      params: :class:`VMPONet` params whose Dense ``head`` gives the normalised value.
      popart: current statistics.
      targets: value targets of the new batch (any shape).
      step_size: exponential-average rate beta. The t-th update uses
        ``max(beta, 1 / t)``: the first 1 / beta updates are the exact running
        average of the batches seen (the first sets the statistics to its own
        moments), later ones an exponential average over the last ~1 / beta. A
        plain average started from (mean 0, variance 1) would stay near its
        prior for ~1 / beta updates (at beta = 3e-4, mean 4 for targets of 100 after
        150 iterations), i.e. hardly normalise at all.
      axis_name: optional mapped device axis holding equal shares of the targets;
        the batch moments are then those of the global batch.
      task_ids: multi-task statistics (``popart.mean`` of shape ``[n]``, a head of
        ``n`` outputs): the task of each target, an int array broadcastable to
        ``targets``; each task's statistics move with the moments of its own targets
        only, and each head output is rescaled with its task's (one shared ``count``:
        every task is updated every time).

    Returns:
      ``(params, popart)`` after the update.
    """
    count = popart.count + 1
    beta = jnp.maximum(step_size, 1.0 / count.astype(popart.mean.dtype))
    if task_ids is None:
        mean = jnp.mean if axis_name is None else (lambda x: jax.lax.pmean(jnp.mean(x), axis_name))
        batch_mean = mean(targets)
        batch_var = mean(jnp.square(targets - batch_mean))
    else:
        if axis_name is not None:
            raise ValueError("popart_update: per-task statistics are single-device only (axis_name=None)")
        num_tasks = popart.mean.shape[-1]
        flat = targets.reshape(-1)
        weights = jax.nn.one_hot(jnp.broadcast_to(task_ids, targets.shape).reshape(-1), num_tasks)  # [B, n]
        counts = jnp.maximum(jnp.sum(weights, axis=0), 1.0)
        batch_mean = jnp.sum(weights * flat[:, None], axis=0) / counts
        batch_var = jnp.sum(weights * jnp.square(flat[:, None] - batch_mean), axis=0) / counts
    delta = batch_mean - popart.mean
    new = PopArtStats(
        popart.mean + beta * delta,
        (1 - beta) * popart.variance + beta * batch_var + beta * (1 - beta) * jnp.square(delta),
        count,
    )
    head = params["params"]["head"]
    head = {
        "kernel": head["kernel"] * (popart.std / new.std),
        "bias": (popart.std * head["bias"] + popart.mean - new.mean) / new.std,
    }
    return dict(params, params=dict(params["params"], head=head)), new
