"""TRPO's surrogate loss against its closed form."""

import jax
import jax.numpy as jnp
import numpy as np

from mpo_jax.losses import trpo


def test_surrogate_at_old_policy_is_minus_mean_advantage():
    lp = jnp.log(jnp.array([0.2, 0.5, 0.9]))
    adv = jnp.array([1.0, -2.0, 4.0])
    loss, e = trpo.surrogate_loss(lp, lp, adv)
    np.testing.assert_allclose(loss, -1.0, rtol=1e-6)
    np.testing.assert_allclose(e.ratio_mean, 1.0, rtol=1e-6)
    # Gradient of -mean(ratio A) at ratio 1 is -A / B per log-prob.
    np.testing.assert_allclose(jax.grad(lambda l: trpo.surrogate_loss(l, lp, adv)[0])(lp), -adv / 3, rtol=1e-6)
    # Extras are reporting only: no gradient through them.
    np.testing.assert_array_equal(jax.grad(lambda l: trpo.surrogate_loss(l, lp, adv)[1].ratio_mean)(lp), 0.0)
