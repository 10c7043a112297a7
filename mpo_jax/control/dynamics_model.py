"""A global neural dynamics model: an ensemble of MLPs fitted on all transitions.

Shape legend:
  E  ensemble members;  M  transitions;  B  minibatch rows
  X  state dimension;  U  control dimension;  F  input features

Seed 004 ("fit a global model of dynamics by fitting a neural network using all
samples of all iterations and time steps ... use model predictive control with
iLQR"). Each member ``e`` predicts the state change from normalised features of
``(x, u)``::

    x_next = x + out_mean + out_std * mlp_e((phi(x, a(u)) - in_mean) / in_std)

with ``a`` the problem's control-to-action map (``tanh`` for the builtin tasks,
so the model sees the same bounded action the plant does) and ``phi`` the state
with the dimensions in ``angle_dims`` replaced by their ``(sin, cos)`` (an angle
that is not wrapped, like the builtin pendulum's, then looks the same after a
full turn), followed by the action. The model's prediction is the ensemble mean;
:func:`make_dynamics` wraps it as ``dynamics(x, u, t)`` of a
:class:`mpo_jax.control.tasks.ControlProblem`, smooth (``tanh`` hidden units), so
iLQR differentiates through it.

Training (:func:`fit`): Adam on the mean squared error of the normalised state
change, one jitted epoch (``lax.scan`` over minibatches, vmapped over members),
each member drawing its own minibatches with replacement from the valid rows (a
bootstrap, so the members differ in data as well as initialisation). The data
are padded to a power-of-two number of rows, so a dataset that grows by
aggregation recompiles the epoch only when it crosses a power of two.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax import lax


@dataclasses.dataclass(frozen=True)
class ModelConfig:
    """Settings of :func:`fit` (all static).

    Attributes:
      ensemble_size: ``E`` members.
      hidden_sizes: hidden layers of each member (``tanh``), beside a linear path from the input.
      learning_rate: Adam's initial step size (cosine-decayed to 1% of it over the fit).
      batch_size: ``B`` rows per minibatch.
      epochs: passes over the data (an epoch is ``padded rows / B`` minibatches).
      weight_decay: L2 penalty on the weights (not the biases) per minibatch loss.
      angle_dims: state dimensions fed as ``(sin, cos)``.
    """

    ensemble_size: int = 3
    hidden_sizes: tuple[int, ...] = (64, 64)
    learning_rate: float = 3e-3
    batch_size: int = 256
    epochs: int = 60
    weight_decay: float = 0.0
    angle_dims: tuple[int, ...] = ()

    def __post_init__(self):
        for name in ("ensemble_size", "batch_size", "epochs"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"ModelConfig.{name}={value!r} is invalid; allowed: an integer >= 1")
        if not all(isinstance(h, int) and not isinstance(h, bool) and h >= 1 for h in self.hidden_sizes):
            raise ValueError(f"ModelConfig.hidden_sizes={self.hidden_sizes!r} is invalid; allowed: a tuple of "
                             "integers >= 1")
        if not (isinstance(self.learning_rate, (int, float)) and math.isfinite(self.learning_rate)
                and self.learning_rate > 0):
            raise ValueError(f"ModelConfig.learning_rate={self.learning_rate!r} is invalid; allowed: finite and > 0")
        if not (math.isfinite(self.weight_decay) and self.weight_decay >= 0):
            raise ValueError(f"ModelConfig.weight_decay={self.weight_decay!r} is invalid; allowed: finite and >= 0")
        if not all(isinstance(d, int) and not isinstance(d, bool) and d >= 0 for d in self.angle_dims):
            raise ValueError(f"ModelConfig.angle_dims={self.angle_dims!r} is invalid; allowed: a tuple of state "
                             "indices")


class DynamicsModel(NamedTuple):
    """A fitted ensemble (a pytree of arrays; pass it through ``jax.jit`` as an argument).

    Attributes:
      params: list of ``(W [E, in, out], b [E, out])`` per layer, then the linear
        path ``(W [E, F, X], b [E, 0])``.
      in_mean, in_std: ``[F]`` feature normalisation.
      out_mean, out_std: ``[X]`` state-change normalisation.
      residual_cov: ``[X, X]`` covariance of the ensemble mean's one-step
        residuals ``x_next - predict`` on the training data.
    """

    params: list
    in_mean: jax.Array
    in_std: jax.Array
    out_mean: jax.Array
    out_std: jax.Array
    residual_cov: jax.Array


class FitInfo(NamedTuple):
    """``losses [epochs]``: the mean minibatch loss (normalised squared error) of each epoch,
    averaged over members."""

    losses: jax.Array


def _features(x: jax.Array, a: jax.Array, angle_dims: tuple[int, ...]) -> jax.Array:
    if not angle_dims:
        return jnp.concatenate([x, a], axis=-1)
    keep = [i for i in range(x.shape[-1]) if i not in angle_dims]
    angles = x[..., list(angle_dims)]
    return jnp.concatenate([x[..., keep], jnp.sin(angles), jnp.cos(angles), a], axis=-1)


def _mlp(params, z: jax.Array) -> jax.Array:
    """Hidden ``tanh`` layers, a linear output layer and a linear path from the input
    (``params[-1]``, no bias): a linear system is one the member represents exactly."""
    (W_skip, _), layers = params[-1], params[:-1]
    h = z
    for W, b in layers[:-1]:
        h = jnp.tanh(h @ W + b)
    W, b = layers[-1]
    return h @ W + b + z @ W_skip


def _init_params(key, sizes: list[int], E: int):
    params = []
    for k, (n_in, n_out) in zip(jax.random.split(key, len(sizes) - 1), zip(sizes[:-1], sizes[1:])):
        W = jax.random.normal(k, (E, n_in, n_out), jnp.float32) * jnp.sqrt(1.0 / n_in)
        params.append((W, jnp.zeros((E, n_out), jnp.float32)))
    params.append((jnp.zeros((E, sizes[0], sizes[-1]), jnp.float32), jnp.zeros((E, 0), jnp.float32)))
    return params


def predict_members(model: DynamicsModel, x: jax.Array, u: jax.Array, action: Callable = lambda u: u,
                    angle_dims: tuple[int, ...] = ()) -> jax.Array:
    """Every member's next state ``[E, X]`` from ``x [X]``, control ``u [U]``."""
    z = (_features(x, action(u), angle_dims) - model.in_mean) / model.in_std
    deltas = jax.vmap(lambda p: _mlp(p, z))(model.params)
    return x + model.out_mean + model.out_std * deltas


