"""Data-parallel training (``devices > 1``, :mod:`mpo_jax.parallel`).

The multi-device checks run in one subprocess with 4 forced CPU devices
(``tests/parallel_checks.py``: ``XLA_FLAGS`` must be set before JAX starts); each
test below asserts on one of its results. The rest runs in this process.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

import mpo_jax
from mpo_jax import parallel
from mpo_jax.cli import main as cli_main
from mpo_jax.runs.errors import UsageError
from mpo_jax.configs import RunConfig

ROOT = Path(__file__).resolve().parents[1]


def _benchmark_module():
    import importlib.util

    spec = importlib.util.spec_from_file_location("scaling_devices", ROOT / "benchmarks" / "scaling_devices.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _run_checks(only: str | None = None) -> dict:
    # Backend optimisation off: compiles ~40% faster; both runs of a pair use the same flags.
    flags = "--xla_force_host_platform_device_count=4 --xla_backend_optimization_level=0"
    env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu")
    env.pop("PARALLEL_CHECKS", None)
    if only:
        env["PARALLEL_CHECKS"] = only
    package_root = str(Path(mpo_jax.__file__).resolve().parents[1])
    env["PYTHONPATH"] = os.pathsep.join(p for p in (package_root, env.get("PYTHONPATH")) if p)
    result = subprocess.run([sys.executable, str(ROOT / "tests" / "parallel_checks.py")], env=env,
                            capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stderr[-4000:]
    return json.loads(result.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def checks():
    return _run_checks()


def _get(checks, name):
    value = checks[name]
    assert "error" not in value, value.get("error")
    return value


def _assert_same_run(r):
    # The sharded run ran on 4 devices with the env batch split ...
    assert r["obs_devices"] == 4 and r["obs_spec"] == "P('data',)"
    assert r["iteration"] == 3 and r["env_steps"][0] == r["env_steps"][1]
    # ... training moved the parameters, and both runs moved them to the same place.
    assert r["params_moved"] > 1e-3
    assert r["params_diff"] <= 1e-5 * max(1.0, r["params_scale"])
    assert r["params_diff"] < r["params_moved"] / 100
    assert r["state_diff"] < 1e-4  # every leaf: replay, env state, optimiser and dual states
    assert r["metric_keys_equal"] and r["metrics_rel_diff"] < 1e-4


def test_mpo_sharded_equals_single_device(checks):
    r = _get(checks, "mpo_equivalence")
    _assert_same_run(r)
    assert r["replay_spec"] == "P(None, 'data')"  # replay columns live with their envs
    # The task terminated, unevenly across the devices' envs, so the masked E- and
    # M-step means differ per device (fails if they are averaged device by device).
    assert sum(r["terminals_per_device"]) > 0 and len(set(r["terminals_per_device"])) > 1


def test_vmpo_sharded_equals_single_device_gaussian_with_popart(checks):
    _assert_same_run(_get(checks, "vmpo_equivalence"))


def test_vmpo_sharded_equals_single_device_discrete(checks):
    _assert_same_run(_get(checks, "vmpo_discrete_equivalence"))


def test_sharded_checkpoint_restores_into_the_sharded_layout_and_trains_on(checks):
    r = _get(checks, "vmpo_equivalence")
    assert r["restored_diff"] == 0.0
    assert r["restored_obs_spec"] == "P('data',)" and r["restored_params_devices"] == 4
    assert r["after_restore_iteration"] == 6 and r["after_restore_finite"]


@pytest.mark.simulator
def test_vmpo_sharded_equals_single_device_on_an_mjx_task():
    # MJX's solver is what needs shard_map's check_vma=False (mpo_jax.parallel).
    r = _get(_run_checks("mjx_equivalence"), "mjx_equivalence")
    assert r["reset_mode"] == "cached" and r["cache_spec"] == "P('data',)" and r["iteration"] == 2
    assert r["moved"] > 1e-4 and r["diff"] < 1e-5 and r["diff"] < r["moved"] / 100


def test_topk_across_devices_equals_topk_of_the_concatenated_batch(checks):
    r = _get(checks, "topk_across_devices")
    assert r["num_ties_at_threshold"] > 1  # the tie rule is exercised
    assert r["mask_equals_numpy"] and r["mask_equals_single"]
    assert r["kept"] == r["k"] == 10
    assert r["weights_err"] < 1e-6
    assert len(set(r["thresholds"])) == 1  # every device found the global threshold


def test_sharded_replay_sampling_is_exactly_the_global_sample(checks):
    r = _get(checks, "replay_sampling_is_the_global_sample")
    assert r["equal"] and r["shape"] == [4, 8, 3]


def test_observation_statistics_merge_all_devices(checks):
    r = _get(checks, "obs_stats_merge_devices")
    assert r["count"] == 56.0
    assert r["mean_err"] < 1e-5 and r["var_err"] < 1e-4


def test_bad_device_settings_are_reported_with_the_allowed_values(checks):
    m = _get(checks, "errors")
    assert "num_envs=6" in m["num_envs"] and "multiple of 4" in m["num_envs"]
    assert "batch_sequences=6" in m["batch_sequences"]
    assert "minibatch size=3" in m["minibatch"] and "multiple of 4" in m["minibatch"]
    assert "only 4 device" in m["too_many"] and "only 4 device" in m["run_too_many"]
    assert "trpo has no data-parallel trainer" in m["trpo"]
    assert "num_envs=6 does not split over 4 devices" in m["auto_split"]
    assert m["auto_vmpo_sharded"] is True and m["auto_trpo_sharded"] is False


def test_scaling_benchmark_writes_json_for_each_device_count(checks):
    r = _get(checks, "benchmark")
    assert r["device_count"] == 4
    rows = r["rows"]
    assert [row["devices"] for row in rows] == [1, 4]
    for row in rows:
        assert row["algo"] == "vmpo" and row["num_envs"] == 8
        assert row["env_steps_per_s"] > 0 and row["sgd_steps_per_s"] > 0
        assert row["env_steps_per_chunk"] == 8 * 2  # num_envs x unroll_length
    assert rows[0]["speedup"] == 1.0


# ---- in this process (one device) ----------------------------------------------------------


def test_single_device_functions_are_the_plain_computation():
    dp = parallel.DataParallel(1)
    assert not dp.sharded and dp.axis_name is None and dp.mesh is None
    key = jax.random.PRNGKey(0)
    mean, std = np.zeros((5, 2), np.float32), np.ones((5, 2), np.float32)
    sampler = lambda k, m, s: m + s * jax.random.normal(k, m.shape)
    np.testing.assert_array_equal(dp.sample_global(sampler, key, mean, std), sampler(key, mean, std))
    x = {"a": np.arange(4.0)}
    assert dp.pmean(x) is x and dp.psum(x) is x and dp.all_gather(x) is x and dp.local_slice(x) is x
    dp.check_split(7, "num_envs")  # anything splits over one device


def test_device_count_resolution():
    n = jax.device_count()
    assert parallel.resolve_devices(0) == n and parallel.resolve_devices(n) == n
    with pytest.raises(ValueError, match=f"only {n} device"):
        parallel.resolve_devices(n + 1)
    with pytest.raises(ValueError, match="devices=-1"):
        RunConfig(devices=-1)
    assert RunConfig().devices == 0
    counts = _benchmark_module().default_device_counts
    assert counts(8) == [1, 2, 4, 8] and counts(6) == [1, 2, 4, 6] and counts(1) == [1]


def test_distributed_arguments_from_flags_and_environment():
    env = {parallel.ENV_COORDINATOR: "10.0.0.1:1234", parallel.ENV_NUM_PROCESSES: "4",
           parallel.ENV_PROCESS_ID: "3"}
    want = {"coordinator_address": "10.0.0.1:1234", "num_processes": 4, "process_id": 3}
    assert parallel.distributed_kwargs(environ=env) == want
    assert parallel.distributed_kwargs("10.0.0.1:1234", 4, 3, environ={}) == want
    # Flags win over the environment.
    assert parallel.distributed_kwargs("h:1", 2, 0, environ=env) == {
        "coordinator_address": "h:1", "num_processes": 2, "process_id": 0}
    assert parallel.distributed_kwargs(environ={}) is None
    assert parallel.distributed_kwargs(num_processes=1, process_id=0, environ={}) is None
    with pytest.raises(ValueError, match="missing: process id"):
        parallel.distributed_kwargs("h:1", 2, environ={})
    with pytest.raises(ValueError, match="allowed: 0 .. 1"):
        parallel.distributed_kwargs("h:1", 2, 2, environ={})
    with pytest.raises(ValueError, match="not an integer"):
        parallel.distributed_kwargs(environ={parallel.ENV_NUM_PROCESSES: "two"})


def test_cli_flags_reach_jax_distributed_initialize(monkeypatch, capsys):
    calls = []
    monkeypatch.setattr(jax.distributed, "initialize", lambda **kw: calls.append(kw))
    for name in (parallel.ENV_COORDINATOR, parallel.ENV_NUM_PROCESSES, parallel.ENV_PROCESS_ID):
        monkeypatch.delenv(name, raising=False)
    parser = cli_main.build_parser()
    args = parser.parse_args(["train", "--coordinator", "10.0.0.1:1234", "--num-processes", "2",
                              "--process-id", "1", "--devices", "8"])
    assert args.devices == 8
    cli_main._initialize_distributed(args)
    assert calls == [{"coordinator_address": "10.0.0.1:1234", "num_processes": 2, "process_id": 1}]

    cli_main._initialize_distributed(parser.parse_args(["train"]))  # single process: not called
    assert len(calls) == 1

    with pytest.raises(UsageError, match="allowed: 0 .. 1"):
        cli_main._initialize_distributed(parser.parse_args(
            ["train", "--coordinator", "h:1", "--num-processes", "2", "--process-id", "5"]))
    # Through main(): a bad set is exit 2 before anything is built.
    code = cli_main.main(["train", "--coordinator", "h:1", "--num-processes", "2"])
    assert code == 2 and "missing: process id" in capsys.readouterr().err
    assert len(calls) == 1
