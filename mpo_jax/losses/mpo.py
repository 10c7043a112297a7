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
Dual variables (``temperature``, the ``alpha`` of each
:class:`~mpo_jax.losses.constraints.LagrangePenalty`) must already be positive (e.g.
:func:`mpo_jax.duals.project` of a raw parameter); these functions do not project.

Constraints. Each KL bound of (M2)/(M3) is passed as a
:class:`~mpo_jax.losses.constraints.LagrangePenalty` (multiplier, bound, per-dimension
or not), after the online and the target policy, as in V-MPO's losses; the shared
Lagrangian is :mod:`mpo_jax.losses.constraints`.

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
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp

from mpo_jax.distributions import gaussian_log_prob
from mpo_jax.losses.constraints import (
    AxisName,
    ConstraintExtras,
    DecoupledExtras,
    LagrangePenalty,
    any_kept,
    check_decoupled_args,
    check_penalty,
    decoupled_kl_terms,
    lagrangian_terms,
    mean_over_states,
)
from mpo_jax.losses.kl import gaussian_kl

Array = chex.Array
Numeric = chex.Numeric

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


class GaussianMStepExtras(NamedTuple):
    """Auxiliary outputs of :func:`gaussian_m_step` (stop-gradiented).

    Attributes:
      loss_policy: weighted negative log-likelihood of the online policy.
      constraint: :class:`~mpo_jax.losses.constraints.ConstraintExtras` of the
        single trust region ``KL(pi_target || pi_online)``.
    """

    loss_policy: Array
    constraint: ConstraintExtras


#: Auxiliary outputs of :func:`decoupled_gaussian_m_step` and :func:`parametric_e_step`:
#: the two constraints and the two policy terms. The same type as V-MPO's
#: :func:`mpo_jax.losses.vmpo.gaussian_kl_constraint` returns (there without policy terms).
MStepExtras = DecoupledExtras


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
    mean_b = lambda x: mean_over_states(x, mask, axis_name)
    loss = temperature * epsilon * any_kept(mask, axis_name) + mean_b(q_max) + temperature * mean_b(shifted_lme)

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


def _weighted_nll(weights: Array, actions: Array, mean: Array, std: Array, mask: Array | None = None,
                  axis_name: AxisName = None) -> Array:
    """``-mean_B sum_N w log N(a; mean, std)``, the likelihood term of (M1)."""
    log_prob = gaussian_log_prob(actions, mean[None], std[None])  # [N, B]
    return -mean_over_states(jnp.sum(weights * log_prob, axis=0), mask, axis_name)


