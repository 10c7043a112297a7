"""MPO policy-improvement losses: the non-parametric E-step and the KL-constrained M-step.

Maximum a-posteriori Policy Optimisation: Abdolmaleki et al. 2018a, "Maximum a
Posteriori Policy Optimisation" (ICLR), including its decoupled Gaussian M-step with
separate mean / covariance bounds (the ``eps_mu, eps_Sigma`` inputs of its
Algorithm 2; developed further in Abdolmaleki et al. 2018b, "Relative Entropy
Regularized Policy Iteration"). The project's own summary is the MPO part of
``shared/seeds/002_*.txt`` (slides "(Hard) Constrained E-step", "(Hard) Constrained
M-step", Algorithm 2). Equations are labelled here and cited by label in the code.

One policy-improvement step, per state ``s`` of a batch and ``N`` actions
``a_j ~ pi_target(.|s)``:

(E1) Constrained E-step. ``max_q E_s E_q[Q(s, a)]  s.t.  E_s KL(q || pi_target) < eps``.

(E2) Its solution: ``q(a|s) ∝ pi_target(a|s) exp(Q(s, a) / eta)``. On actions
     sampled from ``pi_target`` this is ``softmax_j(Q(s, a_j) / eta)``.

(E3) The temperature minimises the convex dual (Algorithm 2, "E-step gradient")
     ``g(eta) = eta eps + eta E_s log E_{pi_target} exp(Q(s, a) / eta)``, whose
     derivative is ``eps - E_s KL(q || pi_target)``.

(M1) Constrained M-step (weighted maximum likelihood under a trust region)
     ``max_theta E_s E_q[log pi_theta(a|s)]  s.t.  E_s KL(pi_target || pi_theta) < eps_M``.

(M2) Its Lagrangian, minimised over theta and maximised over ``alpha >= 0``:
     ``-E_s E_q[log pi_theta] + alpha (E_s KL(pi_target || pi_theta) - eps_M)``.
     As a single loss for simultaneous gradient descent on both, written as
     ``-E_q log pi + sg(alpha) KL + alpha (eps_M - sg(KL))``.

(M3) Decoupled Gaussian M-step: separate trust regions ``eps_mu`` for the mean and
     ``eps_Sigma`` for the covariance; the mean is fitted with the target's
     covariance and the covariance with the target's mean, so neither can use the
     other's KL budget (prevents premature collapse of the std).

(P1-P2) The parametric E-step (the seed's Algorithm 3, :func:`parametric_e_step`):
     q is the policy itself, ``max_theta E_s E_{pi_theta}[Q]`` by reparameterised
     samples under the decoupled trust regions of (M3); no temperature, no M-step.

Shape legend (sample axis FIRST):
  ``N``  actions sampled per state from the target policy
  ``B``  batch of states
  ``D``  action dimensions

Sign conventions: every returned ``loss`` is to be MINIMISED (by gradient descent)
jointly over the policy parameters and the dual variables that are passed in.
Dual variables (``temperature``, ``alpha_*``) must already be positive (e.g.
:func:`mpo_jax.duals.project` of a raw parameter); these functions do not project.

Stop-gradients (all explicit, inside the functions):
  * ``temperature_loss``: ``q_values`` are stopped, so only ``temperature`` gets a
    gradient; the returned weights are stopped.
  * M-step losses: ``normalized_weights``, ``actions`` and the target-policy
    parameters are stopped. In each Lagrangian the multiplier term
    ``alpha * (eps - sg(KL))`` sends gradient only to ``alpha`` and the penalty
    ``sg(alpha) * KL`` only to the online policy.

Every public function here is wrapped in ``jax.jit`` (with its shape-deciding
arguments static), so that eager calls compile once per shape instead of op by
op; inside a caller's ``jit`` / ``grad`` / ``vmap`` the wrapper is simply inlined.
"""

from __future__ import annotations

import functools
import math
from typing import Hashable, NamedTuple, Optional

import chex
import jax
import jax.numpy as jnp

from mpo_jax.distributions import gaussian_log_prob
from mpo_jax.losses.kl import gaussian_kl

Array = chex.Array
Numeric = chex.Numeric
#: Name of a mapped device axis (``shard_map`` / ``pmap``), or None for one device.
AxisName = Optional[Hashable]

sg = jax.lax.stop_gradient


