"""Dual variables (Lagrange multipliers, temperatures) kept as unconstrained parameters.

MPO's and V-MPO's temperature ``eta`` and KL multipliers ``alpha`` must stay positive.
They are stored as unconstrained "raw" parameters and mapped to the positive reals by
one of two parametrisations:

* ``"softplus"``: ``value = softplus(raw) + floor`` (Acme's MPO convention, MPO's
  default). Smooth, with a gradient that never vanishes for moderate ``raw`` (unlike
  clipping). For ``value`` above ~3 it is ``raw`` itself, so an Adam step moves the
  dual by a fixed *absolute* amount (~learning rate).
* ``"log"``: ``value = exp(raw) + floor`` (V-MPO's default). An Adam step moves the
  dual by a fixed *relative* amount (~learning rate x value), so a multiplier that
  must grow from 5 to 60 gets there in a few hundred steps instead of thousands
  (measurements: ``docs/notes/2026-12-17-vmpo-log-duals.md``).
  Its optimiser (:func:`make_dual_optimizer`) is fed the gradient with respect to
  the value, not ``raw``: the raw gradient grows with the dual, which lets Adam run a
  multiplier up by orders of magnitude under a lasting violation. Its steps stop at
  ``exp(raw) = min_value`` (1e-3) so a long-slack dual can come back.

Neither returns exactly zero (a zero temperature would divide by zero in the
E-step). Duals get their own optax optimiser, separate from the networks, because
their scale and learning rate are unrelated to the weights'.

Typical use inside a jitted learner step::

    dual_opt = make_dual_optimizer(1e-2)  # softplus duals
    state = init_dual_state({"temperature": init_dual(1.0),
                             "alpha_mean": init_dual(1.0, shape=(D,))}, dual_opt)
    def dual_loss(raw):
        eta = project(raw["temperature"])
        ...
    grads = jax.grad(dual_loss)(state.raw)
    state = update_dual_state(state, grads, dual_opt)

Pass the same ``parametrization`` to :func:`init_dual`, :func:`project` and
:func:`make_dual_optimizer` (and the same ``floor`` to the first two). All functions
are pure; states are NamedTuples of arrays (pytrees).
"""

from __future__ import annotations

from typing import Any, NamedTuple, Sequence

import chex
import jax
import jax.numpy as jnp
import numpy as np
import optax

DEFAULT_FLOOR = 1e-8


PARAMETRIZATIONS = ("softplus", "log")


def _check_parametrization(parametrization: str) -> None:
    if parametrization not in PARAMETRIZATIONS:
        raise ValueError(f"dual parametrization {parametrization!r} is unknown; allowed: "
                         f"{', '.join(PARAMETRIZATIONS)}")


def project(raw: chex.Array, floor: float = DEFAULT_FLOOR, parametrization: str = "softplus") -> chex.Array:
    """Maps an unconstrained raw dual to its positive value.

    Args:
      raw: array of any shape (e.g. ``[]`` or ``[D]``).
      floor: smallest value returned (keeps a temperature away from zero).
      parametrization: ``"softplus"`` (``softplus(raw) + floor``) or ``"log"``
        (``exp(raw) + floor``); see the module docstring.

    Returns:
      Array of the same shape, ``> floor`` everywhere (``>=`` in finite precision).
    """
    _check_parametrization(parametrization)
    if parametrization == "log":
        return jnp.exp(raw) + floor
    return jax.nn.softplus(raw) + floor


def init_dual(
    value: float,
    shape: Sequence[int] = (),
    floor: float = DEFAULT_FLOOR,
    dtype: Any = jnp.float32,
    parametrization: str = "softplus",
) -> jax.Array:
    """Raw parameter whose projection equals ``value``:
    ``project(init_dual(v, parametrization=p), parametrization=p) == v``.

    With ``y = value - floor``: ``"log"`` gives ``log(y)``; ``"softplus"`` the inverse
    softplus ``y + log(-expm1(-y))``, a form that stays accurate for large ``y``
    (where ``log(expm1(y))`` would overflow).

    Args:
      value: initial positive value, ``> floor``. A Python/numpy number or a
        concrete JAX array (checked eagerly), or a traced scalar (not checked).
      shape: shape of the dual, ``()`` for a scalar or ``(D,)`` for one multiplier
        per action dimension.
      floor: the same floor that will be passed to :func:`project`.
      dtype: dtype of the raw parameter.
      parametrization: the one that will be passed to :func:`project`.

    Returns:
      ``shape``-shaped array of raw values.

    Raises:
      ValueError: if a concrete ``value`` is not greater than ``floor``, or the
        parametrization is unknown.
    """
    _check_parametrization(parametrization)
    concrete = isinstance(value, (int, float, np.number, np.ndarray)) or (
        isinstance(value, jax.Array) and not isinstance(value, jax.core.Tracer))
    if concrete:
        if not np.all(np.asarray(value) > floor):
            raise ValueError(
                f"init_dual: value must be > floor={floor} (the projection "
                f"cannot reach it), got {value!r}.")
    y = jnp.asarray(value, dtype) - jnp.asarray(floor, dtype)
    raw = jnp.log(y) if parametrization == "log" else y + jnp.log(-jnp.expm1(-y))
    return jnp.broadcast_to(raw, tuple(shape)).astype(dtype)


