"""A tiny algorithm for the sweep tests, with vmappable float fields and injectable failures.

``sweepfake`` steps ``builtin:point_mass`` with a linear policy fitted by regression
(compiles in well under a second). ``poison > 0`` makes ``loss/critic`` NaN from the
first iteration (a traced float, so a poisoned run can share a vmapped batch with
healthy ones); ``poison_params > 0`` instead writes NaN into the parameters at the end
of the first chunk, behind that chunk's finite metrics; ``max_envs`` makes ``make_trainer`` refuse larger env batches (an
impossible config); ``raise_in_train`` raises while ``train_chunk`` is traced.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
import pytest

from mpo_jax.agents import registry
from mpo_jax.agents.base import Trainer


@dataclasses.dataclass(frozen=True)
class SweepFakeConfig:
    learning_rate: float = 0.05
    poison: float = 0.0
    poison_params: float = 0.0
    iterations_per_chunk: int = 2
    unroll_length: int = 2
    hidden: int = 3
    max_envs: int = 64
    raise_in_train: bool = False

    def __post_init__(self):
        if not self.learning_rate > 0:
            raise ValueError(f"learning_rate={self.learning_rate!r} is invalid; allowed: > 0")


class FakeState(NamedTuple):
    params: Any
    opt_state: Any
    env_state: Any
    key: jax.Array
    env_steps: jax.Array
    iteration: jax.Array


def make_sweep_fake_trainer(config: SweepFakeConfig, env: Any, eval_env: Any) -> Trainer:
    if env.num_envs > config.max_envs:
        raise ValueError(f"num_envs={env.num_envs} exceeds max_envs={config.max_envs}")
    spec = env.spec
    obs_size, act_size = spec.obs_size, spec.action_size
    tx = optax.sgd(config.learning_rate)

    def policy(params, obs):
        return jnp.tanh(obs @ params["w"] + params["b"].sum() * 0.0)

    def loss_fn(params, obs):
        return jnp.mean((policy(params, obs) + jnp.clip(obs[:, :act_size], -1.0, 1.0)) ** 2)

    def init(key):
        pkey, ekey, key = jax.random.split(key, 3)
        params = {"w": 0.3 * jax.random.normal(pkey, (obs_size, act_size)), "b": jnp.zeros((config.hidden,))}
        return FakeState(params, tx.init(params), env.reset(ekey), key, jnp.zeros((), jnp.int32),
                         jnp.zeros((), jnp.int32))

    def iteration(state, _):
        def step(env_state, k):
            obs = env_state.obs
            noise = 0.1 * jax.random.normal(k, (env.num_envs, act_size))
            env_state, tr = env.step(env_state, jnp.clip(policy(state.params, obs) + noise, -1, 1))
            return env_state, (obs, tr.reward)

        key, sub = jax.random.split(state.key)
        env_state, (obs, reward) = jax.lax.scan(step, state.env_state, jax.random.split(sub, config.unroll_length))
        loss, grads = jax.value_and_grad(loss_fn)(state.params, obs.reshape(-1, obs_size))
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        diverge = (config.poison_params > 0) & (state.iteration + 1 == config.iterations_per_chunk)
        params = jax.tree.map(lambda p: jnp.where(diverge, jnp.nan, p), params)
        metrics = {"loss/critic": jnp.where(config.poison > 0, jnp.nan, loss), "train/reward_mean": reward.mean()}
        new = FakeState(params, opt_state, env_state, key,
                        state.env_steps + config.unroll_length * env.num_envs, state.iteration + 1)
        return new, metrics

    def train_chunk(state):
        if config.raise_in_train:
            raise RuntimeError("injected failure in train_chunk")
        state, metrics = jax.lax.scan(iteration, state, None, length=config.iterations_per_chunk)
        return state, jax.tree.map(jnp.mean, metrics)

    def evaluate(state, key):
        from mpo_jax.envs import evaluate_episodes

        out = evaluate_episodes(eval_env, lambda obs, _k: policy(state.params, obs), key)
        return {"eval/return_mean": out["return_mean"], "eval/return_std": out["return_std"],
                "eval/length_mean": out["length_mean"]}

    return Trainer(init=jax.jit(init), train_chunk=jax.jit(train_chunk), evaluate=jax.jit(evaluate),
                   env_steps_per_chunk=config.iterations_per_chunk * config.unroll_length * env.num_envs, spec=spec)


@pytest.fixture(autouse=True, scope="session")
def sweep_fake_algorithm():
    registry.register_algorithm("sweepfake", SweepFakeConfig, make_sweep_fake_trainer,
                                vmappable_fields=("learning_rate", "poison", "poison_params"),
                                default_run_overrides={"env": "builtin:point_mass", "num_envs": 4, "eval_num_envs": 2,
                                                       "episode_length": 10, "log_every_env_steps": 8,
                                                       "eval_every_env_steps": 16, "checkpoint_every_env_steps": 1000})
    yield
    registry.unregister_algorithm("sweepfake")


@pytest.fixture(scope="module", autouse=True)
def compilation_cache(tmp_path_factory, persistent_xla_cache):
    """Persistent XLA cache for a module's tests: runs that differ only in seed build the
    same programs in fresh closures, so all but the first compile become cache hits."""
    with persistent_xla_cache(tmp_path_factory.getbasetemp() / "sweep_xla_cache"):
        yield
