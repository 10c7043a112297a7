"""A simulator that diverges (NaN/inf observation or reward) ends its episode as a termination
with reward 0, is reset, and is counted; nothing non-finite reaches an agent's metrics."""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpo_jax import rollout
from mpo_jax.envs import VecEnv


class BlowupState(NamedTuple):
    x: jax.Array
    t: jax.Array


class Blowup:
    """``x`` counts simulator steps from 0 and turns NaN for good at step ``at`` of an
    episode (as a diverged physics state does); reward 1 per step, NaN once ``x`` is.
    ``flag_done``: the task reports the NaN as done, as Playground's DM Control tasks do."""

    obs_size = 2
    action_size = 1
    action_low = -np.ones(1, np.float32)
    action_high = np.ones(1, np.float32)
    default_episode_length = 100
    default_reset_mode = "fresh"

    def __init__(self, at: int, flag_done: bool):
        self.at, self.flag_done = at, flag_done
        self.name = f"test:blowup{at}"

    def reset(self, key):
        return BlowupState(jnp.float32(0.0), jnp.int32(0)), jnp.zeros(2, jnp.float32)

    def step(self, state, action):
        t = state.t + 1
        x = jnp.where(t >= self.at, jnp.nan, state.x + 1.0)
        obs = jnp.stack([x, action[0]])
        reward = 1.0 + 0.0 * x
        done = jnp.isnan(x) if self.flag_done else jnp.zeros((), bool)
        return BlowupState(x, t), obs, reward, done


@pytest.mark.parametrize("flag_done", [False, True])
@pytest.mark.parametrize("reset_mode", ["fresh", "cached"])
def test_a_diverged_step_is_a_zero_reward_termination_and_resets(flag_done, reset_mode):
    env = VecEnv(Blowup(at=3, flag_done=flag_done), 2, reset_mode=reset_mode)
    step = jax.jit(env.step)
    state = env.reset(jax.random.PRNGKey(0))
    action = jnp.full((2, 1), 0.5)
    seen = []
    for _ in range(7):
        acted = state.obs
        state, tr = step(state, action)
        seen.append((acted, tr))
    # Steps 1, 2: x = 1, 2; step 3 diverges; the reset env repeats this from step 4 (x = 1, 2, NaN at 6).
    for k, (acted, tr) in enumerate(seen):
        diverged = k in (2, 5)
        np.testing.assert_array_equal(tr.diverged, [float(diverged)] * 2)
        np.testing.assert_array_equal(tr.reward, [0.0 if diverged else 1.0] * 2)
        np.testing.assert_array_equal(tr.discount, [0.0 if diverged else 1.0] * 2)
        np.testing.assert_array_equal(tr.done, [float(diverged)] * 2)
        assert np.all(np.isfinite(tr.next_obs))
        if diverged:
            np.testing.assert_array_equal(tr.next_obs, acted)  # the observation the step started from
            np.testing.assert_array_equal(tr.episode_return, [2.0, 2.0])
            np.testing.assert_array_equal(tr.episode_length, [3, 3])
        else:
            np.testing.assert_array_equal(tr.next_obs[:, 0], [k % 3 + 1.0] * 2)
    np.testing.assert_array_equal(state.obs[:, 0], [1.0, 1.0])  # step 7: x = 1 after the second reset
    assert np.all(np.isfinite(np.asarray(state.task_state.x)))
    stats = state.obs_stats
    assert all(np.all(np.isfinite(np.asarray(leaf))) for leaf in jax.tree.leaves(stats))


def test_a_divergence_inside_an_action_repeat_is_caught():
    """No done flag: the repeat steps on through the NaN state and sums a NaN reward."""
    env = VecEnv(Blowup(at=3, flag_done=False), 1, action_repeat=2)
    state = env.reset(jax.random.PRNGKey(0))
    state, first = env.step(state, jnp.zeros((1, 1)))
    state, second = env.step(state, jnp.zeros((1, 1)))
    np.testing.assert_array_equal(first.reward, [2.0])
    np.testing.assert_array_equal(first.diverged, [0.0])
    np.testing.assert_array_equal(second.reward, [0.0])
    np.testing.assert_array_equal(second.diverged, [1.0])
    np.testing.assert_array_equal(second.discount, [0.0])
    np.testing.assert_array_equal(second.next_obs, first.next_obs)
    np.testing.assert_array_equal(state.obs, [[0.0, 0.0]])  # reset


