"""Model-based RL on an env task (learned observation-and-reward model, MPPI): the episode
bookkeeping against a hand-stepped task, termination, the reward head against the task's own
reward, learning the builtin pendulum, bad input."""

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpo_jax.control import dynamics_model as dm
from mpo_jax.control import model_based_rl as mbrl
from mpo_jax.control import mpc
from mpo_jax.envs import builtin

SMALL = mbrl.ModelBasedRLConfig(rounds=2, num_envs=2, action_repeat=2,
                                planner=mpc.MPPIConfig(horizon=5, num_samples=8, iterations=1, initial_iterations=1),
                                model=dm.ModelConfig(ensemble_size=2, hidden_sizes=(16,), epochs=2))


def test_random_episodes_match_the_task_stepped_by_hand():
    task = builtin.Pendulum(episode_length=10)
    low, high = np.array([-1.0], np.float32), np.array([1.0], np.float32)
    episodes = mbrl.make_episodes(task, SMALL, 10, low, high, actor="random")
    key = jax.random.PRNGKey(3)
    obs, actions, next_obs, rewards, valid, returns, _, labels = jax.device_get(episodes(None, key))
    assert np.all(np.isnan(labels))  # no planner, no labels
    assert obs.shape == (2, 5, 3) and actions.shape == (2, 5, 1) and valid.all()
    for e, k in enumerate(jax.random.split(key, 2)):
        k_reset, _, _ = jax.random.split(k, 3)
        state, o = task.reset(k_reset)
        total = 0.0
        for p in range(5):
            np.testing.assert_allclose(obs[e, p], o, atol=1e-6)
            step_reward = 0.0
            for _ in range(2):  # the action is held for action_repeat env steps
                state, o, r, _ = task.step(state, jnp.asarray(actions[e, p]))
                step_reward += float(r)
            np.testing.assert_allclose(next_obs[e, p], o, atol=1e-6)
            np.testing.assert_allclose(rewards[e, p], step_reward, rtol=1e-5)
            total += step_reward
        np.testing.assert_allclose(returns[e], total, rtol=1e-5)
    assert np.all(np.abs(actions) <= 1.0)


class _LineState(NamedTuple):
    x: jax.Array


class _Line:
    """x <- x + a, reward 1 a step, terminates once x > 2.5; the action box is {1} (so x = 1, 2, 3, ...)."""

    name, obs_size, action_size = "test:line", 1, 1

    def reset(self, key):
        return _LineState(jnp.zeros(())), jnp.zeros((1,))

    def step(self, state, action):
        x = state.x + action[0]
        return _LineState(x), x[None], jnp.ones(()), x > 2.5


def test_an_episode_stops_collecting_at_termination():
    config = SMALL
    one = np.array([1.0], np.float32)
    episodes = mbrl.make_episodes(_Line(), config, 6, one, one, actor="random")
    obs, actions, next_obs, rewards, valid, returns, _, _ = jax.device_get(episodes(None, jax.random.PRNGKey(0)))
    # planning step 0: x 1, 2 (reward 2); step 1: x = 3 terminates (its reward counts, the held
    # action's second env step does not); step 2: nothing.
    np.testing.assert_array_equal(valid[0], [True, True, False])
    np.testing.assert_allclose(rewards[0], [2.0, 1.0, 0.0])
    np.testing.assert_allclose(next_obs[0, :2, 0], [2.0, 3.0])
    np.testing.assert_allclose(returns, [3.0, 3.0])


