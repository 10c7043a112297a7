"""One host loop: a run trained from the command line, from the library, by a sweep one
run at a time and by a sweep as one vmapped program gives the same run."""

import json

import numpy as np
import pytest

from mpo_jax.cli.main import main
from mpo_jax.runs import loop, prepare
from mpo_jax.runs.metrics import read_metrics
from mpo_jax.runs.progress import PlainProgress
from mpo_jax.sweep import runner
from mpo_jax.sweep.spec import RunSpec

# Timing and batch bookkeeping differ between the entry points by construction.
TIMING = ("train/sps", "train/wall_s", "train/compile_s", "train/batch_agents", "eval/wall_s", "eval/compile_s")
TASK, SEED, STEPS, ENVS = "builtin:point_mass", 3, 96, 4
VMPO_TINY = ("policy_hidden_sizes=[8]", "value_hidden_sizes=[8]", "unroll_length=4", "num_epochs=1",
             "num_minibatches=1", "iterations_per_chunk=2", "log_every_env_steps=32", "eval_every_env_steps=64",
             "checkpoint_every_env_steps=64", "eval_num_envs=2")


def _curve(run_dir):
    """The run's metrics records without timing, and its summary's final evaluation."""
    records = [{k: v for k, v in r.items() if k not in TIMING} for r in read_metrics(run_dir / "metrics.jsonl")]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "completed"
    return records, summary["final_eval"]


def _spec(name, seed):
    sets = tuple(f"run.{s}" if s.startswith(("log_", "eval_", "checkpoint_")) else s for s in VMPO_TINY)
    return RunSpec(name=name, variant=name, task=TASK, seed=seed, hparams={}, overrides=(f"run.num_envs={ENVS}",) + sets,
                   algo="vmpo", preset="none", steps=STEPS)


@pytest.mark.slow  # five small V-MPO runs (four compiles)
def test_cli_library_and_sweep_runs_are_the_same_run(tmp_path):
    cli = tmp_path / "cli"
    assert main(["train", "--algo", "vmpo", "--env", TASK, "--num-envs", str(ENVS), "--steps", str(STEPS),
                 "--seed", str(SEED), "--preset", "none", "--out", str(cli), "--no-progress",
                 "--set", *VMPO_TINY]) == 0

    lib = tmp_path / "lib"
    prepared = prepare.prepare_new_run(algo="vmpo", env=TASK, steps=STEPS, seed=SEED, num_envs=ENVS, out=lib,
                                       overrides=VMPO_TINY, preset="none")
    lib.mkdir()
    [result] = loop.train_members([prepared], loop.OneRun(prepared.trainer), loop.RunDisplay(PlainProgress()))
    assert result.status == "completed" and result.exit_code == 0

    assert runner.execute_unit([_spec("alone", SEED)], tmp_path / "seq", vmap=False) == {"alone": "completed"}
    batch = runner.execute_unit([_spec("first", SEED), _spec("second", SEED + 1)], tmp_path / "vmap", vmap=True)
    assert batch == {"first": "completed", "second": "completed"}

    records, final = _curve(cli)
    assert len(records) >= 3 and any("eval/return_mean" in r for r in records)
    # The same program on the same inputs: equal to the last bit.
    assert _curve(lib) == (records, final)
    assert _curve(tmp_path / "seq" / "runs" / "alone") == (records, final)
    # A vmapped program computes the same run up to float reassociation.
    vrecords, vfinal = _curve(tmp_path / "vmap" / "runs" / "first")
    assert [sorted(r) for r in vrecords] == [sorted(r) for r in records]
    for a, b in zip(vrecords, records):
        for key in a:
            np.testing.assert_allclose(a[key], b[key], rtol=2e-3, atol=2e-4, err_msg=key)
    np.testing.assert_allclose(vfinal["eval/return_mean"], final["eval/return_mean"], rtol=2e-3, atol=2e-4)
    other, _ = _curve(tmp_path / "vmap" / "runs" / "second")
    assert other != vrecords  # the other seed is another run
