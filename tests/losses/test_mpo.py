"""Tests for mpo_jax.losses.mpo: E-step temperature dual and KL-constrained M-steps."""

import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import optimize

from mpo_jax import duals
from mpo_jax.losses import mpo
from mpo_jax.losses.constraints import LagrangePenalty as LP


def _np_dual(q, eta, eps):
    """g(eta) = eta eps + eta mean_B log mean_N exp(Q / eta), float64, by direct loops."""
    q = np.asarray(q, np.float64)
    total = 0.0
    for b in range(q.shape[1]):
        z = q[:, b] / eta
        m = z.max()  # shift for a stable log-mean-exp
        total += m + math.log(np.mean(np.exp(z - m)))
    return eta * eps + eta * total / q.shape[1]


def _np_weights(q, eta):
    z = np.asarray(q, np.float64) / eta
    z = z - z.max(axis=0, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=0, keepdims=True)


def _np_kl_to_uniform(w):
    n = w.shape[0]
    terms = np.where(w > 0, w * np.log(np.maximum(n * w, 1e-300)), 0.0)  # 0 log 0 = 0
    return np.mean(np.sum(terms, axis=0))


@pytest.fixture
def q_values():
    rng = np.random.default_rng(0)
    # Different scales and offsets per state, like a real critic.
    return (rng.normal(size=(64, 32)) * rng.uniform(0.5, 3.0, size=32)
            + rng.normal(size=32) * 10.0)


def test_temperature_loss_matches_numpy(q_values):
    for eta, eps in [(0.5, 0.1), (2.0, 0.01), (10.0, 0.5)]:
        loss, extras = mpo.temperature_loss(jnp.asarray(q_values, jnp.float32),
                                            jnp.float32(eta), jnp.float32(eps))
        np.testing.assert_allclose(loss, _np_dual(q_values, eta, eps), rtol=1e-5)
        w = _np_weights(q_values, eta)
        np.testing.assert_allclose(extras.normalized_weights, w, rtol=1e-4, atol=1e-7)
        np.testing.assert_allclose(np.asarray(extras.normalized_weights).sum(0), 1.0, rtol=1e-5)
        np.testing.assert_allclose(extras.kl_q_pi, _np_kl_to_uniform(w), rtol=1e-4, atol=1e-6)
        assert extras.temperature == pytest.approx(eta)


def test_temperature_loss_is_stable_for_large_q():
    q = jnp.array([[1e4, -1e4], [1e4 + 1.0, 3e4], [1e4 - 2.0, 0.0]])
    loss, extras = mpo.temperature_loss(q, jnp.float32(0.01), jnp.float32(0.1))
    assert np.isfinite(loss)
    assert np.all(np.isfinite(extras.normalized_weights))
    np.testing.assert_allclose(loss, _np_dual(np.asarray(q), 0.01, 0.1), rtol=1e-5)


def test_temperature_gradient_finite_differences(q_values):
    eps = 0.1
    q = jnp.asarray(q_values, jnp.float32)
    grad_fn = jax.jit(jax.grad(lambda t: mpo.temperature_loss(q, t, eps)[0]))
    for eta in [0.3, 1.0, 5.0]:
        grad = grad_fn(jnp.float32(eta))
        h = 1e-5 * eta
        fd = (_np_dual(q_values, eta + h, eps) - _np_dual(q_values, eta - h, eps)) / (2 * h)
        np.testing.assert_allclose(grad, fd, rtol=1e-3, atol=1e-5)
        # Closed form of the derivative: eps - KL(q || pi).
        _, extras = mpo.temperature_loss(q, jnp.float32(eta), eps)
        np.testing.assert_allclose(grad, eps - extras.kl_q_pi, rtol=1e-3, atol=1e-5)


@pytest.mark.parametrize("offset,scale,eta,dtype", [
    (1e3, 1.0, 1e-3, jnp.float32),   # temperature near its floor
    (1e6, 1.0, 1.0, jnp.float32),    # large offset
    (1e6, 1.0, 0.01, jnp.float32),
    (10.0, 1.0, 1.0, jnp.bfloat16),  # a mixed-precision critic
    (100.0, 1.0, 1.0, jnp.bfloat16),
])
def test_temperature_gradient_accurate_for_large_q_and_low_precision(offset, scale, eta, dtype):
    # The derivative is eps - KL(q || pi) (closed form, float64 reference on the
    # values actually passed, i.e. after rounding to `dtype`).
    rng = np.random.default_rng(1)
    q = jnp.asarray(offset + scale * rng.normal(size=(20, 64)), dtype)
    q64 = np.asarray(q.astype(jnp.float32), np.float64)
    eps = 0.1
    expected = eps - _np_kl_to_uniform(_np_weights(q64, eta))
    grad = jax.grad(lambda t: mpo.temperature_loss(q, t, jnp.float32(eps))[0])(jnp.float32(eta))
    np.testing.assert_allclose(grad, expected, rtol=1e-2, atol=1e-3)
    loss, _ = mpo.temperature_loss(q, jnp.float32(eta), jnp.float32(eps))
    np.testing.assert_allclose(loss, _np_dual(q64, eta, eps), rtol=1e-6)