class TemperatureExtras(NamedTuple):
    """Auxiliary outputs of :func:`temperature_loss`.

    Attributes:
      normalized_weights: ``[N, B]`` E-step weights ``softmax_N(Q / eta)``
        (stop-gradiented); each column sums to one.
      kl_q_pi: scalar ``mean_B sum_N w log(N w)``, the KL between the sample-based
        non-parametric ``q`` and the sample-based ``pi_target`` (uniform over the
        ``N`` samples): the quantity bounded by ``epsilon``. Stop-gradiented.
      temperature: scalar, the ``eta`` that was used.
    """

    normalized_weights: Array
    kl_q_pi: Array
    temperature: Array


class MStepExtras(NamedTuple):
    """Auxiliary outputs of :func:`decoupled_gaussian_m_step`.

    All fields are stop-gradiented. Scalars are reduced so that each may be
    compared directly with the corresponding epsilon: with ``per_dimension=False``
    ``kl_*`` is the full KL (summed over ``D``); with ``per_dimension=True`` it is
    the mean over ``D`` of the per-dimension KLs. ``kl_*_per_dim`` is always the
    ``[D]`` vector of per-dimension KLs averaged over ``B`` (it sums to ``kl_*`` in
    the full case). ``alpha_*`` are the multipliers averaged over ``D``.

    Attributes:
      loss_policy_mean: weighted negative log-likelihood of the mean-only policy.
      loss_policy_std: weighted negative log-likelihood of the std-only policy.
      kl_mean: KL(pi_target || pi_mu), reduced as above.
      kl_std: KL(pi_target || pi_Sigma), reduced as above.
      kl_mean_per_dim: ``[D]``.
      kl_std_per_dim: ``[D]``.
      loss_alpha_mean: ``sum_D alpha_mean (eps_mean - KL_mean)``.
      loss_alpha_std: ``sum_D alpha_std (eps_std - KL_std)``.
      penalty_kl_mean: ``sum_D alpha_mean KL_mean`` (the policy-side term).
      penalty_kl_std: ``sum_D alpha_std KL_std``.
      alpha_mean: multiplier of the mean constraint, averaged over ``D``.
      alpha_std: multiplier of the std constraint, averaged over ``D``.
    """

    loss_policy_mean: Array
    loss_policy_std: Array
    kl_mean: Array
    kl_std: Array
    kl_mean_per_dim: Array
    kl_std_per_dim: Array
    loss_alpha_mean: Array
    loss_alpha_std: Array
    penalty_kl_mean: Array
    penalty_kl_std: Array
    alpha_mean: Array
    alpha_std: Array


class GaussianMStepExtras(NamedTuple):
    """Auxiliary outputs of :func:`gaussian_m_step` (same reductions as
    :class:`MStepExtras`).

    Attributes:
      loss_policy: weighted negative log-likelihood of the online policy.
      kl: KL(pi_target || pi_online), reduced for comparison with epsilon.
      kl_per_dim: ``[D]`` per-dimension KL averaged over ``B``.
      loss_alpha: ``sum_D alpha (eps - KL)``.
      penalty_kl: ``sum_D alpha KL``.
      alpha: the multiplier averaged over ``D``.
    """

    loss_policy: Array
    kl: Array
    kl_per_dim: Array
    loss_alpha: Array
    penalty_kl: Array
    alpha: Array


