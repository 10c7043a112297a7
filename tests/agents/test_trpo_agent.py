"""TRPO / NPG trainers: one program per chunk, trust region in training, learning on builtin tasks, CLI."""

import json

import jax
import numpy as np
import pytest

from mpo_jax.agents import registry
from mpo_jax.agents.trpo import TRPOConfig, make_trainer
from mpo_jax.envs import make_env

TINY = dict(policy_hidden_sizes=(16,), value_hidden_sizes=(16,), unroll_length=8, iterations_per_chunk=2,
            value_epochs=2, value_minibatches=2)


def _trainer(config, task="builtin:point_mass", num_envs=8):
    return make_trainer(config, make_env(task, num_envs), make_env(task, 4))


@pytest.mark.parametrize("task", ["builtin:point_mass", "builtin:cartpole"])
def test_chunks_advance_counters_without_recompiling(task, compile_count):
    trainer = _trainer(TRPOConfig(**TINY), task)
    state = trainer.init(jax.random.PRNGKey(0))
    state, _ = trainer.train_chunk(state)
    first = compile_count()
    state, metrics = trainer.train_chunk(state)
    second = compile_count()
    assert first >= 1 and second == first
    assert int(state.env_steps) == 2 * trainer.env_steps_per_chunk == 2 * 2 * 8 * 8
    assert int(state.iteration) == 4
    for key in ("trpo/kl", "trpo/surrogate_gain", "trpo/line_search_fraction", "trpo/cg_residual",
                "loss/value", "train/episode_return"):
        assert np.isfinite(float(metrics[key])), key
    assert float(metrics["trpo/kl"]) <= TRPOConfig().max_kl * 1.001


def test_surrogate_ratio_is_against_the_stored_behaviour_log_probs():
    """The rollout stores log mu(a|x) under the statistics in force when acting, and the
    surrogate's ratio pi/mu uses it: shifting the stored log-probs by c scales the ratio,
    hence the surrogate gain, by exp(-c), while the natural step (normalised to the KL
    bound) and so the new parameters stay the same."""
    import jax.numpy as jnp

    from mpo_jax.running_stats import normalize

    trainer = _trainer(TRPOConfig(**TINY))
    internals = trainer.internals
    state = trainer.init(jax.random.PRNGKey(0))
    env_state, data, _ = internals["rollout"](state, jax.random.PRNGKey(1))
    # Stored log-probs: the policy under the statistics of each step (recomputed step by step).
    stats_before = state.env_state.obs_stats
    out = internals["policy_apply"](state.policy_params, normalize(stats_before, data.obs[0]))
    np.testing.assert_allclose(data.aux[0], internals["log_prob"](out, data.action[0]), rtol=1e-5, atol=1e-5)

    flat = lambda x: x.reshape((-1,) + x.shape[2:])
    obs = flat(normalize(env_state.obs_stats, data.obs))
    action, behaviour = flat(data.action), flat(data.aux)
    adv = jax.random.normal(jax.random.PRNGKey(2), behaviour.shape)
    p0, m0 = internals["policy_step"](state.policy_params, obs, action, behaviour, adv)
    c = 0.7
    p1, m1 = internals["policy_step"](state.policy_params, obs, action, behaviour + c, adv)
    assert float(m0["trpo/surrogate_gain"]) > 0
    np.testing.assert_allclose(m1["trpo/surrogate_gain"], np.exp(-c) * m0["trpo/surrogate_gain"], rtol=1e-3)
    for a, b in zip(jax.tree.leaves(p0), jax.tree.leaves(p1)):
        np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-5)
    assert not all(np.allclose(a, b) for a, b in zip(jax.tree.leaves(p0), jax.tree.leaves(state.policy_params)))


