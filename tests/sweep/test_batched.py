"""Vmapped batches: the same seed and hyper-parameters give the same run as training alone."""

import json

import jax
import numpy as np
import pytest

from mpo_jax.runs import prepare
from mpo_jax.runs.metrics import read_metrics
from mpo_jax.sweep import runner
from mpo_jax.sweep.spec import RunSpec

# Timing and batch bookkeeping differ between the two ways by construction.
_TIMING = ("train/sps", "train/wall_s", "train/compile_s", "train/batch_agents", "eval/wall_s", "eval/compile_s")

MPO_TINY = (
    "run.num_envs=4", "run.eval_num_envs=2", "run.log_every_env_steps=40", "run.eval_every_env_steps=80",
    "run.checkpoint_every_env_steps=1000",
    "policy_hidden_sizes=16,16", "critic_hidden_sizes=16,16", "num_samples=4", "batch_sequences=4",
    "sequence_length=4", "unroll_length=2", "sgd_steps_per_iteration=2", "iterations_per_chunk=5",
    "replay_capacity=1024", "min_replay_size=64",
)


def _spec(name, algo, seed, overrides, steps, task="builtin:point_mass", preset="none"):
    return RunSpec(name=name, variant=name, task=task, seed=seed, hparams={}, overrides=tuple(overrides),
                   algo=algo, preset=preset, steps=steps)


def _assert_same_runs(dir_a, dir_b, names, rtol, atol):
    for name in names:
        a = read_metrics(dir_a / "runs" / name / "metrics.jsonl")
        b = read_metrics(dir_b / "runs" / name / "metrics.jsonl")
        assert len(a) == len(b) >= 2, name
        for ra, rb in zip(a, b):
            assert ra["env_steps"] == rb["env_steps"]
            keys = (set(ra) | set(rb)) - set(_TIMING)
            assert set(ra) - set(_TIMING) == set(rb) - set(_TIMING), name
            for key in keys:
                np.testing.assert_allclose(ra[key], rb[key], rtol=rtol, atol=atol, err_msg=f"{name} {key}")
        # Final parameters, restored from each run's last checkpoint.
        sa = prepare.prepare_resume(dir_a / "runs" / name).state
        sb = prepare.prepare_resume(dir_b / "runs" / name).state
        for la, lb in zip(jax.tree.leaves(sa.params), jax.tree.leaves(sb.params)):
            np.testing.assert_allclose(la, lb, rtol=rtol, atol=atol)


@pytest.mark.slow  # three MPO compiles (~60 s on 2 CPU cores)
def test_mpo_batch_of_two_seeds_and_learning_rates_matches_sequential_runs(tmp_path):
    specs = [_spec("a", "mpo", 0, MPO_TINY + ("critic_learning_rate=0.001", "policy_learning_rate=0.001"), 160),
             _spec("b", "mpo", 1, MPO_TINY + ("critic_learning_rate=0.0003", "policy_learning_rate=0.003"), 160)]
    batched = runner.execute_unit(specs, tmp_path / "vmap", vmap=True)
    alone = runner.execute_unit(specs, tmp_path / "seq", vmap=False)
    assert batched == alone == {"a": "completed", "b": "completed"}
    summary = json.loads((tmp_path / "vmap" / "runs" / "a" / "summary.json").read_text())
    assert summary["batch_size"] == 2
    assert summary["batched_fields"] == ["critic_learning_rate", "policy_learning_rate"]
    _assert_same_runs(tmp_path / "vmap", tmp_path / "seq", ["a", "b"], rtol=2e-3, atol=2e-4)
    # The two members really differ (different seeds and rates).
    ra = read_metrics(tmp_path / "vmap" / "runs" / "a" / "metrics.jsonl")[-1]
    rb = read_metrics(tmp_path / "vmap" / "runs" / "b" / "metrics.jsonl")[-1]
    assert ra["loss/critic"] != rb["loss/critic"]


def test_a_member_whose_state_diverges_behind_finite_metrics_is_stopped_unsaved(tmp_path):
    base = ("run.total_env_steps=64", "run.checkpoint_every_env_steps=16", "run.eval_every_env_steps=1000")
    specs = [_spec("ok", "sweepfake", 0, base, 64),
             _spec("diverged", "sweepfake", 1, base + ("poison_params=1.0",), 64)]
    assert runner.execute_unit(specs, tmp_path / "vmap", vmap=True) == {"ok": "completed", "diverged": "nan"}
    run = tmp_path / "vmap" / "runs" / "diverged"
    summary = json.loads((run / "summary.json").read_text())
    assert summary["nan"]["where"] == "training state" and summary["nan"]["metric"].startswith(".params")
    assert summary["env_steps"] == 16 and "last good checkpoint: none" in summary["message"]
    ckpts = run / "checkpoints"
    assert not ckpts.exists() or not any(p.name.isdigit() for p in ckpts.iterdir())
    ok = tmp_path / "vmap" / "runs" / "ok" / "checkpoints"
    assert sorted(int(p.name) for p in ok.iterdir() if p.name.isdigit())[-1] == 64


def test_fake_batch_with_a_poisoned_member_keeps_the_others_training(tmp_path):
    base = ("run.total_env_steps=64",)
    specs = [_spec("ok0", "sweepfake", 0, base + ("learning_rate=0.05",), 64),
             _spec("nan", "sweepfake", 1, base + ("learning_rate=0.05", "poison=1.0"), 64),
             _spec("ok1", "sweepfake", 2, base + ("learning_rate=0.2",), 64)]
    batched = runner.execute_unit(specs, tmp_path / "vmap", vmap=True)
    assert batched == {"ok0": "completed", "nan": "nan", "ok1": "completed"}
    nan_summary = json.loads((tmp_path / "vmap" / "runs" / "nan" / "summary.json").read_text())
    assert nan_summary["nan"]["metric"] == "loss/critic" and nan_summary["env_steps"] == 16
    assert read_metrics(tmp_path / "vmap" / "runs" / "nan" / "metrics.jsonl") == []
    alone = runner.execute_unit([specs[0], specs[2]], tmp_path / "seq", vmap=False)
    assert alone == {"ok0": "completed", "ok1": "completed"}
    _assert_same_runs(tmp_path / "vmap", tmp_path / "seq", ["ok0", "ok1"], rtol=1e-5, atol=1e-6)