@functools.partial(jax.jit, static_argnames="axis_name")
def temperature_loss(
    q_values: Array,
    temperature: Numeric,
    epsilon: Numeric,
    mask: Array | None = None,
    axis_name: AxisName = None,
) -> tuple[Array, TemperatureExtras]:
    """Dual (temperature) loss of the non-parametric E-step and its weights.

    Implements the dual (E3) with the expectation over actions replaced by the
    mean over ``N`` samples from the target policy:

        loss = eta * eps + eta * mean_B [ logsumexp_N(Q / eta) - log N ].

    The log-sum-exp is taken of ``(Q - max_j Q) / eta`` (plus ``max_j Q``, the
    same value), in at least float32, so the loss and its gradient in ``eta`` stay
    accurate for any scale of ``Q`` and dtype. The dual is convex in
    ``eta`` and ``d loss / d eta = eps - kl_q_pi``, so at its minimiser the E-step
    KL constraint is active (complementary slackness): descending this loss drives
    ``extras.kl_q_pi`` towards ``epsilon``.

    Args:
      q_values: ``[N, B]`` target-critic values ``Q(s_b, a_{j,b})`` of the ``N``
        actions sampled per state. Stop-gradiented inside.
      temperature: scalar ``eta > 0`` (already projected, e.g. with
        :func:`mpo_jax.duals.project`). Receives the gradient.
      epsilon: scalar bound on ``E_s KL(q || pi_target)`` (``eps`` above).
      mask: optional ``[B]`` state weights (1 keeps a state, 0 drops it, e.g. a
        terminal observation whose Q was never trained); every ``mean_B`` becomes
        the mask-weighted mean. ``None``: all states.
      axis_name: optional mapped device axis over which the batch ``B`` is
        sharded; every ``mean_B`` (and the all-masked test) is then over the
        global batch, so the loss equals the single-device loss. Differentiate
        it per device and ``pmean`` the gradients (:mod:`mpo_jax.parallel`).

    Returns:
      ``(loss, extras)``: scalar loss and :class:`TemperatureExtras`.
    """
    chex.assert_rank([q_values, temperature, epsilon], [2, 0, 0])
    if mask is not None:
        chex.assert_shape(mask, q_values.shape[1:])
    # At least float32: in bfloat16 the temperature's gradient loses its sign.
    dtype = jnp.promote_types(q_values.dtype, jnp.float32)
    q_values = sg(q_values).astype(dtype)
    temperature = jnp.asarray(temperature, dtype)
    num_samples = q_values.shape[0]

    # (E3): log (1/N) sum_j exp(Q_j / eta), per state: [B]. The sample mean stands
    # in for E_{pi_target} because the a_j were drawn from pi_target. Written as
    # eta * lme(Q / eta) = max_j Q_j + eta * lme((Q - max_j Q_j) / eta): the same
    # value, but d/d eta no longer cancels two numbers of size max Q / eta, which
    # gave gradients of the wrong sign for large Q or eta near its floor.
    q_max = jnp.max(q_values, axis=0)
    shifted_lme = jax.nn.logsumexp((q_values - q_max) / temperature, axis=0) - math.log(num_samples)
    # With every state masked out there is nothing to fit: the bound term goes too,
    # so the temperature gets no gradient (it would otherwise shrink by eps per step).
    mean_b = lambda x: _mean_b(x, mask, axis_name)
    loss = temperature * epsilon * _any_kept(mask, axis_name) + mean_b(q_max) + temperature * mean_b(shifted_lme)

    # (E2) on the samples: pi_target's density is absorbed by sampling from it. The
    # softmax takes the shifted values too: Q / eta itself (1e4 / 0.05 = 2e5) has a
    # float32 spacing of ~0.02, which would put errors of that size into the weights.
    log_weights = sg(jax.nn.log_softmax((q_values - q_max) / temperature, axis=0))
    normalized_weights = jnp.exp(log_weights)
    # KL(q || uniform over the N samples) = sum_j w_j log(N w_j).
    kl_q_pi = mean_b(jnp.sum(normalized_weights * (log_weights + math.log(num_samples)), axis=0))
    extras = TemperatureExtras(
        normalized_weights=normalized_weights,
        kl_q_pi=sg(kl_q_pi),
        temperature=sg(temperature),
    )
    return loss, extras


@jax.jit
def action_penalty(actions: Array) -> Array:
    """The out-of-box cost of MO-MPO's action penalisation, as a second "Q".

    ``-|| a - clip(a, -1, 1) ||_2`` per sampled action: zero inside the normalised
    box ``[-1, 1]^D`` and falling linearly with the distance outside it. Fed to
    :func:`temperature_loss` with its own (small) bound, its E-step weights pull the
    fitted policy back towards the box, which a critic that only ever sees clipped
    actions (flat beyond the box) cannot do. MO-MPO (Abdolmaleki et al. 2020, "A
    distributional view on multi-objective policy optimization") treats such a
    penalty as an objective with its own KL bound; Acme's MPO turns it on for the
    control suite.

    Args:
      actions: ``[N, B, D]`` sampled actions in normalised units.

    Returns:
      ``[N, B]`` penalties (<= 0).
    """
    chex.assert_rank(actions, 3)
    excess = actions - jnp.clip(actions, -1.0, 1.0)
    # sqrt(sum x^2) with a zero-safe gradient (the norm's gradient at 0 is NaN).
    sq = jnp.sum(jnp.square(excess), axis=-1)
    safe = jnp.where(sq > 0, sq, 1.0)
    return -jnp.where(sq > 0, jnp.sqrt(safe), 0.0)


