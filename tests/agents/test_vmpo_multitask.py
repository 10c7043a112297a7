"""Multi-task V-MPO: the multi-task env (padding, masks, per-task normalisation), per-task PopArt
(each task's own statistics, scale-invariant normalised value loss), and multi-task runs with
per-task metrics, continuous (through the CLI) and discrete."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpo_jax.agents.vmpo import VMPOConfig, make_trainer
from mpo_jax.agents.vmpo.networks import VMPONet
from mpo_jax.agents.vmpo.popart import PopArtStats, popart_update
from mpo_jax.envs import MultiTaskVecEnv, VecEnv, make_env
from mpo_jax.envs.builtin import PointMass
from mpo_jax.running_stats import normalize

TINY = dict(
    policy_hidden_sizes=(16,),
    value_hidden_sizes=(16,),
    unroll_length=8,
    num_epochs=1,
    num_minibatches=2,
    iterations_per_chunk=3,
    sampled_eval=False,
)


class ScaledRewards:
    """A task with its rewards multiplied by ``scale`` (same dynamics), under its own name."""

    def __init__(self, task, scale, name):
        self.task, self.scale, self.name = task, scale, name
        for attr in ("obs_size", "action_size", "action_low", "action_high", "default_episode_length",
                     "discrete", "num_actions", "default_reset_mode"):
            setattr(self, attr, getattr(task, attr))

    def reset(self, key):
        return self.task.reset(key)

    def step(self, state, action):
        state, obs, reward, terminated = self.task.step(state, action)
        return state, obs, reward * self.scale, terminated


def _scaled_pair(num_envs_per_task, scale=100.0):
    """``builtin:point_mass`` and the same task with rewards x ``scale``."""
    return MultiTaskVecEnv([VecEnv(PointMass(), num_envs_per_task),
                            VecEnv(ScaledRewards(PointMass(), scale, "test:point_mass_x100"), num_envs_per_task)])


def test_multi_task_env_pads_masks_and_normalises_each_task_with_its_own_statistics():
    env = make_env("builtin:pendulum,builtin:point_mass", 6)
    assert isinstance(env, MultiTaskVecEnv) and env.num_tasks == 2 and env.envs_per_task == 3
    assert (env.spec.obs_size, env.spec.action_size, env.agent_obs_size) == (4, 2, 6)
    assert env.task_labels == ("pendulum", "point_mass") and list(env.task_ids) == [0, 0, 0, 1, 1, 1]
    np.testing.assert_array_equal(env.action_mask, [[True, False], [True, True]])
    state = env.reset(jax.random.PRNGKey(0))
    action = jax.random.uniform(jax.random.PRNGKey(1), (6, 2), minval=-1, maxval=1)
    step, sub_steps = jax.jit(env.step), [jax.jit(sub.step) for sub in env.envs]
    for _ in range(3):
        new, tr = step(state, action)
        # Each task stepped as its own VecEnv with its rows (pendulum: the first column only).
        for i, (sub, sub_state) in enumerate(zip(env.envs, state.tasks)):
            rows = slice(3 * i, 3 * i + 3)
            expected_state, expected = sub_steps[i](sub_state, action[rows, : sub.spec.action_size])
            np.testing.assert_allclose(tr.reward[rows], expected.reward)
            np.testing.assert_allclose(tr.next_obs[rows, : sub.spec.obs_size], expected.next_obs)
            np.testing.assert_array_equal(tr.next_obs[rows, sub.spec.obs_size:], 0.0)  # zero padding
            np.testing.assert_allclose(new.tasks[i].obs, expected_state.obs)
        state = new
    agent = env.normalize(state, env.raw_obs(state))
    assert agent.shape == (6, 6)
    for i, sub_state in enumerate(state.tasks):
        rows = slice(3 * i, 3 * i + 3)
        size = env.obs_sizes[i]
        np.testing.assert_allclose(agent[rows, :size], normalize(sub_state.obs_stats, sub_state.obs), rtol=1e-6)
        np.testing.assert_array_equal(agent[rows, size:4], 0.0)
        np.testing.assert_array_equal(agent[rows, 4:], np.eye(2)[[i] * 3])
    assert not np.allclose(state.tasks[0].obs_stats.mean[:3], state.tasks[1].obs_stats.mean[:3])

    catch_cartpole = make_env("builtin:catch,builtin:cartpole", 4)
    assert catch_cartpole.spec.discrete and catch_cartpole.spec.num_actions == 3
    np.testing.assert_array_equal(catch_cartpole.action_mask, [[True, True, True], [True, True, False]])


@pytest.mark.parametrize("task, message", [
    ("builtin:pendulum,builtin:cartpole_swingup", "num_envs=7 does not split over the 2 tasks"),
    ("builtin:pendulum,builtin:pendulum", "names a task twice"),
    ("builtin:pendulum,builtin:catch", "all discrete or all continuous"),
    ("builtin:pendulum,builtin:pendulm", "unknown builtin task 'pendulm'"),
    ("builtin:pendulum,", "empty task"),
])
def test_bad_multi_task_strings_are_one_line_value_errors(task, message):
    with pytest.raises(ValueError, match=message) as e:
        make_env(task, 7 if "swingup" in task else 8)
    assert "\n" not in str(e.value)


def test_per_task_popart_update_takes_each_task_s_moments_and_preserves_its_outputs():
    net = VMPONet(False, 2, (8,), (8,), False, "elu", 0.5, 1e-3, num_tasks=2)
    obs = jax.random.normal(jax.random.PRNGKey(0), (16, 6))
    params = net.init(jax.random.PRNGKey(1), obs)
    ids = jnp.asarray([0] * 4 + [1] * 4)  # [E]: the env columns' tasks
    rng = np.random.default_rng(0)
    targets = np.concatenate([1.0 + 0.5 * rng.normal(size=(32, 4)), 300.0 + 40.0 * rng.normal(size=(32, 4))], axis=1)
    stats = PopArtStats(jnp.zeros(2), jnp.ones(2), jnp.zeros((), jnp.int32))
    moved, new = popart_update(params, stats, jnp.asarray(targets, jnp.float32), 1e-3, task_ids=ids[None, :])
    # The first update takes each task's own batch moments exactly (beta = 1).
    np.testing.assert_allclose(new.mean, [targets[:, :4].mean(), targets[:, 4:].mean()], rtol=1e-5)
    np.testing.assert_allclose(new.std, [targets[:, :4].std(), targets[:, 4:].std()], rtol=1e-4)
    # Each task's denormalised value is unchanged by the head's rescaling.
    before = net.apply(params, obs)[1] * stats.std + stats.mean
    after = net.apply(moved, obs)[1] * new.std + new.mean
    np.testing.assert_allclose(after, before, rtol=1e-4, atol=1e-3)
    # A second, different batch moves each task's statistics towards its own batch only.
    more = targets.copy()
    more[:, 4:] += 100.0
    _, newer = popart_update(moved, new, jnp.asarray(more, jnp.float32), 1e-3, task_ids=ids[None, :])
    np.testing.assert_allclose(newer.mean[0], new.mean[0], rtol=1e-5)
    np.testing.assert_allclose(newer.mean[1], new.mean[1] + 50.0, rtol=1e-4)  # 1/2 of the way (t = 2)


def _losses(trainer, popart, targets, ids, key=0):
    """``loss/value`` of the trainer's loss function on a fixed minibatch."""
    batch = targets.shape[0]
    obs_key, act_key = jax.random.split(jax.random.PRNGKey(key))
    obs = jnp.concatenate([jax.random.normal(obs_key, (batch, 4)), jax.nn.one_hot(ids, 2)], axis=1)
    action = jax.random.uniform(act_key, (batch, 2), minval=-1, maxval=1)
    state = trainer.init(jax.random.PRNGKey(0))
    adv = jnp.linspace(-1.0, 1.0, batch)
    _, metrics = jax.jit(trainer.internals["losses"])(state.params, state.duals, state.target_params, popart,
                                                      (obs, action, targets, adv, ids))
    return float(metrics["loss/value"])


