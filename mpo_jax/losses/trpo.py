"""TRPO and natural policy gradient: surrogate, KL, Fisher-vector products, CG, line search, GAE.

TRPO: Schulman, Levine, Moritz, Jordan, Abbeel 2015, "Trust Region Policy
Optimization" (ICML); the project's summary is the trust-region half of
``shared/seeds/004_*.txt`` (slides "Surrogate Loss Function", "Improvement
Theorem", "Trust Region Policy Optimization"). Equations are labelled (T1)-(T6)
and cited by label in the code.

(T1) Importance-sampled surrogate (paper eq. 14, single-path estimator), minimised:
     ``L(theta) = - mean_B [ pi_theta(a|s) / pi_old(a|s) * A(s, a) ]``.

(T2) Trust region: ``KLbar(theta) = mean_B KL(pi_old(.|s) || pi_theta(.|s)) <= delta``.

(T3) Fisher-vector product (paper Appendix C.1): the Fisher matrix of the policy
     equals the Hessian of ``KLbar`` at ``theta = theta_old``, so
     ``F v = d/de grad KLbar(theta + e v)`` at ``e = 0`` (forward-over-reverse, one
     gradient's cost), plus ``damping * v`` for a well-conditioned system.

(T4) Search direction ``x ~= F^{-1} g`` with ``g = -grad L`` by conjugate gradient
     (Appendix C), ``iters`` iterations without ever forming ``F``.

(T5) Maximal step on the quadratic model of the KL: ``1/2 (beta x)^T F (beta x) = delta``,
     i.e. ``beta = sqrt(2 delta / x^T F x)`` and the proposal ``beta x``.

(T6) Backtracking line search (Appendix C): the first fraction ``ratio^k`` of the
     proposal for which the exact ``KLbar <= delta`` and ``L`` decreased; if none
     qualifies, no step. Natural policy gradient (Kakade 2001) is (T3)-(T5) without (T6).

:func:`trpo_update` composes (T1)-(T6) on a flat parameter vector.

Advantages are GAE(gamma, lambda) (Schulman et al. 2016, "High-Dimensional
Continuous Control Using Generalized Advantage Estimation", eq. 16).

Shape legend:
  ``B``  flattened batch of samples (time x environments)
  ``T``  time steps of an unroll (time axis FIRST), ``E`` environments
  ``P``  number of policy parameters after ``jax.flatten_util.ravel_pytree``

Per-step conventions for :func:`gae_advantages` are those of
:mod:`mpo_jax.losses.retrace`: ``discount_t`` is 0 where the episode terminated
at ``t`` (else 1, not multiplied by gamma), ``done_t`` is 1 on termination OR
time-limit truncation, and ``v_tp1`` is the value of the pre-reset next
observation, so a time-out bootstraps but no trace crosses an episode boundary.

Functions that take only arrays are wrapped in ``jax.jit``; those that take a
function (``kl_fn``, ``matvec``, ``loss_and_kl_fn``) are meant to be traced inside
the caller's ``jit`` and are not wrapped.
"""

from __future__ import annotations

import functools
from typing import Callable, NamedTuple

import chex
import jax
import jax.numpy as jnp

from mpo_jax.losses.kl import categorical_kl, gaussian_kl

Array = chex.Array
Numeric = chex.Numeric

sg = jax.lax.stop_gradient


class SurrogateExtras(NamedTuple):
    """``ratio_mean``: mean importance ratio pi / pi_old (1 at theta_old)."""

    ratio_mean: Array


class CGResult(NamedTuple):
    """Conjugate-gradient solution ``x ~= A^{-1} b``.

    Attributes:
      x: ``[P]`` solution.
      residual: scalar ``||b - A x||`` of the recursive residual.
      iterations: scalar int, iterations run (fewer than asked if the residual tolerance was reached).
    """

    x: Array
    residual: Array
    iterations: Array


class LineSearchResult(NamedTuple):
    """Outcome of :func:`backtracking_line_search`.

    Attributes:
      params: ``[P]`` accepted flat parameters (the old ones when ``fraction == 0``).
      fraction: scalar accepted fraction of the proposal, 0 when none qualified.
      loss: scalar surrogate loss at the accepted parameters.
      kl: scalar mean KL at the accepted parameters (0 when ``fraction == 0``).
      loss_before: scalar surrogate loss at the old parameters.
    """

    params: Array
    fraction: Array
    loss: Array
    kl: Array
    loss_before: Array