def test_no_gradient_reaches_q_values(q_values):
    q = jnp.asarray(q_values, jnp.float32)

    def f(q):
        loss, extras = mpo.temperature_loss(q, jnp.float32(1.0), 0.1)
        return loss + extras.normalized_weights.sum() + extras.kl_q_pi

    np.testing.assert_array_equal(jax.grad(f)(q), np.zeros_like(q_values))


def test_dual_minimisation_satisfies_kl_constraint(q_values):
    """Complementary slackness of the E-step: at the optimal temperature KL(q||pi) = eps."""
    eps = 0.1
    q = jnp.asarray(q_values, jnp.float32)

    # Reference: bounded scalar minimisation of the float64 numpy dual.
    ref = optimize.minimize_scalar(lambda t: _np_dual(q_values, t, eps), bounds=(1e-3, 1e3),
                                   method="bounded", options={"xatol": 1e-8})
    kl_ref = _np_kl_to_uniform(_np_weights(q_values, ref.x))
    assert kl_ref == pytest.approx(eps, rel=1e-3)

    # The library: Adam on the raw (softplus) dual, as an agent would run it.
    opt = duals.make_dual_optimizer(0.05)
    state = duals.init_dual_state(duals.init_dual(1.0), opt)

    def step(state, _):
        grad = jax.grad(lambda raw: mpo.temperature_loss(q, duals.project(raw), eps)[0])(state.raw)
        return duals.update_dual_state(state, grad, opt), None

    state, _ = jax.jit(lambda s: jax.lax.scan(step, s, None, length=3000))(state)
    eta = duals.project(state.raw)
    _, extras = mpo.temperature_loss(q, eta, eps)
    assert float(eta) == pytest.approx(ref.x, rel=0.05)
    assert float(extras.kl_q_pi) == pytest.approx(eps, rel=0.05)


def _np_log_normal(x, m, s):
    return -0.5 * ((x - m) / s) ** 2 - math.log(s) - 0.5 * math.log(2 * math.pi)


def _np_kl1(mp, sp, mq, sq):
    return math.log(sq / sp) + (sp ** 2 + (mp - mq) ** 2) / (2 * sq ** 2) - 0.5


def _np_m_step(w, a, om, os_, tm, ts, alpha_m, alpha_s, eps_m, eps_s, per_dim):
    """Reference decoupled M-step with explicit loops over N, B, D (float64)."""
    n, b, d = a.shape
    lp_mean = lp_std = 0.0
    kl_m = np.zeros(d)
    kl_s = np.zeros(d)
    for j in range(b):
        for i in range(n):
            lm = sum(_np_log_normal(a[i, j, k], om[j, k], ts[j, k]) for k in range(d))
            ls = sum(_np_log_normal(a[i, j, k], tm[j, k], os_[j, k]) for k in range(d))
            lp_mean -= w[i, j] * lm / b
            lp_std -= w[i, j] * ls / b
        for k in range(d):
            kl_m[k] += _np_kl1(tm[j, k], ts[j, k], om[j, k], ts[j, k]) / b
            kl_s[k] += _np_kl1(tm[j, k], ts[j, k], tm[j, k], os_[j, k]) / b
    if per_dim:
        c_m, c_s = kl_m, kl_s
    else:
        c_m, c_s = kl_m.sum(), kl_s.sum()
    loss_alpha_m = np.sum(alpha_m * (eps_m - c_m))
    loss_alpha_s = np.sum(alpha_s * (eps_s - c_s))
    pen_m = np.sum(alpha_m * c_m)
    pen_s = np.sum(alpha_s * c_s)
    total = lp_mean + lp_std + pen_m + pen_s + loss_alpha_m + loss_alpha_s
    return dict(loss=total, loss_policy_mean=lp_mean, loss_policy_std=lp_std,
                kl_mean=np.mean(c_m), kl_std=np.mean(c_s), kl_mean_per_dim=kl_m,
                kl_std_per_dim=kl_s, loss_alpha_mean=loss_alpha_m, loss_alpha_std=loss_alpha_s,
                penalty_kl_mean=pen_m, penalty_kl_std=pen_s)