def test_normalised_value_loss_is_invariant_to_a_task_s_return_scale():
    """Task 1's targets and PopArt statistics x100: with per-task PopArt the normalised value loss is
    the same; without PopArt it grows ~1e4-fold."""
    env = _scaled_pair(4)
    ids = jnp.asarray([0, 1] * 16)
    targets = 5.0 + 2.0 * jax.random.normal(jax.random.PRNGKey(3), (32,))
    stats = PopArtStats(jnp.asarray([4.0, 6.0]), jnp.asarray([3.0, 5.0]), jnp.asarray(3, jnp.int32))
    scale = jnp.where(ids == 1, 100.0, 1.0)
    scaled_stats = stats._replace(mean=stats.mean * jnp.asarray([1.0, 100.0]),
                                  variance=stats.variance * jnp.asarray([1.0, 1e4]))
    with_popart = make_trainer(VMPOConfig(**TINY, popart=True), env, _scaled_pair(2))
    a = _losses(with_popart, stats, targets, ids)
    b = _losses(with_popart, scaled_stats, targets * scale, ids)
    np.testing.assert_allclose(a, b, rtol=1e-5)
    # Scaling task 0's statistics instead (the wrong task's) changes the loss.
    wrong = stats._replace(mean=stats.mean * jnp.asarray([100.0, 1.0]), variance=stats.variance * jnp.asarray([1e4, 1.0]))
    assert abs(_losses(with_popart, wrong, targets * scale, ids) / a - 1) > 0.5
    without = make_trainer(VMPOConfig(**TINY), env, _scaled_pair(2))
    assert _losses(without, stats, targets * scale, ids) > 1e3 * _losses(without, stats, targets, ids)


