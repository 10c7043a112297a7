"""Return and advantage estimators from sequences: Retrace(lambda), n-step, GAE(lambda).

* :func:`retrace_targets` - off-policy ``Q`` targets (MPO's critic).
* :func:`n_step_targets`  - bootstrapped n-step value targets (V-MPO's value, MPO's
  ``critic_targets="n_step"``); :func:`n_step_windows` gives their parts.
* :func:`gae_advantages`  - GAE(gamma, lambda) advantages (TRPO / NPG); plus the
  values they give the TD(lambda) returns.
* :func:`advantages`      - ``G - sg(V)`` from any targets (V-MPO's E-step input).
* :func:`standardize`     - per-batch advantage standardisation.

Unlike the policy losses these return target arrays, not ``(loss, extras)``: the
critic loss built on them is a plain regression (e.g.
``0.5 * mean((q_online_t - targets) ** 2)``) that the agent writes, and the targets
are always stop-gradiented here so that no gradient reaches the target network or
the behaviour statistics.

Shape legend (time axis FIRST):
  ``T``  time steps in a sampled sequence
  ``B``  batch of sequences (``E`` environments for an on-policy unroll)

Per-step conventions (all ``[T, B]``), for a transition ``(x_t, a_t, r_t, x'_t)``:
  * ``r_t``: reward received after ``a_t``.
  * ``discount_t``: 0 where the episode TERMINATED at step t (``x'_t`` is absorbing),
    else 1. It is not multiplied by ``gamma``.
  * ``done_t``: 1 where the episode ended at step t by termination OR time-limit
    truncation, i.e. ``x_{t+1}`` of the sequence starts a new episode and no trace
    may cross from t to t+1.
  * ``x'_t``: the observation reached by step t BEFORE any auto-reset. It equals
    ``x_{t+1}`` unless ``done_t``; on a truncation it is the real last observation,
    which is what a time-out must bootstrap from.
  * ``q_t = Q_target(x_t, a_t)``;
    ``v_tp1[t] = E_{a ~ pi} Q_target(x'_t, a)`` (zero or anything where
    ``discount_t == 0``: it is multiplied by the discount);
    ``log_rhos_t = log pi(a_t|x_t) - log mu(a_t|x_t)`` with ``mu`` the behaviour
    policy that generated the data.

Truncation is therefore honoured by the two flags: a time-out step has
``discount = 1`` (bootstrap from ``v_tp1``, the value of the real last
observation) and ``done = 1`` (cut the trace, because the next row of the sequence
belongs to another episode). A termination has ``discount = 0`` and ``done = 1``.

Every public function here is wrapped in ``jax.jit`` (with its shape-deciding
arguments static), so that eager calls compile once per shape instead of op by
op; inside a caller's ``jit`` / ``grad`` / ``vmap`` the wrapper is simply inlined.
"""

from __future__ import annotations

import functools
import numbers

import chex
import jax
import jax.numpy as jnp
import numpy as np

Array = chex.Array
Numeric = chex.Numeric

sg = jax.lax.stop_gradient


def _check_sequences(*arrays: Array) -> None:
    chex.assert_rank(arrays, 2)
    chex.assert_equal_shape(arrays)


# Sequences up to this length are unrolled into straight-line code (see ``unroll``).
MAX_FULL_UNROLL = 32