def _decoupled_field(extras, name):
    """A diagnostic of :class:`DecoupledExtras` by the flat name of the numpy reference:
    ``loss_policy_mean`` as is, ``kl_mean_per_dim`` as ``extras.mean.kl_per_dim``, ..."""
    if name.startswith("loss_policy"):
        return getattr(extras, name)
    for half in ("mean", "std"):
        for suffix in ("_per_dim", ""):
            stem = f"_{half}{suffix}"
            if name.endswith(stem):
                return getattr(getattr(extras, half), name[:-len(stem)] + suffix)
    raise KeyError(name)


def _m_step_inputs(seed=0, n=6, b=5, d=3):
    rng = np.random.default_rng(seed)
    logits = rng.normal(size=(n, b))
    w = np.exp(logits) / np.exp(logits).sum(0)
    tm = rng.normal(size=(b, d))
    ts = rng.uniform(0.3, 1.5, size=(b, d))
    a = tm + ts * rng.normal(size=(n, b, d))
    om = tm + 0.3 * rng.normal(size=(b, d))
    os_ = ts * rng.uniform(0.6, 1.4, size=(b, d))
    return w, a, om, os_, tm, ts


@pytest.mark.parametrize("per_dim", [False, True])
def test_decoupled_m_step_matches_numpy(per_dim):
    w, a, om, os_, tm, ts = _m_step_inputs()
    d = a.shape[-1]
    alpha_m = np.array([0.5, 2.0, 1.0]) if per_dim else np.float64(1.5)
    alpha_s = np.array([3.0, 0.1, 0.7]) if per_dim else np.float64(0.2)
    eps_m, eps_s = 0.05, 0.001
    ref = _np_m_step(w, a, om, os_, tm, ts, alpha_m, alpha_s, eps_m, eps_s, per_dim)
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    loss, extras = mpo.decoupled_gaussian_m_step(f32(w), f32(a), f32(om), f32(os_), f32(tm), f32(ts),
                                                 LP(f32(alpha_m), eps_m, per_dim),
                                                 LP(f32(alpha_s), eps_s, per_dim))
    np.testing.assert_allclose(loss, ref["loss"], rtol=1e-5, atol=1e-5)
    for name, value in ref.items():
        if name == "loss":
            continue
        got = _decoupled_field(extras, name)
        np.testing.assert_allclose(got, value, rtol=1e-5, atol=1e-6, err_msg=name)
    assert extras.mean.kl_per_dim.shape == (d,)
    assert extras.mean.kl.shape == ()
    assert extras.mean.alpha.shape == () and extras.std.alpha.shape == ()
    np.testing.assert_allclose(extras.mean.alpha, np.mean(alpha_m), rtol=1e-6)
    if not per_dim:
        np.testing.assert_allclose(extras.mean.kl, extras.mean.kl_per_dim.sum(), rtol=1e-6)


def _jnp_inputs(seed=0):
    return tuple(jnp.asarray(x, jnp.float32) for x in _m_step_inputs(seed))