def test_per_task_popart_statistics_track_each_task_s_return_scale():
    """Two copies of point_mass, one with rewards x100, trained together: each task's PopArt mean and
    std follow its own targets, ~100x apart, and the logged per-task statistics are the state's."""
    env = _scaled_pair(8)
    trainer = make_trainer(VMPOConfig(**TINY, popart=True, popart_step_size=0.05), env, _scaled_pair(2))
    state = trainer.init(jax.random.PRNGKey(0))
    for _ in range(2):
        state, metrics = trainer.train_chunk(state)
    mean, std = np.asarray(state.popart.mean), np.asarray(state.popart.std)
    # point_mass: rewards in (0, 1]; 8-step targets bootstrapped from a value still near its start.
    assert 0.1 < mean[0] < 20.0, mean
    assert 70.0 < mean[1] / mean[0] < 140.0 and 70.0 < std[1] / std[0] < 140.0, (mean, std)
    assert metrics["popart/point_mass/mean"] > 0 and metrics["popart/point_mass_x100/std"] > 50 * metrics[
        "popart/point_mass/std"]
    for key in ("loss/value", "train/point_mass/episode_return", "train/point_mass_x100/episode_return"):
        assert np.isfinite(float(metrics[key])), key


def test_discrete_multi_task_run_masks_the_actions_a_task_does_not_have():
    env = make_env("builtin:catch,builtin:cartpole", 8)
    trainer = make_trainer(VMPOConfig(**TINY, popart=True), env, make_env("builtin:catch,builtin:cartpole", 4))
    state = trainer.init(jax.random.PRNGKey(0))
    _, _, data, _ = jax.jit(trainer.internals["rollout"])(state, jax.random.PRNGKey(1))
    actions = np.asarray(data.action)  # [T, E]: catch rows 0-3 (3 actions), cartpole rows 4-7 (2)
    assert actions[:, 4:].max() <= 1 and actions[:, :4].max() == 2
    np.testing.assert_array_equal(np.asarray(data.aux)[:, 4:, 2], -1e9)
    state, metrics = trainer.train_chunk(state)
    out = trainer.evaluate(state, jax.random.PRNGKey(2))
    assert all(np.isfinite(float(v)) for v in {**metrics, **out}.values())
    for label in ("catch", "cartpole"):
        assert f"eval/{label}/return_mean" in out and f"train/{label}/episode_return" in metrics
    np.testing.assert_allclose(out["eval/return_mean"],
                               (out["eval/catch/return_mean"] + out["eval/cartpole/return_mean"]) / 2, rtol=1e-6)
    assert -1.0 <= float(out["eval/catch/return_mean"]) <= 1.0 and float(out["eval/cartpole/return_mean"]) >= 8


