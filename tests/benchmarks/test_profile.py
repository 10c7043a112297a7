"""benchmarks.profile: a trace's device kernels summarised per program against a hand-made
trace, and the timing harness's traced chunks on the CPU."""

import gzip
import json
import re

import jax
import pytest

from benchmarks import common, profile, sps


def _write(path, events):
    path.parent.mkdir(parents=True, exist_ok=True)
    with gzip.open(path, "wt") as f:
        json.dump({"traceEvents": events}, f)


def test_summary_groups_device_kernels_by_program_and_unions_overlaps(tmp_path):
    meta = [{"ph": "M", "name": "process_name", "pid": 1, "args": {"name": "/device:GPU:0"}},
            {"ph": "M", "name": "process_name", "pid": 2, "args": {"name": "/host:CPU"}}]
    k = lambda name, ts, dur, module, tid=1: {"ph": "X", "pid": 1, "tid": tid, "name": name, "ts": ts,  # noqa: E731
                                             "dur": dur, "args": {"hlo_module": module}}
    events = meta + [
        k("fusion_1", 0.0, 10.0, "jit_train"), k("fusion_2", 5.0, 10.0, "jit_train", tid=2),  # overlap: union 15
        k("fusion_1", 40.0, 10.0, "jit_train"),  # a gap of 25 before it: span 50, busy 25
        k("loop_fusion", 100.0, 4.0, "jit_eval"),
        {"ph": "X", "pid": 1, "tid": 1, "name": "memcpy", "ts": 200.0, "dur": 2.0},  # no program name
        {"ph": "X", "pid": 2, "tid": 9, "name": "PjitFunction", "ts": 0.0, "dur": 500.0},  # host: left out
    ]
    _write(tmp_path / "plugins" / "profile" / "run" / "perfetto_trace.json.gz", events)
    s = profile.summarise(tmp_path)
    assert list(s) == ["/device:GPU:0"]
    gpu = s["/device:GPU:0"]
    assert list(gpu) == ["(all)", "jit_train", "jit_eval", "?"]  # the busiest program first
    assert gpu["(all)"] == {"kernels": 5, "busy_us": 31.0, "span_us": 202.0, "arg_keys": ["hlo_module"]}
    assert gpu["jit_train"]["kernels"] == 3 and gpu["jit_train"]["busy_us"] == 25.0
    assert gpu["jit_train"]["span_us"] == 50.0
    assert gpu["jit_train"]["top"] == [["fusion_1", 2, 20.0], ["fusion_2", 1, 10.0]]
    assert gpu["jit_eval"] == {"kernels": 1, "busy_us": 4.0, "span_us": 4.0, "top": [["loop_fusion", 1, 4.0]],
                               "scopes": [["(no op name)", 1, 4.0]]}
    assert gpu["?"]["kernels"] == 1
    with pytest.raises(FileNotFoundError, match="no perfetto_trace.json.gz"):
        profile.summarise(tmp_path / "empty_dir_that_is_missing")


def test_scopes_of_op_names_and_kernel_time_per_scope(tmp_path):
    assert profile.scope_of("jit(train_chunk)/while/body/while/body/critic/dot_general") == "critic"
    assert profile.scope_of("jit(train_chunk)/while/body/transpose(jvp(critic))/dot_general") == "critic (grad)"
    assert profile.scope_of("jit(f)/jit(sgd_step)/jvp(jit(critic_fn))/vmap(mul)/add") == "sgd_step/critic_fn"
    assert profile.scope_of("jit(f)/while/body/rollout/jit(step)/cond/branch_1/mul", depth=3) == "rollout/step"
    assert profile.scope_of("jit(f)/add") == "(top)"
    assert profile.scope_of(None) == "(no op name)"
    meta = [{"ph": "M", "name": "process_name", "pid": 1, "args": {"name": "/device:GPU:0"}}]
    k = lambda ts, dur, op: {"ph": "X", "pid": 1, "tid": 1, "name": "fusion", "ts": ts, "dur": dur,  # noqa: E731
                             "args": {"hlo_module": "jit_train", "tf_op": op}}
    events = meta + [k(0.0, 3.0, "jit(train)/critic/dot"), k(5.0, 4.0, "jit(train)/transpose(jvp(critic))/dot"),
                     k(10.0, 1.0, "jit(train)/critic/add"), k(20.0, 2.0, "jit(train)/optimizer/mul")]
    _write(tmp_path / "t" / "perfetto_trace.json.gz", events)
    train = profile.summarise(tmp_path)["/device:GPU:0"]["jit_train"]
    assert train["scopes"] == [["critic", 2, 4.0], ["critic (grad)", 1, 4.0], ["optimizer", 1, 2.0]]