def test_the_fitted_model_predicts_the_tasks_reward_and_next_observation():
    task = builtin.Pendulum()
    low, high = np.array([-1.0], np.float32), np.array([1.0], np.float32)
    config = mbrl.ModelBasedRLConfig(num_envs=16, action_repeat=1)
    obs, actions, next_obs, rewards, valid, _, _, _ = jax.device_get(
        mbrl.make_episodes(task, config, 200, low, high, actor="random")(None, jax.random.PRNGKey(0)))
    flat = lambda a: a.reshape((-1,) + a.shape[2:])  # noqa: E731
    model, info = mbrl.fit_model(jax.random.PRNGKey(1), flat(obs), flat(actions), flat(next_obs), flat(rewards),
                                 dm.ModelConfig(hidden_sizes=(64, 64), epochs=30))
    problem = mbrl.model_problem(model, 3, 1, jnp.asarray(low), jnp.asarray(high), horizon=5)
    # Held-out states inside what random actions visit (they tilt it at most ~50 degrees from
    # hanging down); the task's own step is the reference (reward in [0, 1]).
    state = builtin.PendulumState(theta=jnp.linspace(2.6, 3.7, 32), theta_dot=jnp.linspace(-1.0, 1.0, 32))
    us = jnp.linspace(-1.0, 1.0, 32)[:, None]
    _, true_next, true_r, _ = jax.vmap(task.step)(state, us)
    x = jnp.concatenate([jax.vmap(task.observe)(state), jnp.zeros((32, 1))], axis=1)
    pred = jax.vmap(lambda x, u: problem.dynamics(x, u, 0))(x, us)
    assert float(jnp.max(jnp.abs(pred[:, 3] - true_r))) < 0.01  # measured 0.002
    assert float(jnp.max(jnp.abs(pred[:, :3] - true_next))) < 0.05  # measured 0.026
    # The cost of a state is minus the reward that led there.
    np.testing.assert_allclose(jax.vmap(lambda x, u: problem.cost(x, u, 0))(pred, us), -pred[:, 3])


def test_the_disagreement_penalty_takes_the_members_spread_off_the_predicted_reward():
    # Two members without weights: each predicts x + out_std * b_e (no hidden layer, zero output and
    # skip weights), so the numbers below are the whole model.
    b = np.array([[0.1, -0.2, 0.5], [0.3, 0.2, 0.1]], np.float32)  # [members, obs 2 + reward]
    out_std = np.array([1.0, 2.0, 1.0], np.float32)
    params = [(jnp.zeros((2, 4, 3)), jnp.asarray(b)), (jnp.zeros((2, 4, 3)), jnp.zeros((2, 0)))]
    model = dm.DynamicsModel(params=params, in_mean=jnp.zeros(4), in_std=jnp.ones(4), out_mean=jnp.zeros(3),
                             out_std=jnp.asarray(out_std), residual_cov=jnp.zeros((3, 3)))
    x, u = jnp.array([0.5, -1.0, 7.0]), jnp.array([0.2])  # the reward slot (7) is not an input
    members = np.array([0.5, -1.0, 0.0]) + out_std * b
    spread = np.sqrt(np.mean(np.var(members[:, :2], axis=0) / out_std[:2] ** 2))  # 0.1 and 0.2: sqrt(0.025)
    for k in (0.0, 3.0):
        problem = mbrl.model_problem(model, 2, 1, jnp.array([-1.0]), jnp.array([1.0]), 5, disagreement_penalty=k)
        pred = np.asarray(problem.dynamics(x, u, 0))
        np.testing.assert_allclose(pred[:2], members[:, :2].mean(axis=0), rtol=1e-6)
        np.testing.assert_allclose(pred[2], members[:, 2].mean() - k * spread, rtol=1e-6)
    with pytest.raises(ValueError, match="disagreement_penalty=-1 is invalid"):
        mbrl.ModelBasedRLConfig(disagreement_penalty=-1)


@pytest.mark.slow
def test_planning_on_the_learnt_model_swings_the_pendulum_up():
    config = mbrl.ModelBasedRLConfig(
        rounds=4, num_envs=4, action_repeat=2,
        planner=mpc.MPPIConfig(horizon=25, num_samples=64, temperature=0.5, noise_std=0.5, iterations=2,
                               initial_iterations=6),
        model=dm.ModelConfig(ensemble_size=2, hidden_sizes=(64, 64), epochs=40))
    records = mbrl.run("builtin:pendulum", config, seed=0)
    assert [r.env_steps for r in records] == [800, 1600, 2400, 3200]
    assert [r.transitions for r in records] == [400, 800, 1200, 1600]
    assert np.isnan(records[0].model_loss) and all(np.isfinite(r.model_loss) for r in records[1:])
    # Uniform random actions score 2.8 +- 1.9 a 200-step episode, the energy-pumping + PD hand
    # controller 147 (tests/envs/test_builtin_tasks.py). Measured: round means 6, 80, 122, 87
    # (seeds 1, 2: best rounds 130, 101).
    means = [float(np.mean(r.returns)) for r in records]
    assert means[0] < 15, means
    assert max(means[1:]) > 90, means


