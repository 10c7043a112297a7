"""V-MPO losses: value regression, the top-k E-step over advantages, the M-step.

V-MPO: Song, Abdolmaleki et al. 2019, "V-MPO: On-Policy Maximum a Posteriori Policy
Optimization for Discrete and Continuous Control" (arXiv:1909.12238, ICLR 2020),
Sec. 4 ("Method"). The project's own summary is the V-MPO half of
``shared/seeds/002_*.txt`` (slides "Objective of V-MPO", "(Hard) Constrained
E-step", "(Hard) Constrained M-step"). The equations are labelled here (V1)-(V8) and
cited by label in the code, as :mod:`mpo_jax.losses.mpo` does for MPO.

The paper's objective is a sum of three losses minimised together,
``L_V-MPO(theta, eta, alpha) = L_pi(theta) + L_eta(eta) + L_alpha(theta, alpha)``,
plus the value loss of the critic.

(V1) Policy evaluation (Sec. 4.1). n-step targets
     ``G_t = sum_{k<n} gamma^k r_{t+k} + gamma^n V(s_{t+n})`` (see
     :func:`mpo_jax.losses.returns.n_step_targets`) and
     ``L_V(phi) = 1 / (2 |D|) sum_{s_t in D} (V_phi(s_t) - G_t)^2``.

(V2) Advantages ``A(s_t, a_t) = G_t - V_phi(s_t)``, with the value held fixed
     (:func:`mpo_jax.losses.returns.advantages`).

(V3) E-step (Sec. 4.2, "(Hard) Constrained E-step"):
     ``max_psi sum_{s,a} psi(s, a) A(s, a)
       s.t. KL(psi || p_old(s, a)) < eps_eta, sum psi = 1``,
     on the sample-based distribution over the batch, restricted to ``D~``, the
     samples with the highest ``top_fraction`` (by default 50%) of the advantages
     (the paper reports that restricting the E-step to the top half of the
     advantages in each batch improves learning substantially).

(V4) Its solution: ``psi(s, a) = exp(A(s, a) / eta) / sum_{D~} exp(A / eta)`` on
     ``D~`` and 0 elsewhere.

(V5) The temperature minimises the convex dual
     ``L_eta(eta) = eta eps_eta + eta log( 1/|D~| sum_{D~} exp(A / eta) )``, whose
     derivative is ``eps_eta - KL(psi || uniform over D~)``: descending it makes the
     KL constraint of (V3) active (complementary slackness).

(V6) M-step policy loss (Sec. 4.2, weighted maximum likelihood):
     ``L_pi(theta) = - sum_{(s, a) in D~} psi(s, a) log pi_theta(a | s)``.

(V7) Trust region (Sec. 4.2, "(Hard) Constrained M-step"):
     ``E_s KL(pi_old(.|s) || pi_theta(.|s)) < eps_alpha``, as the Lagrangian
     ``L_alpha(theta, alpha) = E_s [ alpha (eps_alpha - sg(KL)) + sg(alpha) KL ]``,
     a single loss for simultaneous descent: the first term moves only ``alpha``
     (it grows while ``KL > eps``), the second only the policy.

(V8) Decoupled Gaussian KL (the paper's continuous-control form): with
     ``pi_old = N(mu_old, Sigma_old)`` and ``pi_theta = N(mu, Sigma)``,
     ``KL_mu = KL(N(mu_old, Sigma_old) || N(mu, Sigma_old))`` (the mean part,
     ``1/2 (mu - mu_old)^T Sigma_old^-1 (mu - mu_old)``) and
     ``KL_Sigma = KL(N(mu_old, Sigma_old) || N(mu_old, Sigma))`` (the covariance
     part), each with its own bound and multiplier, so that the std cannot spend the
     mean's budget (and collapse) or the other way round.

Shape legend:
  ``B``  flattened batch of samples (time x environments); under ``axis_name``,
         the per-device part of the global batch ``B_global = B x num_devices``
  ``D``  action dimensions (diagonal Gaussian)
  ``K``  number of discrete actions (categorical)

Constraints. Each KL bound of (V7)/(V8) is passed as a
:class:`~mpo_jax.losses.constraints.LagrangePenalty` (multiplier, bound, per-dimension
or not), after the online and the old (target) policy, in the order MPO's M-step
takes them; the Lagrangian itself is :mod:`mpo_jax.losses.constraints`.

Sign conventions: every returned ``loss`` is MINIMISED jointly over the network
parameters and the duals that are passed in. Duals (``temperature``, the ``alpha``
of each penalty) must already be positive (e.g. :func:`mpo_jax.duals.project` of a raw parameter);
these functions do not project.

Stop-gradients (all explicit, inside the functions):
  * ``value_loss`` stops the targets (and
    :func:`mpo_jax.losses.returns.advantages` the value).
  * ``temperature_loss`` stops the advantages, so only ``temperature`` gets a
    gradient; the returned weights and every extra are stopped.
  * ``weighted_log_likelihood_loss`` stops the weights.
  * The KL constraints stop the old policy, and in each Lagrangian (V7) the term
    ``alpha (eps - sg(KL))`` reaches only ``alpha`` and ``sg(alpha) KL`` only the
    new policy.

Data parallelism (``axis_name``). With ``axis_name`` set, every function must run
inside a ``jax.pmap``, a ``jax.vmap(..., axis_name=...)`` or a ``shard_map`` over
that axis, each device holding an equal share ``B`` of the batch. The returned loss
and extras then equal those of the unsharded computation on the concatenated
batch (device 0's rows first), and are replicated on every device; per-sample
extras (``weights``, ``mask``) are the device's own rows. Gradients: under
``pmap`` / ``vmap`` each device differentiates its replica of the global loss and
the transposes of the collectives sum the cotangents over devices, so the usual
data-parallel step ``grads = jax.lax.pmean(jax.grad(loss_fn)(params), axis_name)``
gives exactly the gradient of the unsharded loss with respect to replicated
parameters. Under ``shard_map`` the loss and the scalar extras are typed as
replicated (they may be returned with ``out_specs=P()``) and ``jax.grad`` with
respect to replicated (``P()``) parameters already returns that global gradient.
``tests/losses/test_vmpo.py`` checks both (``vmap`` with 4 entries on the axis, and
``shard_map`` on 4 forced host devices in a subprocess).

Every public function here is wrapped in ``jax.jit`` (with its shape-deciding
arguments static), so that eager calls compile once per shape instead of op by
op; inside a caller's ``jit`` / ``grad`` / ``vmap`` the wrapper is simply inlined.
"""

