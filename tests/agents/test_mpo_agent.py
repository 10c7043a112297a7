"""MPO trainer: one-program chunks, no recompilation, bad config, learning on a builtin task."""

import functools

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


@pytest.fixture(scope="module", autouse=True)
def compilation_cache(tmp_path_factory, persistent_xla_cache):
    """One persistent XLA cache for the module: tests that build a trainer of the same config
    (fresh closures, the same programs) compile each program once."""
    with persistent_xla_cache(tmp_path_factory.mktemp("xla_cache")):
        yield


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


@functools.partial(jax.jit, static_argnames="scale")
def _perturbed(tree, key, scale=0.3):
    leaves, treedef = jax.tree.flatten(tree)
    keys = jax.random.split(key, len(leaves))
    return jax.tree.unflatten(treedef, [x + scale * jax.random.normal(k, x.shape) for x, k in zip(leaves, keys)])


def test_learner_wiring_targets_ratios_and_e_step_use_the_right_networks():
    """The MPO step's inputs, checked at the agent level on a real replay batch:
    importance ratios from pi_old at x_t against the stored behaviour log-probs; Retrace
    targets from the target critic only, cut at episode ends (termination: reward only;
    any end: later steps do not reach back); the E-step on the target policy and critic."""
    import jax.numpy as jnp

    from mpo_jax import replay as replay_lib
    from mpo_jax.agents.mpo.train import Params
    from mpo_jax.distributions import gaussian_log_prob
    from mpo_jax.running_stats import normalize

    config = MPOConfig(**TINY)
    trainer = _trainer(config)
    losses = jax.jit(trainer.internals["losses"], static_argnames="with_targets")  # one program for every call
    policy_apply = trainer.internals["policy_apply"]
    state = trainer.init(jax.random.PRNGKey(0))
    state, _ = trainer.train_chunk(state)  # replay: uniform prefill rows and policy rows
    batch = replay_lib.sample_sequences(state.replay, jax.random.PRNGKey(1), 16, config.sequence_length)
    k = jax.random.PRNGKey(2)
    online = Params(_perturbed(state.params.policy, jax.random.PRNGKey(3)),
                    _perturbed(state.params.critic, jax.random.PRNGKey(4)))
    target = state.target_params
    stats = state.env_state.obs_stats

    def run(params=online, target_params=target, b=batch):
        _, metrics, out = losses(params, state.duals, target_params, b, stats, k, with_targets=True)
        return metrics, out

    metrics, out = run()
    mean, std = policy_apply(target.policy, normalize(stats, batch.obs))
    expected = gaussian_log_prob(batch.action, mean, std) - batch.behaviour_log_prob
    np.testing.assert_allclose(out["log_rhos"], expected, rtol=1e-5, atol=1e-5)
    assert float(jnp.std(out["log_rhos"])) > 0.05  # ratios really vary (prefill rows: log pi + D log 2)

    # Targets come from the target critic: the online critic does not move them, the target one does.
    other_online = Params(online.policy, _perturbed(online.critic, jax.random.PRNGKey(5)))
    np.testing.assert_array_equal(run(params=other_online)[1]["targets"], out["targets"])
    other_target = Params(target.policy, _perturbed(target.critic, jax.random.PRNGKey(6)))
    assert not np.allclose(run(target_params=other_target)[1]["targets"], out["targets"])

    # The E-step (temperature loss, KL(q || pi_old)) depends on the target networks only.
    m_online = run(params=Params(_perturbed(online.policy, jax.random.PRNGKey(7)), online.critic))[0]
    for key in ("loss/temperature", "kl/q_pi"):
        assert float(m_online[key]) == float(metrics[key]), key
    m_target = run(target_params=Params(_perturbed(target.policy, jax.random.PRNGKey(8)), target.critic))[0]
    assert float(m_target["kl/q_pi"]) != float(metrics["kl/q_pi"])

    # Episode ends. At t = 2 of every sequence: a termination makes the target the scaled reward;
    # after any end (termination or truncation) a change of the next reward does not reach back.
    t = 2
    assert t + 1 < config.sequence_length  # a later step inside the sequence
    set_t = lambda x, v: x.at[t].set(v)
    for discount in (0.0, 1.0):
        ended = batch._replace(done=set_t(batch.done, 1.0), discount=set_t(batch.discount, discount))
        base = run(b=ended)[1]["targets"]
        if discount == 0.0:
            np.testing.assert_allclose(base[t], config.reward_scale * ended.reward[t], rtol=1e-6)
        later = ended._replace(reward=ended.reward.at[t + 1].add(5.0))
        np.testing.assert_allclose(run(b=later)[1]["targets"][: t + 1], base[: t + 1], rtol=1e-6, atol=1e-6)
    # ... while without an end it does (the trace is not cut).
    open_ = batch._replace(done=jnp.zeros_like(batch.done), discount=jnp.ones_like(batch.discount))
    moved = open_._replace(reward=open_.reward.at[t + 1].add(5.0))
    assert np.all(np.asarray(run(b=moved)[1]["targets"][t]) != np.asarray(run(b=open_)[1]["targets"][t]))