class DualState(NamedTuple):
    """Raw dual parameters and the state of their optimiser.

    Attributes:
      raw: pytree of raw (unprojected) dual parameters.
      opt_state: the optax state of the dual optimiser for ``raw``.
    """

    raw: Any
    opt_state: optax.OptState


LOG_DUAL_MIN = 1e-3  # smallest value a log-parametrised dual's optimiser leaves it at (see below)


def make_dual_optimizer(
    learning_rate: float, parametrization: str = "softplus", min_value: float = LOG_DUAL_MIN,
    **adam_kwargs: Any,
) -> optax.GradientTransformation:
    """Adam on the raw duals (gradient DESCENT on the dual losses).

    With ``parametrization="log"`` two things differ from plain Adam on ``raw``:

    * Adam is fed ``d loss / d value`` (the gradient with respect to ``raw`` divided
      by ``d value / d raw = exp(raw)``) instead of ``d loss / d raw = value x d loss /
      d value``. Same sign, same fixed point, but a gradient whose scale does not
      grow with the dual: while a constraint stays violated, ``value x (epsilon -
      KL)`` grows as fast as the dual, Adam's slow second moment (``b2 = 0.999``) lags
      behind it, and the steps on ``raw`` exceed the learning rate several times over,
      running a multiplier up by orders of magnitude. Fed the value-space gradient, the
      raw dual moves by about the learning rate per step: a relative change of the dual.
    * The step never takes ``exp(raw)`` below ``min_value``: a constraint that stays
      slack lowers its dual by the same relative amount per step without end (to
      ``exp(raw)`` underflowing to 0 after ~8k steps at 1e-2, where it could never
      come back), and a dual must climb back as many steps as it fell. At 1e-3 a
      multiplier penalises a KL of the order of its bound by ~1e-3 x epsilon
      (nothing), and it is back at 1 within ~700 steps. Acme clips its log-space
      duals the same way (at -18).

    The softplus path is Acme's, unchanged. The optimiser state is Adam's in both.

    Args:
      learning_rate: Adam step size (``1e-2`` is a common choice for MPO duals).
      parametrization: the one the duals are projected with (:func:`project`).
      min_value: ``"log"`` only: the smallest ``exp(raw)`` an update leaves (a dual
        initialised below it stays where it is until a step would lower it).
      **adam_kwargs: forwarded to :func:`optax.adam` (``b1``, ``b2``, ``eps``, ...).

    Returns:
      An ``optax.GradientTransformation`` whose ``update`` needs ``params`` (the raw
      duals) for ``"log"``.
    """
    _check_parametrization(parametrization)
    adam = optax.adam(learning_rate, **adam_kwargs)
    if parametrization == "softplus":
        return adam
    if not min_value > 0:
        raise ValueError(f"make_dual_optimizer: min_value must be > 0, got {min_value!r}")
    min_raw = float(np.log(min_value))

    def update(grads, state, params=None):
        if params is None:
            raise ValueError("the log-parametrised dual optimiser needs params (the raw duals) in update()")
        value_space = jax.tree.map(lambda g, r: g * jnp.exp(-r), grads, params)
        steps, state = adam.update(value_space, state, params)
        # A step never lowers raw below min_raw (nor moves a raw already below it further down).
        steps = jax.tree.map(lambda u, r: jnp.maximum(u, jnp.minimum(min_raw - r, 0.0)), steps, params)
        return steps, state

    return optax.GradientTransformation(adam.init, update)


def init_dual_state(raw: Any, optimizer: optax.GradientTransformation) -> DualState:
    """Bundles raw duals with a fresh optimiser state."""
    return DualState(raw=raw, opt_state=optimizer.init(raw))


def update_dual_state(
    state: DualState, grads: Any, optimizer: optax.GradientTransformation
) -> DualState:
    """One optimiser step on the raw duals given ``grads = d loss / d raw``."""
    updates, opt_state = optimizer.update(grads, state.opt_state, state.raw)
    return DualState(raw=optax.apply_updates(state.raw, updates), opt_state=opt_state)