@jax.jit
def surrogate_loss(log_prob: Array, old_log_prob: Array, advantages: Array) -> tuple[Array, SurrogateExtras]:
    """(T1) ``- mean_B [exp(log pi - log pi_old) A]``.

    Args:
      log_prob: ``[B]`` ``log pi_theta(a|s)`` (differentiated).
      old_log_prob: ``[B]`` ``log pi_old(a|s)`` (stop-gradiented here).
      advantages: ``[B]`` advantages (stop-gradiented here).

    Returns:
      ``(loss, SurrogateExtras)``; the loss is a scalar.
    """
    chex.assert_rank(log_prob, 1)
    chex.assert_equal_shape([log_prob, old_log_prob, advantages])
    ratio = jnp.exp(log_prob - sg(old_log_prob))
    return -jnp.mean(ratio * sg(advantages)), SurrogateExtras(sg(jnp.mean(ratio)))


@jax.jit
def categorical_mean_kl(old_logits: Array, logits: Array) -> Array:
    """(T2) ``mean_B KL(pi_old || pi)`` for categoricals; ``[B, K]`` logits in, scalar out.

    The old logits are stop-gradiented, so derivatives are with respect to ``pi`` only.
    """
    chex.assert_rank(logits, 2)
    return jnp.mean(categorical_kl(sg(old_logits), logits))


@jax.jit
def gaussian_mean_kl(old_mean: Array, old_std: Array, mean: Array, std: Array) -> Array:
    """(T2) ``mean_B KL(pi_old || pi)`` for diagonal Gaussians; ``[B, D]`` in, scalar out.

    The old statistics are stop-gradiented.
    """
    chex.assert_rank(mean, 2)
    return jnp.mean(gaussian_kl(sg(old_mean), sg(old_std), mean, std))


def fisher_vector_product(kl_fn: Callable[[Array], Array], params_flat: Array, v: Array,
                          damping: Numeric) -> Array:
    """(T3) ``(H + damping I) v`` with ``H`` the Hessian of ``kl_fn`` at ``params_flat``.

    At ``params_flat = theta_old`` (where ``kl_fn`` and its gradient vanish) ``H`` is
    the Fisher information matrix of the policy averaged over the batch.

    Args:
      kl_fn: ``[P] -> scalar``, the mean KL(pi_old || pi_theta) as a function of the
        flat policy parameters (``pi_old`` held fixed inside it).
      params_flat: ``[P]`` point of linearisation.
      v: ``[P]`` vector.
      damping: scalar added times ``v`` (Tikhonov regularisation of ``F``).

    Returns:
      ``[P]`` the product.
    """
    chex.assert_rank([params_flat, v], 1)
    chex.assert_equal_shape([params_flat, v])
    # Forward-over-reverse: the directional derivative of the gradient.
    _, hv = jax.jvp(jax.grad(kl_fn), (params_flat,), (v,))
    return hv + damping * v


def conjugate_gradient(matvec: Callable[[Array], Array], b: Array, iters: int,
                       residual_tol: Numeric = 1e-10) -> CGResult:
    """(T4) Solves ``A x = b`` for symmetric positive-definite ``A`` given as ``matvec``.

    Standard CG from ``x_0 = 0`` (Hestenes & Stiefel 1952; as in the TRPO reference
    code), stopping after ``iters`` iterations or once ``r^T r <= residual_tol``, in
    a ``lax.while_loop``.

    Args:
      matvec: ``[P] -> [P]``, ``v -> A v``.
      b: ``[P]`` right-hand side.
      iters: Python int ``>= 1``, the maximum number of iterations.
      residual_tol: scalar tolerance on the SQUARED residual norm.

    Returns:
      :class:`CGResult`.
    """
    if not isinstance(iters, int) or isinstance(iters, bool) or iters < 1:
        raise ValueError(f"conjugate_gradient: iters must be a Python int >= 1, got {iters!r}.")
    chex.assert_rank(b, 1)

    def cond(carry):
        i, _, _, _, rdotr = carry
        # `> tol` (not `>= tol`): with tol = 0 an exact solution (r = 0) stops.
        return (i < iters) & (rdotr > residual_tol)

    def body(carry):
        i, x, r, p, rdotr = carry
        ap = matvec(p)
        p_ap = jnp.vdot(p, ap)
        # Guards against 0 / 0 (p = 0 after an exact solve) and a matrix that is
        # not positive definite along p: no move instead of NaN.
        alpha = jnp.where(p_ap > 0, rdotr / jnp.where(p_ap > 0, p_ap, 1.0), 0.0)
        x = x + alpha * p
        r = r - alpha * ap
        new_rdotr = jnp.vdot(r, r)
        p = r + jnp.where(rdotr > 0, new_rdotr / jnp.where(rdotr > 0, rdotr, 1.0), 0.0) * p
        return i + 1, x, r, p, new_rdotr

    init = (jnp.zeros((), jnp.int32), jnp.zeros_like(b), b, b, jnp.vdot(b, b))
    i, x, _, _, rdotr = jax.lax.while_loop(cond, body, init)
    return CGResult(x, jnp.sqrt(rdotr), i)