@pytest.mark.parametrize("critic_type", ["scalar", "categorical"])
def test_n_step_critic_targets_match_a_python_loop(critic_type, n_step_reference):
    """critic_targets="n_step": the targets are the n-step returns of the sampled sequences
    bootstrapped from the same E_{pi_old} Q'(x'_k) as the one-step targets (recovered here
    from the n_step=1 run, whose targets are r + gamma d v). The categorical critic's targets
    are distributions; with a support wide enough that nothing is clipped their means are
    the same n-step returns."""
    from mpo_jax import replay as replay_lib

    extra = {"v_min": -1e4, "v_max": 1e4, "num_atoms": 101} if critic_type == "categorical" else {}
    base = {**TINY, "sequence_length": 6, "critic_type": critic_type, "critic_targets": "n_step",
            "reward_scale": 2.0, "discount": 0.9, **extra}

    def targets_for(n):
        config = MPOConfig(**{**base, "n_step": n})
        trainer = _trainer(config)
        state = trainer.init(jax.random.PRNGKey(0))  # the replay holds the prefill's rows
        batch = replay_lib.sample_sequences(state.replay, jax.random.PRNGKey(1), 16, config.sequence_length)
        # Episode ends inside the sequences: a termination and a truncation.
        batch = batch._replace(done=batch.done.at[2, :4].set(1.0).at[3, 4:8].set(1.0),
                               discount=batch.discount.at[2, :4].set(0.0).at[3, 4:8].set(1.0))
        _, _, out = trainer.internals["losses"](state.params, state.duals, state.target_params, batch,
                                                state.env_state.obs_stats, jax.random.PRNGKey(2),
                                                with_targets=True)
        return np.asarray(out["targets"], np.float64), batch

    one, batch = targets_for(1)
    r = 2.0 * np.asarray(batch.reward, np.float64)
    d = np.asarray(batch.discount, np.float64)
    done = np.asarray(batch.done, np.float64)
    v = np.where(d > 0, (one - r) / (0.9 * np.where(d > 0, d, 1.0)), 0.0)
    assert np.std(v) > 1e-3  # the bootstrap values really vary
    got, _ = targets_for(4)  # windows cut by the episode ends, by n and by the sequence's end
    np.testing.assert_allclose(got, n_step_reference(r, d, done, v, 0.9, 4), rtol=1e-4, atol=2e-3)
    with pytest.raises(ValueError, match="n_step"):
        MPOConfig(**{**base, "n_step": 7})


