"""KL trust regions as Lagrangians: the penalty type and the losses MPO and V-MPO share.

MPO's M-step (M2) and V-MPO's trust region (V7) are the same construction: a bound
``E_s KL(pi_target || pi_theta) < epsilon`` enforced through a multiplier
``alpha >= 0`` that is trained together with the policy on one loss

    alpha (epsilon - sg(KL)) + sg(alpha) KL,

whose first term sends gradient only to ``alpha`` (it grows while ``KL > epsilon``
and shrinks towards 0 while the constraint is slack) and whose second only to the
policy (the KL penalty with the multiplier held fixed). See
:mod:`mpo_jax.losses.mpo` (M2, M3) and :mod:`mpo_jax.losses.vmpo` (V7, V8) for the
equations, ``shared/seeds/002_*.txt`` ("(Hard) Constrained M-step") for their source.

A constraint is given as a pair: the KL (computed by the loss, or by the caller
for :func:`kl_constraint`) and a :class:`LagrangePenalty`, which carries the
multiplier, the bound and whether the bound is per action dimension. Every
KL-constrained loss of :mod:`mpo_jax.losses.mpo` and :mod:`mpo_jax.losses.vmpo`
takes its constraints this way, in the same order (online policy, target policy,
penalties, ``mask``, ``axis_name``), and reports each constraint as one
:class:`ConstraintExtras`.

Two choices, and why:
  * The general pair is :func:`kl_constraint` ``(kl_per_state_dim, penalty)``, for any
    KL the caller computes. The decoupled Gaussian trust region
    (:func:`decoupled_gaussian_kl_constraint`) computes its two KLs itself from the
    online and target statistics: each half mixes the two policies in a fixed way
    (the mean half takes the target's std, the std half the target's mean), and
    computing them in one place keeps MPO and V-MPO from drifting apart.
  * ``per_dimension`` belongs to the penalty, not to the loss, because it decides the
    multiplier's shape; as static pytree metadata it needs no ``static_argnames``
    and a mismatch with ``alpha``'s shape is caught where the penalty is used.

Shape legend:
  ``B``  batch of states (sharded over ``axis_name`` when given)
  ``D``  action dimensions (diagonal Gaussian)

Every public function that takes only arrays is wrapped in ``jax.jit`` (with its
shape-deciding arguments static), so that eager calls compile once per shape.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Hashable, NamedTuple, Optional

import chex
import jax
import jax.numpy as jnp

from mpo_jax.losses.kl import gaussian_kl

Array = chex.Array
Numeric = chex.Numeric
#: Name of a mapped device axis (``shard_map`` / ``pmap``), or None for one device.
AxisName = Optional[Hashable]

sg = jax.lax.stop_gradient


@functools.partial(jax.tree_util.register_dataclass, data_fields=["alpha", "epsilon"],
                   meta_fields=["per_dimension"])
@dataclasses.dataclass(frozen=True, eq=False)
class LagrangePenalty:
    """One KL bound and its Lagrange multiplier.

    A pytree: ``alpha`` and ``epsilon`` are leaves (so they may be traced, vmapped
    over a sweep, or differentiated), ``per_dimension`` is static (part of the tree
    structure), so that a jitted loss compiles once per choice of it. Compared by
    identity (``eq=False``): its leaves are arrays, whose ``==`` is elementwise.

    Attributes:
      alpha: the multiplier, already positive (e.g. :func:`mpo_jax.duals.project`
        of a raw parameter; the losses do not project): a scalar, or ``[D]`` when
        ``per_dimension``. It receives the gradient of the multiplier term.
      epsilon: scalar bound on the KL; per action dimension when ``per_dimension``.
      per_dimension: Python bool. False: one constraint on the KL summed over the
        action dimensions. True: one constraint, bound and multiplier per dimension
        (the ``[D]`` terms are summed into the loss).
    """

    alpha: Array
    epsilon: Numeric
    per_dimension: bool = False


class ConstraintExtras(NamedTuple):
    """Diagnostics of one KL constraint (all stop-gradiented).

    The KL is reduced so that it may be compared directly with ``epsilon``: with
    ``per_dimension=False`` ``kl`` is the full KL (summed over ``D``); with
    ``per_dimension=True`` it is the mean over ``D`` of the per-dimension KLs.

    Attributes:
      kl: scalar batch-mean KL, reduced as above.
      kl_per_dim: ``[D]`` batch-mean per-dimension KL (sums to ``kl`` in the full
        case).
      loss_alpha: ``sum_D alpha (epsilon - KL)``, the multiplier side.
      penalty_kl: ``sum_D alpha KL``, the policy side.
      alpha: the multiplier, averaged over ``D``.
    """

    kl: Array
    kl_per_dim: Array
    loss_alpha: Array
    penalty_kl: Array
    alpha: Array


class DecoupledExtras(NamedTuple):
    """Diagnostics of a decoupled Gaussian trust region (M3, V8), and of the policy
    terms fitted under it. Shared by :func:`mpo_jax.losses.mpo.decoupled_gaussian_m_step`,
    :func:`mpo_jax.losses.mpo.parametric_e_step` and
    :func:`mpo_jax.losses.vmpo.gaussian_kl_constraint` (all stop-gradiented).

    Attributes:
      mean: :class:`ConstraintExtras` of the mean half ``KL(pi_target || pi_mu)``.
      std: :class:`ConstraintExtras` of the std half ``KL(pi_target || pi_Sigma)``.
      loss_policy_mean: the policy term of the mean half (weighted negative
        log-likelihood in the M-step, ``-E[Q]`` in the parametric E-step); None
        for a loss made of the trust region alone.
      loss_policy_std: the same for the std half.
    """

    mean: ConstraintExtras
    std: ConstraintExtras
    loss_policy_mean: Optional[Array] = None
    loss_policy_std: Optional[Array] = None


def mean_over_states(x: Array, mask: Array | None = None, axis_name: AxisName = None) -> Array:
    """Mean over the leading (state) axis ``B`` of ``x`` (``[B, ...] -> [...]``),
    weighted by ``mask [B]`` if given (an all-zero mask gives 0, not NaN; the
    losses then also drop their bound terms, see :func:`any_kept`).

    With ``axis_name`` (a mapped device axis, each device holding its share of the
    batch) it is the mean over the global batch: the masked sum and the kept count
    are each summed over devices before dividing, so a device with fewer kept
    states weighs less (the mean of per-device masked means would not be the
    global masked mean). Without a mask, the equal per-device means are averaged.
    """
    if mask is None:
        mean = jnp.mean(x, axis=0)
        return mean if axis_name is None else jax.lax.pmean(mean, axis_name)
    w = sg(mask).astype(x.dtype).reshape(mask.shape + (1,) * (x.ndim - 1))
    total, count = jnp.sum(w * x, axis=0), jnp.sum(w, axis=0)
    if axis_name is not None:
        total, count = jax.lax.psum((total, count), axis_name)
    return total / jnp.maximum(count, 1e-8)


def any_kept(mask: Array | None, axis_name: AxisName = None) -> Array | float:
    """1 if some state is kept (or there is no mask), else 0: the factor on the
    constraint bounds, so that duals stay put on a batch with nothing kept
    (on any device, with ``axis_name``)."""
    if mask is None:
        return 1.0
    kept = jnp.sum(sg(mask) > 0).astype(jnp.float32)
    if axis_name is not None:
        kept = jax.lax.psum(kept, axis_name)
    return (kept > 0).astype(jnp.float32)


def check_penalty(penalty: LagrangePenalty, num_dims: int, name: str = "penalty") -> None:
    """Asserts that ``penalty.alpha`` is ``[D]`` when ``per_dimension``, else a scalar,
    and that ``epsilon`` is a scalar."""
    if not isinstance(penalty, LagrangePenalty):
        raise TypeError(f"{name} must be a LagrangePenalty, got {type(penalty).__name__}")
    if penalty.per_dimension:
        chex.assert_shape(penalty.alpha, (num_dims,), custom_message=(
            f"{name}.alpha must have shape [D]=({num_dims},) when per_dimension=True"))
    else:
        chex.assert_shape(penalty.alpha, (), custom_message=(
            f"{name}.alpha must be a scalar when per_dimension=False"))
    chex.assert_rank(penalty.epsilon, 0)


def lagrangian_terms(kl_per_state_dim: Array, penalty: LagrangePenalty, mask: Array | None,
                      axis_name: AxisName) -> tuple[Array, Array, ConstraintExtras]:
    """The two terms of :func:`kl_constraint` apart, ``(loss_alpha, penalty_kl, extras)``,
    unchecked and unjitted: for losses that add them to terms of their own (the sum
    ``penalty_kl + loss_alpha`` is the constraint's loss)."""
    alpha = penalty.alpha
    kl_per_dim = mean_over_states(kl_per_state_dim, mask, axis_name)  # [D]
    if penalty.per_dimension:
        kl = kl_per_dim  # [D]: one constraint per dimension.
        kl_reported = jnp.mean(kl_per_dim)
    else:
        kl = jnp.sum(kl_per_dim)  # == mean_B sum_D KL_d, a scalar.
        kl_reported = kl
    # Multiplier side: alpha grows while KL > eps (gradient -(eps - KL) < 0 under
    # descent), and shrinks towards 0 when the constraint is slack.
    loss_alpha = jnp.sum(alpha * (penalty.epsilon * any_kept(mask, axis_name) - sg(kl)))
    # Policy side: the KL penalty with the multiplier held fixed.
    penalty_kl = jnp.sum(sg(alpha) * kl)
    extras = ConstraintExtras(
        kl=sg(kl_reported),
        kl_per_dim=sg(kl_per_dim),
        loss_alpha=sg(loss_alpha),
        penalty_kl=sg(penalty_kl),
        alpha=sg(jnp.mean(alpha)),
    )
    return loss_alpha, penalty_kl, extras


@functools.partial(jax.jit, static_argnames="axis_name")
def kl_constraint(
    kl_per_state_dim: Array,
    penalty: LagrangePenalty,
    mask: Array | None = None,
    axis_name: AxisName = None,
) -> tuple[Array, ConstraintExtras]:
    """The Lagrangian of one KL bound (M2, V7), from per-state, per-dimension KLs.

        loss = sum_D [ sg(alpha) KL + alpha (epsilon - sg(KL)) ],

    with ``KL = mean_B kl_per_state_dim``, summed over ``D`` first (one constraint)
    unless ``penalty.per_dimension``.

    Args:
      kl_per_state_dim: ``[B, D]`` KL of every state and action dimension (a
        categorical policy: ``[B, 1]``). Differentiable in the online policy.
      penalty: :class:`LagrangePenalty` (``alpha`` scalar, or ``[D]`` when
        ``per_dimension``).
      mask: optional ``[B]`` state weights of the mean over states; with every
        state masked out the bound term is dropped too (the multiplier stays put).
      axis_name: optional mapped device axis over which ``B`` is sharded: the mean
        is over the global batch.

    Returns:
      ``(loss, extras)``: scalar loss and :class:`ConstraintExtras`.
    """
    chex.assert_rank(kl_per_state_dim, 2)
    if mask is not None:
        chex.assert_shape(mask, kl_per_state_dim.shape[:1])
    check_penalty(penalty, kl_per_state_dim.shape[-1])
    loss_alpha, penalty_kl, extras = lagrangian_terms(kl_per_state_dim, penalty, mask, axis_name)
    return penalty_kl + loss_alpha, extras


def check_decoupled_args(online_mean: Array, online_std: Array, target_mean: Array, target_std: Array,
                         mean_penalty: LagrangePenalty, std_penalty: LagrangePenalty,
                         mask: Array | None) -> None:
    """The argument checks of the losses built on :func:`decoupled_gaussian_kl_constraint`."""
    chex.assert_rank(online_mean, 2)
    chex.assert_equal_shape([online_mean, online_std, target_mean, target_std])
    if mask is not None:
        chex.assert_shape(mask, online_mean.shape[:1])
    num_dims = online_mean.shape[-1]
    check_penalty(mean_penalty, num_dims, "mean_penalty")
    check_penalty(std_penalty, num_dims, "std_penalty")


def decoupled_kl_terms(online_mean: Array, online_std: Array, target_mean: Array, target_std: Array,
                       mean_penalty: LagrangePenalty, std_penalty: LagrangePenalty,
                       mask: Array | None = None, axis_name: AxisName = None
                       ) -> tuple[Array, ConstraintExtras, ConstraintExtras]:
    """The unchecked, unjitted body of :func:`decoupled_gaussian_kl_constraint`, for the
    losses that add their own policy terms to it: ``(loss, mean_extras, std_extras)``."""
    target_mean = sg(target_mean)
    target_std = sg(target_std)
    # (M3) / (V8): the two halves of KL(pi_target || pi), per state and dimension: [B, D].
    kl_mean_bd = gaussian_kl(target_mean, target_std, online_mean, target_std, per_dimension=True)
    kl_std_bd = gaussian_kl(target_mean, target_std, target_mean, online_std, per_dimension=True)
    loss_alpha_mean, penalty_mean, mean_extras = lagrangian_terms(kl_mean_bd, mean_penalty, mask, axis_name)
    loss_alpha_std, penalty_std, std_extras = lagrangian_terms(kl_std_bd, std_penalty, mask, axis_name)
    loss = penalty_mean + penalty_std + loss_alpha_mean + loss_alpha_std
    return loss, mean_extras, std_extras


@functools.partial(jax.jit, static_argnames="axis_name")
def decoupled_gaussian_kl_constraint(
    online_mean: Array,
    online_std: Array,
    target_mean: Array,
    target_std: Array,
    mean_penalty: LagrangePenalty,
    std_penalty: LagrangePenalty,
    mask: Array | None = None,
    axis_name: AxisName = None,
) -> tuple[Array, DecoupledExtras]:
    """Decoupled trust region for a diagonal Gaussian policy (M3 in MPO, V8 in V-MPO).

    With ``pi_mu = N(online_mean, target_std^2)`` and
    ``pi_Sigma = N(target_mean, online_std^2)``, ``KL_mu = mean_B KL(pi_target || pi_mu)``
    (the mean part) and ``KL_Sigma = mean_B KL(pi_target || pi_Sigma)`` (the
    covariance part):

        loss = sg(alpha_mean) KL_mu + sg(alpha_std) KL_Sigma
             + alpha_mean (eps_mean - sg(KL_mu)) + alpha_std (eps_std - sg(KL_Sigma)).

    ``KL_mu`` depends on ``online_mean`` only and ``KL_Sigma`` on ``online_std``
    only, so the std cannot spend the mean's budget (and collapse) or the other way
    round.

    Args:
      online_mean: ``[B, D]`` mean of the policy being trained.
      online_std: ``[B, D]`` std of the policy being trained (> 0).
      target_mean: ``[B, D]`` mean of the target (old) policy. Stop-gradiented.
      target_std: ``[B, D]`` std of the target policy. Stop-gradiented.
      mean_penalty: :class:`LagrangePenalty` of the mean part.
      std_penalty: :class:`LagrangePenalty` of the std part.
      mask: optional ``[B]`` state weights of every mean over states.
      axis_name: optional mapped device axis over which ``B`` is sharded: the
        means are over the global batch.

    Returns:
      ``(loss, extras)``: scalar loss and :class:`DecoupledExtras` (without policy
      terms).
    """
    check_decoupled_args(online_mean, online_std, target_mean, target_std, mean_penalty, std_penalty, mask)
    loss, mean_extras, std_extras = decoupled_kl_terms(
        online_mean, online_std, target_mean, target_std, mean_penalty, std_penalty, mask, axis_name)
    return loss, DecoupledExtras(mean=mean_extras, std=std_extras)
