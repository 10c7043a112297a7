"""Checks of data-parallel training on 4 forced CPU devices, run by tests/test_parallel.py.

Runs as a script in a fresh process (``XLA_FLAGS`` must be set before JAX starts)
and prints one JSON object of results; the test module asserts on it, so every
check is reported separately while the process (and its compilations) is shared.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
import traceback

assert "--xla_force_host_platform_device_count=4" in os.environ.get("XLA_FLAGS", "")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.sharding import NamedSharding  # noqa: E402
from jax.sharding import PartitionSpec as P  # noqa: E402

from mpo_jax import parallel, replay as replay_lib  # noqa: E402
from mpo_jax.envs import make_env  # noqa: E402
from mpo_jax.losses import vmpo as vmpo_losses  # noqa: E402
from mpo_jax.running_stats import RunningStats, update_stats  # noqa: E402

RESULTS: dict = {}


def check(fn=None, *, default=True):
    """Runs ``fn`` now and records its result; ``PARALLEL_CHECKS=a,b`` runs only those
    (checks with ``default=False`` run only when named)."""
    if fn is None:
        return lambda f: check(f, default=default)
    only = os.environ.get("PARALLEL_CHECKS")
    if (only and fn.__name__ not in only.split(",")) or (not only and not default):
        return fn
    start = time.perf_counter()
    try:
        RESULTS[fn.__name__] = fn()
        RESULTS[fn.__name__]["seconds"] = round(time.perf_counter() - start, 1)
    except Exception:  # reported to the test, which fails with the traceback
        RESULTS[fn.__name__] = {"error": traceback.format_exc()[-3000:]}
    return fn


def tree_max_diff(a, b) -> float:
    leaves = [
        float(np.max(np.abs(np.asarray(x, np.float64) - np.asarray(y, np.float64))))
        for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)) if np.size(x)
    ]
    return max(leaves)


def run_pair(module, config, task, num_envs, chunks=1, **env_kwargs):
    """(state, metrics) of the same run on 1 and on 4 devices, plus the init state."""
    env, eval_env = make_env(task, num_envs, **env_kwargs), make_env(task, 2, **env_kwargs)
    out = {}
    for n in (1, 4):
        trainer = module.make_trainer(config, env, eval_env, devices=n)
        state = trainer.init(jax.random.PRNGKey(3))
        if n == 1:
            out["init"] = jax.device_get(state)
        for _ in range(chunks):
            state, metrics = trainer.train_chunk(state)
        out[n] = (state, jax.device_get(metrics), trainer)
    return out


def compare(out, extra=None) -> dict:
    (s1, m1, _), (s4, m4, _) = out[1], out[4]
    host1, host4 = jax.device_get(s1), jax.device_get(s4)
    result = {
        "params_diff": tree_max_diff(host1.params, host4.params),
        "params_scale": float(max(np.max(np.abs(x)) for x in jax.tree.leaves(host1.params))),
        "params_moved": tree_max_diff(host1.params, out["init"].params),
        "state_diff": tree_max_diff(host1, host4),
        "metrics_rel_diff": max(abs(float(m1[k]) - float(m4[k])) / (1.0 + abs(float(m1[k]))) for k in m1),
        "metric_keys_equal": sorted(m1) == sorted(m4),
        "obs_spec": str(s4.env_state.obs.sharding.spec),
        "obs_devices": len(s4.env_state.obs.sharding.device_set),
        "iteration": int(host4.iteration),
        "env_steps": [int(host1.env_steps), int(host4.env_steps)],
    }
    result.update(extra or {})
    return result


@check
def mpo_equivalence():
    """On a task that terminates: MPO masks terminal states out of its E- and
    M-step means, so each device's share of the batch keeps a different number of
    states and the masked means must be taken over the global batch."""
    from mpo_jax.agents import mpo

    config = mpo.MPOConfig(
        policy_hidden_sizes=(8,), critic_hidden_sizes=(8,), num_samples=3, batch_sequences=8,
        sequence_length=3, unroll_length=2, sgd_steps_per_iteration=2, iterations_per_chunk=3,
        replay_capacity=256, min_replay_size=24,
    )
    # The mass starts in [-1, 1]^2 and the episode ends once it leaves [-0.6, 0.6]^2:
    # most episodes end after one step, a different number in each device's envs.
    out = run_pair(mpo, config, "builtin:point_mass", 8, terminate_on_exit=True, bound=0.6)
    replay = jax.device_get(out[1][0].replay)
    filled = np.asarray(replay.data.discount)[: int(replay.filled)]  # [C, E]
    terminals_per_device = (filled == 0).reshape(filled.shape[0], 4, -1).sum(axis=(0, 2))
    return compare(out, {"replay_spec": str(out[4][0].replay.data.obs.sharding.spec),
                         "terminals_per_device": terminals_per_device.tolist()})


def vmpo_config(**kw):
    from mpo_jax.agents import vmpo

    base = dict(policy_hidden_sizes=(8,), value_hidden_sizes=(8,), unroll_length=4, num_epochs=2,
                num_minibatches=2, iterations_per_chunk=3)
    base.update(kw)
    return vmpo.VMPOConfig(**base)


@check
def vmpo_equivalence():
    from mpo_jax.agents import vmpo

    out = run_pair(vmpo, vmpo_config(popart=True), "builtin:pendulum", 8)
    result = compare(out)
    # Checkpoint round trip into the sharded layout, then one more chunk on it.
    from mpo_jax.runs.checkpoint import CheckpointStore, abstract_state

    state, _, trainer = out[4]
    before = jax.device_get(state)
    with tempfile.TemporaryDirectory() as tmp:
        store = CheckpointStore(os.path.join(tmp, "ckpt"))
        store.save(1, state, {"env_steps": 1})
        store.close()
        store = CheckpointStore(os.path.join(tmp, "ckpt"), read_only=True)
        target = abstract_state(trainer.init, jax.random.PRNGKey(3), shardings=trainer.state_sharding)
        restored, _ = store.restore(1, target)
        store.close()
    result["restored_diff"] = tree_max_diff(before, jax.device_get(restored))
    result["restored_obs_spec"] = str(restored.env_state.obs.sharding.spec)
    result["restored_params_devices"] = len(jax.tree.leaves(restored.params)[0].sharding.device_set)
    state2, metrics2 = trainer.train_chunk(restored)
    result["after_restore_iteration"] = int(state2.iteration)
    result["after_restore_finite"] = bool(all(np.isfinite(float(v)) for v in jax.device_get(metrics2).values()))
    return result


@check
def vmpo_discrete_equivalence():
    from mpo_jax.agents import vmpo

    return compare(run_pair(vmpo, vmpo_config(), "builtin:cartpole", 8))


@check(default=False)
def mjx_equivalence():
    """A Brax task on MJX (cached resets, a real simulator state pytree)."""
    from mpo_jax.agents import vmpo

    config = vmpo_config(unroll_length=2, num_epochs=1, num_minibatches=1, iterations_per_chunk=2)
    env, eval_env = make_env("brax:inverted_pendulum", 4), make_env("brax:inverted_pendulum", 1)
    out = {}
    for n in (1, 4):
        trainer = vmpo.make_trainer(config, env, eval_env, devices=n)
        state, metrics = trainer.train_chunk(trainer.init(jax.random.PRNGKey(0)))
        out[n] = jax.device_get((state.params, state.env_state.obs, state.env_state.obs_stats, metrics))
        if n == 1:
            init_params = jax.device_get(trainer.init(jax.random.PRNGKey(0)).params)
    return {"diff": tree_max_diff(out[1], out[4]), "moved": tree_max_diff(out[1][0], init_params),
            "reset_mode": env.reset_mode, "iteration": int(state.iteration),
            "cache_spec": str(jax.tree.leaves(state.env_state.reset_cache)[0].sharding.spec)}


@check
def topk_across_devices():
    """Top-k over devices vs an independent numpy top-k of the concatenated batch, with ties."""
    rng = np.random.default_rng(1)
    adv = rng.integers(-3, 4, size=32).astype(np.float32)  # many ties at the threshold
    mesh = jax.sharding.Mesh(np.asarray(jax.devices()), ("data",))
    fraction = 0.3
    k = vmpo_losses.num_top_samples(32, fraction)

    def device(a):
        _, extras = vmpo_losses.temperature_loss(a, jnp.float32(0.8), jnp.float32(0.1), fraction, axis_name="data")
        return extras.mask, extras.weights, extras.threshold[None]

    fn = jax.jit(jax.shard_map(device, mesh=mesh, in_specs=P("data"), out_specs=(P("data"), P("data"), P("data"))))
    mask, weights, threshold = jax.device_get(fn(jnp.asarray(adv)))
    _, single = vmpo_losses.temperature_loss(jnp.asarray(adv), jnp.float32(0.8), jnp.float32(0.1), fraction)
    order = np.argsort(-adv, kind="stable")[:k]  # k largest, ties to the lower index
    want = np.zeros(32, np.float32)
    want[order] = 1.0
    w = np.where(want > 0, np.exp((adv - adv.max()) / 0.8), 0.0)
    return {
        "mask_equals_numpy": bool(np.array_equal(mask, want)),
        "mask_equals_single": bool(np.array_equal(mask, np.asarray(single.mask))),
        "weights_err": float(np.max(np.abs(weights - w / w.sum()))),
        "thresholds": [float(t) for t in threshold] + [float(adv[order[-1]])],
        "num_ties_at_threshold": int(np.sum(adv == adv[order[-1]])),
        "kept": int(mask.sum()), "k": k,
    }


@check
def replay_sampling_is_the_global_sample():
    """Sharded sampling gives exactly the single-device batch (bitwise), in order."""
    capacity, num_envs = 12, 8
    rng = np.random.default_rng(2)
    data = {"x": jnp.asarray(rng.normal(size=(capacity, num_envs, 3)), jnp.float32),
            "r": jnp.asarray(rng.normal(size=(capacity, num_envs)), jnp.float32)}
    buf = replay_lib.ReplayState(data, jnp.asarray(5, jnp.int32), jnp.asarray(10, jnp.int32))
    key = jax.random.PRNGKey(7)
    want = replay_lib.sample_sequences(buf, key, 8, 4)
    mesh = jax.sharding.Mesh(np.asarray(jax.devices()), ("data",))
    specs = replay_lib.ReplayState({"x": P(None, "data"), "r": P(None, "data")}, P(), P())

    def device(b):
        return replay_lib.sample_sequences_sharded(b, key, 8, 4, "data", 4)

    got = jax.jit(jax.shard_map(device, mesh=mesh, in_specs=(specs,),
                                out_specs={"x": P(None, "data"), "r": P(None, "data")}))(buf)
    return {"equal": bool(all(np.array_equal(np.asarray(got[k]), np.asarray(want[k])) for k in want)),
            "shape": list(got["x"].shape)}


@check
def obs_stats_merge_devices():
    rng = np.random.default_rng(3)
    batch = jnp.asarray(rng.normal(2.0, 3.0, size=(16, 5)), jnp.float32)
    prior = RunningStats(jnp.asarray(rng.normal(size=5), jnp.float32),
                         jnp.asarray(rng.uniform(0.5, 2.0, size=5), jnp.float32), jnp.float32(40.0))
    mesh = jax.sharding.Mesh(np.asarray(jax.devices()), ("data",))
    fn = jax.jit(jax.shard_map(lambda s, b: update_stats(s, b, axis_name="data"), mesh=mesh,
                               in_specs=(P(), P("data")), out_specs=P()))
    got = fn(prior, batch)
    # Independent reference: moments of the union of the prior's 40 virtual samples and the batch.
    x = np.asarray(batch, np.float64)
    n0, m0, v0 = 40.0, np.asarray(prior.mean, np.float64), np.asarray(prior.var, np.float64)
    n = n0 + len(x)
    mean = (n0 * m0 + x.sum(0)) / n
    second = (n0 * (v0 + m0**2) + (x**2).sum(0)) / n
    return {"mean_err": float(np.max(np.abs(np.asarray(got.mean) - mean))),
            "var_err": float(np.max(np.abs(np.asarray(got.var) - (second - mean**2)))),
            "count": float(got.count)}


@check
def errors():
    from mpo_jax.agents import mpo, vmpo
    from mpo_jax.runs import prepare
    from mpo_jax.runs.errors import UsageError

    messages = {}

    def capture(name, fn, exc=(ValueError, UsageError)):
        try:
            fn()
            messages[name] = None
        except exc as e:
            messages[name] = str(e)

    mpo_cfg = mpo.MPOConfig(policy_hidden_sizes=(8,), critic_hidden_sizes=(8,), batch_sequences=8,
                            replay_capacity=256, min_replay_size=24)
    capture("num_envs", lambda: mpo.make_trainer(mpo_cfg, make_env("builtin:pendulum", 6),
                                                 make_env("builtin:pendulum", 2), devices=4))
    capture("batch_sequences", lambda: mpo.make_trainer(
        mpo.MPOConfig(policy_hidden_sizes=(8,), critic_hidden_sizes=(8,), batch_sequences=6,
                      replay_capacity=256, min_replay_size=24),
        make_env("builtin:pendulum", 8), make_env("builtin:pendulum", 2), devices=4))
    capture("minibatch", lambda: vmpo.make_trainer(
        vmpo_config(unroll_length=3, num_minibatches=4), make_env("builtin:pendulum", 4),
        make_env("builtin:pendulum", 2), devices=4))
    capture("too_many", lambda: parallel.DataParallel(8))
    capture("trpo", lambda: prepare.prepare_new_run(
        algo="trpo", env="builtin:pendulum", num_envs=8, devices=2, out=tempfile.mkdtemp()))
    capture("auto_split", lambda: prepare.prepare_new_run(
        algo="vmpo", env="builtin:pendulum", num_envs=6, devices=0, out=tempfile.mkdtemp()))
    capture("run_too_many", lambda: prepare.prepare_new_run(
        algo="vmpo", env="builtin:pendulum", num_envs=8, devices=5, out=tempfile.mkdtemp()))
    # devices=0 resolves to all 4 for vmpo, and to 1 for trpo (no data-parallel trainer).
    vmpo_run = prepare.prepare_new_run(algo="vmpo", env="builtin:pendulum", num_envs=8, devices=0,
                                      out=tempfile.mkdtemp(), preset="cpu")
    trpo_run = prepare.prepare_new_run(algo="trpo", env="builtin:pendulum", num_envs=8, devices=0,
                                      out=tempfile.mkdtemp())
    messages["auto_vmpo_sharded"] = vmpo_run.trainer.state_sharding is not None
    messages["auto_trpo_sharded"] = getattr(trpo_run.trainer, "state_sharding", None) is not None
    return messages


@check
def benchmark():
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    from benchmarks import scaling_devices

    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "scaling.json")
        scaling_devices.run(["--algos", "vmpo", "--envs", "builtin:catch", "--num-envs", "8", "--devices", "1,4",
                             "--chunks", "1", "--out", out] + [
                                 arg for kv in ("iterations_per_chunk=1", "num_epochs=1", "num_minibatches=1",
                                                "unroll_length=2", "policy_hidden_sizes=8",
                                                "value_hidden_sizes=8") for arg in ("--set", kv)])
        with open(out) as f:
            return json.load(f)


if __name__ == "__main__":
    print(json.dumps(RESULTS))
    sys.exit(0)
