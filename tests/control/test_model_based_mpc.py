"""iLQR-MPC on a learned model of the builtin pendulum swings it up after data aggregation,
at a cost close to MPC on the exact model; bad configs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpo_jax.control import dynamics_model as dm
from mpo_jax.control import model_based_mpc as mb
from mpo_jax.control import mpc, tasks


def test_learned_model_mpc_swings_up_the_pendulum_after_aggregation():
    problem = tasks.pendulum_swingup(horizon=40)
    config = mb.ModelBasedMPCConfig(rounds=3, random_rollouts=16, random_steps=100, starts=4, steps=120,
                                    model=dm.ModelConfig(epochs=60, angle_dims=(0,)))
    rounds = mb.run(jax.random.PRNGKey(0), problem, config)
    assert [r.transitions for r in rounds] == [1600, 2080, 2560]  # 4 x 120 visited rows join each round
    first, last = rounds[0].closed_loop, rounds[-1].closed_loop
    # Random controls from hanging down never reach the top: the first model, fitted on
    # them alone, does not swing it up (measured: costs 236-412, 3 of 4 starts down).
    assert np.mean(np.asarray(first.cost)) > 200, first.cost
    # After aggregating the visited states twice every start ends balanced.
    assert np.all(np.cos(np.asarray(last.xs[:, -10:, 0])) > 0.99), last.xs[:, -10:, 0]
    assert rounds[-1].model_error < 0.02 < rounds[0].model_error  # measured 0.004 and 0.16
    # Against MPC planning on the exact model from the same starts (measured: mean 129
    # against 124; per start at most 1.33x, where the exact planner found a cheaper
    # swing-up from one start).
    us_init = 0.1 * jax.random.normal(jax.random.PRNGKey(5), (4, 40, 1))
    exact = jax.jit(jax.vmap(mpc.make_closed_loop(problem, mpc.make_ilqr_mpc(problem, config.mpc), 120)))(
        last.xs[:, 0], us_init, jax.random.split(jax.random.PRNGKey(0), 4))
    assert float(jnp.mean(last.cost)) < 1.15 * float(jnp.mean(exact.cost)), (last.cost, exact.cost)
    assert np.all(np.asarray(last.cost) < 1.5 * np.asarray(exact.cost)), (last.cost, exact.cost)


@pytest.mark.parametrize("make, message", [
    (lambda: mb.ModelBasedMPCConfig(rounds=0), r"ModelBasedMPCConfig.rounds=0 is invalid; allowed: an integer >= 1"),
    (lambda: mb.ModelBasedMPCConfig(steps=2.0), r"ModelBasedMPCConfig.steps=2.0 is invalid"),
    (lambda: mb.ModelBasedMPCConfig(random_control_std=-1.0), r"random_control_std=-1.0 is invalid"),
    (lambda: mb.ModelBasedMPCConfig(mpc=mpc.MPPIConfig()), r"ModelBasedMPCConfig.mpc must be an MPCConfig"),
    (lambda: mb.ModelBasedMPCConfig(model={}), r"ModelBasedMPCConfig.model must be a ModelConfig, got dict"),
    (lambda: mb.run(jax.random.PRNGKey(0), tasks.point_mass(), {}), r"config must be a ModelBasedMPCConfig"),
])
def test_bad_configs_raise(make, message):
    with pytest.raises(ValueError, match=message):
        make()