from __future__ import annotations

import functools
import math
import numbers
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp

from mpo_jax.losses.kl import categorical_kl
from mpo_jax.losses.constraints import (
    AxisName,
    ConstraintExtras,
    DecoupledExtras,
    LagrangePenalty,
    decoupled_gaussian_kl_constraint,
    kl_constraint,
    mean_over_states,
)

Array = chex.Array
Numeric = chex.Numeric

sg = jax.lax.stop_gradient

# A product top_fraction * B this close (relatively) to an integer counts as that
# integer, so that e.g. 0.3 * 10 = 3.0000000000000004 keeps 3 samples, not 4.
_INTEGER_TOLERANCE = 1e-9


class ValueLossExtras(NamedTuple):
    """Auxiliary outputs of :func:`value_loss` (all stop-gradiented).

    Attributes:
      errors: ``[B]`` ``values - targets`` per sample (this device's rows).
      mean_value: scalar mean of the values over the (global) batch.
      mean_target: scalar mean of the targets over the (global) batch.
    """

    errors: Array
    mean_value: Array
    mean_target: Array


class VMPOTemperatureExtras(NamedTuple):
    """Auxiliary outputs of :func:`temperature_loss` (all stop-gradiented).

    Attributes:
      weights: ``[B]`` E-step weights ``psi`` (V4) of this device's samples; zero
        outside the top-k; they sum to one over the global batch.
      mask: ``[B]`` 1.0 for samples in the top-k ``D~``, else 0.0.
      threshold: scalar, the smallest kept advantage (the k-th largest).
      temperature: scalar, the ``eta`` that was used.
      num_kept: scalar int32 ``k = |D~|`` (global).
      kl_psi: scalar ``KL(psi || uniform over D~) = sum_{D~} psi log(k psi)``, the
        quantity bounded by ``epsilon_eta``.
    """

    weights: Array
    mask: Array
    threshold: Array
    temperature: Array
    num_kept: Array
    kl_psi: Array