def test_terminal_bootstrap_states_do_not_reach_any_loss():
    """A terminal x'_t (discount 0) enters nothing: Retrace multiplies its value by 0 and
    the E- and M-step mask it out (the critic never trains there). With a truncation
    instead (discount 1) the same change of x'_t moves the losses."""
    import jax.numpy as jnp

    from mpo_jax import replay as replay_lib

    config = MPOConfig(**TINY)
    trainer = _trainer(config)
    losses = trainer.internals["losses"]
    state = trainer.init(jax.random.PRNGKey(0))
    state, _ = trainer.train_chunk(state)
    batch = replay_lib.sample_sequences(state.replay, jax.random.PRNGKey(1), 16, config.sequence_length)
    k = jax.random.PRNGKey(2)
    t = config.sequence_length - 1  # the last step: no later step of the sequence reads x'_t as x_{t+1}

    def total_and_metrics(b):
        total, metrics, _ = losses(state.params, state.duals, state.target_params, b, state.env_state.obs_stats, k,
                                   with_targets=True)
        return float(total), metrics

    for discount, should_move in ((0.0, False), (1.0, True)):
        ended = batch._replace(done=batch.done.at[t].set(1.0), discount=batch.discount.at[t].set(discount))
        moved = ended._replace(next_obs=ended.next_obs.at[t].add(3.0))
        (base, mb), (other, mo) = total_and_metrics(ended), total_and_metrics(moved)
        for key in ("loss/temperature", "kl/q_pi", "loss/policy_mean", "loss/policy_std", "kl/mean", "kl/std"):
            if should_move:
                assert float(mo[key]) != float(mb[key]), key
            else:
                np.testing.assert_allclose(float(mo[key]), float(mb[key]), rtol=1e-5, atol=1e-7, err_msg=key)
        assert (other != base) if should_move else np.isclose(other, base, rtol=1e-5, atol=1e-6)
    # The mask is per state: the other steps still count (an all-terminal batch is not what happened).
    assert float(jnp.sum(batch.discount[:t] > 0)) > 0


@pytest.mark.parametrize("period", [3, 4])
def test_target_networks_are_copied_every_target_update_period_sgd_steps(period):
    config = MPOConfig(**{**TINY, "target_update_period": period})
    trainer = _trainer(config)
    state = trainer.init(jax.random.PRNGKey(0))
    state, _ = trainer.train_chunk(state)
    assert int(state.sgd_steps) == 6
    copies = lambda t: [np.array(x) for x in jax.tree.leaves(t)]
    same = all(np.array_equal(a, b) for a, b in zip(copies(state.target_params), copies(state.params)))
    assert same == (6 % period == 0)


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
def test_mpo_learns_point_mass(learn_seeds):
    # Known answers (tests/envs/test_builtin_tasks.py): uniform random 20 +- 16,
    # the hand-tuned linear controller 87 over 100 steps. Measured, seeds 0-5: above 80
    # at chunk 4-5, a peak of 90-91 at chunk 7-12 (jax 0.10.2 and 0.10.1 alike).
    trainer = _trainer(_learning_config(), task="builtin:point_mass", num_envs=16)
    curves = learn_seeds(trainer, 80.0, max_chunks=15)
    assert np.median(curves.before) < 80.0 < curves.median_best, curves


