"""V-MPO's feed-forward network: policy and value in one flax module.

The recurrent network is :class:`mpo_jax.agents.vmpo.recurrent.RecurrentVMPONet`.
The module names (``torso`` or ``policy_torso`` / ``value_torso``, ``head``,
``logits`` or ``mean`` / ``std``) are the keys of the parameter tree that
checkpoints store, and :func:`mpo_jax.agents.vmpo.popart.popart_update` rescales
the Dense layer named ``head``.
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax.numpy as jnp

from mpo_jax.networks import LayerNormMLP


class VMPONet(nn.Module):
    """Policy and value in one module: separate torsos, or one shared torso.

    Returns ``(policy_out, value)`` with ``policy_out = (mean, std)`` for a Gaussian
    policy in ``[-1, 1]`` units or ``logits`` for a categorical one. The value head
    is the Dense layer named ``head`` (PopArt rescales it), with ``num_tasks``
    outputs: the value is ``[...]`` for one task, ``[..., num_tasks]`` for several.
    """

    discrete: bool
    num_outputs: int  # action dims, or number of discrete actions
    policy_hidden_sizes: Sequence[int]
    value_hidden_sizes: Sequence[int]
    shared_torso: bool
    activation: str
    init_std: float
    min_std: float
    tanh_mean: bool = True  # False: a linear mean head (the env clips what leaves the box)
    num_tasks: int = 1

    def setup(self):
        if self.shared_torso:
            self.torso = LayerNormMLP(self.policy_hidden_sizes, self.activation)
        else:
            self.policy_torso = LayerNormMLP(self.policy_hidden_sizes, self.activation)
            self.value_torso = LayerNormMLP(self.value_hidden_sizes, self.activation)
        self.head = nn.Dense(self.num_tasks)
        small = nn.initializers.variance_scaling(1e-2, "fan_in", "uniform")
        if self.discrete:
            self.logits = nn.Dense(self.num_outputs, kernel_init=small)
        else:
            self.mean = nn.Dense(self.num_outputs, kernel_init=small)
            self.std = nn.Dense(self.num_outputs, kernel_init=small)

    def _policy_head(self, h):
        if self.discrete:
            return self.logits(h)
        std = nn.softplus(self.std(h)) * (self.init_std / nn.softplus(0.0)) + self.min_std
        mean = self.mean(h)
        return (jnp.tanh(mean) if self.tanh_mean else mean), std

    def policy(self, obs):
        """The policy output alone: with separate torsos the value torso is not run
        (acting and the old policy's KL term need only this)."""
        return self._policy_head(self.torso(obs) if self.shared_torso else self.policy_torso(obs))

    def _value_head(self, h):
        value = self.head(h)
        return value[..., 0] if self.num_tasks == 1 else value

    def value(self, obs):
        return self._value_head(self.torso(obs) if self.shared_torso else self.value_torso(obs))

    def __call__(self, obs):
        if self.shared_torso:
            h = self.torso(obs)
            return self._policy_head(h), self._value_head(h)
        return self.policy(obs), self.value(obs)
