"""TRPO's natural-gradient step: Fisher-vector products, conjugate gradient, line search.

TRPO: Schulman, Levine, Moritz, Jordan, Abbeel 2015, "Trust Region Policy
Optimization" (ICML); the project's summary is the trust-region half of
``shared/seeds/004_*.txt`` (slides "Surrogate Loss Function", "Improvement
Theorem", "Trust Region Policy Optimization"). The labels (T1)-(T6) are those of
:mod:`mpo_jax.losses.trpo`, which holds the objective: the surrogate (T1) and the
mean KL (T2). This module is the optimiser that minimises (T1) under (T2):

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

:func:`trpo_update` composes (T1)-(T6) on a flat parameter vector. It is an
optimiser, not a loss, so it lives with the agent rather than in
:mod:`mpo_jax.losses`: its inputs are functions of the parameters, not arrays.

Shape legend: ``P`` number of policy parameters after ``jax.flatten_util.ravel_pytree``.

The functions take functions (``kl_fn``, ``matvec``, ``loss_and_kl_fn``) and are
meant to be traced inside the caller's ``jit``; only :func:`trust_region_step`,
which takes arrays alone, is wrapped in ``jax.jit``.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import chex
import jax
import jax.numpy as jnp

Array = chex.Array
Numeric = chex.Numeric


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
