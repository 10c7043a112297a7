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


def _backend_compiles():
    """A context manager yielding a callable: XLA backend compilations since it was entered."""
    import contextlib

    from jax._src import dispatch, monitoring

    @contextlib.contextmanager
    def counting():
        count = [0]

        def listener(event, duration, **kw):
            if event == dispatch.BACKEND_COMPILE_EVENT:
                count[0] += 1

        monitoring.register_event_duration_secs_listener(listener)
        try:
            yield lambda: count[0]
        finally:
            monitoring.unregister_event_duration_listener(listener)

    return counting()


@pytest.mark.parametrize("members,program_cache", [(1, False), (1, True), (2, False)])
def test_programs_compiled_from_the_abstract_state_serve_the_first_calls(tmp_path, members, program_cache):
    """A new run compiles its chunk and evaluation from ``abstract_init`` while init runs: the
    executables must be the ones the calls with the concrete state then use. A plain jitted
    init returns uncommitted arrays and the program cache's committed ones; described with the
    other placement, the first calls would compile again."""
    import jax

    from mpo_jax import program_cache as pc
    from mpo_jax.sweep.batched import BatchedTrainer

    prepared = [prepare.prepare_new_run(algo="vmpo", env=TASK, steps=STEPS, seed=SEED + i, num_envs=ENVS,
                                        out=tmp_path / f"r{i}", overrides=VMPO_TINY, preset="none")
                for i in range(members)]
    p = prepared[0]
    if members == 1:
        trainer = p.trainer
        if program_cache:
            trainer = pc.cached_trainer(trainer, tmp_path / "cache", {"test": "abstract"})
            assert isinstance(trainer.init, pc.CachedProgram)
        program = loop.OneRun(trainer)
    else:
        env = prepare.env_factory(TASK, ENVS)
        eval_env = prepare.env_factory(TASK, p.run_config.eval_num_envs)
        program = BatchedTrainer(p.algorithm, [q.algo_config for q in prepared], env, eval_env,
                                 int(p.trainer.env_steps_per_chunk))
    keys = [jax.random.PRNGKey(SEED + i) for i in range(members)]
    eval_keys = [loop.eval_key(SEED + i, 0) for i in range(members)]
    abstract = program.abstract_init(keys)
    assert program.compile_chunk(abstract) is not None
    assert program.compile_evaluate(abstract, eval_keys) is not None
    state = program.init(keys)
    assert [(a.shape, a.dtype) for a in jax.tree.leaves(abstract)] == [(x.shape, x.dtype)
                                                                        for x in jax.tree.leaves(state)]
    with _backend_compiles() as compiles:
        jax.block_until_ready(program.evaluate(state, eval_keys))
        state, metrics = program.train_chunk(state)
        jax.block_until_ready(metrics)
        assert compiles() == 0