@pytest.mark.slow
def test_mpo_learns_pendulum_swingup(learn_seeds):
    # Known answers: uniform random 2.8, the energy-pumping + PD hand controller 147.
    # Spinning the pendulum round is a local optimum worth ~80-95; passing 140 means MPO
    # learned to swing up and balance. Measured, seeds 0-5: 80-95 from chunk 4,
    # then above 140 at chunk 17, 14, 18, 13, 16, 19 (jax 0.10.2 and 0.10.1 alike) and 148-153 after.
    trainer = _trainer(_learning_config(), task="builtin:pendulum", num_envs=16)
    curves = learn_seeds(trainer, 140.0, max_chunks=30)
    assert np.median(curves.before) < 140.0 < curves.median_best, curves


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
    from mpo_jax.runs.prepare import prepare_new_run
    from mpo_jax.runs.errors import UsageError

    trainer = _trainer(MPOConfig(**TINY))
    state = trainer.init(jax.random.PRNGKey(0))
    assert trainer.init_env_steps == int(state.env_steps) > 0  # what preparing a run checks is what init collects
    out = tmp_path / "run"
    with pytest.raises(UsageError, match=r"total_env_steps=3000 leaves nothing to train: mpo collects 4000 env "
                                         r"steps \(min_replay_size=4000 .*allowed: total_env_steps > 4000"):
        prepare_new_run(algo="mpo", env="builtin:pendulum", steps=3000, num_envs=8, out=out, preset="cpu",
                        overrides=["min_replay_size=4000"])
    assert not out.exists()
    with pytest.raises(UsageError, match=r"mpo collects 40000 env steps \(one sequence_length=5000 per env"):
        prepare_new_run(algo="mpo", env="builtin:pendulum", steps=2000, num_envs=8, out=out, preset="cpu",
                        overrides=["sequence_length=5000"])
    # A budget beyond the prefill of half a chunk trains one whole chunk: allowed (refused below half).
    per_chunk = prepare_new_run(algo="mpo", env="builtin:pendulum", steps=8000, num_envs=8, out=out, preset="cpu",
                                overrides=["min_replay_size=4000"]).trainer.env_steps_per_chunk
    assert prepare_new_run(algo="mpo", env="builtin:pendulum", steps=4000 + -(-per_chunk // 2), num_envs=8, out=out,
                           preset="cpu", overrides=["min_replay_size=4000"]).trainer.init_env_steps == 4000


@pytest.mark.parametrize("capacity, num_envs, unroll, seq, min_size", [
    (20, 4, 16, 4, 1), (32, 4, 16, 4, 1), (200, 4, 7, 8, 200)])
def test_replay_capacity_advice_is_a_capacity_that_works(capacity, num_envs, unroll, seq, min_size):
    """The message names a replay_capacity, and that capacity is accepted."""
    import re

    config = MPOConfig(**{**TINY, "replay_capacity": capacity, "unroll_length": unroll, "sequence_length": seq,
                          "min_replay_size": min_size})
    with pytest.raises(ValueError, match="raise replay_capacity to at least") as e:
        config.validate_for_env(num_envs)
    advised = int(re.search(r"at least (\d+)", str(e.value)).group(1))
    MPOConfig(**{**config.__dict__, "replay_capacity": advised}).validate_for_env(num_envs)


def test_policy_anchor_has_its_own_update_period():
    """policy_target_update_period copies pi_old on its own schedule; the critic target keeps
    target_update_period (6 SGD steps per chunk: policy every 3, critic every 4)."""
    config = MPOConfig(**{**TINY, "target_update_period": 4, "policy_target_update_period": 3})
    trainer = _trainer(config)
    state, _ = trainer.train_chunk(trainer.init(jax.random.PRNGKey(0)))
    assert int(state.sgd_steps) == 6
    equal = lambda a, b: all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))
    assert equal(state.target_params.policy, state.params.policy)  # 6 % 3 == 0: just copied
    assert not equal(state.target_params.critic, state.params.critic)  # 6 % 4 != 0
    # None (the default) keeps both on the critic's schedule, as runs saved before the field.
    assert MPOConfig().policy_target_update_period is None


def test_default_config_keeps_the_state_layout_of_earlier_runs():
    """One critic and no action penalisation leave the parameter and dual trees as they were, so
    checkpoints written before num_critics / action_penalization existed still restore."""
    trainer = _trainer(MPOConfig(**TINY))
    state = jax.eval_shape(trainer.init, jax.random.PRNGKey(0))
    assert "members" not in str(jax.tree_util.tree_structure(state.params.critic))
    assert len(jax.tree.leaves(state.duals)) == 3 and state.duals.temperature_penalty is None


