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


def build_heads(module: nn.Module) -> None:
    """The value head ``head`` (``num_tasks`` outputs) and the policy head (``logits``, or ``mean``
    and ``std``) of a V-MPO network; called from its ``setup``. The names are parameter-tree keys."""
    module.head = nn.Dense(module.num_tasks)
    small = nn.initializers.variance_scaling(1e-2, "fan_in", "uniform")
    if module.discrete:
        module.logits = nn.Dense(module.num_outputs, kernel_init=small)
    else:
        module.mean = nn.Dense(module.num_outputs, kernel_init=small)
        module.std = nn.Dense(module.num_outputs, kernel_init=small)


def policy_output(module: nn.Module, h):
    """``logits``, or ``(mean, std)`` with the std ``init_std`` at a zero pre-activation, of the
    heads :func:`build_heads` made, at features ``h``."""
    if module.discrete:
        return module.logits(h)
    std = nn.softplus(module.std(h)) * (module.init_std / nn.softplus(0.0)) + module.min_std
    mean = module.mean(h)
    return (jnp.tanh(mean) if module.tanh_mean else mean), std


def value_output(module: nn.Module, h):
    """The value head at ``h``: ``[...]`` for one task, ``[..., num_tasks]`` for several."""
    value = module.head(h)
    return value[..., 0] if module.num_tasks == 1 else value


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
        build_heads(self)

    def _policy_head(self, h):
        return policy_output(self, h)

    def policy(self, obs):
        """The policy output alone: with separate torsos the value torso is not run
        (acting and the old policy's KL term need only this)."""
        return self._policy_head(self.torso(obs) if self.shared_torso else self.policy_torso(obs))

    def _value_head(self, h):
        return value_output(self, h)

    def value(self, obs):
        return self._value_head(self.torso(obs) if self.shared_torso else self.value_torso(obs))

    def __call__(self, obs):
        if self.shared_torso:
            h = self.torso(obs)
            return self._policy_head(h), self._value_head(h)
        return self.policy(obs), self.value(obs)