def test_the_mpo_steps_parts_carry_their_scopes_into_the_compiled_program():
    from mpo_jax.agents.mpo import MPOConfig, make_trainer
    from mpo_jax.envs import make_env

    config = MPOConfig(policy_hidden_sizes=(8,), critic_hidden_sizes=(8,), num_samples=4, batch_sequences=4,
                       sequence_length=4, unroll_length=2, sgd_steps_per_iteration=1, iterations_per_chunk=1,
                       replay_capacity=256, min_replay_size=16)
    trainer = make_trainer(config, make_env("builtin:point_mass", 2), make_env("builtin:point_mass", 2))
    state = trainer.init(jax.random.PRNGKey(0))
    # The compiled program's op names: the ones a device trace's kernels carry as tf_op.
    text = trainer.train_chunk.lower(state).compile().as_text()
    scopes = {profile.scope_of(name, depth=1) for name in re.findall(r'op_name="([^"]+)"', text)}
    for part in ("rollout", "replay_insert", "replay_sample", "target_policy", "critic", "critic (grad)",
                 "online_policy (grad)", "e_step", "m_step (grad)", "optimizer", "target_update", "metrics"):
        assert part in scopes, (part, sorted(scopes))


def test_peer_updates_from_the_peer_config():
    sac = {"config": {"num_envs": 128, "grad_updates_per_step": 8, "action_repeat": 1}, "profiled_steps": 64_000}
    assert sps.peer_updates("sac", sac) == 500 * 8
    ppo = {"config": {"batch_size": 256, "num_minibatches": 32, "unroll_length": 30, "num_updates_per_batch": 16,
                      "action_repeat": 1}, "profiled_steps": 2 * 256 * 32 * 30}
    assert sps.peer_updates("ppo", ppo) == 2 * 32 * 16
    assert sps.peer_updates("sac", {"config": {}, "profiled_steps": 10}) is None


def test_the_timing_harness_traces_extra_chunks_after_timing(tmp_path):
    config = common.make_config("trpo", ["policy_hidden_sizes=(8,)", "value_hidden_sizes=(8,)", "unroll_length=8",
                                         "iterations_per_chunk=2"])
    r = common.measure_train_rate("trpo", "builtin:pendulum", 4, 1, config, profile_dir=str(tmp_path / "p"))
    assert r["profile"] == {}  # a CPU trace holds no device kernels
    assert profile.newest_trace(tmp_path / "p").is_file()
    assert r["train_sps"] > 0


def test_a_failing_profiler_costs_the_profile_not_the_rate(tmp_path, monkeypatch):
    def broken(directory):
        raise RuntimeError("no profiler here")

    monkeypatch.setattr(profile, "start", broken)
    config = common.make_config("trpo", ["policy_hidden_sizes=(8,)", "value_hidden_sizes=(8,)", "unroll_length=8",
                                         "iterations_per_chunk=2"])
    r = common.measure_train_rate("trpo", "builtin:pendulum", 4, 1, config, profile_dir=str(tmp_path / "p"))
    assert r["profile_error"] == "RuntimeError: no profiler here" and "profile" not in r
    assert r["train_sps"] > 0