class WeightedLogLikelihoodExtras(NamedTuple):
    """Auxiliary outputs of :func:`weighted_log_likelihood_loss` (stop-gradiented).

    Attributes:
      weight_sum: scalar ``sum psi`` over the global batch (1 for E-step weights).
      mean_log_prob: scalar unweighted mean of ``log pi(a|s)`` over the global batch.
    """

    weight_sum: Array
    mean_log_prob: Array


def num_top_samples(num_samples: int, top_fraction: float) -> int:
    """Size ``k = ceil(top_fraction * num_samples)`` of the E-step's top-k set ``D~``.

    A product within a relative 1e-9 of an integer is taken as that integer (so
    float rounding such as ``0.3 * 10 = 3.0000000000000004`` does not add a
    sample), and at least one sample is always kept.

    Args:
      num_samples: Python int ``>= 1``, the (global) batch size.
      top_fraction: Python float in ``(0, 1]``.

    Returns:
      Python int in ``[1, num_samples]``.

    Raises:
      ValueError: if ``top_fraction`` is not a real number in ``(0, 1]`` or
        ``num_samples`` is not a positive int.
    """
    _check_top_fraction(top_fraction)
    if not isinstance(num_samples, numbers.Integral) or num_samples < 1:
        raise ValueError(
            f"num_top_samples: num_samples must be a positive int, got {num_samples!r}.")
    product = float(top_fraction) * int(num_samples)
    nearest = round(product)
    if abs(product - nearest) <= _INTEGER_TOLERANCE * max(1.0, product):
        k = int(nearest)
    else:
        k = math.ceil(product)
    return min(max(k, 1), int(num_samples))


def _check_top_fraction(top_fraction: float) -> None:
    if (isinstance(top_fraction, bool) or not isinstance(top_fraction, numbers.Real)
            or not 0.0 < float(top_fraction) <= 1.0):
        raise ValueError(
            "top_fraction must be a Python float in (0, 1] (the fraction of the batch, "
            f"by advantage, that the E-step keeps), got {top_fraction!r}.")


def _global_mean(x: Array, axis_name: AxisName) -> Array:
    """Mean over the leading (batch) axis, and over devices when ``axis_name``.

    With equal per-device batches the mean of the device means is the global mean
    (the MPO losses' unmasked mean).
    """
    return mean_over_states(x, None, axis_name)


def _global_sum(x: Array, axis_name: AxisName) -> Array:
    total = jnp.sum(x)
    return total if axis_name is None else jax.lax.psum(total, axis_name)


@functools.partial(jax.jit, static_argnames="axis_name")
def value_loss(
    values: Array, targets: Array, axis_name: AxisName = None
) -> tuple[Array, ValueLossExtras]:
    """Value regression (V1): ``0.5 * mean((V - sg(G))^2)``.

    Args:
      values: ``[B]`` value estimates ``V_phi(s_t)`` (receive the gradient). Any
        shape equal to that of ``targets`` is accepted; the mean is over all of it.
      targets: ``[B]`` n-step targets ``G_t``. Stop-gradiented.
      axis_name: optional name of a mapped device axis; the mean is then over the
        global batch (``pmean`` of the equal-sized per-device means).

    Returns:
      ``(loss, extras)``: scalar loss and :class:`ValueLossExtras`.
    """
    chex.assert_equal_shape([values, targets])
    errors = values - sg(targets)
    loss = 0.5 * _global_mean(jnp.square(errors).reshape(-1), axis_name)
    extras = ValueLossExtras(
        errors=sg(errors),
        mean_value=sg(_global_mean(values.reshape(-1), axis_name)),
        mean_target=sg(_global_mean(targets.reshape(-1), axis_name)),
    )
    return loss, extras