def test_twin_critics_are_independent_and_the_targets_use_their_minimum():
    import jax.numpy as jnp

    config = MPOConfig(**{**TINY, "num_critics": 2, "critic_layer_norm": "all"})
    trainer = _trainer(config)
    state = trainer.init(jax.random.PRNGKey(0))
    kernels = [x for x in jax.tree.leaves(state.params.critic) if x.ndim == 3]
    assert kernels and all(k.shape[0] == 2 for k in kernels)
    assert not np.allclose(kernels[0][0], kernels[0][1])  # own initialisation
    obs = jax.random.normal(jax.random.PRNGKey(1), (5, trainer.spec.obs_size))
    act = jax.random.uniform(jax.random.PRNGKey(2), (5, trainer.spec.action_size), minval=-1, maxval=1)
    both = trainer.internals["critics_apply"](state.params.critic, obs, act)
    assert both.shape == (2, 5) and not np.allclose(both[0], both[1])
    np.testing.assert_allclose(trainer.internals["critic_apply"](state.params.critic, obs, act),
                               jnp.min(both, axis=0), rtol=1e-6)
    state, metrics = trainer.train_chunk(state)
    assert np.isfinite(float(metrics["loss/critic"]))


def test_action_penalization_adds_its_own_temperature_and_runs():
    config = MPOConfig(**{**TINY, "action_penalization": True, "tanh_mean": False})
    trainer = _trainer(config)
    state = trainer.init(jax.random.PRNGKey(0))
    assert state.duals.temperature_penalty is not None
    state, metrics = trainer.train_chunk(state)
    for key in ("dual/temperature_penalty", "kl/q_pi_penalty", "policy/mean_saturated"):
        assert np.isfinite(float(metrics[key])), key
    assert 0.0 <= float(metrics["policy/mean_saturated"]) <= 1.0


def test_greedy_critic_action_is_the_best_candidate_under_the_critic():
    config = MPOConfig(**{**TINY, "greedy_eval_samples": 16})
    trainer = _trainer(config)
    state, _ = trainer.train_chunk(trainer.init(jax.random.PRNGKey(0)))
    obs = jax.random.normal(jax.random.PRNGKey(4), (6, trainer.spec.obs_size))
    action = trainer.internals["greedy_q_action"](state.params, obs, jax.random.PRNGKey(5))
    q = lambda a: np.asarray(trainer.internals["critic_apply"](state.params.critic, obs, a))
    mean, _ = trainer.internals["policy_apply"](state.params.policy, obs)
    assert action.shape == mean.shape
    assert np.all(q(action) >= q(mean) - 1e-6)  # the mean is one of the candidates
    out = trainer.evaluate(state, jax.random.PRNGKey(3))
    assert np.isfinite(float(out["eval/greedy_q_return_mean"]))
    off = _trainer(MPOConfig(**{**TINY, "greedy_eval_samples": 0})).evaluate(state, jax.random.PRNGKey(3))
    assert "eval/greedy_q_return_mean" not in off


@pytest.mark.parametrize("squash", ["clip", "tanh"])
def test_mean_greedy_critic_and_sampled_evaluations_in_one_loop_equal_separate_ones(squash):
    """The greedy-critic and the sampled copies of each episode run in the mean action's loop; each
    must equal an evaluation of its own with the same key (same resets; the greedy copy's step keys,
    the sampled copy's folded with 1). The sample is drawn around the raw mean, as the rollouts draw
    it, then boxed (clipped or squashed)."""
    import jax.numpy as jnp

    from mpo_jax.agents.policy_ops import make_policy_ops
    from mpo_jax.distributions import gaussian_sample
    from mpo_jax.envs import evaluate_episodes
    from mpo_jax.running_stats import normalize

    config = MPOConfig(**{**TINY, "greedy_eval_samples": 16, "action_squash": squash,
                          "tanh_mean": squash == "clip"})
    trainer = _trainer(config, task="builtin:pendulum")
    state, _ = trainer.train_chunk(trainer.init(jax.random.PRNGKey(0)))
    key = jax.random.PRNGKey(3)
    folded = trainer.evaluate(state, key)
    ops, eval_env = make_policy_ops(trainer.spec), make_env("builtin:pendulum", 2)
    to_box = jnp.tanh if squash == "tanh" else (lambda u: jnp.clip(u, -1.0, 1.0))
    box = lambda u: ops.to_env_action(to_box(u))
    boxed = lambda a: ops.to_env_action(a)  # greedy_q_action's candidates are boxed already
    obs_of = lambda raw: normalize(state.env_state.obs_stats, raw)
    policy = lambda raw: trainer.internals["policy_apply"](state.params.policy, obs_of(raw))
    mean = evaluate_episodes(eval_env, lambda raw, k: box(policy(raw)[0]), key)
    greedy = evaluate_episodes(eval_env, lambda raw, k: boxed(to_box(
        trainer.internals["greedy_q_action"](state.params, obs_of(raw), k))), key)
    sampled = evaluate_episodes(eval_env, lambda raw, k: box(
        gaussian_sample(jax.random.fold_in(k, 1), *policy(raw))), key)
    for name, value in [("eval/return_mean", mean["return_mean"]), ("eval/return_std", mean["return_std"]),
                        ("eval/return_max", jnp.max(mean["returns"])), ("eval/length_mean", mean["length_mean"]),
                        ("eval/greedy_q_return_mean", greedy["return_mean"]),
                        ("eval/sampled_return_mean", sampled["return_mean"]),
                        ("eval/sampled_return_std", sampled["return_std"])]:
        np.testing.assert_allclose(float(folded[name]), float(value), rtol=1e-6, err_msg=name)
    assert float(folded["eval/sampled_return_mean"]) != float(folded["eval/return_mean"])
    off = _trainer(MPOConfig(**{**TINY, "sampled_eval": False}), task="builtin:pendulum").evaluate(state, key)
    assert "eval/sampled_return_mean" not in off and "eval/greedy_q_return_mean" in off


