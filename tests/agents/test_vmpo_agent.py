"""V-MPO trainer: one program per chunk, no recompilation, KL bound, learning on builtin tasks."""


import jax
import numpy as np
import pytest

from mpo_jax.agents.vmpo import VMPOConfig, make_trainer
from mpo_jax.envs import make_env

TINY = dict(
    policy_hidden_sizes=(32, 32),
    value_hidden_sizes=(32, 32),
    unroll_length=8,
    num_epochs=2,
    num_minibatches=2,
    iterations_per_chunk=3,
)


def _trainer(config, task="builtin:point_mass", num_envs=8):
    return make_trainer(config, make_env(task, num_envs), make_env(task, 4))


@pytest.mark.parametrize("task", ["builtin:point_mass", "builtin:catch"])
def test_chunks_advance_counters_without_recompiling(task, compile_count):
    config = VMPOConfig(**TINY)
    trainer = _trainer(config, task)
    state = trainer.init(jax.random.PRNGKey(0))
    state, _ = trainer.train_chunk(state)
    first = compile_count()
    state, metrics = trainer.train_chunk(state)
    second = compile_count()
    assert first >= 1 and second == first
    assert int(state.env_steps) == 2 * trainer.env_steps_per_chunk == 2 * 3 * 8 * 8
    assert int(state.sgd_steps) == 2 * 3 * 2 * 2
    for key in ("loss/value", "loss/temperature", "loss/policy", "dual/temperature", "vmpo/kl_psi"):
        assert np.isfinite(float(metrics[key])), key


@pytest.mark.parametrize("period", [4, 12, 5, 13])
def test_old_policy_is_refreshed_every_target_update_period_sgd_steps(period):
    """One chunk is 3 iterations x 2 epochs x 2 minibatches = 12 SGD steps. The old policy
    is the online one exactly when the last refresh fell on the last step (period 4, 12);
    with period 5 it is the step-10 copy (differs); with 13 it is still the initial one."""
    config = VMPOConfig(**{**TINY, "target_update_period": period})
    trainer = _trainer(config)
    state = trainer.init(jax.random.PRNGKey(0))
    leaves = lambda t: [np.array(x) for x in jax.tree.leaves(t)]  # copies: train_chunk donates the state
    initial = leaves(state.target_params)
    state, _ = trainer.train_chunk(state)
    assert int(state.sgd_steps) == 12
    same_as_online = all(np.array_equal(a, b) for a, b in zip(leaves(state.target_params), leaves(state.params)))
    same_as_initial = all(np.array_equal(a, b) for a, b in zip(leaves(state.target_params), initial))
    assert same_as_online == (12 % period == 0)
    assert same_as_initial == (period > 12)


def test_shared_torso_and_popart_run():
    config = VMPOConfig(**TINY, shared_torso=True, popart=True)
    trainer = _trainer(config)
    state = trainer.init(jax.random.PRNGKey(0))
    assert "torso" in state.params["params"] and "policy_torso" not in state.params["params"]
    state, metrics = trainer.train_chunk(state)
    assert np.isfinite(float(metrics["loss/value"]))
    assert float(state.popart.mean) != 0.0  # statistics moved toward the targets


def test_popart_update_preserves_denormalised_values():
    # After the statistics move, the rescaled head must give the same unnormalised value.
    import jax.numpy as jnp

    from mpo_jax.agents.vmpo.networks import VMPONet
    from mpo_jax.agents.vmpo.popart import PopArtStats, popart_update

    net = VMPONet(False, 2, (16,), (16,), False, "elu", 0.5, 1e-3)
    obs = jax.random.normal(jax.random.PRNGKey(0), (32, 4))
    params = net.init(jax.random.PRNGKey(1), obs)
    old = PopArtStats(jnp.asarray(1.0), jnp.asarray(5.0), jnp.asarray(7, jnp.int32))
    targets = 50.0 + 10.0 * jax.random.normal(jax.random.PRNGKey(2), (256,))
    moved, new = popart_update(params, old, targets, 0.5)
    # Closed form of the statistics: an exponential average with rate 0.5 (> 1 / 8).
    np.testing.assert_allclose(new.mean, 0.5 * 1.0 + 0.5 * float(jnp.mean(targets)), rtol=1e-6)
    # The variance of the same mixture: prior (mean 1, variance 5) and the batch, half each.
    t64 = np.asarray(targets, np.float64)
    mixture_second_moment = 0.5 * (5.0 + 1.0**2) + 0.5 * np.mean(t64**2)
    np.testing.assert_allclose(new.variance, mixture_second_moment - float(new.mean) ** 2, rtol=1e-5)
    v_old = net.apply(params, obs)[1] * old.std + old.mean
    v_new = net.apply(moved, obs)[1] * new.std + new.mean
    np.testing.assert_allclose(v_old, v_new, rtol=1e-4, atol=1e-4)
    assert not np.allclose(net.apply(params, obs)[1], net.apply(moved, obs)[1])