def _check_alpha(alpha: Array, per_dimension: bool, num_dims: int, name: str) -> None:
    if per_dimension:
        chex.assert_shape(alpha, (num_dims,), custom_message=(
            f"{name} must have shape [D]=({num_dims},) when per_dimension=True"))
    else:
        chex.assert_shape(alpha, (), custom_message=(
            f"{name} must be a scalar when per_dimension=False"))


def _mean_b(x: Array, mask: Array | None, axis_name: AxisName = None) -> Array:
    """Mean over the leading (state) axis ``B`` of ``x`` (``[B, ...] -> [...]``),
    weighted by ``mask [B]`` if given (an all-zero mask gives 0, not NaN; the
    losses then also drop their bound terms, see :func:`_any_kept`).

    With ``axis_name`` (a mapped device axis, each device holding its share of the
    batch) it is the mean over the global batch: the masked sum and the kept count
    are each summed over devices before dividing, so a device with fewer kept
    states weighs less (the mean of per-device masked means would not be the
    global masked mean).
    """
    if mask is None:
        mean = jnp.mean(x, axis=0)
        return mean if axis_name is None else jax.lax.pmean(mean, axis_name)
    w = sg(mask).astype(x.dtype).reshape(mask.shape + (1,) * (x.ndim - 1))
    total, count = jnp.sum(w * x, axis=0), jnp.sum(w, axis=0)
    if axis_name is not None:
        total, count = jax.lax.psum((total, count), axis_name)
    return total / jnp.maximum(count, 1e-8)


def _any_kept(mask: Array | None, axis_name: AxisName = None) -> Array | float:
    """1 if some state is kept (or there is no mask), else 0: the factor on the
    constraint bounds, so that duals stay put on a batch with nothing kept
    (on any device, with ``axis_name``)."""
    if mask is None:
        return 1.0
    kept = jnp.sum(sg(mask) > 0).astype(jnp.float32)
    if axis_name is not None:
        kept = jax.lax.psum(kept, axis_name)
    return (kept > 0).astype(jnp.float32)


def _weighted_nll(weights: Array, actions: Array, mean: Array, std: Array, mask: Array | None = None,
                  axis_name: AxisName = None) -> Array:
    """``-mean_B sum_N w log N(a; mean, std)``, the likelihood term of (M1)."""
    log_prob = gaussian_log_prob(actions, mean[None], std[None])  # [N, B]
    return -_mean_b(jnp.sum(weights * log_prob, axis=0), mask, axis_name)


def _kl_constraint(
    kl_per_state_dim: Array,
    alpha: Array,
    epsilon: Numeric,
    per_dimension: bool,
    mask: Array | None = None,
    axis_name: AxisName = None,
) -> tuple[Array, Array, Array, Array]:
    """Lagrangian terms (M2) of one KL constraint.

    Args:
      kl_per_state_dim: ``[B, D]`` per-dimension KL for every state.
      alpha: positive multiplier, ``[D]`` if per_dimension else scalar.
      epsilon: the bound (per dimension when per_dimension).
      per_dimension: one constraint per action dimension or one on the sum.
      mask: optional ``[B]`` state weights of the mean over states.
      axis_name: optional mapped device axis: the mean over the global batch.

    Returns:
      ``(loss_alpha, penalty, kl_reported, kl_per_dim)``.
    """
    kl_per_dim = _mean_b(kl_per_state_dim, mask, axis_name)  # [D]
    if per_dimension:
        kl = kl_per_dim  # [D]: one constraint per dimension.
        kl_reported = jnp.mean(kl_per_dim)
    else:
        kl = jnp.sum(kl_per_dim)  # == mean_B sum_D KL_d, a scalar.
        kl_reported = kl
    # Multiplier side: alpha grows while KL > eps (gradient -(eps - KL) < 0 under
    # descent), and shrinks towards 0 when the constraint is slack.
    loss_alpha = jnp.sum(alpha * (epsilon * _any_kept(mask, axis_name) - sg(kl)))
    # Policy side: the KL penalty with the multiplier held fixed.
    penalty = jnp.sum(sg(alpha) * kl)
    return loss_alpha, penalty, kl_reported, kl_per_dim