def test_categorical_critic_trains_and_its_value_is_the_distribution_mean():
    import jax.numpy as jnp

    config = MPOConfig(**{**TINY, "critic_type": "categorical", "num_atoms": 11, "v_min": -5.0, "v_max": 5.0})
    trainer = _trainer(config)
    state = trainer.init(jax.random.PRNGKey(0))
    state, metrics = trainer.train_chunk(state)
    assert np.isfinite(float(metrics["loss/critic"])) and float(metrics["loss/critic"]) > 0  # a cross-entropy
    obs = jax.random.normal(jax.random.PRNGKey(1), (5, trainer.spec.obs_size))
    act = jnp.zeros((5, trainer.spec.action_size))
    q = trainer.internals["critic_apply"](state.params.critic, obs, act)
    assert q.shape == (5,) and np.all(np.abs(np.asarray(q)) <= 5.0)  # a mean on the support
    # It starts concentrated on the atom nearest 0 (atom 5 of -5..5), not spread over the support.
    from mpo_jax.losses.categorical import atoms

    fresh = trainer.init(jax.random.PRNGKey(0))
    logits = trainer.internals["critic_logits"](fresh.params.critic, obs, act)
    probs = np.asarray(jax.nn.softmax(logits))
    assert np.all(probs[:, 5] > 0.95)
    np.testing.assert_allclose(np.asarray(trainer.internals["critic_apply"](fresh.params.critic, obs, act)),
                               probs @ np.asarray(atoms(-5.0, 5.0, 11)), rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="num_critics"):
        MPOConfig(critic_type="categorical", num_critics=2)


