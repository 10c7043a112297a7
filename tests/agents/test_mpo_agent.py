"""MPO trainer: one-program chunks, no recompilation, bad config, learning on a builtin task."""


import jax
import numpy as np
import pytest

from mpo_jax.agents.mpo import MPOConfig, make_trainer
from mpo_jax.envs import make_env

TINY = dict(
    policy_hidden_sizes=(32, 32),
    critic_hidden_sizes=(32, 32),
    num_samples=8,
    batch_sequences=8,
    sequence_length=4,
    unroll_length=2,
    sgd_steps_per_iteration=2,
    iterations_per_chunk=3,
    replay_capacity=1024,
    min_replay_size=64,
)


def _trainer(config, task="builtin:point_mass", num_envs=4):
    return make_trainer(config, make_env(task, num_envs), make_env(task, 2))


def test_chunk_advances_counters_and_second_chunk_does_not_recompile(compile_count):
    config = MPOConfig(**TINY)
    trainer = _trainer(config)
    state = trainer.init(jax.random.PRNGKey(0))
    start_steps = int(state.env_steps)
    assert start_steps == config.prefill_steps(4) * 4
    assert int(state.replay.filled) == config.prefill_steps(4)

    state, m1 = trainer.train_chunk(state)
    first = compile_count()
    state, m2 = trainer.train_chunk(state)
    second = compile_count()
    assert first >= 1
    assert second == first, "second chunk recompiled"
    assert trainer.train_chunk._cache_size() == 1
    per_chunk = config.iterations_per_chunk * config.unroll_length * 4
    assert trainer.env_steps_per_chunk == per_chunk
    assert int(state.env_steps) == start_steps + 2 * per_chunk
    assert int(state.sgd_steps) == 2 * config.iterations_per_chunk * config.sgd_steps_per_iteration
    for key in ("loss/critic", "loss/temperature", "dual/temperature", "dual/alpha_mean",
                "dual/alpha_std", "kl/q_pi", "kl/mean", "kl/std", "train/episode_return"):
        assert key in m2 and np.isfinite(float(m2[key])), key


def test_duals_move_towards_their_constraints():
    # With KL(q||pi) far below epsilon at eta=10, the temperature dual must shrink;
    # with the M-step KL far below its bound, alpha must shrink too.
    config = MPOConfig(**{**TINY, "iterations_per_chunk": 5, "init_temperature": 10.0})
    trainer = _trainer(config)
    state = trainer.init(jax.random.PRNGKey(1))
    state, m = trainer.train_chunk(state)
    assert float(m["dual/temperature"]) < 10.0
    assert float(m["dual/alpha_mean"]) < 10.0


def test_invalid_configs_fail_before_compilation():
    with pytest.raises(ValueError, match="epsilon"):
        MPOConfig(epsilon=-1.0)
    with pytest.raises(ValueError, match="min_replay_size"):
        MPOConfig(replay_capacity=100, min_replay_size=1000)
    with pytest.raises(ValueError, match="sequence_length"):
        _trainer(MPOConfig(**{**TINY, "replay_capacity": 8, "min_replay_size": 4, "sequence_length": 4}), num_envs=4)


def test_evaluate_runs_full_episodes_with_the_policy_mean():
    config = MPOConfig(**TINY)
    trainer = _trainer(config)
    state = trainer.init(jax.random.PRNGKey(0))
    out = trainer.evaluate(state, jax.random.PRNGKey(3))
    assert float(out["eval/length_mean"]) == trainer.spec.episode_length
    again = trainer.evaluate(state, jax.random.PRNGKey(3))
    assert float(out["eval/return_mean"]) == float(again["eval/return_mean"])


def _learning_config(**overrides):
    # Small networks and a high update-to-data ratio (8 SGD steps of 128 samples per
    # 16 env steps) so that CPU learning takes seconds.
    base = dict(
        policy_hidden_sizes=(64, 64),
        critic_hidden_sizes=(128, 128),
        num_samples=16,
        batch_sequences=32,
        sequence_length=4,
        unroll_length=4,
        sgd_steps_per_iteration=8,
        iterations_per_chunk=50,
        replay_capacity=100_000,
        min_replay_size=2_000,
        epsilon_mean=0.01,
        epsilon_std=1e-4,
        critic_learning_rate=1e-3,
        policy_learning_rate=1e-3,
        target_update_period=0,
        target_update_tau=0.01,
    )
    return MPOConfig(**{**base, **overrides})


@pytest.mark.slow
def test_mpo_learns_point_mass(train_until):
    # Known answers (tests/envs/test_builtin_tasks.py): uniform random 20 +- 16,
    # the hand-tuned linear controller 87 over 100 steps.
    trainer = _trainer(_learning_config(), task="builtin:point_mass", num_envs=16)
    before, returns, steps = train_until(trainer, 80.0, max_chunks=20)
    print("point_mass eval returns", before, returns, "env steps", steps)
    assert returns[-1] > 80.0, (before, returns)


@pytest.mark.slow
def test_mpo_learns_pendulum_swingup(train_until):
    # Known answers: uniform random 2.8, the energy-pumping + PD hand controller 147.
    # Spinning the pendulum round is a local optimum worth ~85-95; passing 140 means
    # MPO learned to swing up and balance (it reaches ~152 at ~50k env steps here).
    trainer = _trainer(_learning_config(), task="builtin:pendulum", num_envs=16)
    before, returns, steps = train_until(trainer, 140.0, max_chunks=30)
    print("pendulum eval returns", before, returns, "env steps", steps)
    assert returns[-1] > 140.0, (before, returns)


def test_vmap_over_seeds_matches_separate_runs():
    # Many agents in one program (the sweep launcher's plan): vmapping init and
    # train_chunk over seeds gives each seed's own run.
    config = MPOConfig(**TINY)
    trainer = _trainer(config)
    keys = jax.random.split(jax.random.PRNGKey(7), 2)
    batched = jax.vmap(trainer.init)(keys)
    batched, metrics = jax.jit(jax.vmap(trainer.train_chunk))(batched)
    for i in range(2):
        single, m = trainer.train_chunk(trainer.init(keys[i]))
        np.testing.assert_allclose(metrics["loss/critic"][i], m["loss/critic"], rtol=2e-3, atol=1e-5)
        leaves_b = jax.tree.leaves(jax.tree.map(lambda x: x[i], batched.params))
        for a, b in zip(leaves_b, jax.tree.leaves(single.params)):
            np.testing.assert_allclose(a, b, rtol=2e-3, atol=2e-5)


def test_a_step_budget_the_replay_prefill_uses_up_is_refused(tmp_path):
    from mpo_jax.cli.driver import prepare_new_run
    from mpo_jax.cli.errors import UsageError

    trainer = _trainer(MPOConfig(**TINY))
    state = trainer.init(jax.random.PRNGKey(0))
    assert trainer.init_env_steps == int(state.env_steps) > 0  # what the driver checks is what init collects
    out = tmp_path / "run"
    with pytest.raises(UsageError, match=r"total_env_steps=3000 leaves nothing to train: mpo collects 4000 env "
                                         r"steps \(min_replay_size=4000 .*allowed: total_env_steps > 4000"):
        prepare_new_run(algo="mpo", env="builtin:pendulum", steps=3000, num_envs=8, out=out, preset="cpu",
                        overrides=["min_replay_size=4000"])
    assert not out.exists()
    assert prepare_new_run(algo="mpo", env="builtin:pendulum", steps=4001, num_envs=8, out=out, preset="cpu",
                           overrides=["min_replay_size=4000"]).trainer.init_env_steps == 4000