def predict(model: DynamicsModel, x: jax.Array, u: jax.Array, action: Callable = lambda u: u,
            angle_dims: tuple[int, ...] = ()) -> jax.Array:
    """The ensemble mean's next state ``[X]`` from ``x [X]``, control ``u [U]``."""
    return jnp.mean(predict_members(model, x, u, action, angle_dims), axis=0)


def make_dynamics(model: DynamicsModel, config: ModelConfig, action: Callable = lambda u: u) -> Callable:
    """``dynamics(x [X], u [U], t) -> x_next [X]``: the ensemble mean, for a ``ControlProblem``.

    ``action`` must be the map the model was fitted with (:func:`fit`'s ``action``).
    """
    angle_dims = tuple(config.angle_dims)

    def dynamics(x, u, t):
        del t
        return predict(model, x, u, action, angle_dims)

    return dynamics


def _check_transitions(xs, us, next_xs, angle_dims) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    xs, us, next_xs = (np.asarray(a, np.float32) for a in (xs, us, next_xs))
    if xs.ndim != 2 or us.ndim != 2 or next_xs.ndim != 2:
        raise ValueError(f"transitions must be 2-d arrays (rows, size); got states {xs.shape}, controls {us.shape}, "
                         f"next states {next_xs.shape}")
    if not (xs.shape[0] == us.shape[0] == next_xs.shape[0]) or xs.shape != next_xs.shape:
        raise ValueError(f"transitions disagree in shape: states {xs.shape}, controls {us.shape}, next states "
                         f"{next_xs.shape}")
    if xs.shape[0] < 2:
        raise ValueError(f"fit needs at least 2 transitions, got {xs.shape[0]}")
    if not (np.all(np.isfinite(xs)) and np.all(np.isfinite(us)) and np.all(np.isfinite(next_xs))):
        raise ValueError("transitions contain non-finite values")
    if any(d >= xs.shape[1] for d in angle_dims):
        raise ValueError(f"ModelConfig.angle_dims={tuple(angle_dims)!r} names a state dimension >= {xs.shape[1]}")
    return xs, us, next_xs


def _masked_moments(a: jax.Array, mask: jax.Array) -> tuple[jax.Array, jax.Array]:
    n = jnp.sum(mask)
    mean = mask @ a / n
    var = mask @ jnp.square(a - mean) / n
    return mean, jnp.sqrt(var + 1e-8)