def _decoupled_kl_constraints(
    kl_mean_per_state_dim: Array,
    kl_std_per_state_dim: Array,
    alpha_mean: Array,
    alpha_std: Array,
    epsilon_mean: Numeric,
    epsilon_std: Numeric,
    per_dimension: bool,
    mask: Array | None = None,
    axis_name: AxisName = None,
) -> tuple[Array, dict[str, Array]]:
    """(M2) for both halves of a decoupled Gaussian trust region (mean and std).

    Shared by :func:`decoupled_gaussian_m_step` and V-MPO's
    :func:`mpo_jax.losses.vmpo.gaussian_kl_constraint`.

    Returns:
      ``(loss, fields)``: the sum of both multiplier losses and both penalties, and
      the stop-gradiented diagnostics (``kl_mean`` ... ``alpha_std``) common to
      :class:`MStepExtras` and :class:`mpo_jax.losses.vmpo.KLConstraintExtras`.
    """
    loss_alpha_mean, penalty_mean, kl_mean, kl_mean_per_dim = _kl_constraint(
        kl_mean_per_state_dim, alpha_mean, epsilon_mean, per_dimension, mask, axis_name)
    loss_alpha_std, penalty_std, kl_std, kl_std_per_dim = _kl_constraint(
        kl_std_per_state_dim, alpha_std, epsilon_std, per_dimension, mask, axis_name)
    loss = penalty_mean + penalty_std + loss_alpha_mean + loss_alpha_std
    fields = dict(
        kl_mean=sg(kl_mean),
        kl_std=sg(kl_std),
        kl_mean_per_dim=sg(kl_mean_per_dim),
        kl_std_per_dim=sg(kl_std_per_dim),
        loss_alpha_mean=sg(loss_alpha_mean),
        loss_alpha_std=sg(loss_alpha_std),
        penalty_kl_mean=sg(penalty_mean),
        penalty_kl_std=sg(penalty_std),
        alpha_mean=sg(jnp.mean(alpha_mean)),
        alpha_std=sg(jnp.mean(alpha_std)),
    )
    return loss, fields


def _check_decoupled_args(online_mean: Array, online_std: Array, target_mean: Array, target_std: Array,
                          alpha_mean: Array, alpha_std: Array, epsilon_mean: Numeric, epsilon_std: Numeric,
                          per_dimension: bool, mask: Array | None) -> None:
    """The argument checks :func:`decoupled_gaussian_m_step` and :func:`parametric_e_step` share."""
    chex.assert_equal_shape([online_mean, online_std, target_mean, target_std])
    chex.assert_rank([epsilon_mean, epsilon_std], 0)
    if mask is not None:
        chex.assert_shape(mask, online_mean.shape[:1])
    num_dims = online_mean.shape[-1]
    _check_alpha(alpha_mean, per_dimension, num_dims, "alpha_mean")
    _check_alpha(alpha_std, per_dimension, num_dims, "alpha_std")


def _decoupled_trust_region(online_mean: Array, online_std: Array, target_mean: Array, target_std: Array,
                            alpha_mean: Array, alpha_std: Array, epsilon_mean: Numeric, epsilon_std: Numeric,
                            per_dimension: bool, mask: Array | None, axis_name: AxisName
                            ) -> tuple[Array, dict[str, Array]]:
    """(M3)'s two trust regions, ``KL(pi_target || pi_mu)`` and ``KL(pi_target || pi_Sigma)``, through
    :func:`_decoupled_kl_constraints`; the target's mean and std must be stop-gradiented already."""
    kl_mean_bd = gaussian_kl(target_mean, target_std, online_mean, target_std, per_dimension=True)
    kl_std_bd = gaussian_kl(target_mean, target_std, target_mean, online_std, per_dimension=True)
    return _decoupled_kl_constraints(
        kl_mean_bd, kl_std_bd, alpha_mean, alpha_std, epsilon_mean, epsilon_std, per_dimension, mask, axis_name)