def test_a_fit_of_few_rows_gets_more_epochs():
    config = dm.ModelConfig(batch_size=256, epochs=40)
    # dm.fit pads 400 rows to 512: 2 minibatches an epoch, so 1000 epochs for 2000 steps.
    assert mbrl.fit_epochs(config, 400, 2000) == 1000
    assert mbrl.fit_epochs(config, 100, 2000) == 2000  # one (padded) batch an epoch
    assert mbrl.fit_epochs(config, 100_000, 2000) == 40  # 512 batches an epoch: the floor does not bind


def test_bad_input_is_refused_before_anything_compiles():
    with pytest.raises(ValueError, match="random_rounds=3 exceeds rounds=2"):
        mbrl.ModelBasedRLConfig(rounds=2, random_rounds=3)
    with pytest.raises(ValueError, match="episode_length=2 is invalid"):
        mbrl.ModelBasedRLConfig(action_repeat=4, episode_length=2)
    with pytest.raises(ValueError, match="planner must be an MPPIConfig with a horizon"):
        mbrl.ModelBasedRLConfig(planner=mpc.MPPIConfig())
    with pytest.raises(ValueError, match="builtin:catch is discrete"):
        mbrl.run("builtin:catch", SMALL)
    with pytest.raises(ValueError, match="unknown"):
        mbrl.run("builtin:no_such_task", SMALL)


class _Broken(_Line):
    def step(self, state, action):
        s, o, r, t = super().step(state, action)
        return s, o, jnp.where(s.x > 1.5, jnp.nan, r), jnp.zeros((), bool)


def test_a_non_finite_reward_is_reported():
    one = np.array([1.0], np.float32)
    episodes = mbrl.make_episodes(_Broken(), SMALL, 6, one, one, actor="random")
    with pytest.raises(FloatingPointError, match="non-finite observation or reward"):
        mbrl._collect(episodes, None, jax.random.PRNGKey(0), SMALL, 3)


def test_fit_policy_recovers_a_policy_from_its_own_actions():
    low, high = np.array([-1.0, 0.0], np.float32), np.array([1.0, 2.0], np.float32)
    teacher = mbrl.Policy(params=[(jnp.array([[1.5, -0.5], [0.3, 1.0], [-0.8, 0.2]]), jnp.array([0.1, -0.2]))],
                          obs_mean=jnp.zeros(3), obs_std=jnp.ones(3))
    obs = np.asarray(jax.random.normal(jax.random.PRNGKey(0), (600, 3)))
    act = lambda p, o: np.asarray(jax.vmap(lambda x: mbrl.policy_action(p, x, low, high))(o))  # noqa: E731
    labels = act(teacher, obs)
    assert np.all(labels >= low) and np.all(labels <= high)
    policy, loss = mbrl.fit_policy(jax.random.PRNGKey(1), obs[:500], labels[:500], low, high,
                                   mbrl.DistillConfig(hidden_sizes=(32,), sgd_steps=1500, learning_rate=3e-3))
    assert loss < 1e-3
    assert np.max(np.abs(act(policy, obs[500:]) - labels[500:])) < 0.1  # held-out states


