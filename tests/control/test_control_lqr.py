"""LQR backward pass against closed forms (scipy Riccati, a brute-force QP)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from mpo_jax.control import lqr


def _random_stable_system(rng, X, U):
    A = rng.normal(size=(X, X))
    A = 0.9 * A / np.max(np.abs(np.linalg.eigvals(A)))
    B = rng.normal(size=(X, U))
    M = rng.normal(size=(X, X))
    Q = M @ M.T + 0.5 * np.eye(X)
    N = rng.normal(size=(U, U))
    R = N @ N.T + 0.5 * np.eye(U)
    return A, B, Q, R


def test_first_gain_matches_discrete_riccati():
    rng = np.random.default_rng(0)
    X, U, T = 4, 2, 200
    A, B, Q, R = _random_stable_system(rng, X, U)
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    K_ref = -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)

    F = jnp.tile(jnp.asarray(np.concatenate([A, B], 1), jnp.float32), (T, 1, 1))
    C = jnp.tile(jnp.asarray(scipy.linalg.block_diag(Q, R), jnp.float32), (T, 1, 1))
    sol = jax.jit(lqr.lqr_backward_pass)(F, jnp.zeros((T, X)), C, jnp.zeros((T, X + U)))
    assert bool(sol.success)
    np.testing.assert_allclose(sol.K[0], K_ref, rtol=1e-3, atol=1e-4)
    np.testing.assert_allclose(sol.V[0], P, rtol=1e-3, atol=1e-3)
    assert sol.K.shape == (T, U, X) and sol.V.shape == (T + 1, X, X) and sol.Q_uu.shape == (T, U, U)


def test_matches_brute_force_quadratic_program():
    # With offsets and linear cost terms, the LQR controller's open-loop actions
    # from x0 minimise the total cost written as a function of the actions only.
    rng = np.random.default_rng(1)
    X, U, T = 3, 2, 4
    Z = X + U
    F = jnp.asarray(rng.normal(size=(T, X, Z)) * 0.5, jnp.float32)
    f = jnp.asarray(rng.normal(size=(T, X)), jnp.float32)
    M = rng.normal(size=(T, Z, Z))
    C = jnp.asarray(M @ np.swapaxes(M, 1, 2) + np.eye(Z), jnp.float32)
    c = jnp.asarray(rng.normal(size=(T, Z)), jnp.float32)
    Vf = jnp.eye(X) * 2.0
    vf = jnp.asarray(rng.normal(size=(X,)), jnp.float32)
    x0 = jnp.asarray(rng.normal(size=(X,)), jnp.float32)

    def total_cost(us):
        x, total = x0, 0.0
        for t in range(T):
            z = jnp.concatenate([x, us[t]])
            total += 0.5 * z @ C[t] @ z + c[t] @ z
            x = F[t] @ z + f[t]
        return total + 0.5 * x @ Vf @ x + vf @ x

    u0 = jnp.zeros((T, U))
    total_cost = jax.jit(total_cost)
    g = jax.grad(total_cost)(u0).reshape(-1)
    H = jax.hessian(total_cost)(u0).reshape(T * U, T * U)
    u_star = -jnp.linalg.solve(H, g).reshape(T, U)

    sol = lqr.lqr_backward_pass(F, f, C, c, Vf, vf)
    _, us = lqr.rollout_linear(sol.K, sol.k, F, f, x0)
    np.testing.assert_allclose(us, u_star, rtol=1e-3, atol=1e-3)
    # Value function gives the optimal cost: 1/2 x0^T V0 x0 + v0^T x0 + const.
    assert float(total_cost(us)) <= float(total_cost(u_star)) + 1e-3


def test_non_positive_definite_raises_flag_and_mu():
    X, U, T = 2, 1, 5
    A, B = np.eye(X), np.ones((X, U))
    F = jnp.tile(jnp.asarray(np.concatenate([A, B], 1), jnp.float32), (T, 1, 1))
    C = jnp.tile(jnp.diag(jnp.array([1.0, 1.0, -3.0])), (T, 1, 1))  # concave in u
    zeros = (jnp.zeros((T, X)), jnp.zeros((T, X + U)))
    plain = lqr.lqr_backward_pass(F, zeros[0], C, zeros[1], mu=0.0)
    assert not bool(plain.success)

    sol, _ = jax.jit(lqr.solve_lqr)(F, zeros[0], C, zeros[1], mu=0.0)
    assert bool(sol.success)
    assert float(sol.mu) > 3.0  # Q_uu = -3 at the last step needs mu > 3
    assert np.all(np.linalg.eigvalsh(np.asarray(sol.Q_uu)) + float(sol.mu) > 0)
    assert np.all(np.isfinite(sol.K))
    # A hopeless case (mu capped below what is needed) reports failure.
    bad, after = lqr.solve_lqr(
        F, zeros[0], C * 1e6, zeros[1], schedule=lqr.RegularisationSchedule(mu_max=1e3)
    )
    assert not bool(bad.success)
    assert float(after.mu) >= 1e3


def _reference_schedule(mu, delta, steps, factor=2.0, mu_min=1e-6):
    """Tassa et al. (2012) Sec. II-F, step by step: +1 raises mu, -1 lowers it."""
    out = []
    for direction in steps:
        if direction > 0:
            delta = max(factor, delta * factor)
            mu = max(mu_min, mu * delta)
        else:
            delta = min(1.0 / factor, delta / factor)
            mu = mu * delta if mu * delta > mu_min else 0.0
        out.append((mu, delta))
    return out


def test_schedule_compounds_over_runs_and_restarts_on_a_change_of_direction():
    schedule = lqr.RegularisationSchedule()
    steps = [1, 1, 1, 1, -1, -1, -1, 1, 1, -1] + [-1] * 8
    mu, delta, got = 0.0, 1.0, []
    for direction in steps:
        change = lqr.increase_mu if direction > 0 else lqr.decrease_mu
        mu, delta = (float(v) for v in change(jnp.float32(mu), jnp.float32(delta), schedule))
        got.append((mu, delta))
    ref = _reference_schedule(0.0, 1.0, steps)
    np.testing.assert_allclose(got, ref, rtol=1e-6)
    # Four raises from 0: 1e-6 * 4 * 8 * 16; a run of decreases reaches exactly 0.
    assert got[3][0] == pytest.approx(1e-6 * 4 * 8 * 16, rel=1e-6) and got[-1][0] == 0.0


def test_solve_lqr_raises_mu_on_the_compounding_schedule_to_the_first_workable_value():
    X, U, T = 2, 1, 5
    F = jnp.tile(jnp.asarray(np.concatenate([np.eye(X), np.ones((X, U))], 1), jnp.float32), (T, 1, 1))
    C = jnp.tile(jnp.diag(jnp.array([1.0, 1.0, -3.0])), (T, 1, 1))  # Q_uu = -3 at the last step
    zeros = (jnp.zeros((T, X)), jnp.zeros((T, X + U)))
    sol, reg = lqr.solve_lqr(F, zeros[0], C, zeros[1], mu=0.0)
    tried = [0.0] + [m for m, _ in _reference_schedule(0.0, 1.0, [1] * 12)]
    works = [bool(lqr.lqr_backward_pass(F, zeros[0], C, zeros[1], mu=m).success) for m in tried]
    first = works.index(True)
    assert bool(sol.success) and bool(reg.raised) and first > 0
    assert float(sol.mu) == pytest.approx(tried[first], rel=1e-6) and float(reg.mu) == float(sol.mu)
    assert float(reg.delta) == pytest.approx(_reference_schedule(0.0, 1.0, [1] * first)[-1][1])
    # Given a workable mu it keeps it (lowering is the caller's decision) and says so.
    sol, reg = lqr.solve_lqr(F, zeros[0], C, zeros[1], mu=2 * tried[first], delta=0.5)
    assert float(sol.mu) == pytest.approx(2 * tried[first]) and not bool(reg.raised) and float(reg.delta) == 0.5


def test_smallest_mu_search_brackets_and_bisects_to_the_first_workable_mu():
    X, U, T = 2, 1, 5
    F = jnp.tile(jnp.asarray(np.concatenate([np.eye(X), np.ones((X, U))], 1), jnp.float32), (T, 1, 1))
    C = jnp.tile(jnp.diag(jnp.array([1.0, 1.0, -3.0])), (T, 1, 1))  # Q_uu = -3 at the last step
    zeros = (jnp.zeros((T, X)), jnp.zeros((T, X + U)))
    works = jax.jit(jax.vmap(lambda m: lqr.lqr_backward_pass(F, zeros[0], C, zeros[1], mu=m).success))
    # Reference: the first success on a fine log grid (0.01% steps) of the pass's own flag.
    grid = np.geomspace(1e-3, 1e3, 140_000).astype(np.float32)
    ok = np.asarray(works(jnp.asarray(grid)))
    assert not ok[0] and ok[-1] and np.all(ok[np.argmax(ok):])  # one threshold
    reference = float(grid[np.argmax(ok)])
    sol = jax.jit(lqr.solve_lqr_smallest_mu)(F, zeros[0], C, zeros[1])
    assert bool(sol.success)
    # The compounding search alone lands on 134 here; bisection gets within 2%.
    assert reference <= float(sol.mu) <= 1.02 * reference, (float(sol.mu), reference)
    # A problem that needs no regularisation keeps mu = 0 and the plain pass.
    C_ok = jnp.tile(jnp.eye(X + U)[None], (T, 1, 1))
    plain = lqr.lqr_backward_pass(F, zeros[0], C_ok, zeros[1], mu=0.0)
    sol = lqr.solve_lqr_smallest_mu(F, zeros[0], C_ok, zeros[1])
    assert float(sol.mu) == 0.0
    np.testing.assert_allclose(sol.K, plain.K)


def test_the_package_reaches_its_submodules_by_attribute():
    import subprocess
    import sys

    # A fresh interpreter, so no earlier test has imported the submodules already.
    code = ("import mpo_jax.control as c, sys; assert 'mpo_jax.control.kl_lqr' not in sys.modules; "
            "assert c.kl_lqr.__name__ == 'mpo_jax.control.kl_lqr' and callable(c.lqr.lqr_backward_pass)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    with pytest.raises(AttributeError, match="has no attribute 'nope'"):
        __import__("mpo_jax.control").control.nope