@functools.partial(jax.jit, static_argnames=("per_dimension", "axis_name"))
def decoupled_gaussian_m_step(
    normalized_weights: Array,
    actions: Array,
    online_mean: Array,
    online_std: Array,
    target_mean: Array,
    target_std: Array,
    alpha_mean: Array,
    alpha_std: Array,
    epsilon_mean: Numeric,
    epsilon_std: Numeric,
    per_dimension: bool,
    mask: Array | None = None,
    axis_name: AxisName = None,
) -> tuple[Array, MStepExtras]:
    """KL-constrained weighted maximum likelihood with decoupled mean / std updates.

    Two auxiliary Gaussians share one parameter with the online policy and the
    other with the (frozen) target policy, (M3):

        pi_mu    = N(online_mean, target_std^2)    learns the mean
        pi_Sigma = N(target_mean, online_std^2)    learns the std

    and the total loss is

        - mean_B sum_N w log pi_mu(a)
            + sg(alpha_mean) KL_mu + alpha_mean (eps_mean - sg(KL_mu))
        - mean_B sum_N w log pi_Sigma(a)
            + sg(alpha_std) KL_Sigma + alpha_std (eps_std - sg(KL_Sigma))

    with ``KL_mu = mean_B KL(pi_target || pi_mu)`` and
    ``KL_Sigma = mean_B KL(pi_target || pi_Sigma)``. With ``per_dimension=False``
    each KL is summed over ``D`` and constrained once (scalar alpha); with
    ``per_dimension=True`` each action dimension has its own KL, bound and
    multiplier (``[D]`` alpha; the ``[D]`` terms are summed into the loss, so each
    epsilon is a per-dimension bound).

    Because ``pi_mu`` only depends on ``online_mean`` and ``pi_Sigma`` only on
    ``online_std``, the mean is driven by the mean terms alone and the std by the
    std terms alone; a std that collapses cannot be traded against a mean that
    moves, which is the point of decoupling.

    The online policy comes before the target one here; V-MPO's
    :func:`mpo_jax.losses.vmpo.gaussian_kl_constraint` takes old (target) first,
    as in ``KL(old || new)``. Pass them by keyword when in doubt.

    Args:
      normalized_weights: ``[N, B]`` E-step weights (columns sum to one), e.g.
        ``temperature_loss(...)[1].normalized_weights``. Stop-gradiented.
      actions: ``[N, B, D]`` the actions the weights refer to (sampled from the
        target policy). Stop-gradiented.
      online_mean: ``[B, D]`` mean of the policy being trained.
      online_std: ``[B, D]`` std of the policy being trained (> 0).
      target_mean: ``[B, D]`` mean of the target policy. Stop-gradiented.
      target_std: ``[B, D]`` std of the target policy. Stop-gradiented.
      alpha_mean: positive multiplier of the mean constraint: scalar, or ``[D]``
        when ``per_dimension``.
      alpha_std: positive multiplier of the std constraint, same shape rule.
      epsilon_mean: bound on the mean KL (per dimension when ``per_dimension``).
      epsilon_std: bound on the std KL (per dimension when ``per_dimension``).
      per_dimension: Python bool (static under ``jit``), one constraint per action
        dimension instead of one on the full KL.
      mask: optional ``[B]`` state weights: every ``mean_B`` above becomes the
        mask-weighted mean (pass the E-step's mask). ``None``: all states.
      axis_name: optional mapped device axis over which ``B`` is sharded: the
        means are over the global batch (as in :func:`temperature_loss`).

    Returns:
      ``(loss, extras)``: scalar loss and :class:`MStepExtras`.
    """
    chex.assert_rank([normalized_weights, actions, online_mean], [2, 3, 2])
    chex.assert_equal_shape_prefix([normalized_weights, actions], 2)
    chex.assert_equal_shape_suffix([actions, online_mean], 2)
    _check_decoupled_args(online_mean, online_std, target_mean, target_std, alpha_mean, alpha_std,
                          epsilon_mean, epsilon_std, per_dimension, mask)

    weights = sg(normalized_weights)
    actions = sg(actions)
    target_mean = sg(target_mean)
    target_std = sg(target_std)

    # Weighted maximum likelihood of each half, (M1) with (M3).
    loss_policy_mean = _weighted_nll(weights, actions, online_mean, target_std, mask, axis_name)
    loss_policy_std = _weighted_nll(weights, actions, target_mean, online_std, mask, axis_name)

    # (M3) trust regions KL(pi_target || pi_mu) and KL(pi_target || pi_Sigma).
    kl_loss, kl_fields = _decoupled_trust_region(online_mean, online_std, target_mean, target_std, alpha_mean,
                                                 alpha_std, epsilon_mean, epsilon_std, per_dimension, mask, axis_name)
    loss = loss_policy_mean + loss_policy_std + kl_loss
    extras = MStepExtras(
        loss_policy_mean=sg(loss_policy_mean),
        loss_policy_std=sg(loss_policy_std),
        **kl_fields,
    )
    return loss, extras