@functools.partial(jax.jit, static_argnames="unroll")
def retrace_targets(
    r_t: Array,
    discount_t: Array,
    done_t: Array,
    q_t: Array,
    v_tp1: Array,
    log_rhos_t: Array,
    gamma: Numeric,
    lambda_: Numeric = 1.0,
    unroll: int | bool | None = None,
) -> Array:
    """Retrace(lambda) targets for ``Q(x_t, a_t)`` (Munos et al. 2016).

    With truncated importance weights ``c_t = lambda * min(1, pi(a_t|x_t) / mu(a_t|x_t))``
    the targets satisfy the backward recursion

        G_{T-1} = r_{T-1} + gamma d_{T-1} v_tp1_{T-1}
        G_t     = r_t + gamma d_t ( v_tp1_t + (1 - done_t) c_{t+1} (G_{t+1} - q_{t+1}) )

    (``d`` = ``discount_t``), evaluated with a reverse ``lax.scan``.

    Equivalence with the Retrace operator. Write the TD errors
    ``delta_s = r_s + gamma d_s v_tp1_s - q_s``. Since a termination is also an
    episode end, ``d_t (1 - done_t) = 1 - done_t``, so the recursion reads
    ``G_t - q_t = delta_t + gamma (1 - done_t) c_{t+1} (G_{t+1} - q_{t+1})``, which
    unrolls to

        G_t = q_t + sum_{s=t}^{e} gamma^{s-t} (prod_{i=t+1}^{s} c_i) delta_s,

    where ``e`` is the first step ``>= t`` with ``done_e = 1`` (or ``T - 1``): the
    return-based operator of Munos et al. (2016) with the Retrace trace
    coefficients, applied to ``Q_target`` on one sampled trajectory, with
    ``E_pi Q(x'_s, .)`` supplied by ``v_tp1`` and the sum cut where the episode
    ends or the sequence does.

    Special cases: ``lambda = 0`` gives one-step TD targets ``r + gamma d v_tp1``.
    On-policy (``log_rhos = 0``, ``lambda = 1``) without episode ends, the target is
    the discounted return of the rest of the sequence plus
    ``gamma^(T-t) v_tp1_{T-1}``, plus the terms ``gamma^(s-t+1) (v_tp1_s - q_{s+1})``
    which vanish in expectation over ``a_{s+1} ~ pi`` (and exactly when
    ``v_tp1_s = q_{s+1}``).

    Args:
      r_t: ``[T, B]`` rewards.
      discount_t: ``[T, B]`` 0 where terminated at t, else 1.
      done_t: ``[T, B]`` 1 where the episode ended at t (terminated or truncated).
      q_t: ``[T, B]`` target-network ``Q(x_t, a_t)``.
      v_tp1: ``[T, B]`` target-network ``E_pi Q(x'_t, .)``.
      log_rhos_t: ``[T, B]`` ``log pi(a_t|x_t) - log mu(a_t|x_t)``.
      gamma: scalar discount factor.
      lambda_: scalar trace coefficient in ``[0, 1]``.
      unroll: passed to ``lax.scan``. ``None`` (default) unrolls sequences of up to
        ``MAX_FULL_UNROLL`` steps completely and loops over longer ones: inside an
        SGD step of MPO (T = 8) a loop pays a loop iteration (on a GPU, a round of
        kernel launches) per step for a handful of elementwise ops, which the
        unrolled form fuses. The result is the same either way.

    Returns:
      ``[T, B]`` stop-gradiented targets ``G_t``.
    """
    _check_sequences(r_t, discount_t, done_t, q_t, v_tp1, log_rhos_t)
    chex.assert_rank([gamma, lambda_], 0)
    dtype = q_t.dtype
    r_t, discount_t, done_t, q_t, v_tp1, log_rhos_t = (
        sg(jnp.asarray(x, dtype)) for x in (r_t, discount_t, done_t, q_t, v_tp1, log_rhos_t))
    gamma = jnp.asarray(gamma, dtype)
    lambda_ = jnp.asarray(lambda_, dtype)

    # min(1, exp(x)) as exp(min(0, x)): cannot overflow for large log-ratios.
    c_t = lambda_ * jnp.exp(jnp.minimum(log_rhos_t, 0.0))
    not_done_t = 1.0 - done_t

    def step(correction_tp1, inputs):
        # correction_tp1 = c_{t+1} (G_{t+1} - q_{t+1}); zero past the last step.
        r, d, nd, v, q, c = inputs
        g = r + gamma * d * (v + nd * correction_tp1)
        return c * (g - q), g

    if unroll is None:
        unroll = r_t.shape[0] <= MAX_FULL_UNROLL
    _, targets = jax.lax.scan(
        step,
        jnp.zeros_like(r_t[0]),
        (r_t, discount_t, not_done_t, v_tp1, q_t, c_t),
        reverse=True,
        unroll=unroll,
    )
    return sg(targets)


@functools.partial(jax.jit, static_argnames="n")
def n_step_windows(
    r_t: Array,
    discount_t: Array,
    done_t: Array,
    gamma: Numeric,
    n: int,
) -> tuple[Array, Array, Array]:
    """The n-step windows of sequences, cut at episode boundaries, as three arrays.

    For each ``t`` the window covers steps ``t, ..., t + m - 1``, where ``m <= n``
    stops early at the first step ``e >= t`` with ``done_e = 1`` and at the end of
    the sequence; ``k_t = t + m - 1`` is its last step. Returns

        reward_sum_t = sum_{i=0}^{m-1} gamma^i r_{t+i},
        bootstrap_t  = gamma^m d_{k_t},
        last_t       = k_t,

    so that any estimate ``V`` of the observations ``x'_k`` reached at the steps
    (a value, or a return distribution) gives the n-step target
    ``reward_sum_t + bootstrap_t * V[last_t]``: a window that ends on a termination
    does not bootstrap (``d = 0``), one that ends on a truncation, on step
    ``t + n - 1`` or on the sequence's last row bootstraps from ``x'_k``. (Inside a
    window every step has ``done = 0`` and hence ``d = 1``; the discounts are still
    multiplied in, so inconsistent flags degrade gracefully.)

    Args:
      r_t, discount_t, done_t: ``[T, B]``, as in the module docstring.
      gamma: scalar discount factor.
      n: Python int ``>= 1`` (static: it sets the number of unrolled terms).

    Returns:
      ``(reward_sum, bootstrap, last)``: ``[T, B]`` float, float (stop-gradiented)
      and int32 row indices into the time axis.
    """
    if not isinstance(n, numbers.Integral) or isinstance(n, (bool, np.bool_)) or n < 1:
        raise ValueError(f"n-step windows: n must be an int >= 1, got {n!r}.")
    n = int(n)
    _check_sequences(r_t, discount_t, done_t)
    chex.assert_rank(gamma, 0)
    dtype = jnp.result_type(r_t, jnp.float32)
    r_t, discount_t, done_t = (sg(jnp.asarray(x, dtype)) for x in (r_t, discount_t, done_t))
    gamma = jnp.asarray(gamma, dtype)
    num_steps = r_t.shape[0]

    def shifted(x, k):
        # Row t holds x[t + k]; rows past the end are zero (and masked below).
        return jnp.concatenate([x[k:], jnp.zeros_like(x[:k])], axis=0)

    time = jnp.broadcast_to(jnp.arange(num_steps, dtype=jnp.int32)[:, None], r_t.shape)
    reward_sum = jnp.zeros_like(r_t)
    bootstrap = jnp.zeros_like(r_t)
    last = time
    scale = jnp.ones_like(r_t)  # gamma^i prod_{j<i} d_{t+j}
    open_window = jnp.ones_like(r_t, dtype=bool)
    for i in range(min(n, num_steps)):
        r_i, d_i, done_i = (shifted(x, i) for x in (r_t, discount_t, done_t))
        reward_sum = reward_sum + jnp.where(open_window, scale * r_i, 0.0)
        closes = (i == n - 1) | (done_i > 0) | (time + i == num_steps - 1)
        ends_here = open_window & closes
        bootstrap = jnp.where(ends_here, scale * gamma * d_i, bootstrap)
        last = jnp.where(ends_here, time + i, last)
        scale = scale * gamma * d_i
        open_window = open_window & ~closes
    return sg(reward_sum), sg(bootstrap), last