def test_popart_statistics_average_exactly_before_the_exponential_rate_takes_over():
    """Update t uses max(beta, 1 / t): the first updates give the running mean and second
    moment of all batches so far (numpy), whatever the prior; later ones the EMA."""
    import jax.numpy as jnp

    from mpo_jax.agents.vmpo.networks import VMPONet
    from mpo_jax.agents.vmpo.popart import PopArtStats, popart_update

    net = VMPONet(False, 2, (8,), (8,), False, "elu", 0.5, 1e-3)
    params = net.init(jax.random.PRNGKey(1), jnp.zeros((1, 4)))
    stats = PopArtStats(jnp.asarray(0.0), jnp.asarray(1.0), jnp.asarray(0, jnp.int32))
    rng = np.random.default_rng(0)
    batches = [100.0 + 10.0 * rng.normal(size=64) for _ in range(6)]
    beta = 0.25  # 1 / t > beta for t < 4
    for t, b in enumerate(batches[:3], start=1):
        params, stats = popart_update(params, stats, jnp.asarray(b, jnp.float32), beta)
        seen = np.concatenate(batches[:t])
        np.testing.assert_allclose(stats.mean, seen.mean(), rtol=1e-5)
        np.testing.assert_allclose(stats.std, seen.std(), rtol=1e-3)
    # Then the paper's exponential averages of the first and second moments (in float64).
    m, s2 = float(stats.mean), float(stats.variance) + float(stats.mean) ** 2
    for b in batches[3:]:
        params, stats = popart_update(params, stats, jnp.asarray(b, jnp.float32), beta)
        m, s2 = (1 - beta) * m + beta * b.mean(), (1 - beta) * s2 + beta * np.mean(b**2)
    np.testing.assert_allclose(stats.mean, m, rtol=1e-5)
    np.testing.assert_allclose(stats.std, np.sqrt(s2 - m**2), rtol=1e-4)
    assert int(stats.count) == 6


def test_popart_keeps_the_std_of_targets_far_from_zero():
    """Targets of mean 1e4 and std 5 in float32: the std must come out near 5 (with
    second_moment - mean**2 it fell to the 1e-2 floor, the normalised targets to ~+-500)."""
    import jax.numpy as jnp

    from mpo_jax.agents.vmpo.networks import VMPONet
    from mpo_jax.agents.vmpo.popart import PopArtStats, popart_update

    net = VMPONet(False, 2, (8,), (8,), False, "elu", 0.5, 1e-3)
    params = net.init(jax.random.PRNGKey(1), jnp.zeros((1, 4)))
    stats = PopArtStats(jnp.asarray(0.0), jnp.asarray(1.0), jnp.asarray(0, jnp.int32))
    update = jax.jit(lambda p, s, t: popart_update(p, s, t, 3e-2))
    rng = np.random.default_rng(0)
    for _ in range(200):
        batch = 1e4 + 5.0 * rng.normal(size=2048)
        params, stats = update(params, stats, jnp.asarray(batch, jnp.float32))
    assert stats.mean.dtype == jnp.float32
    np.testing.assert_allclose(stats.mean, 1e4, rtol=1e-4)
    np.testing.assert_allclose(stats.std, 5.0, rtol=0.05)


def test_bad_batch_split_fails_before_compilation():
    with pytest.raises(ValueError, match="num_minibatches"):
        _trainer(VMPOConfig(**{**TINY, "num_minibatches": 3}), num_envs=8)
    with pytest.raises(ValueError, match="n_step"):
        VMPOConfig(unroll_length=8, n_step=9)
    with pytest.raises(ValueError, match="top_fraction"):
        VMPOConfig(top_fraction=0.0)