@jax.jit
def trust_region_step(direction: Array, direction_fvp: Array, max_kl: Numeric) -> tuple[Array, Array]:
    """(T5) Scales ``x`` to ``beta x`` with ``beta = sqrt(2 delta / x^T F x)``.

    Args:
      direction: ``[P]`` search direction ``x``.
      direction_fvp: ``[P]`` ``F x`` (damped or not, as the caller chooses).
      max_kl: scalar ``delta``.

    Returns:
      ``(step, beta)``: ``[P]`` proposal and the scalar ``beta`` (0 if ``x^T F x <= 0``).
    """
    chex.assert_rank([direction, direction_fvp], 1)
    xfx = jnp.vdot(direction, direction_fvp)
    beta = jnp.where(xfx > 0, jnp.sqrt(2.0 * max_kl / jnp.where(xfx > 0, xfx, 1.0)), 0.0)
    return beta * direction, beta


def backtracking_line_search(loss_and_kl_fn: Callable[[Array], tuple[Array, Array]], params_flat: Array,
                             full_step: Array, max_kl: Numeric, ratio: Numeric = 0.8,
                             tries: int = 10) -> LineSearchResult:
    """(T6) First fraction ``ratio^k, k = 0..tries-1`` with KL <= ``max_kl`` and a lower loss.

    All fractions are evaluated at once with ``vmap`` (one batched pass instead of a
    sequential loop of up to ``tries`` passes).

    Args:
      loss_and_kl_fn: ``[P] -> (surrogate loss, mean KL(pi_old || pi))``.
      params_flat: ``[P]`` old parameters.
      full_step: ``[P]`` proposal (e.g. from :func:`trust_region_step`).
      max_kl: scalar ``delta``.
      ratio: shrink factor in (0, 1).
      tries: Python int ``>= 1``.

    Returns:
      :class:`LineSearchResult`; the old parameters with ``fraction = 0`` if no
      fraction qualified (or the losses were not finite).
    """
    if not isinstance(tries, int) or isinstance(tries, bool) or tries < 1:
        raise ValueError(f"backtracking_line_search: tries must be a Python int >= 1, got {tries!r}.")
    chex.assert_rank([params_flat, full_step], 1)
    chex.assert_equal_shape([params_flat, full_step])
    loss_before, _ = loss_and_kl_fn(params_flat)
    fractions = jnp.asarray(ratio, params_flat.dtype) ** jnp.arange(tries, dtype=params_flat.dtype)
    losses, kls = jax.vmap(lambda f: loss_and_kl_fn(params_flat + f * full_step))(fractions)
    ok = (kls <= max_kl) & (losses < loss_before) & jnp.isfinite(losses) & jnp.isfinite(kls)
    first = jnp.argmax(ok)  # index of the first True (0 if none; masked below)
    accepted = jnp.any(ok)
    fraction = jnp.where(accepted, fractions[first], 0.0)
    return LineSearchResult(
        # `where`, not `+ 0 * full_step`: a NaN proposal must leave the parameters intact.
        params=jnp.where(accepted, params_flat + fraction * full_step, params_flat),
        fraction=fraction,
        loss=jnp.where(accepted, losses[first], loss_before),
        kl=jnp.where(accepted, kls[first], 0.0),
        loss_before=loss_before,
    )


@jax.jit
def gae_advantages(r_t: Array, discount_t: Array, done_t: Array, values_t: Array, v_tp1: Array,
                   gamma: Numeric, lambda_: Numeric) -> Array:
    """GAE(gamma, lambda) advantages from sequences, cut at episode boundaries.

    With ``delta_t = r_t + gamma d_t v_tp1_t - v_t`` (``d`` = ``discount_t``):

        A_{T-1} = delta_{T-1}
        A_t     = delta_t + gamma lambda (1 - done_t) A_{t+1},

    evaluated with a reverse ``lax.scan``. A termination does not bootstrap
    (``d = 0``); a truncation bootstraps from the pre-reset observation's value
    and, like a termination, stops the trace (``done = 1``). Value targets for a
    critic are ``A + values_t`` (the TD(lambda) returns).

    Args:
      r_t: ``[T, E]`` rewards.
      discount_t: ``[T, E]`` 0 where terminated at t, else 1.
      done_t: ``[T, E]`` 1 where the episode ended at t (terminated or truncated).
      values_t: ``[T, E]`` ``V(x_t)``.
      v_tp1: ``[T, E]`` ``V(x'_t)`` of the pre-reset next observation.
      gamma: scalar discount.
      lambda_: scalar GAE lambda in [0, 1].

    Returns:
      ``[T, E]`` stop-gradiented advantages.
    """
    chex.assert_rank([r_t, discount_t, done_t, values_t, v_tp1], 2)
    chex.assert_equal_shape([r_t, discount_t, done_t, values_t, v_tp1])
    dtype = values_t.dtype
    r_t, discount_t, done_t, values_t, v_tp1 = (
        sg(jnp.asarray(x, dtype)) for x in (r_t, discount_t, done_t, values_t, v_tp1))
    # Scalars in the data's dtype: a float64 gamma must not promote float32 data.
    gamma = jnp.asarray(gamma, r_t.dtype)
    lambda_ = jnp.asarray(lambda_, r_t.dtype)
    deltas = r_t + gamma * discount_t * v_tp1 - values_t
    carry_scale = gamma * lambda_ * (1.0 - done_t)

    def step(adv_tp1, inputs):
        delta, scale = inputs
        adv = delta + scale * adv_tp1
        return adv, adv

    _, adv = jax.lax.scan(step, jnp.zeros_like(deltas[0]), (deltas, carry_scale), reverse=True)
    return sg(adv)