@functools.partial(jax.jit, static_argnames="n")
def n_step_targets(
    r_t: Array,
    discount_t: Array,
    done_t: Array,
    v_tp1: Array,
    gamma: Numeric,
    n: int,
) -> Array:
    """n-step bootstrapped value targets from sequences, cut at episode boundaries.

    With the windows of :func:`n_step_windows` (``m <= n`` steps from ``t``, last
    step ``k = t + m - 1``):

        G_t = sum_{i=0}^{m-1} gamma^i r_{t+i} + gamma^m d_k v_tp1_k,

    so a window ending on a termination does not bootstrap, and one ending on a
    truncation, on step ``t + n - 1`` or on the last row bootstraps from the value
    of the observation reached at that step. ``n = 1`` gives ``r_t + gamma d_t v_tp1_t``.

    V-MPO's value targets use it (with ``v_tp1`` the state value of ``x'_t``), and
    MPO's critic with ``critic_targets="n_step"`` (Acme's default, n = 5). As an
    off-policy critic target it has no importance correction, so it is biased
    when the behaviour policy differs from the evaluated one (towards the returns
    of the older policies that filled the replay); :func:`retrace_targets` is the
    corrected alternative.

    Args:
      r_t: ``[T, B]`` rewards.
      discount_t: ``[T, B]`` 0 where terminated at t, else 1.
      done_t: ``[T, B]`` 1 where the episode ended at t (terminated or truncated).
      v_tp1: ``[T, B]`` value estimate of ``x'_t`` (pre-reset next observation).
      gamma: scalar discount factor.
      n: Python int ``>= 1`` (static: it sets the number of unrolled terms).

    Returns:
      ``[T, B]`` stop-gradiented targets.
    """
    _check_sequences(r_t, discount_t, done_t, v_tp1)
    dtype = v_tp1.dtype
    reward_sum, bootstrap, last = n_step_windows(
        jnp.asarray(r_t, dtype), jnp.asarray(discount_t, dtype), jnp.asarray(done_t, dtype), gamma, n)
    v_last = jnp.take_along_axis(sg(jnp.asarray(v_tp1, dtype)), last, axis=0)
    return sg(reward_sum + bootstrap * v_last)


@jax.jit
def gae_advantages(r_t: Array, discount_t: Array, done_t: Array, values_t: Array, v_tp1: Array,
                   gamma: Numeric, lambda_: Numeric) -> Array:
    """GAE(gamma, lambda) advantages from sequences, cut at episode boundaries.

    Schulman et al. 2016, "High-Dimensional Continuous Control Using Generalized
    Advantage Estimation", eq. 16.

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


@jax.jit
def advantages(targets: Array, values: Array) -> Array:
    """Advantages ``A = G - sg(V)`` (V-MPO's (V2), :mod:`mpo_jax.losses.vmpo`).

    The value is stop-gradiented so the advantage is a fixed signal for the policy
    and temperature losses; the value network is trained by
    :func:`mpo_jax.losses.vmpo.value_loss` only. (The E-step stops the advantages
    again, so this is belt and braces.)

    Args:
      targets: ``[B]`` targets ``G`` (e.g. flattened :func:`n_step_targets`). Any
        shape is accepted as long as ``values`` has the same one (the function is
        elementwise).
      values: ``[B]`` value estimates ``V(s)`` of the same samples.

    Returns:
      ``[B]`` stop-gradiented advantages.
    """
    chex.assert_equal_shape([targets, values])
    return sg(targets - values)