@functools.partial(jax.jit, static_argnames=("top_fraction", "axis_name"))
def temperature_loss(
    advantages: Array,
    temperature: Numeric,
    epsilon_eta: Numeric,
    top_fraction: float = 0.5,
    axis_name: AxisName = None,
) -> tuple[Array, VMPOTemperatureExtras]:
    """E-step of V-MPO: top-k selection, weights ``psi`` (V4) and the dual (V5).

    Selection (V3). ``k = ceil(top_fraction * B_global)`` (see
    :func:`num_top_samples`) samples with the largest advantages form ``D~``.
    Exactly ``k`` are kept even when several advantages tie at the threshold: ties
    go to the LOWER index in the global batch (device 0's rows first, then device
    1's, ...), the order of ``jax.lax.top_k``. With ``axis_name``, the advantages
    are gathered from all devices (``all_gather``) so that every device finds the
    same global threshold and the same ``D~``.

    Weights (V4), computed stably by subtracting the global maximum ``A_max``:
    ``psi_i = exp((A_i - A_max) / eta) / S`` on ``D~`` and 0 elsewhere, with
    ``S = sum_{D~} exp((A_j - A_max) / eta)`` (a ``psum`` of per-device sums).

    Loss (V5), the dual, with the same shift:

        loss = eta eps_eta + A_max + eta log(S / k)
             = eta eps_eta + eta log( mean_{D~} exp(A / eta) ),

    finite for any scale of ``A`` and ``eta > 0``. It is convex in ``eta`` with
    ``d loss / d eta = eps_eta - extras.kl_psi``. Advantages are stopped, so only
    ``temperature`` receives a gradient. Everything is computed in at least
    float32 (bfloat16 advantages are upcast), and the loss and weights come back in
    that dtype.

    Args:
      advantages: ``[B]`` advantages ``A = G - V`` (finite floats).
        Stop-gradiented inside.
      temperature: scalar ``eta > 0`` (already projected). Receives the gradient.
      epsilon_eta: scalar bound on ``KL(psi || uniform over D~)``.
      top_fraction: Python float in ``(0, 1]`` (static): the fraction of the global
        batch kept by the E-step; 0.5 in the paper.
      axis_name: optional name of a mapped device axis holding equal shares of the
        batch (static). See the module docstring for the semantics.

    Returns:
      ``(loss, extras)``: scalar loss and :class:`VMPOTemperatureExtras`.

    Raises:
      ValueError: if ``top_fraction`` is not in ``(0, 1]``.
    """
    chex.assert_rank([advantages, temperature, epsilon_eta], [1, 0, 0])
    chex.assert_type(advantages, float)
    _check_top_fraction(top_fraction)
    # At least float32: in bfloat16 the normaliser S and log S carry a 25% error in
    # KL(psi || uniform), so the temperature would balance at the wrong eta.
    dtype = jnp.promote_types(advantages.dtype, jnp.float32)
    temperature = jnp.asarray(temperature, dtype)
    epsilon_eta = jnp.asarray(epsilon_eta, dtype)
    local_adv = sg(advantages).astype(dtype)
    batch_size = local_adv.shape[0]

    if axis_name is None:
        global_adv = local_adv
        offset = 0
    else:
        # [B_global], device-major: the concatenation the unsharded caller would use.
        global_adv = jax.lax.all_gather(local_adv, axis_name, tiled=True)
        offset = jax.lax.axis_index(axis_name) * batch_size
    num_global = global_adv.shape[0]
    k = num_top_samples(num_global, top_fraction)

    # (V3) D~: top_k returns the k largest in descending order, equal values in
    # ascending index order, so exactly k indices and a deterministic tie rule.
    top_values, top_indices = jax.lax.top_k(global_adv, k)
    global_mask = jnp.zeros((num_global,), dtype).at[top_indices].set(1.0)
    mask = jax.lax.dynamic_slice_in_dim(global_mask, offset, batch_size)
    if axis_name is None:
        adv_max, threshold = top_values[0], top_values[-1]
    else:
        # The same two numbers, but as reductions over devices: shard_map types an
        # all_gather result as per-device ("varying"), and a loss built on it would
        # be too, so that its gradient w.r.t. a replicated eta would be summed over
        # devices. pmax / pmin results are typed as replicated.
        adv_max = jax.lax.pmax(jnp.max(local_adv), axis_name)
        threshold = jax.lax.pmin(jnp.min(jnp.where(mask > 0, local_adv, jnp.inf)), axis_name)

    # (V4) exp((A - A_max) / eta) <= 1 for every sample (A_max is the global max), so
    # nothing overflows; samples outside D~ are zeroed by the mask.
    scaled = (local_adv - adv_max) / temperature
    unnormalised = mask * jnp.exp(scaled)
    total = _global_sum(unnormalised, axis_name)  # S >= 1: the max itself gives 1.
    weights = sg(unnormalised / total)

    # (V5) eta log mean_{D~} exp(A / eta) = A_max + eta (log S - log k).
    log_mean_exp = jnp.log(total) - math.log(k)
    loss = temperature * epsilon_eta + adv_max + temperature * log_mean_exp

    # KL(psi || uniform on D~) = sum psi log psi + log k (sum psi = 1); xlogy keeps
    # weights that underflowed to 0 at 0 instead of 0 * -inf.
    kl_psi = _global_sum(jax.scipy.special.xlogy(weights, weights), axis_name) + math.log(k)
    extras = VMPOTemperatureExtras(
        weights=weights,
        mask=sg(mask),
        threshold=sg(threshold),
        temperature=sg(temperature),
        num_kept=jnp.asarray(k, jnp.int32),
        kl_psi=sg(kl_psi),
    )
    return loss, extras


