"""Tests for mpo_jax.losses.vmpo against independent float64 numpy / scipy references.

Sharding: a pytest process has already initialised JAX with one CPU device, so the
``axis_name`` code paths are exercised with ``jax.vmap(..., axis_name="d")`` over a
leading device axis of size 4, which runs the same ``all_gather`` / ``psum`` /
``pmean`` / ``axis_index`` collectives as ``pmap`` does.
"""

import decimal
import math

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import optimize

from mpo_jax import duals
from mpo_jax.distributions import gaussian_log_prob
from mpo_jax.losses import returns, vmpo
from mpo_jax.losses.constraints import LagrangePenalty as LP

NUM_DEVICES = 4
f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731


def _np_k(n, frac):
    # ceil(frac * n) in exact decimal arithmetic on the fraction as written.
    return math.ceil(decimal.Decimal(repr(frac)) * n)


def _np_mask(a, frac):
    """Top-k by a stable descending argsort: among ties the lower index wins."""
    a = np.asarray(a, np.float64)
    k = _np_k(a.size, frac)
    mask = np.zeros(a.size)
    mask[np.argsort(-a, kind="stable")[:k]] = 1.0
    return mask, k


def _np_e_step(a, eta, eps, frac):
    """Weights (V4), dual (V5) and KL(psi || uniform over kept) by explicit loops."""
    a = np.asarray(a, np.float64)
    mask, k = _np_mask(a, frac)
    kept = [i for i in range(a.size) if mask[i]]
    z = np.array([a[i] / eta for i in kept])
    m = z.max()
    e = np.exp(z - m)
    w = np.zeros(a.size)
    for j, i in enumerate(kept):
        w[i] = e[j] / e.sum()
    dual = eta * eps + eta * (m + math.log(np.mean(e)))
    kl = sum(w[i] * math.log(k * w[i]) for i in kept if w[i] > 0)
    threshold = min(a[i] for i in kept)
    return dict(weights=w, mask=mask, loss=dual, kl_psi=kl, threshold=threshold, k=k)


def _np_kl1(mp, sp, mq, sq):
    return math.log(sq / sp) + (sp ** 2 + (mp - mq) ** 2) / (2 * sq ** 2) - 0.5


@pytest.fixture
def adv():
    rng = np.random.default_rng(0)
    return rng.normal(size=48) * 2.0 + 1.0


# ---------------------------------------------------------------------- top-k


@pytest.mark.parametrize("n,frac", [(10, 0.3), (10, 0.1), (10, 0.7), (9, 1 / 3), (7, 0.5),
                                    (23, 0.37), (50, 0.01), (10, 1e-6), (12, 1.0),
                                    (1000, 0.999), (3, 0.9999999)])
def test_num_top_samples_is_ceil(n, frac):
    assert vmpo.num_top_samples(n, frac) == _np_k(n, frac)


@pytest.mark.parametrize("frac", [0.0, -0.1, 1.5, True, "0.5", float("nan")])
def test_invalid_top_fraction_raises(frac):
    with pytest.raises(ValueError, match="top_fraction"):
        vmpo.temperature_loss(f32(np.zeros(8)), 1.0, 0.1, top_fraction=frac)


@pytest.mark.parametrize("frac", [0.5, 0.3, 0.37, 0.01, 0.999, 1.0])
def test_top_k_selection_matches_argsort(frac):
    a = np.random.default_rng(1).normal(size=23)
    mask, k = _np_mask(a, frac)
    _, extras = vmpo.temperature_loss(f32(a), 1.0, 0.1, top_fraction=frac)
    np.testing.assert_array_equal(extras.mask, mask)
    assert int(extras.num_kept) == k == int(np.sum(extras.mask))
    assert float(extras.threshold) == pytest.approx(np.sort(a)[::-1][k - 1], rel=1e-6)
    assert np.all(np.asarray(extras.weights)[mask == 0] == 0.0)


def test_ties_at_threshold_keep_exactly_k_lowest_indices():
    a = np.array([0.0, 1.0, 1.0, 1.0, 1.0, 2.0, 1.0, 0.0])
    _, extras = vmpo.temperature_loss(f32(a), 1.0, 0.1, top_fraction=0.5)
    # k = 4: the 2.0 and the first three of the five tied 1.0s.
    np.testing.assert_array_equal(extras.mask, [0, 1, 1, 1, 0, 1, 0, 0])
    np.testing.assert_array_equal(extras.mask, _np_mask(a, 0.5)[0])
    assert float(extras.threshold) == 1.0
    # All equal: the first k, with uniform weights and zero KL.
    _, extras = vmpo.temperature_loss(f32(np.full(7, 3.0)), 0.5, 0.1, top_fraction=0.3)
    np.testing.assert_array_equal(extras.mask, [1, 1, 1, 0, 0, 0, 0])
    np.testing.assert_allclose(extras.weights, [1 / 3] * 3 + [0] * 4, rtol=1e-6)
    assert float(extras.kl_psi) == pytest.approx(0.0, abs=1e-6)