def _make_epoch(config: ModelConfig, num_batches: int):
    schedule = optax.cosine_decay_schedule(config.learning_rate, config.epochs * num_batches, alpha=0.01)
    optimiser = optax.adam(schedule)
    B = config.batch_size

    def member_loss(params, z, y):
        loss = jnp.mean(jnp.square(_mlp(params, z) - y))
        if config.weight_decay > 0:
            loss += config.weight_decay * sum(jnp.sum(jnp.square(W)) for W, _ in params)
        return loss

    def member_epoch(params, opt_state, key, count, z_all, y_all):
        idx = jax.random.randint(key, (num_batches, B), 0, count)

        def body(carry, rows):
            params, opt_state = carry
            loss, grads = jax.value_and_grad(member_loss)(params, z_all[rows], y_all[rows])
            updates, opt_state = optimiser.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), loss

        (params, opt_state), losses = lax.scan(body, (params, opt_state), idx)
        return params, opt_state, jnp.mean(losses)

    @jax.jit
    def epochs(params, opt_state, key, count, z_all, y_all):
        def one(carry, k):
            params, opt_state = carry
            keys = jax.random.split(k, config.ensemble_size)
            params, opt_state, loss = jax.vmap(member_epoch, in_axes=(0, 0, 0, None, None, None))(
                params, opt_state, keys, count, z_all, y_all)
            return (params, opt_state), jnp.mean(loss)

        (params, opt_state), losses = lax.scan(one, (params, opt_state), jax.random.split(key, config.epochs))
        return params, opt_state, losses

    return optimiser, epochs


_EPOCHS: dict = {}


@functools.partial(jax.jit, static_argnames=("action", "angle_dims"))
def _residual_cov(model, xs, us, next_xs, action, angle_dims):
    r = next_xs - jax.vmap(lambda x, u: predict(model, x, u, action, angle_dims))(xs, us)
    r = r - jnp.mean(r, axis=0)
    return r.T @ r / xs.shape[0]


def padded_rows(rows: int, batch_size: int) -> int:
    """The rows a fit of ``rows`` transitions pads its data to: the next power of two, at least one
    batch (so a growing dataset recompiles the fit only when it crosses a power of two)."""
    return max(batch_size, 1 << (rows - 1).bit_length())


def fit(key: jax.Array, xs, us, next_xs, config: ModelConfig = ModelConfig(),
        action: Callable = lambda u: u) -> tuple[DynamicsModel, FitInfo]:
    """Fits a fresh ensemble to transitions ``x -> x_next`` under control ``u``.

    Args:
      key: PRNG key (initialisation and minibatches).
      xs: ``[M, X]`` states;  us: ``[M, U]`` controls;  next_xs: ``[M, X]`` next states.
      config: :class:`ModelConfig`.
      action: the control-to-action map applied before the features (e.g. the
        problem's ``action``, ``tanh``); the same map must go to :func:`make_dynamics`.

    Returns:
      ``(model, info)``.
    """
    if not isinstance(config, ModelConfig):
        raise ValueError(f"config must be a ModelConfig, got {type(config).__name__}")
    angle_dims = tuple(config.angle_dims)
    xs, us, next_xs = _check_transitions(xs, us, next_xs, angle_dims)
    M, X = xs.shape
    rows = padded_rows(M, config.batch_size)
    pad = rows - M
    feats = np.asarray(_features(jnp.asarray(xs), action(jnp.asarray(us)), angle_dims))
    deltas = next_xs - xs
    mask = jnp.asarray(np.concatenate([np.ones(M), np.zeros(pad)]), jnp.float32)
    feats = jnp.asarray(np.concatenate([feats, np.zeros((pad, feats.shape[1]), np.float32)]))
    deltas_p = jnp.asarray(np.concatenate([deltas, np.zeros((pad, X), np.float32)]))
    in_mean, in_std = _masked_moments(feats, mask)
    out_mean, out_std = _masked_moments(deltas_p, mask)
    z_all = (feats - in_mean) / in_std
    y_all = (deltas_p - out_mean) / out_std

    num_batches = rows // config.batch_size
    cache_key = (config, num_batches)
    if cache_key not in _EPOCHS:
        _EPOCHS[cache_key] = _make_epoch(config, num_batches)
    optimiser, epochs = _EPOCHS[cache_key]
    k_init, k_train = jax.random.split(key)
    sizes = [feats.shape[1], *config.hidden_sizes, X]
    params = _init_params(k_init, sizes, config.ensemble_size)
    opt_state = jax.vmap(optimiser.init)(params)
    params, _, losses = epochs(params, opt_state, k_train, jnp.asarray(M, jnp.int32), z_all, y_all)

    model = DynamicsModel(params=params, in_mean=in_mean, in_std=in_std, out_mean=out_mean, out_std=out_std,
                          residual_cov=jnp.zeros((X, X), jnp.float32))
    model = model._replace(residual_cov=_residual_cov(model, jnp.asarray(xs), jnp.asarray(us), jnp.asarray(next_xs),
                                                      action, angle_dims))
    return model, FitInfo(losses=losses)