def test_kl_to_old_policy_stays_near_its_bound():
    # With many SGD steps between old-policy refreshes, the M-step's Lagrangian keeps
    # the mean KL(pi_old || pi) of each constraint at the order of its epsilon.
    config = VMPOConfig(**{**TINY, "iterations_per_chunk": 20, "num_epochs": 4, "target_update_period": 64,
                           "learning_rate": 3e-3, "epsilon_alpha_mean": 0.01, "epsilon_alpha_std": 1e-3})
    trainer = _trainer(config)
    state = trainer.init(jax.random.PRNGKey(0))
    for _ in range(2):
        state, metrics = trainer.train_chunk(state)
    assert float(metrics["kl/mean"]) < 3 * config.epsilon_alpha_mean
    assert float(metrics["kl/std"]) < 3 * config.epsilon_alpha_std


def test_log_duals_hold_the_default_std_bound_that_softplus_duals_overshoot():
    # The default epsilon_alpha_std (5e-5) with the default init_alpha_std (5): alpha_std must
    # grow ~10x to hold the bound. Log-parametrised duals (the default) gain up to 1% a step
    # (ln 10 / 0.01 ~ 230 SGD steps); softplus ones climb ~0.01 per step and leave the std
    # constraint violated (640 SGD steps, seeds 0-2: last chunk 1.7-2.3x the bound vs 6-14x).
    ratio, alpha = {}, {}
    for parametrization in ("log", "softplus"):
        config = VMPOConfig(**{**TINY, "iterations_per_chunk": 20, "num_epochs": 4, "learning_rate": 1e-3,
                               "dual_parametrization": parametrization})
        trainer = _trainer(config)
        state = trainer.init(jax.random.PRNGKey(0))
        for _ in range(4):
            state, metrics = trainer.train_chunk(state)
        ratio[parametrization] = float(metrics["kl/std"]) / config.epsilon_alpha_std
        alpha[parametrization] = float(metrics["dual/alpha_std"])
    assert VMPOConfig().dual_parametrization == "log"
    assert ratio["log"] < 3.0 and ratio["softplus"] > 4.0, ratio
    assert alpha["log"] > 3 * alpha["softplus"], alpha


def _learn(learn_seeds, task, threshold, max_chunks, num_envs=32, **overrides):
    base = dict(policy_hidden_sizes=(64, 64), value_hidden_sizes=(64, 64), unroll_length=16,
                num_epochs=4, num_minibatches=4, iterations_per_chunk=20, learning_rate=1e-3)
    trainer = _trainer(VMPOConfig(**{**base, **overrides}), task, num_envs=num_envs)
    curves = learn_seeds(trainer, threshold, max_chunks)
    assert np.median(curves.before) < threshold, curves  # the untrained policies do not pass already
    return curves


@pytest.mark.slow
def test_vmpo_learns_catch_discrete(learn_seeds):
    # Known answers (tests/envs/test_discrete_tasks.py): random about -0.6, optimal +1.
    # Measured, seeds 0-5: every eval catches all 4 balls from the first chunk on (jax 0.10.2 and 0.10.1).
    curves = _learn(learn_seeds, "builtin:catch", 0.9, max_chunks=15)
    assert curves.median_best > 0.9, curves


@pytest.mark.slow
def test_vmpo_learns_point_mass_continuous(learn_seeds):
    # Known answers: random 20, hand-tuned linear controller 87. Measured, seeds 0-5: above 80 at
    # chunk 3-4 and 88-90 from chunk ~8 on (jax 0.10.2 and 0.10.1 alike, to +-1).
    curves = _learn(learn_seeds, "builtin:point_mass", 80.0, max_chunks=15)
    assert curves.median_best > 80.0, curves


@pytest.mark.slow
def test_vmpo_learns_cartpole_with_terminations(learn_seeds):
    # Discrete cart-pole: terminations end episodes early. Random ~22, time limit 500. Measured,
    # seeds 0-5: first eval above 450 at chunk 1, 1, 1, 2, 2, 3 under jax 0.10.2 and 0.10.1 alike.
    # An untrained argmax policy can balance (seed 1 scores 500 before training): the median
    # of three runs, two of which start at 10-50, is what says it learnt.
    curves = _learn(learn_seeds, "builtin:cartpole", 450.0, max_chunks=15)
    assert curves.median_best > 450.0, curves


def test_a_squashed_policy_needs_a_linear_mean_and_a_known_squash():
    with pytest.raises(ValueError, match="tanh_mean.*False with action_squash='tanh'"):
        VMPOConfig(action_squash="tanh")  # tanh_mean defaults to True
    with pytest.raises(ValueError, match="action_squash.*clip, tanh"):
        VMPOConfig(action_squash="sigmoid")
    assert VMPOConfig(action_squash="tanh", tanh_mean=False).action_squash == "tanh"