# ------------------------------------------------------------------- E-step


@pytest.mark.parametrize("eta,eps,frac", [(0.5, 0.1, 0.5), (2.0, 0.01, 0.3), (10.0, 0.5, 1.0),
                                          (0.05, 0.1, 0.77)])
def test_temperature_loss_matches_numpy(adv, eta, eps, frac):
    ref = _np_e_step(adv, eta, eps, frac)
    loss, extras = vmpo.temperature_loss(f32(adv), f32(eta), f32(eps), top_fraction=frac)
    np.testing.assert_allclose(loss, ref["loss"], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(extras.weights, ref["weights"], rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(np.sum(extras.weights), 1.0, rtol=1e-5)
    np.testing.assert_array_equal(extras.mask, ref["mask"])
    np.testing.assert_allclose(extras.kl_psi, ref["kl_psi"], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(extras.threshold, ref["threshold"], rtol=1e-6)
    assert int(extras.num_kept) == ref["k"]
    assert float(extras.temperature) == pytest.approx(eta)
    assert extras.weights.shape == extras.mask.shape == (adv.size,)


def test_temperature_loss_is_stable_for_large_advantages():
    a = np.array([1e4, -1e4, 1e4 + 1.0, 3e4, 1e4 - 2.0, 0.0, 2e4, -5.0])
    loss, extras = vmpo.temperature_loss(f32(a), f32(0.01), f32(0.1))
    assert np.isfinite(loss) and np.all(np.isfinite(extras.weights))
    assert np.isfinite(extras.kl_psi)
    np.testing.assert_allclose(loss, _np_e_step(a, 0.01, 0.1, 0.5)["loss"], rtol=1e-5)
    grad = jax.grad(lambda t: vmpo.temperature_loss(f32(a), t, 0.1)[0])(f32(0.01))
    assert np.isfinite(grad)


def test_temperature_loss_of_bfloat16_advantages_is_computed_in_float32():
    """bf16 advantages: the same k, weights and KL as the float64 reference on the
    bf16-rounded values (so the dual balances at the right eta)."""
    a = np.random.default_rng(3).normal(size=16384) * 3.0
    a_bf16 = jnp.asarray(a, jnp.bfloat16)
    a_rounded = np.asarray(a_bf16.astype(jnp.float32), np.float64)
    eta, eps = 0.9, 0.1
    ref = _np_e_step(a_rounded, eta, eps, 0.5)
    loss, extras = vmpo.temperature_loss(a_bf16, eta, eps)
    assert loss.dtype == extras.weights.dtype == jnp.float32
    np.testing.assert_allclose(extras.kl_psi, ref["kl_psi"], rtol=1e-3)
    np.testing.assert_allclose(loss, ref["loss"], rtol=1e-5)
    np.testing.assert_allclose(np.sum(extras.weights), 1.0, rtol=1e-5)
    grad = jax.grad(lambda t: vmpo.temperature_loss(a_bf16, t, eps)[0])(f32(eta))
    np.testing.assert_allclose(grad, eps - ref["kl_psi"], rtol=1e-3, atol=1e-5)


def test_temperature_gradient_finite_differences(adv):
    eps, frac = 0.1, 0.5
    grad_fn = jax.jit(jax.grad(lambda t: vmpo.temperature_loss(f32(adv), t, eps, frac)[0]))
    for eta in [0.3, 1.0, 5.0]:
        grad = grad_fn(f32(eta))
        h = 1e-5 * eta
        fd = (_np_e_step(adv, eta + h, eps, frac)["loss"]
              - _np_e_step(adv, eta - h, eps, frac)["loss"]) / (2 * h)
        np.testing.assert_allclose(grad, fd, rtol=1e-3, atol=1e-4)
        # Closed form of the derivative (V5): eps - KL(psi || uniform over kept).
        _, extras = vmpo.temperature_loss(f32(adv), f32(eta), eps, frac)
        np.testing.assert_allclose(grad, eps - extras.kl_psi, rtol=1e-3, atol=1e-4)


def test_no_gradient_reaches_advantages(adv):
    def f(a):
        loss, extras = vmpo.temperature_loss(a, f32(1.0), 0.1)
        return (loss + jnp.sum(extras.weights) + jnp.sum(extras.mask) + extras.kl_psi
                + extras.threshold)

    np.testing.assert_array_equal(jax.grad(f)(f32(adv)), np.zeros(adv.size))


def test_dual_minimisation_satisfies_kl_constraint(adv):
    """Complementary slackness of (V5): at the optimal eta, KL(psi || uniform) = eps."""
    eps, frac = 0.1, 0.5
    ref = optimize.minimize_scalar(lambda t: _np_e_step(adv, t, eps, frac)["loss"],
                                   bounds=(1e-3, 1e3), method="bounded",
                                   options={"xatol": 1e-8})
    assert _np_e_step(adv, ref.x, eps, frac)["kl_psi"] == pytest.approx(eps, rel=1e-3)

    # The library, as an agent runs it: Adam on the raw (softplus) dual.
    opt = duals.make_dual_optimizer(0.05)
    state = duals.init_dual_state(duals.init_dual(1.0), opt)
    a = f32(adv)

    def step(state, _):
        grad = jax.grad(
            lambda raw: vmpo.temperature_loss(a, duals.project(raw), eps, frac)[0])(state.raw)
        return duals.update_dual_state(state, grad, opt), None

    state, _ = jax.jit(lambda s: jax.lax.scan(step, s, None, length=2000))(state)
    eta = duals.project(state.raw)
    _, extras = vmpo.temperature_loss(a, eta, eps, frac)
    assert float(eta) == pytest.approx(ref.x, rel=0.05)
    assert float(extras.kl_psi) == pytest.approx(eps, rel=0.05)


# --------------------------------------------------- value, advantage, M-step


def test_advantages_and_value_loss():
    rng = np.random.default_rng(2)
    g, v = rng.normal(size=12), rng.normal(size=12)
    np.testing.assert_allclose(returns.advantages(f32(g), f32(v)), g - v, rtol=1e-6)
    grad_v = jax.grad(lambda v_: jnp.sum(returns.advantages(f32(g), v_)))(f32(v))
    np.testing.assert_array_equal(grad_v, np.zeros(12))

    loss, extras = vmpo.value_loss(f32(v), f32(g))
    np.testing.assert_allclose(loss, 0.5 * np.mean((v - g) ** 2), rtol=1e-6)
    np.testing.assert_allclose(extras.errors, v - g, rtol=1e-6)
    np.testing.assert_allclose(extras.mean_value, v.mean(), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(extras.mean_target, g.mean(), rtol=1e-5, atol=1e-7)
    gv, gg = jax.grad(lambda v_, g_: vmpo.value_loss(v_, g_)[0], argnums=(0, 1))(f32(v), f32(g))
    np.testing.assert_allclose(gv, (v - g) / 12, rtol=1e-5)
    np.testing.assert_array_equal(gg, np.zeros(12))


def test_weighted_log_likelihood_matches_numpy(adv):
    _, extras = vmpo.temperature_loss(f32(adv), f32(0.7), 0.1)
    w = np.asarray(extras.weights, np.float64)
    log_probs = np.random.default_rng(3).normal(size=adv.size) - 2.0
    loss, nll_extras = vmpo.weighted_log_likelihood_loss(extras.weights, f32(log_probs))
    np.testing.assert_allclose(loss, -sum(w[i] * log_probs[i] for i in range(adv.size)),
                               rtol=1e-5)
    np.testing.assert_allclose(nll_extras.weight_sum, 1.0, rtol=1e-5)
    np.testing.assert_allclose(nll_extras.mean_log_prob, log_probs.mean(), rtol=1e-5)
    gw, glp = jax.grad(lambda w_, lp: vmpo.weighted_log_likelihood_loss(w_, lp)[0],
                       argnums=(0, 1))(extras.weights, f32(log_probs))
    np.testing.assert_array_equal(gw, np.zeros(adv.size))
    np.testing.assert_allclose(glp, -w, rtol=1e-6)


def _gauss_inputs(seed=0, b=8, d=3):
    rng = np.random.default_rng(seed)
    om = rng.normal(size=(b, d))
    os_ = rng.uniform(0.3, 1.5, size=(b, d))
    nm = om + 0.3 * rng.normal(size=(b, d))
    ns = os_ * rng.uniform(0.6, 1.4, size=(b, d))
    return om, os_, nm, ns


def _np_gauss_constraint(om, os_, nm, ns, am, as_, em, es, per_dim):
    b, d = om.shape
    kl_m, kl_s = np.zeros(d), np.zeros(d)
    for i in range(b):
        for j in range(d):
            kl_m[j] += _np_kl1(om[i, j], os_[i, j], nm[i, j], os_[i, j]) / b
            kl_s[j] += _np_kl1(om[i, j], os_[i, j], om[i, j], ns[i, j]) / b
    c_m, c_s = (kl_m, kl_s) if per_dim else (kl_m.sum(), kl_s.sum())
    la_m, la_s = np.sum(am * (em - c_m)), np.sum(as_ * (es - c_s))
    pen_m, pen_s = np.sum(am * c_m), np.sum(as_ * c_s)
    return dict(loss=la_m + la_s + pen_m + pen_s, kl_mean=np.mean(c_m), kl_std=np.mean(c_s),
                kl_mean_per_dim=kl_m, kl_std_per_dim=kl_s, loss_alpha_mean=la_m,
                loss_alpha_std=la_s, penalty_kl_mean=pen_m, penalty_kl_std=pen_s,
                alpha_mean=np.mean(am), alpha_std=np.mean(as_), c_m=c_m, c_s=c_s)


#: The per-constraint diagnostics of a DecoupledExtras, by the flat names of the numpy reference.
_DECOUPLED_FIELDS = tuple(f"{q}_{half}{suffix}" for half in ("mean", "std")
                          for q, suffix in (("kl", ""), ("kl", "_per_dim"), ("loss_alpha", ""),
                                            ("penalty_kl", ""), ("alpha", "")))


def _decoupled_field(extras, name):
    """``kl_mean_per_dim`` -> ``extras.mean.kl_per_dim``, ``loss_alpha_std`` -> ``extras.std.loss_alpha``."""
    for half in ("mean", "std"):
        for suffix in ("_per_dim", ""):
            stem = f"_{half}{suffix}"
            if name.endswith(stem):
                return getattr(getattr(extras, half), name[:-len(stem)] + suffix)
    raise KeyError(name)

def _alphas(per_dim):
    if per_dim:
        return np.array([0.5, 2.0, 1.0]), np.array([3.0, 0.1, 0.7])
    return np.float64(1.5), np.float64(0.2)


@pytest.mark.parametrize("per_dim", [False, True])
def test_gaussian_kl_constraint_matches_numpy(per_dim):
    om, os_, nm, ns = _gauss_inputs()
    am, as_ = _alphas(per_dim)
    em, es = 0.05, 0.001
    ref = _np_gauss_constraint(om, os_, nm, ns, am, as_, em, es, per_dim)
    loss, extras = vmpo.gaussian_kl_constraint(f32(nm), f32(ns), f32(om), f32(os_), LP(f32(am), em, per_dim),
                                               LP(f32(as_), es, per_dim))
    np.testing.assert_allclose(loss, ref["loss"], rtol=1e-5, atol=1e-6)
    assert extras.loss_policy_mean is None and extras.loss_policy_std is None
    for name in _DECOUPLED_FIELDS:
        np.testing.assert_allclose(_decoupled_field(extras, name), ref[name], rtol=1e-5, atol=1e-6,
                                   err_msg=name)


@pytest.mark.parametrize("per_dim", [False, True])
def test_gaussian_kl_constraint_gradients(per_dim):
    om, os_, nm, ns = _gauss_inputs(1)
    b = om.shape[0]
    am, as_ = _alphas(per_dim)
    em, es = 0.05, 0.001
    ref = _np_gauss_constraint(om, os_, nm, ns, am, as_, em, es, per_dim)

    def loss_fn(om_, os__, nm_, ns_, am_, as__):
        return vmpo.gaussian_kl_constraint(nm_, ns_, om_, os__, LP(am_, em, per_dim), LP(as__, es, per_dim))[0]

    grads = jax.grad(loss_fn, argnums=range(6))(f32(om), f32(os_), f32(nm), f32(ns),
                                                f32(am), f32(as_))
    g_om, g_os, g_nm, g_ns, g_am, g_as = grads
    # Dual side: d loss / d alpha = eps - KL.
    np.testing.assert_allclose(g_am, em - ref["c_m"], rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(g_as, es - ref["c_s"], rtol=1e-4, atol=1e-6)
    # Policy side, closed forms of sg(alpha) * dKL: the mean part only moves the mean,
    # the std part only the std.
    am_d = np.broadcast_to(am, om.shape[-1:])
    as_d = np.broadcast_to(as_, om.shape[-1:])
    np.testing.assert_allclose(g_nm, am_d * (nm - om) / os_ ** 2 / b, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(g_ns, as_d * (1 / ns - os_ ** 2 / ns ** 3) / b,
                               rtol=1e-4, atol=1e-6)
    # The old policy is stopped.
    np.testing.assert_array_equal(g_om, np.zeros_like(om))
    np.testing.assert_array_equal(g_os, np.zeros_like(os_))

    # Decoupling: the mean part (alpha_std = 0) has zero gradient w.r.t. new_std and
    # the std part (alpha_mean = 0) zero gradient w.r.t. new_mean.
    def loss_part(which):
        zero = np.zeros_like(am)
        a_m, a_s = (am, zero) if which == "mean" else (zero, as_)
        return lambda nm_, ns_: vmpo.gaussian_kl_constraint(nm_, ns_, f32(om), f32(os_),
                                                            LP(f32(a_m), em, per_dim),
                                                            LP(f32(a_s), es, per_dim))[0]

    gm_nm, gm_ns = jax.grad(loss_part("mean"), argnums=(0, 1))(f32(nm), f32(ns))
    gs_nm, gs_ns = jax.grad(loss_part("std"), argnums=(0, 1))(f32(nm), f32(ns))
    np.testing.assert_array_equal(gm_ns, np.zeros_like(ns))
    np.testing.assert_array_equal(gs_nm, np.zeros_like(nm))
    assert np.all(np.abs(gm_nm) > 0) and np.all(np.abs(gs_ns) > 0)

    # The extras carry no gradient.
    def kl_extras(nm_, ns_):
        _, e = vmpo.gaussian_kl_constraint(nm_, ns_, f32(om), f32(os_), LP(f32(am), em, per_dim),
                                           LP(f32(as_), es, per_dim))
        return e.mean.kl + e.std.kl + e.mean.penalty_kl

    for g in jax.grad(kl_extras, argnums=(0, 1))(f32(nm), f32(ns)):
        np.testing.assert_array_equal(g, np.zeros_like(nm))


def test_categorical_kl_constraint_matches_numpy():
    rng = np.random.default_rng(4)
    old, new = rng.normal(size=(10, 5)), rng.normal(size=(10, 5))
    alpha, eps = 0.8, 0.02

    def np_kl(lp, lq):
        p = np.exp(lp - lp.max()) / np.exp(lp - lp.max()).sum()
        q = np.exp(lq - lq.max()) / np.exp(lq - lq.max()).sum()
        return float(np.sum(p * np.log(p / q)))

    kl = np.mean([np_kl(old[i], new[i]) for i in range(10)])
    loss, extras = vmpo.categorical_kl_constraint(f32(new), f32(old), LP(f32(alpha), eps))
    np.testing.assert_allclose(loss, alpha * (eps - kl) + alpha * kl, rtol=1e-5)
    np.testing.assert_allclose(extras.kl, kl, rtol=1e-5)
    np.testing.assert_allclose(extras.loss_alpha, alpha * (eps - kl), rtol=1e-5)
    np.testing.assert_allclose(extras.penalty_kl, alpha * kl, rtol=1e-5)
    g_old, g_new, g_alpha = jax.grad(
        lambda o, n, a: vmpo.categorical_kl_constraint(n, o, LP(a, eps))[0],
        argnums=(0, 1, 2))(f32(old), f32(new), f32(alpha))
    np.testing.assert_allclose(g_alpha, eps - kl, rtol=1e-4)
    np.testing.assert_array_equal(g_old, np.zeros_like(old))
    # d KL / d new_logits = softmax(new) - softmax(old), times sg(alpha) / B.
    sm = lambda x: np.exp(x) / np.exp(x).sum(-1, keepdims=True)  # noqa: E731
    np.testing.assert_allclose(g_new, alpha * (sm(new) - sm(old)) / 10, rtol=1e-4, atol=1e-7)


# ------------------------------------------------------------------ sharding


def _shard(x):
    x = jnp.asarray(x)
    return x.reshape((NUM_DEVICES, x.shape[0] // NUM_DEVICES) + x.shape[1:])


def _unshard(x):
    return np.asarray(x).reshape((-1,) + np.asarray(x).shape[2:])


def _replicated(x):
    """All devices hold the same value; return it."""
    x = np.asarray(x)
    np.testing.assert_array_equal(x, np.broadcast_to(x[0], x.shape))
    return x[0]


@pytest.mark.parametrize("frac", [0.5, 0.3])
def test_temperature_loss_sharded_equals_unsharded(frac):
    rng = np.random.default_rng(5)
    # B_global = 24 (0.3 -> k = ceil(7.2) = 8), with ties across device boundaries.
    a = np.round(rng.normal(size=24), 1)
    a[[3, 9, 15, 20]] = np.sort(a)[::-1][7]
    eta, eps = f32(0.6), f32(0.1)
    loss, extras = vmpo.temperature_loss(f32(a), eta, eps, top_fraction=frac)
    s_loss, s_extras = jax.vmap(
        lambda x: vmpo.temperature_loss(x, eta, eps, top_fraction=frac, axis_name="d"),
        axis_name="d")(_shard(f32(a)))
    np.testing.assert_allclose(_replicated(s_loss), loss, rtol=1e-6)
    np.testing.assert_allclose(_unshard(s_extras.weights), extras.weights, rtol=1e-6, atol=1e-8)
    np.testing.assert_array_equal(_unshard(s_extras.mask), extras.mask)
    np.testing.assert_array_equal(_unshard(s_extras.mask), _np_mask(a, frac)[0])
    for name in ("threshold", "temperature", "num_kept", "kl_psi"):
        np.testing.assert_allclose(_replicated(getattr(s_extras, name)),
                                   getattr(extras, name), rtol=1e-6, atol=1e-7, err_msg=name)

    # Data-parallel gradient: pmean of per-device grads == unsharded gradient.
    grad = jax.grad(lambda t: vmpo.temperature_loss(f32(a), t, eps, frac)[0])(eta)
    s_grad = jax.vmap(
        lambda x: jax.lax.pmean(jax.grad(
            lambda t: vmpo.temperature_loss(x, t, eps, frac, axis_name="d")[0])(eta), "d"),
        axis_name="d")(_shard(f32(a)))
    np.testing.assert_allclose(_replicated(s_grad), grad, rtol=1e-5)


def test_weighted_nll_and_value_loss_sharded_equal_unsharded():
    rng = np.random.default_rng(6)
    actions, v, g = rng.normal(size=(16, 2)), rng.normal(size=16), rng.normal(size=16)
    w = rng.dirichlet(np.ones(16))
    theta = f32([0.3, -0.2])

    def nll(theta, w_, act, axis_name=None):
        log_probs = gaussian_log_prob(act, theta, jnp.ones_like(act))
        return vmpo.weighted_log_likelihood_loss(w_, log_probs, axis_name=axis_name)

    loss, extras = nll(theta, f32(w), f32(actions))
    grad = jax.grad(lambda t: nll(t, f32(w), f32(actions))[0])(theta)

    def device(w_, act):
        loss_d, extras_d = nll(theta, w_, act, "d")
        grad_d = jax.grad(lambda t: nll(t, w_, act, "d")[0])(theta)
        return loss_d, extras_d, jax.lax.pmean(grad_d, "d")

    s_loss, s_extras, s_grad = jax.vmap(device, axis_name="d")(_shard(f32(w)), _shard(f32(actions)))
    np.testing.assert_allclose(_replicated(s_loss), loss, rtol=1e-6)
    np.testing.assert_allclose(_replicated(s_extras.weight_sum), extras.weight_sum, rtol=1e-6)
    np.testing.assert_allclose(_replicated(s_extras.mean_log_prob), extras.mean_log_prob,
                               rtol=1e-6)
    np.testing.assert_allclose(_replicated(s_grad), grad, rtol=1e-5)

    vloss, vextras = vmpo.value_loss(f32(v), f32(g))
    s_vloss, s_vextras = jax.vmap(lambda a, b: vmpo.value_loss(a, b, axis_name="d"),
                                  axis_name="d")(_shard(f32(v)), _shard(f32(g)))
    np.testing.assert_allclose(_replicated(s_vloss), vloss, rtol=1e-6)
    np.testing.assert_allclose(_unshard(s_vextras.errors), vextras.errors, rtol=1e-6)
    np.testing.assert_allclose(_replicated(s_vextras.mean_value), vextras.mean_value, rtol=1e-5)


@pytest.mark.parametrize("per_dim", [False, True])
def test_kl_constraints_sharded_equal_unsharded(per_dim):
    om, os_, nm, ns = (f32(x) for x in _gauss_inputs(2, b=16))
    am, as_ = (f32(x) for x in _alphas(per_dim))
    em, es = 0.05, 0.001
    shift, scale = f32([0.1, -0.2, 0.05]), f32([0.1, 0.0, -0.1])

    def loss_fn(params, om_, os__, nm_, ns_, axis_name=None):
        sh, sc, a_m, a_s = params
        return vmpo.gaussian_kl_constraint(nm_ + sh, ns_ * jnp.exp(sc), om_, os__, LP(a_m, em, per_dim),
                                           LP(a_s, es, per_dim), axis_name=axis_name)

    params = (shift, scale, am, as_)
    loss, extras = loss_fn(params, om, os_, nm, ns)
    grads = jax.grad(lambda p: loss_fn(p, om, os_, nm, ns)[0])(params)

    def device(om_, os__, nm_, ns_):
        out = loss_fn(params, om_, os__, nm_, ns_, "d")
        g = jax.grad(lambda p: loss_fn(p, om_, os__, nm_, ns_, "d")[0])(params)
        return out, jax.lax.pmean(g, "d")

    (s_loss, s_extras), s_grads = jax.vmap(device, axis_name="d")(
        _shard(om), _shard(os_), _shard(nm), _shard(ns))
    np.testing.assert_allclose(_replicated(s_loss), loss, rtol=1e-5)
    for name in _DECOUPLED_FIELDS:
        np.testing.assert_allclose(_replicated(_decoupled_field(s_extras, name)), _decoupled_field(extras, name),
                                   rtol=1e-5, atol=1e-7, err_msg=name)
    for g, s_g in zip(grads, s_grads):
        np.testing.assert_allclose(_replicated(s_g), g, rtol=1e-4, atol=1e-7)

    old, new = (f32(np.random.default_rng(7).normal(size=(16, 4))) for _ in range(2))
    new = new + 0.5 * old
    c_loss, c_extras = vmpo.categorical_kl_constraint(new, old, LP(f32(0.8), 0.02))
    s_c_loss, s_c_extras = jax.vmap(
        lambda o, n: vmpo.categorical_kl_constraint(n, o, LP(f32(0.8), 0.02), axis_name="d"),
        axis_name="d")(_shard(old), _shard(new))
    np.testing.assert_allclose(_replicated(s_c_loss), c_loss, rtol=1e-5)
    np.testing.assert_allclose(_replicated(s_c_extras.kl), c_extras.kl, rtol=1e-5)


# ----------------------------------------------------------- jit, vmap, shapes


def test_jit_and_vmap_over_independent_problems():
    rng = np.random.default_rng(8)
    a = f32(rng.normal(size=(3, 20)))
    etas = f32([0.3, 1.0, 4.0])

    @jax.jit
    def f(a_, eta):
        loss, extras = vmpo.temperature_loss(a_, eta, 0.1, top_fraction=0.4)
        nll, _ = vmpo.weighted_log_likelihood_loss(extras.weights, -jnp.abs(a_))
        return loss, extras.weights, nll

    losses, weights, nlls = jax.vmap(f)(a, etas)
    for i in range(3):
        ref = _np_e_step(np.asarray(a[i]), float(etas[i]), 0.1, 0.4)
        np.testing.assert_allclose(losses[i], ref["loss"], rtol=1e-5)
        np.testing.assert_allclose(weights[i], ref["weights"], rtol=1e-4, atol=1e-7)
        np.testing.assert_allclose(nlls[i], np.sum(ref["weights"] * np.abs(np.asarray(a[i]))),
                                   rtol=1e-5)

    om, os_, nm, ns = (f32(np.stack([x, x * 1.1])) for x in _gauss_inputs(3))
    vm = jax.vmap(lambda o, os__, n, ns_: vmpo.gaussian_kl_constraint(n, ns_, o, os__, LP(f32(1.0), 0.1),
                                                                     LP(f32(1.0), 0.01)))
    out, _ = vm(om, os_, nm, ns)
    assert out.shape == (2,)


def test_shape_errors():
    a = f32(np.zeros(8))
    with pytest.raises(AssertionError):
        vmpo.temperature_loss(f32(np.zeros((2, 4))), 1.0, 0.1)
    with pytest.raises(AssertionError):
        vmpo.temperature_loss(a, f32([1.0, 2.0]), 0.1)
    with pytest.raises(AssertionError):
        vmpo.weighted_log_likelihood_loss(a, f32(np.zeros(7)))
    with pytest.raises(AssertionError):
        vmpo.value_loss(a, f32(np.zeros(7)))
    with pytest.raises(AssertionError):
        returns.advantages(a, f32(np.zeros(7)))
    g = f32(np.ones((4, 3)))
    with pytest.raises(AssertionError):
        vmpo.gaussian_kl_constraint(g, f32(np.ones((4, 2))), g, g, LP(f32(1.0), 0.1, False),
                                    LP(f32(1.0), 0.1, False))
    with pytest.raises(AssertionError, match="per_dimension"):
        vmpo.gaussian_kl_constraint(g, g, g, g, LP(f32(1.0), 0.1, True), LP(f32(1.0), 0.1, True))
    with pytest.raises(AssertionError, match="per_dimension"):
        vmpo.gaussian_kl_constraint(g, g, g, g, LP(f32(np.ones(3)), 0.1, False),
                                    LP(f32(np.ones(3)), 0.1, False))
    with pytest.raises(AssertionError):
        vmpo.categorical_kl_constraint(f32(np.ones((4, 2))), g, LP(f32(1.0), 0.1))
    with pytest.raises(AssertionError):
        vmpo.categorical_kl_constraint(g, g, LP(f32(np.ones(3)), 0.1))
    chex.assert_shape(vmpo.temperature_loss(a, 1.0, 0.1)[1].weights, (8,))


_SHARD_MAP_SCRIPT = r"""
import jax, jax.numpy as jnp, numpy as np
from jax import shard_map
from jax.sharding import NamedSharding, PartitionSpec as P
from mpo_jax.losses import vmpo
from mpo_jax.losses.constraints import LagrangePenalty as LP

assert jax.device_count() == 4
mesh = jax.make_mesh((4,), ("d",))
put = lambda x, spec: jax.device_put(jnp.asarray(x, jnp.float32), NamedSharding(mesh, spec))
rng = np.random.default_rng(0)
adv = rng.normal(size=24)
om, nm = rng.normal(size=(24, 2)), rng.normal(size=(24, 2))
os_, ns = rng.uniform(0.5, 1.5, size=(24, 2)), rng.uniform(0.5, 1.5, size=(24, 2))
f32 = lambda x: jnp.asarray(x, jnp.float32)
eta, theta = f32(0.7), f32([0.2, -0.1])


def total(eta, theta, a, om, os_, nm, ns, axis_name=None):
    loss_t, ext = vmpo.temperature_loss(a, eta, 0.1, 0.3, axis_name=axis_name)
    log_probs = -jnp.sum(jnp.square(om - theta), axis=-1)
    loss_p, _ = vmpo.weighted_log_likelihood_loss(ext.weights, log_probs, axis_name=axis_name)
    loss_k, ext_k = vmpo.gaussian_kl_constraint(nm + theta, ns, om, os_, LP(f32(1.0), 0.01, False),
                                                LP(f32(2.0), 0.01, False), axis_name=axis_name)
    return loss_t + loss_p + loss_k, (ext.threshold, ext.kl_psi, ext_k.mean.kl, ext.weights)


args = (f32(adv), f32(om), f32(os_), f32(nm), f32(ns))
ref, ref_aux = total(eta, theta, *args)
ref_grads = jax.grad(lambda e, t: total(e, t, *args)[0], argnums=(0, 1))(eta, theta)


def device(eta, theta, *xs):
    loss, aux = total(eta, theta, *xs, axis_name="d")
    grads = jax.grad(lambda e, t: total(e, t, *xs, axis_name="d")[0], argnums=(0, 1))(eta, theta)
    return loss, aux, grads


# out_specs P() for the loss, scalar extras and gradients: with shard_map's default
# replication check this only traces if they are typed as replicated.
fn = jax.jit(shard_map(device, mesh=mesh, in_specs=(P(), P()) + (P("d"),) * 5,
                       out_specs=(P(), (P(), P(), P(), P("d")), (P(), P()))))
loss, aux, grads = fn(eta, theta, *(put(x, P("d")) for x in (adv, om, os_, nm, ns)))
np.testing.assert_allclose(loss, ref, rtol=1e-5)
for got, want in zip(aux, ref_aux):
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-7)
for got, want in zip(grads, ref_grads):
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-6)
print("ok")
"""


def test_shard_map_on_four_host_devices():
    """Real shard_map on 4 forced CPU devices, in a fresh process (the flag must be set
    before JAX initialises): values and gradients equal the unsharded ones."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4",
               JAX_PLATFORMS="cpu")
    result = subprocess.run([sys.executable, "-c", _SHARD_MAP_SCRIPT], env=env,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout.strip().endswith("ok")
