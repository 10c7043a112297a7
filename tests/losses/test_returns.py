"""Tests for mpo_jax.losses.returns against slow pure-python references."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpo_jax.losses import returns


def _episode_flags(rng, t, b):
    """Random termination and truncation flags, with both occurring mid-sequence."""
    terminated = rng.uniform(size=(t, b)) < 0.12
    truncated = (rng.uniform(size=(t, b)) < 0.12) & ~terminated
    # Make sure the interesting cases are present in the middle of column 0 and 1.
    terminated[3, 0], truncated[3, 0] = True, False
    terminated[6, 1], truncated[6, 1] = False, True
    discount = (~terminated).astype(np.float64)
    done = (terminated | truncated).astype(np.float64)
    return discount, done


def _random_sequences(seed=0, t=12, b=5):
    rng = np.random.default_rng(seed)
    r = rng.normal(size=(t, b))
    q = rng.normal(size=(t, b))
    v = rng.normal(size=(t, b))
    log_rhos = rng.normal(size=(t, b)) * 1.5
    discount, done = _episode_flags(rng, t, b)
    return r, discount, done, q, v, log_rhos


def _ref_retrace(r, discount, done, q, v, log_rhos, gamma, lam):
    """Textbook Retrace: G_t = Q_t + sum_s gamma^{s-t} (prod_{i=t+1}^s c_i) delta_s.

    delta_s = r_s + gamma d_s V(x'_s) - Q(x_s, a_s); the sum runs until the first
    step e >= t at which the episode ended (done), or the end of the sequence.
    """
    t_len, b_len = r.shape
    out = np.zeros_like(r)
    c = lam * np.minimum(1.0, np.exp(log_rhos))
    for b in range(b_len):
        for t in range(t_len):
            total = q[t, b]
            trace = 1.0
            for s in range(t, t_len):
                if s > t:
                    trace *= c[s, b]
                delta = r[s, b] + gamma * discount[s, b] * v[s, b] - q[s, b]
                total += gamma ** (s - t) * trace * delta
                if done[s, b]:
                    break
            out[t, b] = total
    return out


def _f32(*xs):
    return tuple(jnp.asarray(x, jnp.float32) for x in xs)


@pytest.mark.parametrize("gamma,lam", [(0.99, 1.0), (0.9, 0.95), (0.5, 0.7)])
def test_retrace_matches_textbook_reference(gamma, lam):
    args = _random_sequences()
    expected = _ref_retrace(*args, gamma, lam)
    got = returns.retrace_targets(*_f32(*args), gamma, lam)
    assert got.shape == args[0].shape
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("t_len,unroll", [(8, None), (8, 1), (40, None), (40, True), (40, 4)])
def test_retrace_unrolled_and_looped_forms_match_reference(t_len, unroll):
    # T = 8 is unrolled by default and T = 40 (> MAX_FULL_UNROLL) looped; every form
    # must give the textbook targets.
    assert (t_len <= returns.MAX_FULL_UNROLL) == (t_len == 8)
    args = _random_sequences(seed=3, t=t_len, b=4)
    expected = _ref_retrace(*args, 0.95, 0.9)
    got = returns.retrace_targets(*_f32(*args), 0.95, 0.9, unroll=unroll)
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)


def test_retrace_lambda_zero_is_one_step_td():
    r, discount, done, q, v, log_rhos = _random_sequences(1)
    got = returns.retrace_targets(*_f32(r, discount, done, q, v, log_rhos), 0.97, 0.0)
    np.testing.assert_allclose(got, r + 0.97 * discount * v, rtol=1e-6, atol=1e-6)


def test_retrace_on_policy_is_monte_carlo_return_plus_bootstrap():
    rng = np.random.default_rng(2)
    t_len, b_len, gamma = 10, 3, 0.9
    r = rng.normal(size=(t_len, b_len))
    q = rng.normal(size=(t_len, b_len))
    # The expected next value equals the taken next action's value (e.g. one action).
    v = np.concatenate([q[1:], rng.normal(size=(1, b_len))], axis=0)
    zeros, ones = np.zeros_like(r), np.ones_like(r)
    got = returns.retrace_targets(*_f32(r, ones, zeros, q, v, zeros), gamma, 1.0)
    expected = np.zeros_like(r)
    for t in range(t_len):
        expected[t] = sum(gamma ** (s - t) * r[s] for s in range(t, t_len))
        expected[t] += gamma ** (t_len - t) * v[-1]
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)


def test_retrace_honours_truncation_and_termination():
    t_len = 6
    r = np.arange(1.0, t_len + 1.0)[:, None]
    q = np.zeros((t_len, 1))
    v = np.full((t_len, 1), 10.0)
    log_rhos = np.zeros((t_len, 1))
    gamma = 0.5
    # Truncation at step 1, termination at step 3.
    discount = np.ones((t_len, 1))
    discount[3] = 0.0
    done = np.zeros((t_len, 1))
    done[1] = done[3] = 1.0
    got = np.asarray(returns.retrace_targets(*_f32(r, discount, done, q, v, log_rhos), gamma))
    # Step 1 is a time-out: it bootstraps from its real last observation and does
    # not see the rewards of the next episode.
    assert got[1, 0] == pytest.approx(2.0 + gamma * 10.0)
    # Step 3 terminates: no bootstrap.
    assert got[3, 0] == pytest.approx(4.0)
    # Step 0 carries the trace up to the truncation only.
    assert got[0, 0] == pytest.approx(1.0 + gamma * 10.0 + gamma * (got[1, 0] - 0.0))
    # Changing anything after a boundary leaves the targets before it unchanged.
    r2 = r.copy()
    r2[2:] += 100.0
    got2 = np.asarray(returns.retrace_targets(*_f32(r2, discount, done, q, v, log_rhos), gamma))
    np.testing.assert_allclose(got2[:2], got[:2])


def test_retrace_large_log_rhos_and_no_gradient():
    r, discount, done, q, v, log_rhos = _f32(*_random_sequences(3))
    big = log_rhos * 1e3  # exp would overflow; min(1, rho) must not.
    got = returns.retrace_targets(r, discount, done, q, v, big, 0.99)
    assert np.all(np.isfinite(got))

    def f(q, v):
        return returns.retrace_targets(r, discount, done, q, v, log_rhos, 0.99).sum()

    for g in jax.grad(f, argnums=(0, 1))(q, v):
        np.testing.assert_array_equal(g, np.zeros_like(g))


@pytest.mark.parametrize("n", [1, 2, 3, 5, 20])
def test_n_step_matches_python_loop(n, n_step_reference):
    r, discount, done, _, v, _ = _random_sequences(4)
    expected = n_step_reference(r, discount, done, v, 0.95, n)
    got = returns.n_step_targets(*_f32(r, discount, done, v), 0.95, n)
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)


def test_n_step_special_cases():
    r, discount, done, q, v, log_rhos = _random_sequences(5)
    one = returns.n_step_targets(*_f32(r, discount, done, v), 0.9, 1)
    np.testing.assert_allclose(one, r + 0.9 * discount * v, rtol=1e-6, atol=1e-6)
    # With n covering the whole sequence, n-step equals on-policy Retrace whose
    # corrections vanish when v_tp1 = q_{t+1} inside episodes. Build such data.
    t_len = r.shape[0]
    q_next = np.concatenate([q[1:], q[:1]], axis=0)
    v_cons = np.where(done > 0, v, q_next)
    full = returns.n_step_targets(*_f32(r, discount, done, v_cons), 0.9, t_len)
    ret = returns.retrace_targets(*_f32(r, discount, done, q, v_cons, np.zeros_like(r)), 0.9)
    np.testing.assert_allclose(full, ret, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError):
        returns.n_step_targets(*_f32(r, discount, done, v), 0.9, 0)
    # numpy integers are ints too.
    np.testing.assert_array_equal(returns.n_step_targets(*_f32(r, discount, done, v), 0.9, np.int64(1)), one)


def test_shape_errors():
    r, discount, done, q, v, log_rhos = _f32(*_random_sequences(6))
    with pytest.raises(AssertionError):
        returns.retrace_targets(r, discount, done, q[:-1], v, log_rhos, 0.99)
    with pytest.raises(AssertionError):
        returns.retrace_targets(r[:, 0], discount[:, 0], done[:, 0], q[:, 0], v[:, 0],
                                log_rhos[:, 0], 0.99)
    with pytest.raises(AssertionError):
        returns.n_step_targets(r, discount, done, v[:, :2], 0.99, 3)


def test_jit_and_vmap():
    args = _f32(*_random_sequences(7))
    direct = returns.retrace_targets(*args, 0.99, 0.9)
    jitted = jax.jit(returns.retrace_targets)(*args, 0.99, 0.9)
    np.testing.assert_allclose(jitted, direct, rtol=1e-6, atol=1e-6)
    # vmap over the batch axis: each column as a [T, 1] problem.
    per_column = jax.jit(jax.vmap(lambda *xs: returns.retrace_targets(
        *(x[:, None] for x in xs), 0.99, 0.9)[:, 0], in_axes=1, out_axes=1))(*args)
    np.testing.assert_allclose(per_column, direct, rtol=1e-6, atol=1e-6)
    # vmap over traced hyper-parameters (a population of agents).
    gammas = jnp.array([0.9, 0.99])
    pop = jax.jit(jax.vmap(lambda g: returns.retrace_targets(*args, g, 0.9)))(gammas)
    np.testing.assert_allclose(pop[1], direct, rtol=1e-6, atol=1e-6)

    r, discount, done, _, v, _ = args
    n_direct = returns.n_step_targets(r, discount, done, v, 0.99, 3)
    n_jit = jax.jit(returns.n_step_targets, static_argnames="n")(r, discount, done, v, 0.99, n=3)
    np.testing.assert_allclose(n_jit, n_direct, rtol=1e-6, atol=1e-6)
    n_vmap = jax.jit(jax.vmap(lambda g: returns.n_step_targets(r, discount, done, v, g, 3)))(gammas)
    np.testing.assert_allclose(n_vmap[1], n_direct, rtol=1e-6, atol=1e-6)


def _gae_loop(r, d, done, v, v_tp1, gamma, lam):
    t_len, e_len = r.shape
    adv = np.zeros_like(r)
    for e in range(e_len):
        running = 0.0
        for t in reversed(range(t_len)):
            delta = r[t, e] + gamma * d[t, e] * v_tp1[t, e] - v[t, e]
            if t == t_len - 1 or done[t, e]:
                running = delta
            else:
                running = delta + gamma * lam * running
            adv[t, e] = running
    return adv


def test_gae_matches_python_loop_with_termination_and_truncation():
    rng = np.random.default_rng(0)
    t_len, e_len = 9, 3
    r, v, v_tp1 = (rng.normal(size=(t_len, e_len)).astype(np.float32) for _ in range(3))
    d = np.ones((t_len, e_len), np.float32)
    done = np.zeros((t_len, e_len), np.float32)
    d[3, 0] = 0.0; done[3, 0] = 1.0  # termination: no bootstrap, trace cut
    done[5, 1] = 1.0  # truncation: bootstrap from v_tp1, trace cut
    d[1, 2] = 0.0; done[1, 2] = 1.0; done[6, 2] = 1.0
    got = returns.gae_advantages(r, d, done, v, v_tp1, 0.99, 0.95)
    np.testing.assert_allclose(got, _gae_loop(r, d, done, v, v_tp1, 0.99, 0.95), rtol=1e-5, atol=1e-5)
    # lambda = 0 is the one-step TD error; lambda = 1, gamma = 1 without ends is return-to-go minus v.
    np.testing.assert_allclose(returns.gae_advantages(r, d, done, v, v_tp1, 0.99, 0.0),
                               r + 0.99 * d * v_tp1 - v, rtol=1e-5, atol=1e-6)
    ones, zeros = np.ones_like(r), np.zeros_like(r)
    v_next = np.concatenate([v[1:], zeros[:1]])  # consistent values telescope; the last step ends in 0
    mc = returns.gae_advantages(r, ones, zeros, v, v_next, 1.0, 1.0)
    np.testing.assert_allclose(mc, np.cumsum(r[::-1], axis=0)[::-1] - v, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("n", [1, 3, 20])
def test_n_step_windows_parts_match_python_loop(n):
    """reward_sum, bootstrap = gamma^m d_k and the last row k of each window, from a loop."""
    r, discount, done, _, _, _ = _random_sequences(6)
    gamma = 0.9
    t_len, b_len = r.shape
    want_sum, want_boot, want_last = (np.zeros_like(r) for _ in range(3))
    for b in range(b_len):
        for t in range(t_len):
            for i in range(n):
                s = t + i
                want_sum[t, b] += gamma ** i * r[s, b]
                if done[s, b] or i == n - 1 or s == t_len - 1:
                    want_boot[t, b] = gamma ** (i + 1) * discount[s, b]
                    want_last[t, b] = s
                    break
    got_sum, got_boot, got_last = returns.n_step_windows(*_f32(r, discount, done), gamma, n)
    np.testing.assert_allclose(got_sum, want_sum, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(got_boot, want_boot, rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(got_last, want_last.astype(np.int32))