def test_npg_module_is_trpo_without_line_search():
    npg = registry.get_algorithm("npg")
    trpo = registry.get_algorithm("trpo")
    assert npg.config_cls().line_search is False and trpo.config_cls().line_search is True
    with pytest.raises(ValueError, match=r"line_search=True is invalid; allowed: False \(npg is TRPO without"):
        npg.config_cls(line_search=True).check_new_run()  # would be TRPO under npg's name
    from mpo_jax.configs import config_from_saved_dict

    saved = config_from_saved_dict(npg.config_cls, {"line_search": True})  # an NPG run saved before: still loads
    assert saved.line_search is True
    assert "cpu" in npg.presets and "cpu" in trpo.presets
    trainer = npg.make_trainer(npg.config_cls(**TINY), make_env("builtin:cartpole", 8), make_env("builtin:cartpole", 4))
    state, metrics = trainer.train_chunk(trainer.init(jax.random.PRNGKey(0)))
    assert float(metrics["trpo/line_search_fraction"]) == 1.0  # always the full step
    assert np.isfinite(float(metrics["trpo/kl"]))


def test_bad_config_fails_before_compilation():
    with pytest.raises(ValueError, match="value_minibatches"):
        _trainer(TRPOConfig(**{**TINY, "value_minibatches": 3}), num_envs=8)
    with pytest.raises(ValueError, match="backtrack_ratio"):
        TRPOConfig(backtrack_ratio=1.0)
    with pytest.raises(ValueError, match="max_kl"):
        TRPOConfig(max_kl=0.0)


def test_cli_train_trpo_end_to_end(tmp_path):
    from mpo_jax.cli.main import main

    out = tmp_path / "run"
    overrides = ["unroll_length=8", "iterations_per_chunk=2", "policy_hidden_sizes=[16]",
                 "value_hidden_sizes=[16]", "log_every_env_steps=128", "eval_every_env_steps=256",
                 "checkpoint_every_env_steps=256", "eval_num_envs=2"]
    rc = main(["train", "--algo", "trpo", "--env", "builtin:cartpole", "--steps", "256", "--num-envs", "8",
               "--out", str(out), "--no-progress", "--set", *overrides])
    assert rc == 0
    records = [json.loads(l) for l in (out / "metrics.jsonl").read_text().splitlines() if l.strip()]
    assert records and records[-1]["env_steps"] == 256
    assert any("trpo/kl" in r for r in records) and any("eval/return_mean" in r for r in records)
    # Resume from the checkpoint at 256 and continue to 512 (value optimiser state included).
    assert main(["train", "--resume", str(out), "--steps", "512", "--no-progress"]) == 0
    records = [json.loads(l) for l in (out / "metrics.jsonl").read_text().splitlines() if l.strip()]
    assert records[-1]["env_steps"] == 512


def _learn(learn_seeds, task, threshold, max_chunks, algo_overrides=None, num_envs=16):
    config = TRPOConfig(**{"unroll_length": 64, "iterations_per_chunk": 5, **(algo_overrides or {})})
    curves = learn_seeds(_trainer(config, task, num_envs=num_envs), threshold, max_chunks)
    assert np.median(curves.before) < threshold, curves  # the untrained policies do not pass already
    return curves


@pytest.mark.slow
def test_trpo_learns_cartpole_discrete(learn_seeds):
    # Discrete cart-pole with terminations: random ~22, time limit 500. Measured with these
    # defaults, seeds 0-5: first eval above 400 at chunk 16, 2, 12, 3, 12, 2 (jax 0.10.2) and
    # 12, 2, 6, 3, 11, 2 (jax 0.10.1). Until then the cart drifts off the track at 150-200 steps
    # while the value function catches up with the returns (TRPOConfig.value_minibatches).
    curves = _learn(learn_seeds, "builtin:cartpole", 400.0, max_chunks=25)
    assert curves.median_best > 400.0, curves


@pytest.mark.slow
def test_trpo_learns_point_mass_continuous(learn_seeds):
    # Known answers: random 20, hand-tuned linear controller 87. Measured, seeds 0-5: first eval
    # above 80 at chunk 8-13 (jax 0.10.2) and 8-14 (0.10.1), 88-90 from chunk ~17 on.
    curves = _learn(learn_seeds, "builtin:point_mass", 80.0, max_chunks=22)
    assert curves.median_best > 80.0, curves