@functools.partial(jax.jit, static_argnames="axis_name")
def weighted_log_likelihood_loss(
    weights: Array, log_probs: Array, axis_name: AxisName = None
) -> tuple[Array, WeightedLogLikelihoodExtras]:
    """M-step policy loss (V6): ``- sum_i psi_i log pi_theta(a_i | s_i)``.

    A SUM over the (global) batch, not a mean: the E-step weights already sum to
    one over ``D~`` and are zero outside it.

    Args:
      weights: ``[B]`` E-step weights, e.g. ``temperature_loss(...)[1].weights``.
        Stop-gradiented.
      log_probs: ``[B]`` ``log pi_theta(a_i | s_i)`` of the online policy at the
        sampled actions (receive the gradient).
      axis_name: optional name of a mapped device axis; the sum is then over the
        global batch (``psum``).

    Returns:
      ``(loss, extras)``: scalar loss and :class:`WeightedLogLikelihoodExtras`.
    """
    chex.assert_rank([weights, log_probs], 1)
    chex.assert_equal_shape([weights, log_probs])
    weights = sg(weights)
    loss = -_global_sum(weights * log_probs, axis_name)
    extras = WeightedLogLikelihoodExtras(
        weight_sum=sg(_global_sum(weights, axis_name)),
        mean_log_prob=sg(_global_mean(log_probs, axis_name)),
    )
    return loss, extras


