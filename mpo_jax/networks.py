"""Flax networks shared by the agents.

Actions inside the agents live in the normalised box ``[-1, 1]^D``; the agents
map them to the env's bounds. Policies output the mean and standard deviation
of a diagonal Gaussian; critics take ``(obs, action)``.
"""

from __future__ import annotations

from typing import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

_ACTIVATIONS: dict[str, Callable[[jax.Array], jax.Array]] = {
    "elu": nn.elu,
    "relu": nn.relu,
    "swish": nn.swish,
    "tanh": nn.tanh,
    "gelu": nn.gelu,
}


def activation_by_name(name: str) -> Callable[[jax.Array], jax.Array]:
    if name not in _ACTIVATIONS:
        raise ValueError(f"unknown activation {name!r}; allowed: {sorted(_ACTIVATIONS)}")
    return _ACTIVATIONS[name]


LAYER_NORMS = ("first", "all")


class LayerNormMLP(nn.Module):
    """MLP with layer norm after the first layer (``"first"``) or after every layer (``"all"``).

    ``"first"``: the first layer is followed by layer norm and tanh, the others by
    ``activation``. The normalised first layer keeps the scale of the features fixed
    whatever the observation scale, which is what makes MPO's critic stable at the
    learning rates the paper uses (Acme's ``LayerNormMLP`` makes the same choice).

    ``"all"``: every hidden layer is ``Dense -> LayerNorm -> activation``, the critic
    torso of Brax/Playground's tuned SAC; it keeps every layer's pre-activations at unit
    scale, which lets a critic train at a higher learning rate and update-to-data ratio.
    """

    hidden_sizes: Sequence[int]
    activation: str = "elu"
    activate_final: bool = True
    layer_norm: str = "first"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        if self.layer_norm not in LAYER_NORMS:
            raise ValueError(f"unknown layer_norm {self.layer_norm!r}; allowed: {', '.join(LAYER_NORMS)}")
        act = activation_by_name(self.activation)
        init = nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")
        last = len(self.hidden_sizes) - 1
        for i, size in enumerate(self.hidden_sizes):
            x = nn.Dense(size, kernel_init=init)(x)
            if self.layer_norm == "all":
                x = nn.LayerNorm()(x)
                if i < last or self.activate_final:
                    x = act(x)
            elif i == 0:
                x = nn.tanh(nn.LayerNorm()(x))
            elif i < last or self.activate_final:
                x = act(x)
        return x


class GaussianPolicy(nn.Module):
    """Diagonal Gaussian policy head on a layer-norm MLP torso.

    The mean is squashed into ``[-1, 1]`` with tanh so the deterministic (mean)
    action always lies inside the action box; samples are clipped by the caller
    before they reach the env or the critic. The standard deviation is
    ``softplus(x)`` rescaled so that a zero pre-activation gives ``init_std``,
    plus ``min_std``.
    """

    action_size: int
    hidden_sizes: Sequence[int] = (256, 256, 256)
    activation: str = "elu"
    init_std: float = 0.5
    min_std: float = 1e-4
    tanh_mean: bool = True
    layer_norm: str = "first"

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        h = LayerNormMLP(self.hidden_sizes, self.activation, layer_norm=self.layer_norm)(obs)
        small = nn.initializers.variance_scaling(1e-4, "fan_in", "uniform")
        mean = nn.Dense(self.action_size, kernel_init=small)(h)
        if self.tanh_mean:
            mean = jnp.tanh(mean)
        pre_std = nn.Dense(self.action_size, kernel_init=small)(h)
        std = nn.softplus(pre_std) * (self.init_std / nn.softplus(0.0)) + self.min_std
        return mean, std


class QCritic(nn.Module):
    """State-action value ``Q(s, a)`` from a layer-norm MLP on ``[obs, action]``."""

    hidden_sizes: Sequence[int] = (256, 256, 256)
    activation: str = "elu"
    layer_norm: str = "first"

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        x = jnp.concatenate([obs, action], axis=-1)
        h = LayerNormMLP(self.hidden_sizes, self.activation, layer_norm=self.layer_norm)(x)
        return nn.Dense(1)(h)[..., 0]


class CategoricalQCritic(nn.Module):
    """Logits ``[..., num_atoms]`` of a return distribution ``Z(s, a)`` on a fixed support
    (:mod:`mpo_jax.losses.categorical`), from a layer-norm MLP on ``[obs, action]``.

    With ``init_atom`` set, the head starts with small weights and a bias that puts ~98% of
    the mass on that atom (the one nearest a return of 0): a distributional Bellman backup
    only narrows a distribution by ``gamma`` per step, so a critic that starts spread over
    the whole support stays wide for hundreds of backups and its means barely tell actions apart.
    """

    num_atoms: int = 51
    hidden_sizes: Sequence[int] = (256, 256, 256)
    activation: str = "elu"
    layer_norm: str = "first"
    init_atom: int | None = None

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        x = jnp.concatenate([obs, action], axis=-1)
        h = LayerNormMLP(self.hidden_sizes, self.activation, layer_norm=self.layer_norm)(x)
        if self.init_atom is None:
            return nn.Dense(self.num_atoms)(h)
        peak = jnp.full((self.num_atoms,), -8.0).at[self.init_atom].set(0.0)
        return nn.Dense(self.num_atoms, kernel_init=nn.initializers.variance_scaling(1e-2, "fan_in", "uniform"),
                        bias_init=lambda key, shape, dtype=jnp.float32: peak.astype(dtype))(h)


class QEnsemble(nn.Module):
    """``num_critics`` independent :class:`QCritic` s (own parameters, own initialisation)
    evaluated on the same inputs: ``(obs [..., O], action [..., A]) -> [K, ...]``.

    The members' parameters are stacked on a leading axis (``nn.vmap``), so K critics
    cost one batched matmul per layer instead of K launches.
    """

    num_critics: int = 2
    hidden_sizes: Sequence[int] = (256, 256, 256)
    activation: str = "elu"
    layer_norm: str = "first"

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        ensemble = nn.vmap(
            QCritic, variable_axes={"params": 0}, split_rngs={"params": True},
            in_axes=None, out_axes=0, axis_size=self.num_critics,
        )
        return ensemble(self.hidden_sizes, self.activation, self.layer_norm, name="members")(obs, action)


class CategoricalPolicy(nn.Module):
    """Logits of a categorical policy over ``num_actions`` discrete actions."""

    num_actions: int
    hidden_sizes: Sequence[int] = (256, 256)
    activation: str = "elu"

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        h = LayerNormMLP(self.hidden_sizes, self.activation)(obs)
        small = nn.initializers.variance_scaling(1e-2, "fan_in", "uniform")
        return nn.Dense(self.num_actions, kernel_init=small)(h)


class ValueNet(nn.Module):
    """State value ``V(s)``; the last layer is named ``head`` so PopArt can rescale it."""

    hidden_sizes: Sequence[int] = (256, 256)
    activation: str = "elu"

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        h = LayerNormMLP(self.hidden_sizes, self.activation)(obs)
        return nn.Dense(1, name="head")(h)[..., 0]