def test_categorical_critic_builds_inside_a_vmapped_sweep_program_and_logs_its_support_edge_mass():
    """A sweep batch calls make_trainer under a trace: the support and its zero atom must not
    need concrete arrays there. point_mass's rewards are 1 / (1 + 10 |pos|^2) > 0: scaled by
    1e4 every target lies above v_max = 5 and projects onto the top atom (edge mass 1); scaled
    by 1e-3 the targets are about gamma d Z' of a critic started on the zero atom (mass ~ 0)."""
    from mpo_jax.agents import registry
    from mpo_jax.agents.mpo import ALGORITHM
    from mpo_jax.agents.mpo.config import SUPPORT_EDGE_MASS_LIMIT
    from mpo_jax.sweep.batched import BatchedTrainer

    base = {**TINY, "critic_type": "categorical", "num_atoms": 11, "v_min": -5.0, "v_max": 5.0}
    configs = [MPOConfig(**{**base, "reward_scale": scale}) for scale in (1e-3, 1e4)]
    batched = BatchedTrainer(registry.get_algorithm("mpo"), configs, make_env("builtin:point_mass", 4),
                             make_env("builtin:point_mass", 2))
    states = batched.init(jax.random.split(jax.random.PRNGKey(0), 2))
    states, metrics = batched.train_chunk(states)
    assert np.all(np.isfinite(np.asarray(metrics["loss/critic"])))
    low, high = (float(m) for m in np.asarray(metrics["critic/support_edge_mass"]))
    assert high > 0.99 and low < 0.05
    config = MPOConfig(**base)
    topic, note = ALGORITHM.advice(config, {"critic/support_edge_mass": high, "critic/q_mean": 4.9})
    assert topic == "critic_support"
    assert "[v_min, v_max] = [-5, 5]" in note and "mean Q 4.9" in note and "v_max=" in note
    assert ALGORITHM.advice(config, {"critic/support_edge_mass": SUPPORT_EDGE_MASS_LIMIT / 2}) is None
    assert ALGORITHM.advice(MPOConfig(**TINY), {"critic/support_edge_mass": 0.5}) is None  # scalar critic
    assert ALGORITHM.advice(config, {}) is None


def test_tanh_squashed_actions_reach_the_critic_and_the_prefill_density_is_that_of_atanh_of_a_uniform():
    import jax.numpy as jnp

    with pytest.raises(ValueError, match="tanh_mean"):
        MPOConfig(action_squash="tanh")  # tanh_mean defaults to True
    with pytest.raises(ValueError, match="action_squash"):
        MPOConfig(action_squash="sigmoid", tanh_mean=False)
    with pytest.raises(ValueError, match="action_penalization"):
        MPOConfig(action_squash="tanh", tanh_mean=False, action_penalization=True)

    config = MPOConfig(**{**TINY, "action_squash": "tanh", "tanh_mean": False})
    trainer = _trainer(config)
    state = trainer.init(jax.random.PRNGKey(0))
    rows = int(state.replay.filled)
    u = np.asarray(state.replay.data.action[:rows]).reshape(-1, trainer.spec.action_size)
    logp = np.asarray(state.replay.data.behaviour_log_prob[:rows]).reshape(-1)
    assert np.abs(u).max() > 1.5, "the stored prefill actions are atanh of uniform box actions, not the box actions"
    # The density of u = atanh(a), a ~ U(-1, 1)^D, as the derivative of its CDF (tanh(u) + 1) / 2.
    pdf = jax.vmap(jax.vmap(jax.grad(lambda x: (jnp.tanh(x) + 1.0) / 2.0)))(jnp.asarray(u))
    np.testing.assert_allclose(logp, np.sum(np.log(np.asarray(pdf)), axis=-1), rtol=1e-4, atol=1e-4)

    # The critic sees tanh(u): the same parameters under "clip" given tanh(u) give the same values.
    clip_trainer = _trainer(MPOConfig(**{**TINY, "tanh_mean": False}))
    obs = jax.random.normal(jax.random.PRNGKey(1), (7, trainer.spec.obs_size))
    raw = 3.0 * jax.random.normal(jax.random.PRNGKey(2), (7, trainer.spec.action_size))
    np.testing.assert_allclose(trainer.internals["critic_apply"](state.params.critic, obs, raw),
                               clip_trainer.internals["critic_apply"](state.params.critic, obs, jnp.tanh(raw)),
                               rtol=1e-6)
    assert not np.allclose(trainer.internals["critic_apply"](state.params.critic, obs, raw),
                           clip_trainer.internals["critic_apply"](state.params.critic, obs, raw))
    state, metrics = trainer.train_chunk(state)
    assert all(np.isfinite(float(v)) for v in metrics.values())
    out = trainer.evaluate(state, jax.random.PRNGKey(3))
    assert float(out["eval/length_mean"]) == trainer.spec.episode_length


