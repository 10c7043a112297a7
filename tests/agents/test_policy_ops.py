"""PolicyOps: how an agent's Gaussian action reaches the env's box (clipped or tanh-squashed)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpo_jax.agents.policy_ops import make_policy_ops
from mpo_jax.envs.core import EnvSpec


def _spec():
    return EnvSpec(name="t", obs_size=3, action_size=2, action_low=np.array([-2.0, 0.0], np.float32),
                   action_high=np.array([2.0, 10.0], np.float32), episode_length=10, discrete=False, num_actions=None)


def test_clip_and_tanh_map_agent_actions_into_the_env_bounds():
    u = jnp.array([[-3.0, 0.5], [0.25, 4.0]])
    clip, squash = make_policy_ops(_spec()), make_policy_ops(_spec(), "tanh")
    # low + (b + 1) / 2 (high - low), b = clip(u) or tanh(u), by hand:
    np.testing.assert_allclose(clip.to_env_action(u), [[-2.0, 7.5], [0.5, 10.0]], rtol=1e-6)
    b = np.tanh(np.asarray(u))
    np.testing.assert_allclose(squash.to_env_action(u), np.stack([2.0 * b[:, 0], 5.0 * (b[:, 1] + 1.0)], axis=1),
                               rtol=1e-6)
    # The agent's own quantities stay those of the Gaussian in u: log-density, samples and the mode.
    mean, std = jnp.array([[0.3, -1.2]]), jnp.array([[0.5, 2.0]])
    a = jnp.array([[1.0, 0.0]])
    expected = np.sum(-0.5 * ((np.asarray(a) - mean) / std) ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi))
    for ops in (clip, squash):
        np.testing.assert_allclose(ops.log_prob((mean, std), a), [expected], rtol=1e-5)
        np.testing.assert_allclose(ops.mode((mean, std)), mean)
        key = jax.random.PRNGKey(0)
        np.testing.assert_allclose(ops.sample((mean, std), key), clip.sample((mean, std), key))


def test_an_unknown_squash_is_refused():
    with pytest.raises(ValueError, match="allowed clip, tanh"):
        make_policy_ops(_spec(), "sigmoid")