@functools.partial(jax.jit, static_argnames=("per_dimension", "axis_name"))
def gaussian_m_step(
    normalized_weights: Array,
    actions: Array,
    online_mean: Array,
    online_std: Array,
    target_mean: Array,
    target_std: Array,
    alpha: Array,
    epsilon: Numeric,
    per_dimension: bool,
    mask: Array | None = None,
    axis_name: AxisName = None,
) -> tuple[Array, GaussianMStepExtras]:
    """KL-constrained weighted maximum likelihood with a single (coupled) trust region.

    The plain Lagrangian (M2) for a diagonal Gaussian:

        - mean_B sum_N w log pi_online(a) + sg(alpha) KL + alpha (eps - sg(KL)),

    ``KL = mean_B KL(pi_target || pi_online)``. Mean and std share one constraint, so
    the optimiser may spend the KL budget on either; prefer
    :func:`decoupled_gaussian_m_step` for Gaussian policies (it avoids premature
    std collapse) and use this for ablations or where a single bound is wanted.

    Args:
      normalized_weights: ``[N, B]`` E-step weights. Stop-gradiented.
      actions: ``[N, B, D]`` sampled actions. Stop-gradiented.
      online_mean: ``[B, D]``.
      online_std: ``[B, D]`` (> 0).
      target_mean: ``[B, D]``. Stop-gradiented.
      target_std: ``[B, D]``. Stop-gradiented.
      alpha: positive multiplier, scalar or ``[D]`` when ``per_dimension``.
      epsilon: KL bound (per dimension when ``per_dimension``).
      per_dimension: Python bool (static under ``jit``).
      mask: optional ``[B]`` state weights of every mean over states.
      axis_name: optional mapped device axis: means over the global batch.

    Returns:
      ``(loss, extras)``: scalar loss and :class:`GaussianMStepExtras`.
    """
    chex.assert_rank([normalized_weights, actions, online_mean], [2, 3, 2])
    chex.assert_equal_shape([online_mean, online_std, target_mean, target_std])
    chex.assert_equal_shape_prefix([normalized_weights, actions], 2)
    chex.assert_equal_shape_suffix([actions, online_mean], 2)
    chex.assert_rank(epsilon, 0)
    if mask is not None:
        chex.assert_shape(mask, online_mean.shape[:1])
    _check_alpha(alpha, per_dimension, online_mean.shape[-1], "alpha")

    weights = sg(normalized_weights)
    actions = sg(actions)
    target_mean = sg(target_mean)
    target_std = sg(target_std)

    loss_policy = _weighted_nll(weights, actions, online_mean, online_std, mask, axis_name)
    kl_bd = gaussian_kl(target_mean, target_std, online_mean, online_std,
                        per_dimension=True)
    loss_alpha, penalty, kl, kl_per_dim = _kl_constraint(
        kl_bd, alpha, epsilon, per_dimension, mask, axis_name)
    loss = loss_policy + penalty + loss_alpha
    extras = GaussianMStepExtras(
        loss_policy=sg(loss_policy),
        kl=sg(kl),
        kl_per_dim=sg(kl_per_dim),
        loss_alpha=sg(loss_alpha),
        penalty_kl=sg(penalty),
        alpha=sg(jnp.mean(alpha)),
    )
    return loss, extras


def decoupled_reparameterized_actions(
    noise: Array, online_mean: Array, online_std: Array, target_mean: Array, target_std: Array,
) -> tuple[Array, Array]:
    """The two reparameterised samples of the parametric E-step (P2), from one ``noise``.

    Args:
      noise: ``[N, B, D]`` standard normal draws.
      online_mean, online_std: ``[B, D]`` of the policy being trained.
      target_mean, target_std: ``[B, D]`` of the target policy. Stop-gradiented.

    Returns:
      ``(actions_mean, actions_std)``, each ``[N, B, D]``:
      ``online_mean + target_std * noise`` (differentiable in the mean only) and
      ``target_mean + online_std * noise`` (in the std only).
    """
    chex.assert_rank(noise, 3)
    chex.assert_equal_shape([online_mean, online_std, target_mean, target_std])
    chex.assert_equal_shape_suffix([noise, online_mean], 2)
    return (online_mean[None] + sg(target_std)[None] * noise,
            sg(target_mean)[None] + online_std[None] * noise)