@functools.partial(jax.jit, static_argnames="axis_name")
def decoupled_gaussian_m_step(
    normalized_weights: Array,
    actions: Array,
    online_mean: Array,
    online_std: Array,
    target_mean: Array,
    target_std: Array,
    mean_penalty: LagrangePenalty,
    std_penalty: LagrangePenalty,
    mask: Array | None = None,
    axis_name: AxisName = None,
) -> tuple[Array, DecoupledExtras]:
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
    ``KL_Sigma = mean_B KL(pi_target || pi_Sigma)``, the trust region of
    :func:`mpo_jax.losses.constraints.decoupled_gaussian_kl_constraint` (V-MPO's
    :func:`mpo_jax.losses.vmpo.gaussian_kl_constraint` is the same function). With
    ``per_dimension=False`` in a penalty its KL is summed over ``D`` and constrained
    once (scalar alpha); with ``per_dimension=True`` each action dimension has its
    own KL, bound and multiplier (``[D]`` alpha; the ``[D]`` terms are summed into
    the loss, so epsilon is a per-dimension bound).

    Because ``pi_mu`` only depends on ``online_mean`` and ``pi_Sigma`` only on
    ``online_std``, the mean is driven by the mean terms alone and the std by the
    std terms alone; a std that collapses cannot be traded against a mean that
    moves, which is the point of decoupling.

    Args:
      normalized_weights: ``[N, B]`` E-step weights (columns sum to one), e.g.
        ``temperature_loss(...)[1].normalized_weights``. Stop-gradiented.
      actions: ``[N, B, D]`` the actions the weights refer to (sampled from the
        target policy). Stop-gradiented.
      online_mean: ``[B, D]`` mean of the policy being trained.
      online_std: ``[B, D]`` std of the policy being trained (> 0).
      target_mean: ``[B, D]`` mean of the target policy. Stop-gradiented.
      target_std: ``[B, D]`` std of the target policy. Stop-gradiented.
      mean_penalty: :class:`~mpo_jax.losses.constraints.LagrangePenalty` of the mean
        constraint (``alpha_mean``, ``epsilon_mean``).
      std_penalty: the same for the std constraint.
      mask: optional ``[B]`` state weights: every ``mean_B`` above becomes the
        mask-weighted mean (pass the E-step's mask). ``None``: all states.
      axis_name: optional mapped device axis over which ``B`` is sharded: the
        means are over the global batch (as in :func:`temperature_loss`).

    Returns:
      ``(loss, extras)``: scalar loss and
      :class:`~mpo_jax.losses.constraints.DecoupledExtras`.
    """
    chex.assert_rank([normalized_weights, actions, online_mean], [2, 3, 2])
    chex.assert_equal_shape_prefix([normalized_weights, actions], 2)
    chex.assert_equal_shape_suffix([actions, online_mean], 2)
    check_decoupled_args(online_mean, online_std, target_mean, target_std, mean_penalty, std_penalty, mask)

    weights = sg(normalized_weights)
    actions = sg(actions)
    target_mean = sg(target_mean)
    target_std = sg(target_std)

    # Weighted maximum likelihood of each half, (M1) with (M3).
    loss_policy_mean = _weighted_nll(weights, actions, online_mean, target_std, mask, axis_name)
    loss_policy_std = _weighted_nll(weights, actions, target_mean, online_std, mask, axis_name)

    # (M3) trust regions KL(pi_target || pi_mu) and KL(pi_target || pi_Sigma).
    kl_loss, mean_extras, std_extras = decoupled_kl_terms(
        online_mean, online_std, target_mean, target_std, mean_penalty, std_penalty, mask, axis_name)
    loss = loss_policy_mean + loss_policy_std + kl_loss
    extras = DecoupledExtras(mean=mean_extras, std=std_extras, loss_policy_mean=sg(loss_policy_mean),
                             loss_policy_std=sg(loss_policy_std))
    return loss, extras


@functools.partial(jax.jit, static_argnames="axis_name")
def gaussian_m_step(
    normalized_weights: Array,
    actions: Array,
    online_mean: Array,
    online_std: Array,
    target_mean: Array,
    target_std: Array,
    penalty: LagrangePenalty,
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
      penalty: :class:`~mpo_jax.losses.constraints.LagrangePenalty` (``alpha``
        scalar, or ``[D]`` when ``per_dimension``).
      mask: optional ``[B]`` state weights of every mean over states.
      axis_name: optional mapped device axis: means over the global batch.

    Returns:
      ``(loss, extras)``: scalar loss and :class:`GaussianMStepExtras`.
    """
    chex.assert_rank([normalized_weights, actions, online_mean], [2, 3, 2])
    chex.assert_equal_shape([online_mean, online_std, target_mean, target_std])
    chex.assert_equal_shape_prefix([normalized_weights, actions], 2)
    chex.assert_equal_shape_suffix([actions, online_mean], 2)
    if mask is not None:
        chex.assert_shape(mask, online_mean.shape[:1])
    check_penalty(penalty, online_mean.shape[-1])

    weights = sg(normalized_weights)
    actions = sg(actions)
    target_mean = sg(target_mean)
    target_std = sg(target_std)

    loss_policy = _weighted_nll(weights, actions, online_mean, online_std, mask, axis_name)
    kl_bd = gaussian_kl(target_mean, target_std, online_mean, online_std,
                        per_dimension=True)
    loss_alpha, penalty_kl, constraint = lagrangian_terms(kl_bd, penalty, mask, axis_name)
    loss = loss_policy + penalty_kl + loss_alpha
    return loss, GaussianMStepExtras(loss_policy=sg(loss_policy), constraint=constraint)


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


@functools.partial(jax.jit, static_argnames="axis_name")
def parametric_e_step(
    q_mean: Array,
    q_std: Array,
    online_mean: Array,
    online_std: Array,
    target_mean: Array,
    target_std: Array,
    mean_penalty: LagrangePenalty,
    std_penalty: LagrangePenalty,
    mask: Array | None = None,
    axis_name: AxisName = None,
) -> tuple[Array, DecoupledExtras]:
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
    The arguments after the first two are those of :func:`decoupled_gaussian_m_step`.

    Args:
      q_mean: ``[N, B]`` ``Q(s, a)`` at the mean half's actions of
        :func:`decoupled_reparameterized_actions`, carrying the gradient through the
        actions to the policy (the critic's parameters held fixed by the caller).
      q_std: ``[N, B]`` the same at the std half's actions.
      online_mean, online_std: ``[B, D]`` of the policy being trained.
      target_mean, target_std: ``[B, D]`` of the target policy. Stop-gradiented.
      mean_penalty, std_penalty: the
        :class:`~mpo_jax.losses.constraints.LagrangePenalty` of each half.
      mask: optional ``[B]`` state weights of every mean over states.
      axis_name: optional mapped device axis: means over the global batch.

    Returns:
      ``(loss, extras)``: scalar loss and
      :class:`~mpo_jax.losses.constraints.DecoupledExtras`, whose
      ``loss_policy_mean`` / ``loss_policy_std`` are ``-E[Q]`` of each half.
    """
    chex.assert_rank([q_mean, q_std, online_mean], [2, 2, 2])
    chex.assert_equal_shape([q_mean, q_std])
    chex.assert_equal_shape_suffix([q_mean, online_mean[..., 0]], 1)
    check_decoupled_args(online_mean, online_std, target_mean, target_std, mean_penalty, std_penalty, mask)
    target_mean = sg(target_mean)
    target_std = sg(target_std)

    loss_policy_mean = -mean_over_states(jnp.mean(q_mean, axis=0), mask, axis_name)
    loss_policy_std = -mean_over_states(jnp.mean(q_std, axis=0), mask, axis_name)
    kl_loss, mean_extras, std_extras = decoupled_kl_terms(
        online_mean, online_std, target_mean, target_std, mean_penalty, std_penalty, mask, axis_name)
    loss = loss_policy_mean + loss_policy_std + kl_loss
    return loss, DecoupledExtras(mean=mean_extras, std=std_extras, loss_policy_mean=sg(loss_policy_mean),
                                 loss_policy_std=sg(loss_policy_std))
