"""Every field declared vmappable really can be traced: make_trainer accepts tracers for
all of them at once, and the vmapped program has the shapes of the unbatched one."""

import jax
import jax.numpy as jnp
import pytest

from mpo_jax.agents import registry
from mpo_jax.configs import field_names
from mpo_jax.envs import make_env
from mpo_jax.sweep.vmappable import batch_key, replace_unchecked

CONFIGS = {
    "mpo": dict(policy_hidden_sizes=(8,), critic_hidden_sizes=(8,), num_samples=2, batch_sequences=2,
                sequence_length=2, unroll_length=1, sgd_steps_per_iteration=1, iterations_per_chunk=1,
                replay_capacity=64, min_replay_size=8),
    "vmpo": dict(policy_hidden_sizes=(8,), value_hidden_sizes=(8,)),
    "trpo": dict(policy_hidden_sizes=(8,), value_hidden_sizes=(8,), unroll_length=4, iterations_per_chunk=1),
    "npg": dict(policy_hidden_sizes=(8,), value_hidden_sizes=(8,), unroll_length=4, iterations_per_chunk=1),
}


@pytest.mark.parametrize("name", registry.KNOWN_ALGORITHMS)
def test_declared_fields_trace_through_make_trainer(name):
    algorithm = registry.get_algorithm(name)
    fields = sorted(algorithm.vmappable_fields)
    assert fields and set(fields) <= set(field_names(algorithm.config_cls))
    cfg = algorithm.config_cls(**CONFIGS[name])
    env, eval_env = make_env("builtin:point_mass", 4), make_env("builtin:point_mass", 2)
    single = algorithm.make_trainer(cfg, env, eval_env)
    hp = {f: jnp.full((3,), float(getattr(cfg, f)), jnp.float32) for f in fields}

    def build(h):
        return algorithm.make_trainer(replace_unchecked(cfg, h), env, eval_env)

    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    state = jax.eval_shape(jax.vmap(lambda h, k: build(h).init(k)), hp, keys)
    new_state, metrics = jax.eval_shape(jax.vmap(lambda h, s: build(h).train_chunk(s)), hp, state)
    one = jax.eval_shape(single.init, keys[0])
    one_new, one_metrics = jax.eval_shape(single.train_chunk, one)
    assert jax.tree.map(lambda x: (x.shape[1:], x.dtype), new_state) == jax.tree.map(lambda x: (x.shape, x.dtype), one_new)
    assert set(metrics) == set(one_metrics)
    out = jax.eval_shape(jax.vmap(lambda h, s, k: build(h).evaluate(s, k)), hp, state, keys)
    assert out["eval/return_mean"].shape == (3,)


def test_batch_key_ignores_seed_and_vmappable_fields_only():
    from mpo_jax.configs import RunConfig

    mpo = registry.get_algorithm("mpo").config_cls
    run = RunConfig(env="builtin:pendulum")
    base = batch_key("mpo", run, mpo())
    assert batch_key("mpo", RunConfig(env="builtin:pendulum", seed=5), mpo(critic_learning_rate=1e-4, discount=0.9)) == base
    assert batch_key("mpo", run, mpo(num_samples=8)) != base
    assert batch_key("mpo", RunConfig(env="builtin:pendulum", num_envs=8), mpo()) != base
    assert batch_key("mpo", run, mpo(init_std=0.3)) != base  # a flax module attribute: not vmappable


def test_replace_unchecked_skips_validation_and_names_unknown_fields():
    mpo = registry.get_algorithm("mpo").config_cls
    tracer_like = jnp.float32(-1.0)  # would fail __post_init__ ("> 0")
    out = replace_unchecked(mpo(), {"epsilon": tracer_like})
    assert out.epsilon is tracer_like and mpo().epsilon == 0.1
    with pytest.raises(KeyError, match="no fields"):
        replace_unchecked(mpo(), {"epsilonn": 1.0})