@functools.partial(jax.jit, static_argnames=("per_dimension", "axis_name"))
def parametric_e_step(
    q_mean: Array,
    q_std: Array,
    online_mean: Array,
    online_std: Array,
    target_mean: Array,
    target_std: Array,
    alpha_mean: Array,
    alpha_std: Array,
    epsilon_mean: Numeric,
    epsilon_std: Numeric,
    per_dimension: bool,
    mask: Array | None = None,
    axis_name: AxisName = None,
) -> tuple[Array, MStepExtras]:
    """MPO's E-step with a parametric variational distribution (the seed's Algorithm 3).

    (P1) ``max_theta E_s E_{pi_theta}[Q(s, a)]  s.t.  E_s KL(pi_target || pi_theta) < eps``:
         q is the policy itself, improved by gradient under the trust region, so there is
         no separate M-step and no temperature.
    (P2) The expectation by reparameterisation, decoupled as in (M3): the mean half
         ``a = mu_theta + sigma_target * noise`` moves only the mean, the std half
         ``a = mu_target + sigma_theta * noise`` only the std, each under its own bound.

    The loss, minimised jointly over the policy and the multipliers, is

        - mean_B mean_N q_mean - mean_B mean_N q_std
            + sg(alpha_mean) KL_mu + alpha_mean (eps_mean - sg(KL_mu))
            + sg(alpha_std) KL_Sigma + alpha_std (eps_std - sg(KL_Sigma))

    with the KLs of :func:`decoupled_gaussian_m_step` (``KL(pi_target || .)``, the same
    direction as the M-step's; for the mean half, whose stds are equal, it is symmetric).

    Args:
      q_mean: ``[N, B]`` ``Q(s, a)`` at the mean half's actions of
        :func:`decoupled_reparameterized_actions`, carrying the gradient through the
        actions to the policy (the critic's parameters held fixed by the caller).
      q_std: ``[N, B]`` the same at the std half's actions.
      online_mean, online_std: ``[B, D]`` of the policy being trained.
      target_mean, target_std: ``[B, D]`` of the target policy. Stop-gradiented.
      alpha_mean, alpha_std: positive multipliers, scalars or ``[D]`` when ``per_dimension``.
      epsilon_mean, epsilon_std: the bounds (per dimension when ``per_dimension``).
      per_dimension: Python bool (static under ``jit``).
      mask: optional ``[B]`` state weights of every mean over states.
      axis_name: optional mapped device axis: means over the global batch.

    Returns:
      ``(loss, extras)``: scalar loss and :class:`MStepExtras`, whose
      ``loss_policy_mean`` / ``loss_policy_std`` are ``-E[Q]`` of each half.
    """
    chex.assert_rank([q_mean, q_std, online_mean], [2, 2, 2])
    chex.assert_equal_shape([q_mean, q_std])
    chex.assert_equal_shape_suffix([q_mean, online_mean[..., 0]], 1)
    _check_decoupled_args(online_mean, online_std, target_mean, target_std, alpha_mean, alpha_std,
                          epsilon_mean, epsilon_std, per_dimension, mask)
    target_mean = sg(target_mean)
    target_std = sg(target_std)

    loss_policy_mean = -_mean_b(jnp.mean(q_mean, axis=0), mask, axis_name)
    loss_policy_std = -_mean_b(jnp.mean(q_std, axis=0), mask, axis_name)
    kl_loss, kl_fields = _decoupled_trust_region(online_mean, online_std, target_mean, target_std, alpha_mean,
                                                 alpha_std, epsilon_mean, epsilon_std, per_dimension, mask, axis_name)
    loss = loss_policy_mean + loss_policy_std + kl_loss
    return loss, MStepExtras(loss_policy_mean=sg(loss_policy_mean), loss_policy_std=sg(loss_policy_std),
                             **kl_fields)