def test_parametric_e_step_moves_the_policy_up_the_target_critic():
    """e_step='parametric': a small gradient step on the agent's loss raises E_pi[Q'(x', a)] (the
    target critic's value of the online policy's actions) and a step the other way lowers it; no
    temperature is learnt and a chunk trains with finite metrics."""
    import jax.numpy as jnp

    from mpo_jax import replay as replay_lib
    from mpo_jax.agents.mpo.train import Params
    from mpo_jax.running_stats import normalize

    with pytest.raises(ValueError, match="e_step"):
        MPOConfig(e_step="gradient")
    config = MPOConfig(**{**TINY, "e_step": "parametric"})
    trainer = _trainer(config)
    losses, policy_apply = trainer.internals["losses"], trainer.internals["policy_apply"]
    critic_apply = trainer.internals["critic_apply"]
    state, metrics = trainer.train_chunk(trainer.init(jax.random.PRNGKey(0)))
    assert all(np.isfinite(float(v)) for v in metrics.values())
    assert "dual/temperature" not in metrics and float(metrics["loss/temperature"]) == 0.0
    target = Params(_perturbed(state.params.policy, jax.random.PRNGKey(3), 0.05), state.target_params.critic)
    online = Params(target.policy, state.params.critic)  # at the anchor: the KL terms have no gradient
    batch = replay_lib.sample_sequences(state.replay, jax.random.PRNGKey(1), 16, config.sequence_length)
    stats = state.env_state.obs_stats
    next_obs = normalize(stats, batch.next_obs)
    noise = jax.random.normal(jax.random.PRNGKey(9), (256,) + next_obs.shape[:-1] + (trainer.spec.action_size,))

    def value(policy):  # E_pi[Q'(x', a)] over the batch's bootstrap states, by fixed noise
        mean, std = policy_apply(policy, next_obs)
        return float(jnp.mean(critic_apply(target.critic, jnp.broadcast_to(next_obs, noise.shape[:1] + next_obs.shape),
                                           mean + std * noise)))

    grads = jax.grad(lambda p: losses(p, state.duals, target, batch, stats, jax.random.PRNGKey(2))[0])(online)
    assert optax_norm(grads.policy) > 0
    stepped = jax.tree.map(lambda p, g: p - 1e-3 * g / optax_norm(grads.policy), online.policy, grads.policy)
    assert value(stepped) > value(online.policy)
    ascent = jax.tree.map(lambda p, g: p + 1e-3 * g / optax_norm(grads.policy), online.policy, grads.policy)
    assert value(ascent) < value(online.policy)


def optax_norm(tree):
    import optax

    return float(optax.tree.norm(tree))


def test_flat_optimizer_takes_the_same_steps_in_fewer_kernels():
    """optax.flatten around the clip + Adam of each network: the parameters after a chunk equal the
    per-array optimiser's (the global norm sums in another order), the optimiser state is one vector
    per network, and the compiled chunk holds fewer kernels."""
    runs = {}
    for flat in (False, True):
        trainer = _trainer(MPOConfig(**TINY, flat_optimizer=flat))
        state = trainer.init(jax.random.PRNGKey(3))
        chunk = jax.jit(trainer.train_chunk).lower(state).compile()
        hlo = chunk.as_text()
        state, metrics = chunk(state)
        runs[flat] = (state, metrics, hlo.count(" fusion(") + hlo.count(" dot("))  # the compiled kernels
    (plain, m_plain, k_plain), (flat, m_flat, k_flat) = runs[False], runs[True]
    for a, b in zip(jax.tree.leaves(flat.params), jax.tree.leaves(plain.params)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(m_flat["loss/critic"], m_plain["loss/critic"], rtol=1e-4)
    n_policy = sum(x.size for x in jax.tree.leaves(plain.params.policy))
    mu_sizes = [x.size for x in jax.tree.leaves(flat.opt_states.policy) if x.ndim == 1]
    assert n_policy in mu_sizes  # Adam's moments over the whole policy as one vector
    assert max(x.size for x in jax.tree.leaves(plain.opt_states.policy)) < n_policy
    assert k_flat < k_plain, (k_flat, k_plain)