def test_sampled_episodes_share_each_task_s_loop_and_leave_the_mean_action_metrics_as_they_are():
    tasks = "builtin:pendulum,builtin:point_mass"
    make = lambda sampled: make_trainer(VMPOConfig(**{**TINY, "sampled_eval": sampled}), make_env(tasks, 4),
                                        make_env(tasks, 6))
    plain, with_samples = make(False), make(True)
    state = plain.init(jax.random.PRNGKey(0))
    key = jax.random.PRNGKey(2)
    mean_only = {k: float(v) for k, v in plain.evaluate(state, key).items()}
    both = {k: float(v) for k, v in with_samples.evaluate(state, key).items()}
    assert {k: v for k, v in both.items() if "sampled" not in k} == mean_only
    for prefix in ("eval/pendulum/", "eval/point_mass/"):
        assert np.isfinite(both[prefix + "sampled_return_std"])
        assert both[prefix + "sampled_return_mean"] != both[prefix + "return_mean"]  # std 0.5: other actions
    np.testing.assert_allclose(both["eval/sampled_return_mean"], (both["eval/pendulum/sampled_return_mean"]
                                                                  + both["eval/point_mass/sampled_return_mean"]) / 2,
                               rtol=1e-6)


def test_multi_task_cli_run_logs_finite_per_task_metrics(tmp_path, capsys):
    from mpo_jax.cli.main import main

    run = tmp_path / "mt"
    sets = ["policy_hidden_sizes=[16]", "value_hidden_sizes=[16]", "unroll_length=8", "num_epochs=1",
            "num_minibatches=2", "iterations_per_chunk=2", "popart=true", "sampled_eval=false",
            "log_every_env_steps=128", "eval_every_env_steps=256", "eval_num_envs=4", "episode_length=20"]
    assert main(["train", "--algo", "vmpo", "--env", "builtin:pendulum,builtin:cartpole_swingup", "--num-envs", "8",
                 "--steps", "256", "--out", str(run), "--no-progress", "--set", *sets]) == 0, capsys.readouterr().err
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    last = records[-1]
    assert last["env_steps"] == 256
    for key in ("eval/return_mean", "eval/pendulum/return_mean", "eval/cartpole_swingup/return_mean",
                "train/pendulum/episode_return", "train/cartpole_swingup/episode_return",
                "popart/pendulum/mean", "popart/cartpole_swingup/std", "loss/value", "kl/mean"):
        assert key in last and np.isfinite(last[key]), key
    assert last["eval/return_mean"] == pytest.approx(
        (last["eval/pendulum/return_mean"] + last["eval/cartpole_swingup/return_mean"]) / 2, rel=1e-5)
    # An algorithm without multi-task support refuses the env before compiling anything.
    assert main(["train", "--algo", "trpo", "--env", "builtin:pendulum,builtin:point_mass", "--steps", "64",
                 "--out", str(tmp_path / "trpo"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "is several tasks (a multi-task env); trpo trains on one task" in err and err.count("\n") == 1, err