def test_a_non_finite_action_is_not_taken_for_a_diverged_simulator():
    """A NaN action (a NaN policy) must reach the rewards, so the run's NaN check stops the run."""
    env = VecEnv(Blowup(at=100, flag_done=False), 2)
    state = env.reset(jax.random.PRNGKey(0))
    state, tr = env.step(state, jnp.array([[jnp.nan], [0.5]]))
    assert np.isnan(tr.next_obs[0, 1]) and np.isfinite(tr.next_obs[1, 1])
    np.testing.assert_array_equal(tr.diverged, [0.0, 0.0])
    np.testing.assert_array_equal(tr.discount, [1.0, 1.0])


def test_unroll_counts_the_diverged_steps():
    env = VecEnv(Blowup(at=4, flag_done=False), 3)
    act = lambda s, k: (jnp.zeros((3, 1)), jnp.zeros((3, 1)), ())
    _, rows, stats = rollout.unroll(env, act, env.reset(jax.random.PRNGKey(0)), jax.random.PRNGKey(1), 10)
    assert float(stats.diverged) == 3 * 2  # steps 4 and 8 of each env
    assert float(stats.count) == 3 * 2
    assert float(stats.return_sum) == 3 * 2 * 3.0
    assert np.all(np.isfinite(np.asarray(rows.next_obs)))


def _steps_before(t: int, at: int) -> int:
    """Diverged steps among an env's first ``t`` steps (one every ``at``, episodes never time out)."""
    return t // at


@pytest.mark.parametrize("algo", ["mpo", "vmpo", "trpo"])
def test_agents_train_on_through_divergence_and_count_it(algo):
    at, num_envs = 5, 4
    env, eval_env = VecEnv(Blowup(at, False), num_envs), VecEnv(Blowup(at, False), 2)
    if algo == "mpo":
        from mpo_jax.agents.mpo import MPOConfig, make_trainer

        config = MPOConfig(policy_hidden_sizes=(16,), critic_hidden_sizes=(16,), num_samples=4, batch_sequences=4,
                           sequence_length=2, unroll_length=2, sgd_steps_per_iteration=1, iterations_per_chunk=3,
                           replay_capacity=256, min_replay_size=16)
    elif algo == "vmpo":
        from mpo_jax.agents.vmpo import VMPOConfig, make_trainer

        config = VMPOConfig(policy_hidden_sizes=(16,), value_hidden_sizes=(16,), unroll_length=4, num_epochs=1,
                            num_minibatches=2, iterations_per_chunk=3)
    else:
        from mpo_jax.agents.trpo import TRPOConfig, make_trainer

        config = TRPOConfig(policy_hidden_sizes=(16,), value_hidden_sizes=(16,), unroll_length=4,
                            iterations_per_chunk=3)
    trainer = make_trainer(config, env, eval_env)
    state = trainer.init(jax.random.PRNGKey(0))
    for _ in range(2):
        before = int(state.env_steps) // num_envs
        state, metrics = trainer.train_chunk(state)
        after = int(state.env_steps) // num_envs
        expected = num_envs * (_steps_before(after, at) - _steps_before(before, at))
        assert expected > 0
        assert float(metrics[rollout.DIVERGED]) == expected
        bad = [k for k, v in metrics.items() if not np.all(np.isfinite(np.asarray(v)))]
        assert not bad, bad
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(state)
               if jnp.issubdtype(jnp.asarray(x).dtype, jnp.floating))


@pytest.fixture
def blowup_task(monkeypatch):
    """``builtin:blowup``: :class:`Blowup` (NaN at step 5 of every episode) as a builtin task, for a run."""
    from mpo_jax.envs import builtin, registry

    monkeypatch.setitem(builtin.BUILTIN_TASKS, "blowup", lambda: Blowup(at=5, flag_done=False))
    registry._cached_names.cache_clear()
    yield "builtin:blowup"
    registry._cached_names.cache_clear()


def test_a_run_notes_and_totals_the_diverged_steps(blowup_task, tmp_path, capsys):
    import json

    from mpo_jax.runs import loop, prepare
    from mpo_jax.runs.progress import PlainProgress

    envs, steps = 4, 96
    prepared = prepare.prepare_new_run(
        algo="vmpo", env=blowup_task, steps=steps, seed=0, num_envs=envs, out=tmp_path / "run", preset="none",
        overrides=("policy_hidden_sizes=[8]", "value_hidden_sizes=[8]", "unroll_length=4", "num_epochs=1",
                   "num_minibatches=1", "iterations_per_chunk=2", "run.log_every_env_steps=32",
                   "run.eval_every_env_steps=96", "run.eval_num_envs=2"))
    (tmp_path / "run").mkdir()
    [result] = loop.train_members([prepared], loop.OneRun(prepared.trainer), loop.RunDisplay(PlainProgress()))
    assert result.status == "completed"
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["diverged_env_steps"] == envs * _steps_before(steps // envs, 5)
    out = capsys.readouterr()
    assert "non-finite observation or reward" in out.out + out.err
