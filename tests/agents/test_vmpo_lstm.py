"""V-MPO with an LSTM core (core="lstm"): resets at episode starts, the learner's rerun of the
acting computation, its own core state in evaluation, configuration errors, resume, and
learning a partially observed task that a memoryless policy cannot."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpo_jax.agents.policy_ops import make_policy_ops
from mpo_jax.agents.vmpo import VMPOConfig, make_trainer
from mpo_jax.agents.vmpo import recurrent
from mpo_jax.agents.vmpo.recurrent import CoreState, RecurrentVMPONet
from mpo_jax.envs import make_env

LSTM = dict(
    policy_hidden_sizes=(16,),
    value_hidden_sizes=(16,),
    unroll_length=12,
    num_epochs=1,
    num_minibatches=2,
    iterations_per_chunk=2,
    core="lstm",
    shared_torso=True,
    lstm_size=8,
)


@pytest.fixture(scope="module", autouse=True)
def compilation_cache(tmp_path_factory, persistent_xla_cache):
    """One persistent XLA cache for the module: trainers built again with the same programs (the
    CLI runs of the resume test, the chunk test's trainer) compile once."""
    with persistent_xla_cache(tmp_path_factory.mktemp("xla_cache")):
        yield


def _trainer(task, num_envs=4, episode_length=5, normalize_observations=False, **overrides):
    env = make_env(task, num_envs, episode_length=episode_length, normalize_observations=normalize_observations)
    return make_trainer(VMPOConfig(**{**LSTM, **overrides}), env, make_env(task, 3, episode_length=episode_length))


def _perturbed(state, scale=0.5):
    """``state`` with random acting (old-policy) parameters: the LSTM's carry then matters."""
    leaves, tree = jax.tree.flatten(state.target_params)
    keys = jax.random.split(jax.random.PRNGKey(7), len(leaves))
    noisy = [x + scale * jax.random.normal(k, x.shape) for x, k in zip(leaves, keys)]
    return state._replace(target_params=jax.tree.unflatten(tree, noisy))


def _outputs_close(a, b, atol):
    return all(bool(jnp.allclose(x, y, atol=atol)) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


@pytest.mark.parametrize("task", ["builtin:cartpole_no_velocity"])
def test_core_state_resets_at_episode_starts(task):
    """After a step that ended an episode, the acting output is that of a fresh (all-zero) core
    state on the reset observation; inside an episode it is not; and the carried state of an env
    whose episode ended at the segment's last step is zero."""
    trainer = _trainer(task, episode_length=6)  # episodes end at steps 5 and 11 (or earlier)
    net, rollout = trainer.internals["net"], jax.jit(trainer.internals["rollout"])
    state = _perturbed(trainer.init(jax.random.PRNGKey(0)))
    _, core, data, _ = rollout(state, jax.random.PRNGKey(1))
    done = np.asarray(data.done)
    num_steps, num_envs = done.shape
    # Every step's observation (raw = normalised: normalize_observations=False) from a fresh state.
    fresh = recurrent.zero_core(num_steps * num_envs, LSTM["lstm_size"], core.prev_action.shape[-1])
    from_fresh = net.apply(state.target_params, fresh, data.obs.reshape((num_steps * num_envs, -1)))[0]
    from_fresh = jax.tree.map(lambda x: np.asarray(x).reshape((num_steps, num_envs) + x.shape[1:]), from_fresh)
    acted = jax.tree.map(np.asarray, data.aux)
    gap = sum(np.abs(a - f).reshape(num_steps, num_envs, -1).max(-1)
              for a, f in zip(jax.tree.leaves(acted), jax.tree.leaves(from_fresh)))  # [T, E]
    starts = np.zeros_like(done, bool)
    starts[0] = True  # the initial state is zeros as well
    starts[1:] = done[:-1] > 0
    inside = np.zeros_like(starts)
    inside[2:] = ~starts[2:] & ~starts[1:-1]  # at least two steps into an episode
    assert starts[1:].sum() >= 4 and inside.sum() >= 4
    assert gap[starts].max() < 1e-6
    assert gap[inside].min() > 1e-4
    ended = done[-1] > 0
    assert ended.any()
    for leaf in jax.tree.leaves(core):
        np.testing.assert_array_equal(np.asarray(leaf)[ended], 0.0)
        if (~ended).any():
            assert np.any(np.asarray(leaf)[~ended] != 0.0)


@pytest.mark.parametrize("task", ["builtin:pendulum"])
def test_learner_rerun_over_a_segment_equals_the_acting_outputs(task):
    """Same parameters: the learner's unroll from the segment's stored initial core state, with
    resets at the episode boundaries inside the segment, gives the policy outputs acting drew its
    actions from, at every step; the stored state is not zero (a second segment); and the
    bootstrap value of a step inside an episode is the value of the next step."""
    trainer = _trainer(task, episode_length=7)
    rollout, seq = jax.jit(trainer.internals["rollout"]), jax.jit(trainer.internals["sequence_outputs"])
    state = _perturbed(trainer.init(jax.random.PRNGKey(0)))
    env_state, core, _, _ = rollout(state, jax.random.PRNGKey(1))
    state = state._replace(env_state=env_state, core_state=core)  # a segment that starts mid-episode
    assert any(np.any(np.asarray(x) != 0) for x in jax.tree.leaves(core))
    env_state, _, data, _ = rollout(state, jax.random.PRNGKey(2))
    assert 0 < float(jnp.sum(data.done[:-1])) < data.done.size
    obs = trainer.internals["obs_fn"](env_state, data.obs)
    a_in = trainer.internals["action_input"](data.action, None)
    policy, value, carries = seq(state.target_params, state.core_state, obs, a_in, data.reward, data.done, None)
    assert _outputs_close(policy, data.aux, 1e-5)
    # Without the resets (or from a zero state) the rerun would not match.
    no_reset, _, _ = seq(state.target_params, state.core_state, obs, a_in, data.reward, 0 * data.done, None)
    assert not _outputs_close(no_reset, data.aux, 1e-3)
    net = trainer.internals["net"]
    next_obs = trainer.internals["obs_fn"](env_state, data.next_obs)
    v_next = recurrent.bootstrap_values(net, state.target_params, carries, next_obs, a_in, data.reward)
    inside = np.asarray(data.done[:-1]) < 0.5
    np.testing.assert_allclose(np.asarray(v_next[:-1])[inside], np.asarray(value[1:])[inside], atol=1e-5)


def test_evaluation_carries_its_own_core_state():
    """The evaluation starts from zeros whatever the training state's core state holds, and
    gives the same returns as a step-by-step loop of the network over one env batch."""
    trainer = _trainer("builtin:pendulum", sampled_eval=False)
    state = trainer.init(jax.random.PRNGKey(0))
    key = jax.random.PRNGKey(3)
    base = trainer.evaluate(state, key)
    garbage = jax.tree.map(lambda x: x + 5.0, state.core_state)
    moved = trainer.evaluate(state._replace(core_state=garbage), key)
    assert {k: float(v) for k, v in moved.items()} == {k: float(v) for k, v in base.items()}
    # The same episodes by hand: reset with the first half of the key, mean actions, own carry.
    eval_env = make_env("builtin:pendulum", 3, episode_length=5)
    net = trainer.internals["net"]

    @jax.jit
    def step(env_state, core):
        obs = trainer.internals["obs_fn"](state.env_state, env_state.obs)
        (mean, _), _, carry = net.apply(state.params, core, obs)
        env_state, tr = eval_env.step(env_state, jnp.clip(mean, -1, 1))
        return env_state, recurrent.advance(carry, jnp.clip(mean, -1, 1), tr.reward, tr.done), tr.reward

    env_state = eval_env.reset(jax.random.split(key)[0])
    core = recurrent.zero_core(3, LSTM["lstm_size"], 1)
    returns = np.zeros(3)
    for _ in range(eval_env.spec.episode_length):
        env_state, core, reward = step(env_state, core)
        returns += np.asarray(reward)
    np.testing.assert_allclose(float(base["eval/return_mean"]), returns.mean(), rtol=1e-4)


def test_mean_and_sampled_evaluations_in_one_loop_equal_separate_ones():
    """With sampled_eval, the sampled-action copy of each episode runs in the mean action's loop,
    each row with its own core state: both equal recurrent evaluations of their own."""
    trainer = _trainer("builtin:pendulum")
    state = _perturbed(trainer.init(jax.random.PRNGKey(0)))
    state = state._replace(params=state.target_params)
    key = jax.random.PRNGKey(3)
    folded = trainer.evaluate(state, key)
    eval_env = make_env("builtin:pendulum", 3, episode_length=5)
    net, ops = trainer.internals["net"], make_policy_ops(trainer.spec)

    def alone(choose):
        def act(core, raw, k):
            policy_out, _, carry = net.apply(state.params, core, trainer.internals["obs_fn"](state.env_state, raw))
            action = choose(policy_out, k)
            return ops.to_env_action(action), carry, trainer.internals["action_input"](action, None)

        return recurrent.evaluate_recurrent(eval_env, act, recurrent.zero_core(3, LSTM["lstm_size"], 1), key)

    mean = alone(lambda out, k: ops.mode(out))
    sampled = alone(ops.sample)
    for name, value in [("eval/return_mean", mean["return_mean"]), ("eval/return_std", mean["return_std"]),
                        ("eval/return_min", jnp.min(mean["returns"])), ("eval/length_mean", mean["length_mean"]),
                        ("eval/sampled_return_mean", sampled["return_mean"]),
                        ("eval/sampled_return_std", sampled["return_std"])]:
        np.testing.assert_allclose(float(folded[name]), float(value), rtol=1e-6, err_msg=name)
    assert float(folded["eval/sampled_return_mean"]) != float(folded["eval/return_mean"])


# The resume test's runs (CLI keys); the chunk test builds the same trainer, so it compiles once.
RUN = dict(policy_hidden_sizes=(8,), lstm_size=8, core="lstm", shared_torso=True, unroll_length=4, num_epochs=1,
           num_minibatches=2, iterations_per_chunk=2, sampled_eval=False)
RUN_TASK, RUN_ENVS, RUN_EPISODE = "builtin:pendulum", 4, 6


def test_lstm_chunks_run_without_recompiling_and_keep_the_state_in_the_train_state(compile_count):
    env = make_env(RUN_TASK, RUN_ENVS, episode_length=RUN_EPISODE)
    trainer = make_trainer(VMPOConfig(**RUN), env, make_env(RUN_TASK, 2, episode_length=RUN_EPISODE))
    state = trainer.init(jax.random.PRNGKey(0))
    assert isinstance(state.core_state, CoreState)
    assert state.core_state.lstm[0].shape == (4, 8) and state.core_state.prev_action.shape == (4, 1)
    assert {"torso", "core", "head", "mean", "std"} <= set(state.params["params"])
    state, _ = trainer.train_chunk(state)
    first = compile_count()
    state, metrics = trainer.train_chunk(state)
    assert compile_count() == first
    assert int(state.env_steps) == 2 * 2 * 4 * 4 and int(state.sgd_steps) == 2 * 2 * 2
    for key in ("loss/value", "loss/policy", "kl/mean", "vmpo/kl_psi", "policy/kl_chunk", "train/episode_return"):
        assert np.isfinite(float(metrics[key])), key
    assert any(np.any(np.asarray(x) != 0) for x in jax.tree.leaves(state.core_state))


def test_mlp_default_keeps_its_parameter_tree():
    state = jax.eval_shape(make_trainer(VMPOConfig(policy_hidden_sizes=(8,), value_hidden_sizes=(8,), unroll_length=4,
                                                   num_minibatches=1), make_env("builtin:point_mass", 2),
                                        make_env("builtin:point_mass", 2)).init, jax.random.PRNGKey(0))
    assert VMPOConfig().core == "mlp" and state.core_state is None
    assert set(state.params["params"]) == {"policy_torso", "value_torso", "head", "mean", "std"}


def test_bad_lstm_configs_are_one_line_value_errors():
    with pytest.raises(ValueError, match=r"^core='gru' is invalid; allowed: mlp, lstm$"):
        VMPOConfig(core="gru")
    with pytest.raises(ValueError, match=r"^shared_torso=False is invalid; allowed: True with core='lstm'"):
        VMPOConfig(core="lstm")
    with pytest.raises(ValueError, match=r"^lstm_size=0 is invalid"):
        VMPOConfig(core="lstm", shared_torso=True, lstm_size=0)
    with pytest.raises(ValueError, match=r"^num_minibatches=3 is invalid with core='lstm' and num_envs=4"):
        _trainer("builtin:point_mass", num_envs=4, num_minibatches=3, unroll_length=6)
    with pytest.raises(ValueError, match=r"^devices=2 is invalid with core='lstm'; allowed: devices=1$"):
        make_trainer(VMPOConfig(**LSTM), make_env("builtin:point_mass", 4), make_env("builtin:point_mass", 2),
                     devices=2)


def test_a_resumed_lstm_run_gives_the_metrics_of_an_uninterrupted_one(tmp_path):
    from mpo_jax.cli.main import main

    def value(v):
        return f"[{v[0]}]" if isinstance(v, tuple) else str(v).lower()

    sets = [f"{k}={value(v)}" for k, v in RUN.items()] + [
        "log_every_env_steps=32", "eval_every_env_steps=64", "checkpoint_every_env_steps=64", "eval_num_envs=2",
        f"episode_length={RUN_EPISODE}"]
    args = ["--algo", "vmpo", "--env", RUN_TASK, "--num-envs", str(RUN_ENVS), "--no-progress", "--set", *sets]
    whole, split = tmp_path / "whole", tmp_path / "split"
    assert main(["train", *args, "--steps", "192", "--out", str(whole)]) == 0
    assert main(["train", *args, "--steps", "64", "--out", str(split)]) == 0
    assert main(["train", "--resume", str(split), "--steps", "192", "--no-progress"]) == 0

    def records(run):
        rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]
        return [{k: v for k, v in r.items() if not k.endswith(("_s", "/sps"))} for r in rows]

    a, b = records(whole), records(split)
    assert [r["env_steps"] for r in a] == [32, 64, 96, 128, 160, 192]
    assert a == b
    import orbax.checkpoint as ocp

    def leaves(run):
        with ocp.StandardCheckpointer() as ckptr:
            return ocp.tree.to_flat_dict(ckptr.restore((run / "checkpoints" / "192" / "state").absolute()))

    sa, sb = leaves(whole), leaves(split)
    assert sa.keys() == sb.keys() and any("core_state" in str(k) for k in sa)
    for k in sa:
        np.testing.assert_array_equal(np.asarray(sa[k]), np.asarray(sb[k]), err_msg=str(k))


# Small networks learn the task in fewer chunks (seeds 0-4, 2026-12-24: 64-unit torso and LSTM took
# 4-8 chunks to pass 300, these 4-7). PopArt keeps the shared network's value gradient at the policy's
# scale (docs/notes/2026-12-24-vmpo-lstm.md).
POMDP = dict(policy_hidden_sizes=(32,), value_hidden_sizes=(32,), unroll_length=16, num_epochs=4,
             num_minibatches=4, iterations_per_chunk=20, learning_rate=1e-3, shared_torso=True, popart=True)


@pytest.mark.slow
def test_lstm_learns_cartpole_without_velocities_where_the_mlp_cannot(learn_seeds):
    """``builtin:cartpole_no_velocity`` (obs ``[x, theta]``): the memoryless hand policy scores 42.6,
    a policy that differences two observations 500. Measured, seeds 0-4 (2026-12-24): the LSTM agent's
    evaluation first passes 300 at chunk 4, 4, 5, 7, 6 (400-500 then); the MLP agent's best over
    8 chunks stays at 44-50."""
    task = "builtin:cartpole_no_velocity"

    def trainer(**extra):
        return make_trainer(VMPOConfig(**{**POMDP, **extra}), make_env(task, 32), make_env(task, 8))

    lstm = learn_seeds(trainer(core="lstm", lstm_size=32), 300.0, max_chunks=8)
    assert np.median(lstm.before) < 300.0 and lstm.median_best > 300.0, lstm
    mlp = learn_seeds(trainer(), 300.0, max_chunks=8)
    assert mlp.median_best < 100.0, mlp