@functools.partial(jax.jit, static_argnames=("eps",))
def standardize(x: Array, eps: float = 1e-8) -> Array:
    """``(x - mean) / (std + eps)`` over all elements (advantage standardisation)."""
    return (x - jnp.mean(x)) / (jnp.std(x) + eps)


class TRPOStepExtras(NamedTuple):
    """Diagnostics of :func:`trpo_update` (all scalars).

    Attributes:
      loss_before: surrogate loss at the old parameters.
      loss_after: surrogate loss at the new parameters.
      kl: mean KL(pi_old || pi_new) (exact, not the quadratic model).
      fraction: accepted fraction of the proposal (1 without line search, 0 if rejected).
      beta: the (T5) scale of the CG direction.
      cg_residual: ``||g - F x||`` of conjugate gradient's recursive residual.
      expected_gain: first-order predicted decrease of the loss, ``-grad . step``.
    """

    loss_before: Array
    loss_after: Array
    kl: Array
    fraction: Array
    beta: Array
    cg_residual: Array
    expected_gain: Array


def trpo_update(loss_and_kl_fn: Callable[[Array], tuple[Array, Array]], params_flat: Array, *,
                max_kl: Numeric = 0.01, cg_iters: int = 10, cg_damping: Numeric = 0.1,
                cg_residual_tol: Numeric = 1e-10, backtrack_ratio: Numeric = 0.8, line_search_tries: int = 10,
                line_search: bool = True) -> tuple[Array, TRPOStepExtras]:
    """One TRPO step (T1)-(T6), or a natural-gradient step (T1)-(T5) with ``line_search=False``.

    Args:
      loss_and_kl_fn: ``[P] -> (surrogate loss, mean KL(pi_old || pi))`` with ``pi_old``
        fixed at ``params_flat``; the KL's Hessian there is the Fisher matrix.
      params_flat: ``[P]`` old policy parameters.
      max_kl, cg_iters, cg_damping, cg_residual_tol, backtrack_ratio, line_search_tries:
        see :func:`trust_region_step`, :func:`conjugate_gradient`,
        :func:`fisher_vector_product` and :func:`backtracking_line_search`.
      line_search: Python bool; False takes the full (T5) step unconditionally.

    Returns:
      ``(new_params_flat, TRPOStepExtras)``.
    """
    loss_fn = lambda p: loss_and_kl_fn(p)[0]
    kl_fn = lambda p: loss_and_kl_fn(p)[1]
    fvp = lambda v: fisher_vector_product(kl_fn, params_flat, v, cg_damping)
    loss_before, grad = jax.value_and_grad(loss_fn)(params_flat)
    cg = conjugate_gradient(fvp, -grad, cg_iters, cg_residual_tol)
    full_step, beta = trust_region_step(cg.x, fvp(cg.x), max_kl)
    if line_search:
        ls = backtracking_line_search(loss_and_kl_fn, params_flat, full_step, max_kl, backtrack_ratio,
                                      line_search_tries)
        new_params, fraction, loss_after, kl = ls.params, ls.fraction, ls.loss, ls.kl
    else:
        new_params, fraction = params_flat + full_step, jnp.ones((), params_flat.dtype)
        loss_after, kl = loss_and_kl_fn(new_params)
    expected_gain = jnp.where(fraction > 0, -jnp.vdot(grad, fraction * full_step), 0.0)
    extras = TRPOStepExtras(loss_before, loss_after, kl, fraction, beta, cg.residual, expected_gain)
    return new_params, extras