def test_a_warm_started_fit_continues_from_its_initial_policy():
    low, high = np.array([-1.0], np.float32), np.array([1.0], np.float32)
    obs = np.asarray(jax.random.normal(jax.random.PRNGKey(0), (300, 3)))
    labels = np.tanh(obs @ np.array([[0.5], [-0.3], [0.2]], np.float32))
    config = mbrl.DistillConfig(hidden_sizes=(16,), sgd_steps=400, learning_rate=3e-3)
    first, first_losses = mbrl.fit_policy(jax.random.PRNGKey(1), obs, labels, low, high, config, return_losses=True)
    # Data from elsewhere: a warm start keeps the first fit's input normalisation, a fresh fit its own.
    shifted = obs + 5.0
    warm, warm_losses = mbrl.fit_policy(jax.random.PRNGKey(2), shifted, labels, low, high, config, init=first,
                                        return_losses=True)
    fresh, fresh_losses = mbrl.fit_policy(jax.random.PRNGKey(2), shifted, labels, low, high, config,
                                          return_losses=True)
    np.testing.assert_array_equal(warm.obs_mean, first.obs_mean)
    np.testing.assert_allclose(fresh.obs_mean, shifted.mean(axis=0), rtol=1e-5)
    # One step at a negligible rate: the weights are the initial policy's.
    still, _ = mbrl.fit_policy(jax.random.PRNGKey(3), obs, labels, low, high,
                               dataclasses.replace(config, sgd_steps=1, learning_rate=1e-9), init=first)
    for (w, b), (w0, b0) in zip(still.params, first.params):
        np.testing.assert_allclose(w, w0, atol=1e-7)
        np.testing.assert_allclose(b, b0, atol=1e-7)
    # On the same data a warm start begins where the first fit ended, a fresh one where it began.
    again, again_losses = mbrl.fit_policy(jax.random.PRNGKey(4), obs, labels, low, high, config, init=first,
                                          return_losses=True)
    assert again_losses.shape == (400,)
    assert np.mean(again_losses[:10]) < 3 * np.mean(first_losses[-10:]) < 0.1 * np.mean(first_losses[:10])
    assert np.isfinite(warm_losses).all() and np.isfinite(fresh_losses).all()
    with pytest.raises(ValueError, match=r"init has layer sizes \[3, 16, 1\]; allowed: \[3, 8, 1\]"):
        mbrl.fit_policy(jax.random.PRNGKey(5), obs, labels, low, high,
                        dataclasses.replace(config, hidden_sizes=(8,)), init=first)
    with pytest.raises(ValueError, match="DistillConfig.warm_start=1 is invalid; allowed: True or False"):
        mbrl.DistillConfig(warm_start=1)


def test_distill_with_warm_start_refits_the_last_policy(monkeypatch):
    small = dataclasses.replace(SMALL, episode_length=20)
    records = mbrl.run("builtin:pendulum", small, seed=0)
    inits = []
    real_fit = mbrl.fit_policy

    def spy(key, obs, labels, low, high, config, init=None):
        inits.append(init)
        return real_fit(key, obs, labels, low, high, config, init=init)

    monkeypatch.setattr(mbrl, "fit_policy", spy)
    config = mbrl.DistillConfig(iterations=3, hidden_sizes=(8,), sgd_steps=10, warm_start=True)
    out = list(mbrl.distill("builtin:pendulum", small, config, records[-1].model, [records[-1].episodes]))
    assert inits[0] is None
    assert inits[1] is out[0].policy and inits[2] is out[1].policy


def _pendulum_model_and_policy():
    """A 10-step pendulum, a small model fitted to random episodes of it, and a fixed linear policy."""
    task = builtin.Pendulum(episode_length=10)
    low, high = np.array([-1.0], np.float32), np.array([1.0], np.float32)
    obs, actions, next_obs, rewards, _, _, _, _ = jax.device_get(
        mbrl.make_episodes(task, SMALL, 10, low, high, actor="random")(None, jax.random.PRNGKey(0)))
    flat = lambda a: a.reshape((-1,) + a.shape[2:])  # noqa: E731
    model, _ = mbrl.fit_model(jax.random.PRNGKey(1), flat(obs), flat(actions), flat(next_obs), flat(rewards),
                              dm.ModelConfig(hidden_sizes=(8,), epochs=2))
    policy = mbrl.Policy(params=[(jnp.array([[0.5], [-1.0], [0.3]]), jnp.array([0.1]))], obs_mean=jnp.zeros(3),
                         obs_std=jnp.ones(3))
    return task, low, high, model, policy


def test_the_policy_acts_while_the_planner_labels_in_its_shadow():
    task, low, high, model, policy = _pendulum_model_and_policy()
    run = mbrl.make_episodes(task, SMALL, 10, low, high, actor="policy")
    obs, actions, _, _, valid, _, _, labels = jax.device_get(run(model, jax.random.PRNGKey(2), policy))
    expected = jax.vmap(jax.vmap(lambda o: mbrl.policy_action(policy, o, jnp.asarray(low), jnp.asarray(high))))(obs)
    np.testing.assert_allclose(actions, expected, rtol=1e-6)  # the policy acts ...
    assert np.all(np.isfinite(labels)) and np.all(np.abs(labels) <= 1.0)  # ... the planner labels
    assert not np.allclose(labels, actions)
    planned = mbrl.make_episodes(task, SMALL, 10, low, high, actor="plan")
    _, actions, _, _, _, _, _, labels = jax.device_get(planned(model, jax.random.PRNGKey(2)))
    np.testing.assert_array_equal(actions, labels)  # planning: the labels are the actions taken
    with pytest.raises(ValueError, match="actor='dagger' is invalid; allowed: random, plan, policy"):
        mbrl.make_episodes(task, SMALL, 10, low, high, actor="dagger")
    with pytest.raises(ValueError, match="needs at least one round that planned"):
        next(mbrl.distill("builtin:pendulum", SMALL, mbrl.DistillConfig(), model, []))
    with pytest.raises(ValueError, match="DistillConfig.iterations=0 is invalid"):
        mbrl.DistillConfig(iterations=0)