@functools.partial(jax.jit, static_argnames="axis_name")
def gaussian_kl_constraint(
    online_mean: Array,
    online_std: Array,
    target_mean: Array,
    target_std: Array,
    mean_penalty: LagrangePenalty,
    std_penalty: LagrangePenalty,
    mask: Array | None = None,
    axis_name: AxisName = None,
) -> tuple[Array, DecoupledExtras]:
    """Decoupled trust region (V7, V8) for a diagonal Gaussian policy.

    With ``KL_mu = mean_B KL(N(old_mean, old_std) || N(new_mean, old_std))`` and
    ``KL_Sigma = mean_B KL(N(old_mean, old_std) || N(old_mean, new_std))`` (old =
    target, new = online):

        loss = alpha_mean (eps_mean - sg(KL_mu)) + sg(alpha_mean) KL_mu
             + alpha_std  (eps_std  - sg(KL_Sigma)) + sg(alpha_std) KL_Sigma.

    This is :func:`mpo_jax.losses.constraints.decoupled_gaussian_kl_constraint`, the
    trust region of MPO's :func:`mpo_jax.losses.mpo.decoupled_gaussian_m_step`, with
    the same arguments in the same order: online policy, target (old) policy, the
    two penalties. ``KL_mu`` depends on ``online_mean`` only and ``KL_Sigma`` on
    ``online_std`` only. With ``per_dimension=False`` in a penalty its KL is summed
    over ``D`` and constrained once (scalar alpha); with ``per_dimension=True``
    every action dimension has its own KL and multiplier (``[D]`` alpha; epsilon is
    then a per-dimension bound and the ``[D]`` terms are summed into the loss).

    Args:
      online_mean: ``[B, D]`` mean of the online policy.
      online_std: ``[B, D]`` std of the online policy (> 0).
      target_mean: ``[B, D]`` mean of the old (target / behaviour) policy.
        Stop-gradiented.
      target_std: ``[B, D]`` std of the old policy (> 0). Stop-gradiented.
      mean_penalty: :class:`~mpo_jax.losses.constraints.LagrangePenalty` of the
        mean constraint (``alpha_mean``, ``epsilon_alpha_mean``).
      std_penalty: the same for the std constraint.
      mask: optional ``[B]`` sample weights of the batch means (V-MPO uses none).
      axis_name: optional name of a mapped device axis; the batch means are then
        over the global batch (``pmean``).

    Returns:
      ``(loss, extras)``: scalar loss and
      :class:`~mpo_jax.losses.constraints.DecoupledExtras` (its policy terms None).
    """
    return decoupled_gaussian_kl_constraint(online_mean, online_std, target_mean, target_std, mean_penalty,
                                            std_penalty, mask, axis_name=axis_name)


@functools.partial(jax.jit, static_argnames="axis_name")
def categorical_kl_constraint(
    online_logits: Array,
    target_logits: Array,
    penalty: LagrangePenalty,
    mask: Array | None = None,
    axis_name: AxisName = None,
) -> tuple[Array, ConstraintExtras]:
    """Trust region (V7) for a categorical policy (the paper's discrete control).

        loss = alpha (eps - sg(KL)) + sg(alpha) KL,  KL = mean_B KL(pi_old || pi).

    One constraint on a single "dimension": :func:`mpo_jax.losses.constraints.kl_constraint`
    of the ``[B, 1]`` KLs.

    Args:
      online_logits: ``[B, K]`` logits of the online policy.
      target_logits: ``[B, K]`` logits of the old policy. Stop-gradiented.
      penalty: :class:`~mpo_jax.losses.constraints.LagrangePenalty` with a scalar
        ``alpha`` and ``per_dimension=False``.
      mask: optional ``[B]`` sample weights of the batch mean (V-MPO uses none).
      axis_name: optional name of a mapped device axis; the batch mean is then over
        the global batch (``pmean``).

    Returns:
      ``(loss, extras)``: scalar loss and
      :class:`~mpo_jax.losses.constraints.ConstraintExtras`.
    """
    chex.assert_rank(online_logits, 2)
    chex.assert_equal_shape([online_logits, target_logits])
    if penalty.per_dimension:
        raise ValueError("categorical_kl_constraint: a categorical policy has one constraint "
                         "(penalty.per_dimension must be False)")
    kl_b1 = categorical_kl(sg(target_logits), online_logits)[:, None]  # [B, 1]
    return kl_constraint(kl_b1, penalty, mask, axis_name=axis_name)