def test_decoupled_gradients_match_closed_form():
    w, a, om, os_, tm, ts = _jnp_inputs(1)
    b = om.shape[0]
    alpha_m, alpha_s = jnp.float32(2.0), jnp.float32(3.0)

    def loss_fn(om, os_):
        return mpo.decoupled_gaussian_m_step(w, a, om, os_, tm, ts, LP(alpha_m, 0.1, False),
                                             LP(alpha_s, 0.01, False))[0]

    g_mean, g_std = jax.jit(jax.grad(loss_fn, argnums=(0, 1)))(om, os_)
    w_, a_, om_, os__, tm_, ts_ = (np.asarray(x, np.float64) for x in (w, a, om, os_, tm, ts))
    # d/d mu of the weighted NLL with the TARGET std, plus alpha * d KL(N(tm, ts)||N(mu, ts)).
    ref_mean = (-(w_[..., None] * (a_ - om_) / ts_ ** 2).sum(0)
                - 2.0 * (tm_ - om_) / ts_ ** 2) / b
    # d/d sigma of the weighted NLL with the TARGET mean, plus alpha * d KL(N(tm, ts)||N(tm, s)).
    ref_std = (-(w_[..., None] * ((a_ - tm_) ** 2 / os__ ** 3 - 1.0 / os__)).sum(0)
               + 3.0 * (1.0 / os__ - ts_ ** 2 / os__ ** 3)) / b
    np.testing.assert_allclose(g_mean, ref_mean, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(g_std, ref_std, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("per_dim", [False, True])
def test_decoupling_mean_and_std_paths(per_dim):
    """The mean gradient does not depend on online_std and vice versa (zero cross terms)."""
    w, a, om, os_, tm, ts = _jnp_inputs(2)
    d = om.shape[-1]
    alpha = jnp.full((d,), 1.3) if per_dim else jnp.float32(1.3)

    def loss_fn(om, os_):
        return mpo.decoupled_gaussian_m_step(w, a, om, os_, tm, ts, LP(alpha, 0.1, per_dim),
                                             LP(alpha, 0.01, per_dim))[0]

    grad_mean = jax.jit(jax.grad(loss_fn, argnums=0))
    grad_std = jax.jit(jax.grad(loss_fn, argnums=1))
    cross_ms = jax.jit(jax.jacfwd(grad_mean, argnums=1))(om, os_)
    cross_sm = jax.jit(jax.jacfwd(grad_std, argnums=0))(om, os_)
    np.testing.assert_array_equal(cross_ms, np.zeros_like(cross_ms))
    np.testing.assert_array_equal(cross_sm, np.zeros_like(cross_sm))
    # ... and in particular, moving the std leaves the mean gradient unchanged.
    np.testing.assert_array_equal(grad_mean(om, os_ * 3.0), grad_mean(om, os_))
    np.testing.assert_array_equal(grad_std(om + 1.0, os_), grad_std(om, os_))


def test_no_gradient_to_weights_actions_or_target():
    w, a, om, os_, tm, ts = _jnp_inputs(3)

    def loss_fn(w, a, tm, ts):
        return mpo.decoupled_gaussian_m_step(w, a, om, os_, tm, ts, LP(jnp.float32(1.0), 0.1, False),
                                             LP(jnp.float32(1.0), 0.01, False))[0]

    for g in jax.jit(jax.grad(loss_fn, argnums=(0, 1, 2, 3)))(w, a, tm, ts):
        np.testing.assert_array_equal(g, np.zeros_like(g))


@pytest.mark.parametrize("per_dim", [False, True])
def test_alpha_gradient_sign_and_isolation(per_dim):
    w, a, om, os_, tm, ts = _jnp_inputs(4)
    d = om.shape[-1]
    shape = (d,) if per_dim else ()
    eps_m, eps_s = 1e-3, 1e-3

    def loss_fn(alpha_m, alpha_s, om, os_):
        return mpo.decoupled_gaussian_m_step(w, a, om, os_, tm, ts, LP(alpha_m, eps_m, per_dim),
                                             LP(alpha_s, eps_s, per_dim))

    alphas = (jnp.ones(shape), jnp.ones(shape))
    # Online far from target: KL > eps, so descent must INCREASE alpha.
    far_m, far_s = om + 2.0, os_ * 3.0
    (_, extras), (g_am, g_as) = jax.value_and_grad(
        lambda am, as_: loss_fn(am, as_, far_m, far_s), argnums=(0, 1), has_aux=True)(*alphas)
    assert np.all(g_am < 0) and np.all(g_as < 0)
    # The alpha gradient is exactly eps - KL: the policy-side penalty sends none to alpha.
    expected_m = eps_m - (extras.mean.kl_per_dim if per_dim else extras.mean.kl)
    np.testing.assert_allclose(g_am, expected_m, rtol=1e-6)
    # Through the softplus parametrisation a descent step on the raw dual grows alpha.
    raw = duals.init_dual(1.0, shape)
    g_raw = jax.grad(lambda r: loss_fn(duals.project(r), alphas[1], far_m, far_s)[0])(raw)
    assert np.all(duals.project(raw - 0.1 * g_raw) > 1.0)
    # Online == target: KL = 0 < eps, so descent must DECREASE alpha.
    g_am, g_as = jax.grad(lambda am, as_: loss_fn(am, as_, tm, ts)[0], argnums=(0, 1))(*alphas)
    np.testing.assert_allclose(g_am, np.full(shape, eps_m), rtol=1e-6)
    np.testing.assert_allclose(g_as, np.full(shape, eps_s), rtol=1e-6)


def test_per_dimension_equals_full_with_matching_bounds():
    """With equal per-dimension multipliers and eps_full = D * eps_dim the losses agree."""
    w, a, om, os_, tm, ts = _jnp_inputs(5)
    d = om.shape[-1]
    full, fx = mpo.decoupled_gaussian_m_step(w, a, om, os_, tm, ts, LP(jnp.float32(0.7), d * 0.02, False),
                                             LP(jnp.float32(1.1), d * 0.003, False))
    per, px = mpo.decoupled_gaussian_m_step(w, a, om, os_, tm, ts, LP(jnp.full((d,), 0.7), 0.02, True),
                                            LP(jnp.full((d,), 1.1), 0.003, True))
    np.testing.assert_allclose(per, full, rtol=1e-5)
    np.testing.assert_allclose(px.mean.kl * d, fx.mean.kl, rtol=1e-5)
    np.testing.assert_allclose(px.mean.kl_per_dim, fx.mean.kl_per_dim, rtol=1e-6)


def test_m_step_shape_errors():
    w, a, om, os_, tm, ts = _jnp_inputs(6)
    d = om.shape[-1]
    one = jnp.float32(1.0)
    ok = (LP(one, 0.1), LP(one, 0.1))
    mpo.decoupled_gaussian_m_step(w, a, om, os_, tm, ts, *ok)
    with pytest.raises(AssertionError):  # weights [B, N] instead of [N, B]
        mpo.decoupled_gaussian_m_step(w.T, a, om, os_, tm, ts, *ok)
    with pytest.raises(AssertionError):  # actions without the sample axis
        mpo.decoupled_gaussian_m_step(w, a[0], om, os_, tm, ts, *ok)
    with pytest.raises(AssertionError):  # mismatched action dims
        mpo.decoupled_gaussian_m_step(w, a, om[:, :2], os_[:, :2], tm[:, :2], ts[:, :2], *ok)
    with pytest.raises(AssertionError):  # [D] alpha in full mode
        mpo.decoupled_gaussian_m_step(w, a, om, os_, tm, ts, LP(jnp.ones(d), 0.1), ok[1])
    with pytest.raises(AssertionError):  # scalar alpha in per-dimension mode
        mpo.decoupled_gaussian_m_step(w, a, om, os_, tm, ts, LP(one, 0.1, True), LP(one, 0.1, True))
    with pytest.raises(AssertionError):  # a [D] bound: epsilon is a scalar (per dimension or not)
        mpo.decoupled_gaussian_m_step(w, a, om, os_, tm, ts, LP(jnp.ones(d), jnp.full(d, 0.1), True),
                                      LP(jnp.ones(d), 0.1, True))
    with pytest.raises(TypeError):  # a bare multiplier instead of a LagrangePenalty
        mpo.decoupled_gaussian_m_step(w, a, om, os_, tm, ts, one, one)
    with pytest.raises(AssertionError):
        mpo.temperature_loss(jnp.zeros((4,)), one, 0.1)
    with pytest.raises(AssertionError):
        mpo.temperature_loss(jnp.zeros((4, 3)), jnp.ones(3), 0.1)


def test_coupled_gaussian_m_step_matches_numpy():
    w, a, om, os_, tm, ts = _m_step_inputs(7)
    n, b, d = a.shape
    alpha, eps = 0.8, 0.05
    nll = -sum(w[i, j] * sum(_np_log_normal(a[i, j, k], om[j, k], os_[j, k]) for k in range(d))
               for i in range(n) for j in range(b)) / b
    kl_pd = np.array([sum(_np_kl1(tm[j, k], ts[j, k], om[j, k], os_[j, k]) for j in range(b)) / b
                      for k in range(d)])
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    loss, extras = mpo.gaussian_m_step(f32(w), f32(a), f32(om), f32(os_), f32(tm), f32(ts),
                                       LP(jnp.float32(alpha), eps, False))
    np.testing.assert_allclose(loss, nll + alpha * kl_pd.sum() + alpha * (eps - kl_pd.sum()),
                               rtol=1e-5)
    np.testing.assert_allclose(extras.loss_policy, nll, rtol=1e-5)
    np.testing.assert_allclose(extras.constraint.kl, kl_pd.sum(), rtol=1e-5)
    np.testing.assert_allclose(extras.constraint.kl_per_dim, kl_pd, rtol=1e-5)
    alpha_v = jnp.array([0.5, 1.0, 2.0])
    loss_pd, extras_pd = mpo.gaussian_m_step(f32(w), f32(a), f32(om), f32(os_), f32(tm), f32(ts),
                                             LP(alpha_v, eps, True))
    np.testing.assert_allclose(loss_pd, nll + float(np.sum(np.asarray(alpha_v) * eps)), rtol=1e-5)
    np.testing.assert_allclose(extras_pd.constraint.kl, kl_pd.mean(), rtol=1e-5)
    # Mean and std are coupled here: the cross second derivative is not zero.
    grad_mean = jax.grad(lambda m, s: mpo.gaussian_m_step(f32(w), f32(a), m, s, f32(tm), f32(ts),
                                                          LP(jnp.float32(alpha), eps, False))[0])
    cross = jax.jit(jax.jacfwd(grad_mean, argnums=1))(f32(om), f32(os_))
    assert np.any(np.abs(cross) > 1e-3)


def test_jit_and_vmap(q_values):
    q = jnp.asarray(q_values, jnp.float32)
    loss, extras = mpo.temperature_loss(q, jnp.float32(1.0), jnp.float32(0.1))
    jloss, jextras = jax.jit(mpo.temperature_loss)(q, jnp.float32(1.0), jnp.float32(0.1))
    np.testing.assert_allclose(jloss, loss, rtol=1e-6)
    chex.assert_trees_all_close(jextras, extras, rtol=1e-5, atol=1e-7)
    # vmap over a population of agents with their own temperatures.
    qs = jnp.stack([q, 2.0 * q])
    etas = jnp.array([1.0, 2.0])
    vloss, vextras = jax.jit(jax.vmap(mpo.temperature_loss, in_axes=(0, 0, None)))(qs, etas, 0.1)
    np.testing.assert_allclose(vloss[0], loss, rtol=1e-6)
    np.testing.assert_allclose(vloss[1], 2.0 * loss, rtol=1e-5)  # g is 1-homogeneous in (Q, eta)
    assert vextras.normalized_weights.shape == (2, 64, 32)

    inputs = _jnp_inputs(8)
    d = inputs[2].shape[-1]
    alpha_d = jnp.ones((d,))
    direct = mpo.decoupled_gaussian_m_step(*inputs, LP(alpha_d, 0.1, True), LP(alpha_d, 0.01, True))
    jitted = jax.jit(mpo.decoupled_gaussian_m_step)(*inputs, LP(alpha_d, 0.1, True), LP(alpha_d, 0.01, True))
    chex.assert_trees_all_close(jitted, direct, rtol=1e-5, atol=1e-6)
    # vmap over a batch of problems (e.g. agents), full-KL mode.
    alpha = jnp.float32(1.0)
    direct = mpo.decoupled_gaussian_m_step(*inputs, LP(alpha, 0.1), LP(alpha, 0.01))
    batched = jax.tree.map(lambda x: jnp.stack([x, x]), inputs)
    vmapped = jax.jit(jax.vmap(
        lambda *xs: mpo.decoupled_gaussian_m_step(*xs, LP(alpha, 0.1), LP(alpha, 0.01))))(*batched)
    chex.assert_trees_all_close(jax.tree.map(lambda x: x[1], vmapped), direct,
                                rtol=1e-5, atol=1e-6)
    coupled = jax.jit(jax.vmap(lambda *xs: mpo.gaussian_m_step(*xs, LP(alpha, 0.1))))(*batched)
    chex.assert_trees_all_close(jax.tree.map(lambda x: x[0], coupled),
                                mpo.gaussian_m_step(*inputs, LP(alpha, 0.1)),
                                rtol=1e-5, atol=1e-6)


def test_masked_temperature_loss_is_the_loss_of_the_kept_states(q_values):
    # A 0/1 mask over states gives the numpy dual, weights and KL of the kept
    # columns alone, and the same temperature gradient; an all-ones mask is no mask.
    keep = np.arange(q_values.shape[1]) % 3 != 0
    eta, eps = 1.5, 0.1
    q = jnp.asarray(q_values, jnp.float32)
    loss, extras = mpo.temperature_loss(q, jnp.float32(eta), jnp.float32(eps), jnp.asarray(keep, jnp.float32))
    np.testing.assert_allclose(loss, _np_dual(q_values[:, keep], eta, eps), rtol=1e-5)
    np.testing.assert_allclose(extras.kl_q_pi, _np_kl_to_uniform(_np_weights(q_values[:, keep], eta)),
                               rtol=1e-4, atol=1e-6)
    grad = lambda q_, m: jax.grad(lambda t: mpo.temperature_loss(q_, t, jnp.float32(eps), m)[0])(jnp.float32(eta))
    np.testing.assert_allclose(grad(q, jnp.asarray(keep)), grad(q[:, keep], None), rtol=1e-5)
    full = mpo.temperature_loss(q, jnp.float32(eta), jnp.float32(eps))[0]
    ones = mpo.temperature_loss(q, jnp.float32(eta), jnp.float32(eps), jnp.ones(q.shape[1]))[0]
    np.testing.assert_allclose(ones, full, rtol=1e-6)
    with pytest.raises(AssertionError):
        mpo.temperature_loss(q, jnp.float32(eta), jnp.float32(eps), jnp.ones(q.shape[1] + 1))


@pytest.mark.parametrize("per_dim", [False, True])
def test_masked_m_steps_are_the_m_steps_of_the_kept_states(per_dim):
    w, a, om, os_, tm, ts = _m_step_inputs(n=6, b=7)
    keep = np.array([1, 0, 1, 1, 0, 1, 1], bool)
    alpha_m = np.array([0.5, 2.0, 1.0]) if per_dim else np.float64(1.5)
    alpha_s = np.array([3.0, 0.1, 0.7]) if per_dim else np.float64(0.2)
    ref = _np_m_step(w[:, keep], a[:, keep], om[keep], os_[keep], tm[keep], ts[keep],
                     alpha_m, alpha_s, 0.05, 0.001, per_dim)
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    loss, extras = mpo.decoupled_gaussian_m_step(f32(w), f32(a), f32(om), f32(os_), f32(tm), f32(ts),
                                                 LP(f32(alpha_m), 0.05, per_dim),
                                                 LP(f32(alpha_s), 0.001, per_dim), mask=f32(keep))
    np.testing.assert_allclose(loss, ref["loss"], rtol=1e-5, atol=1e-5)
    for name in ("loss_policy_mean", "loss_policy_std", "kl_mean_per_dim", "kl_std_per_dim"):
        np.testing.assert_allclose(_decoupled_field(extras, name), ref[name], rtol=1e-5, atol=1e-6, err_msg=name)
    # The coupled M-step: masked == computed on the kept states only.
    alpha = f32(alpha_m)
    masked = mpo.gaussian_m_step(f32(w), f32(a), f32(om), f32(os_), f32(tm), f32(ts), LP(alpha, 0.05, per_dim),
                                 mask=f32(keep))
    subset = mpo.gaussian_m_step(f32(w[:, keep]), f32(a[:, keep]), f32(om[keep]), f32(os_[keep]),
                                 f32(tm[keep]), f32(ts[keep]), LP(alpha, 0.05, per_dim))
    np.testing.assert_allclose(masked[0], subset[0], rtol=1e-5, atol=1e-6)
    # Gradients reach only the kept states' policy outputs.
    g = jax.grad(lambda m: mpo.decoupled_gaussian_m_step(
        f32(w), f32(a), m, f32(os_), f32(tm), f32(ts), LP(f32(alpha_m), 0.05, per_dim),
        LP(f32(alpha_s), 0.001, per_dim), mask=f32(keep))[0])(f32(om))
    assert np.all(np.asarray(g)[~keep] == 0) and np.all(np.any(np.asarray(g)[keep] != 0, axis=-1))


def test_an_all_masked_batch_leaves_every_dual_without_gradient(q_values):
    # Nothing kept, nothing learnt: without dropping the bound terms the temperature
    # and both multipliers would get a gradient of +eps and shrink on no evidence.
    q = jnp.asarray(q_values, jnp.float32)
    none = jnp.zeros(q.shape[1])
    g_eta = jax.grad(lambda t: mpo.temperature_loss(q, t, jnp.float32(0.1), none)[0])(jnp.float32(1.0))
    assert float(g_eta) == 0.0
    w, a, om, os_, tm, ts = (jnp.asarray(x, jnp.float32) for x in _m_step_inputs())
    loss, grads = jax.value_and_grad(lambda am, as_: mpo.decoupled_gaussian_m_step(
        w, a, om, os_, tm, ts, LP(am, 0.05), LP(as_, 0.001), mask=jnp.zeros(a.shape[1]))[0],
        argnums=(0, 1))(jnp.float32(1.0), jnp.float32(1.0))
    assert np.isfinite(float(loss)) and float(grads[0]) == 0.0 and float(grads[1]) == 0.0
    # One kept state is enough for the usual dual gradient eps - KL.
    one = none.at[0].set(1.0)
    g_one = jax.grad(lambda t: mpo.temperature_loss(q, t, jnp.float32(0.1), one)[0])(jnp.float32(1.0))
    kl = mpo.temperature_loss(q[:, :1], jnp.float32(1.0), jnp.float32(0.1))[1].kl_q_pi
    np.testing.assert_allclose(g_one, 0.1 - float(kl), rtol=1e-4, atol=1e-6)


def test_masked_losses_over_a_sharded_batch_equal_the_unsharded_losses(q_values):
    # Two shards of the batch with different numbers of kept states, mapped over a
    # named axis (vmap stands in for the devices of shard_map): with axis_name every
    # shard computes the loss of the whole masked batch, and the mean of the shards'
    # gradients is the unsharded gradient (the recipe of mpo_jax.parallel). The mean
    # of per-shard masked means would weigh the 1-kept shard like the 3-kept one.
    keep = jnp.asarray([1, 1, 1, 0, 1, 0, 0, 0], jnp.float32)
    q = jnp.asarray(q_values[:, :8], jnp.float32)
    shard = lambda x, axis: jnp.moveaxis(x.reshape(x.shape[:axis] + (2, 4) + x.shape[axis + 1:]), axis, 0)  # noqa: E731

    def dual(t, q_, m, axis_name=None):
        return mpo.temperature_loss(q_, t, jnp.float32(0.1), m, axis_name=axis_name)[0]

    eta = jnp.float32(1.3)
    loss, grad = jax.value_and_grad(dual)(eta, q, keep)
    sharded = jax.vmap(lambda q_, m: jax.value_and_grad(dual)(eta, q_, m, "d"), axis_name="d")
    s_loss, s_grad = sharded(shard(q, 1), shard(keep, 0))
    np.testing.assert_allclose(s_loss, [loss, loss], rtol=1e-6)
    np.testing.assert_allclose(jnp.mean(s_grad), grad, rtol=1e-5)
    naive = jnp.mean(jax.vmap(lambda q_, m: dual(eta, q_, m))(shard(q, 1), shard(keep, 0)))
    assert abs(float(naive) - float(loss)) > 1e-3

    w, a, om, os_, tm, ts = (jnp.asarray(x, jnp.float32) for x in _m_step_inputs(n=6, b=8))

    def m_step(om_, am, as_, w_, a_, os__, tm_, ts_, m, axis_name=None):
        return mpo.decoupled_gaussian_m_step(w_, a_, om_, os__, tm_, ts_, LP(am, 0.05, False),
                                             LP(as_, 0.001, False), mask=m, axis_name=axis_name)[0]

    one = jnp.float32(1.0)
    args = (w, a, os_, tm, ts, keep)
    loss, grads = jax.value_and_grad(m_step, argnums=(0, 1, 2))(om, one, one, *args)
    s_loss, s_grads = jax.vmap(
        lambda om_, *xs: jax.value_and_grad(m_step, argnums=(0, 1, 2))(om_, one, one, *xs, axis_name="d"),
        axis_name="d")(shard(om, 0), shard(w, 1), shard(a, 1), shard(os_, 0), shard(tm, 0), shard(ts, 0),
                       shard(keep, 0))
    np.testing.assert_allclose(s_loss, [loss, loss], rtol=1e-5)
    # Each shard's gradient for its own rows of online_mean is 2x its share (mean over
    # the 2 shards), the replicated multipliers' gradients average to the unsharded ones.
    np.testing.assert_allclose(s_grads[0].reshape(om.shape) / 2, grads[0], rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(jnp.mean(s_grads[1]), grads[1], rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(jnp.mean(s_grads[2]), grads[2], rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("offset", [0.0, 1e4, -3e4])
def test_e_step_weights_and_kl_are_accurate_at_large_q_offsets(q_values, offset):
    """The weights depend on Q only through differences: a critic whose float32 values sit at
    1e4 must give the float64 weights of those same values to float32 rounding (Q / eta
    itself, 2e5 at eta=0.05, has a float32 spacing of ~0.02, which put errors of ~1e-3
    into the weights before they were computed from Q - max Q)."""
    eta = 0.05
    q = q_values * 0.05  # spreads of ~0.1 per state, so eta=0.05 gives non-trivial weights
    q32 = (q + offset).astype(np.float32)  # the critic's output: the rounding of the input is given
    _, extras = mpo.temperature_loss(jnp.asarray(q32), jnp.float32(eta), jnp.float32(0.1))
    w = _np_weights(q32.astype(np.float64) - offset, eta)  # float64 from the same float32 values
    np.testing.assert_allclose(extras.normalized_weights, w, atol=2e-6)
    np.testing.assert_allclose(extras.kl_q_pi, _np_kl_to_uniform(w), rtol=1e-4, atol=1e-5)


def test_action_penalty_is_minus_the_distance_to_the_box():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(5, 7, 3)) * 1.5
    a[0, 0] = [0.2, -0.9, 1.0]  # inside (and on the edge): no penalty
    ref = -np.linalg.norm(a - np.clip(a, -1.0, 1.0), axis=-1)
    out = mpo.action_penalty(jnp.asarray(a, jnp.float32))
    np.testing.assert_allclose(out, ref, rtol=1e-5, atol=1e-6)
    assert float(out[0, 0]) == 0.0
    # The gradient is finite everywhere, zero inside the box, and points back into it outside.
    g = jax.grad(lambda x: jnp.sum(mpo.action_penalty(x)))(jnp.asarray(a, jnp.float32))
    assert np.all(np.isfinite(g))
    inside = np.abs(a) <= 1.0
    np.testing.assert_array_equal(np.asarray(g)[inside], 0.0)
    assert np.all(np.sign(np.asarray(g)[~inside]) == -np.sign(a[~inside]))


def test_action_penalty_weights_pull_an_out_of_box_policy_back():
    """With a policy centred outside the box, the penalty objective's E-step weights favour the
    samples nearer the box: the weighted-ML mean they give is inside the sample mean."""
    rng = np.random.default_rng(0)
    a = 1.5 + 0.5 * rng.normal(size=(64, 10, 2))
    _, extras = mpo.temperature_loss(mpo.action_penalty(jnp.asarray(a, jnp.float32)), jnp.float32(0.1),
                                     jnp.float32(1e-3))
    w = np.asarray(extras.normalized_weights)
    weighted_mean = np.einsum("nb,nbd->bd", w, a)
    assert np.all(weighted_mean < a.mean(axis=0))