def test_distill_runs_its_own_episode_count_and_fits_the_newest_labels(monkeypatch):
    small = dataclasses.replace(SMALL, episode_length=20)
    records = mbrl.run("builtin:pendulum", small, seed=0)
    planned = records[-1].episodes  # 2 envs x 10 planning steps: 20 labels
    assert planned.obs.shape[0] == 20
    fitted = []
    real_fit = mbrl.fit_policy

    def spy(key, obs, labels, low, high, config, **kw):
        fitted.append(np.array(obs))
        return real_fit(key, obs, labels, low, high, config, **kw)

    monkeypatch.setattr(mbrl, "fit_policy", spy)
    config = mbrl.DistillConfig(iterations=3, episodes=3, label_window=25, hidden_sizes=(8,), sgd_steps=10)
    out = list(mbrl.distill("builtin:pendulum", small, config, records[-1].model, [planned], seed=0))
    assert [d.returns.shape for d in out] == [(3,)] * 3  # 3 policy episodes, not the run's 2
    assert [d.env_steps for d in out] == [60, 120, 180]  # 3 episodes x 20 env steps per iteration
    assert [d.labels for d in out] == [20, 25, 25]  # all 20 labels, then the newest 25 of 50 and of 80
    np.testing.assert_array_equal(fitted[0], planned.obs)
    assert not any(np.any(np.all(f == planned.obs[-1], axis=1)) for f in fitted[1:])  # the planner's rows left
    with pytest.raises(ValueError, match="DistillConfig.label_window=-1 is invalid; allowed: an integer >= 0"):
        mbrl.DistillConfig(label_window=-1)


def test_cold_labels_are_fresh_plans_at_each_visited_state():
    """With ``cold_labels`` a label depends on the state and its key only: a cold plan made at
    that state by hand with the same key gives the same action; the shadow plan's warm start
    gives other labels on the same trajectory."""
    task, low, high, model, policy = _pendulum_model_and_policy()
    key = jax.random.PRNGKey(2)
    cold = mbrl.make_episodes(task, SMALL, 10, low, high, actor="policy", cold_labels=True)
    obs, actions, _, _, _, _, _, labels = jax.device_get(cold(model, key, policy))
    shadow = mbrl.make_episodes(task, SMALL, 10, low, high, actor="policy")
    obs_s, actions_s, _, _, _, _, _, labels_s = jax.device_get(shadow(model, key, policy))
    np.testing.assert_allclose(actions_s, actions, rtol=1e-6)  # the policy acts the same in both
    H, A = SMALL.planner.horizon, 1
    controller = mpc.make_mppi(mbrl.model_problem(model, 3, A, jnp.asarray(low), jnp.asarray(high), H,
                                                  SMALL.disagreement_penalty), SMALL.planner)
    for e, k_env in enumerate(jax.random.split(key, SMALL.num_envs)):
        _, _, k_steps = jax.random.split(k_env, 3)
        for p, k in enumerate(jax.random.split(k_steps, 5)):
            k_cold, k_step = jax.random.split(k)
            x = jnp.concatenate([jnp.asarray(obs[e, p]), jnp.zeros((1,), jnp.float32)])
            u, _, _ = controller.step(controller.init(x, jnp.zeros((H, A), jnp.float32), k_cold), x, k_step)
            np.testing.assert_allclose(labels[e, p], np.clip(np.asarray(u), low, high), rtol=1e-5, atol=1e-6)
    assert not np.allclose(labels[:, 1:], labels_s[:, 1:])  # warm starts label otherwise
    with pytest.raises(ValueError, match="cold_labels is for actor='policy', not 'plan'"):
        mbrl.make_episodes(task, SMALL, 10, low, high, actor="plan", cold_labels=True)
    with pytest.raises(ValueError, match="DistillConfig.cold_labels=1 is invalid; allowed: True or False"):
        mbrl.DistillConfig(cold_labels=1)
