"""A tiny, deterministic fake algorithm for run-engine / CLI tests.

``fake`` steps a real built-in env (``builtin:point_mass``) with a linear policy and
fits that policy by regression on the visited observations, so its TrainState has
the parts a real one has (params, optimiser state, env state with running stats,
RNG key, counters) while compiling in well under a second. ``nan_at_iteration``
makes ``loss/critic`` NaN from that iteration on; ``nan_params_at_iteration`` instead
writes NaN into the parameters at the end of that iteration, as a diverging update
does, while that iteration's metrics (computed before the update) stay finite.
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

TRACE_COUNT = {"n": 0}  # incremented whenever train_chunk / evaluate is traced (i.e. about to compile)


@dataclasses.dataclass(frozen=True)
class FakeConfig:
    learning_rate: float = 0.05
    iterations_per_chunk: int = 3
    unroll_length: int = 2
    hidden_sizes: tuple[int, ...] = (4,)
    nan_at_iteration: int = -1  # -1: never
    nan_params_at_iteration: int = -1  # -1: never
    max_envs: int = 64  # make_trainer refuses more envs ("impossible config")
    seed: int = 0  # also a RunConfig field: lets tests exercise ambiguous --set keys
    ballast: int = 0  # > 0: an incompressible random parameter of this many floats (large checkpoints)

    def __post_init__(self):
        if not self.learning_rate > 0:
            raise ValueError(f"learning_rate={self.learning_rate!r} is invalid; allowed: > 0")
        for name in ("iterations_per_chunk", "unroll_length", "max_envs"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)!r} is invalid; allowed: >= 1")
        if not self.hidden_sizes or min(self.hidden_sizes) < 1:
            raise ValueError(f"hidden_sizes={self.hidden_sizes!r} is invalid; allowed: positive ints")


class FakeState(NamedTuple):
    params: Any
    opt_state: Any
    env_state: Any
    key: jax.Array
    env_steps: jax.Array
    iteration: jax.Array


def make_fake_trainer(config: FakeConfig, env: Any, eval_env: Any) -> Trainer:
    if env.num_envs > config.max_envs:
        raise ValueError(f"num_envs={env.num_envs} exceeds max_envs={config.max_envs}")
    spec = env.spec
    obs_size, act_size = spec.obs_size, spec.action_size
    tx = optax.adam(config.learning_rate)
    steps_per_chunk = config.iterations_per_chunk * config.unroll_length * env.num_envs

    def policy(params, obs):
        return jnp.tanh(obs @ params["w"] + params["h"].sum() * 0.0)

    def loss_fn(params, obs):
        target = -jnp.clip(obs[:, :act_size], -1.0, 1.0)
        return jnp.mean((policy(params, obs) - target) ** 2)

    def init(key):  # traced by jax.eval_shape to build the restore target: not counted
        pkey, ekey, key = jax.random.split(key, 3)
        params = {"w": 0.1 * jax.random.normal(pkey, (obs_size, act_size)),
                  "h": jnp.zeros((config.hidden_sizes[0],))}
        if config.ballast > 0:  # its own stream: the other draws stay those of a run without it
            params["ballast"] = jax.random.normal(jax.random.fold_in(key, 7), (config.ballast,))
        return FakeState(params, tx.init(params), env.reset(ekey), key,
                         jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))

    def iteration(state, _):
        def step(env_state, _):
            obs = env_state.obs
            env_state, tr = env.step(env_state, policy(state.params, obs))
            return env_state, (obs, tr.reward)

        env_state, (obs, reward) = jax.lax.scan(step, state.env_state, None, length=config.unroll_length)
        loss, grads = jax.value_and_grad(loss_fn)(state.params, obs.reshape(-1, obs_size))
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        it = state.iteration + 1
        poisoned = jnp.logical_and(config.nan_at_iteration >= 0, it >= config.nan_at_iteration)
        params = jax.tree.map(lambda p: jnp.where(it == config.nan_params_at_iteration, jnp.nan, p), params)
        metrics = {"loss/critic": jnp.where(poisoned, jnp.nan, loss), "train/reward_mean": reward.mean(),
                   "dual/fake": jnp.float32(1.0)}
        new = FakeState(params, opt_state, env_state, jax.random.fold_in(state.key, 1),
                        state.env_steps + config.unroll_length * env.num_envs, it)
        return new, metrics

    @jax.jit
    def train_chunk(state):
        TRACE_COUNT["n"] += 1
        state, metrics = jax.lax.scan(iteration, state, None, length=config.iterations_per_chunk)
        return state, jax.tree.map(jnp.mean, metrics)

    @jax.jit
    def evaluate(state, key):
        TRACE_COUNT["n"] += 1
        from mpo_jax.envs import evaluate_episodes

        out = evaluate_episodes(eval_env, lambda obs, _k: policy(state.params, obs), key)
        return {"eval/return_mean": out["return_mean"], "eval/return_std": out["return_std"],
                "eval/return_min": out["returns"].min(), "eval/return_max": out["returns"].max(),
                "eval/length_mean": out["length_mean"]}

    return Trainer(init=init, train_chunk=train_chunk, evaluate=evaluate,
                   env_steps_per_chunk=steps_per_chunk, spec=spec)


@pytest.fixture(autouse=True, scope="session")
def fake_algorithm():
    registry.register_algorithm("fake", FakeConfig, make_fake_trainer,
                                default_run_overrides={"env": "builtin:point_mass", "num_envs": 4,
                                                       "eval_num_envs": 3, "episode_length": 10})
    yield
    registry.unregister_algorithm("fake")


@pytest.fixture(scope="module", autouse=True)
def compilation_cache(tmp_path_factory, persistent_xla_cache):
    """Persistent XLA cache for this module's tests: every test builds a fresh trainer
    (new closures, same programs), so all but the first compile become cache hits."""
    with persistent_xla_cache(tmp_path_factory.getbasetemp() / "xla_cache"):
        yield


@pytest.fixture
def trace_count():
    return TRACE_COUNT
