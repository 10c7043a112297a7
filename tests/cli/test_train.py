"""End-to-end run tests through ``main([...])`` with the fake algorithm (see conftest.py).

The fake run: 4 envs x 2 unroll x 3 iterations = 24 env steps per chunk.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from mpo_jax.runs.errors import UsageError
from mpo_jax.cli.main import main

PER_CHUNK = 24
INTERVALS = ["log_every_env_steps=48", "eval_every_env_steps=96", "checkpoint_every_env_steps=96"]
TIMING_KEYS = ("train/sps", "train/wall_s", "train/compile_s", "eval/wall_s", "eval/compile_s")


def train(out: Path, steps: int, *extra: str) -> int:
    return main(["train", "--algo", "fake", "--steps", str(steps), "--out", str(out), "--no-progress",
                 "--set", *INTERVALS, *extra])


def records(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]


def without_timing(recs: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in TIMING_KEYS} for r in recs]


def checkpoint_steps(run: Path) -> list[int]:
    return sorted(int(p.name) for p in (run / "checkpoints").iterdir() if p.name.isdigit())


def load_state_arrays(run: Path, step: int) -> dict:
    import orbax.checkpoint as ocp

    with ocp.StandardCheckpointer() as ckptr:
        tree = ckptr.restore((run / "checkpoints" / str(step) / "state").absolute())
    return ocp.tree.to_flat_dict(tree)


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory, fake_algorithm):
    """One short completed run (240 env steps), shared by read-only tests."""
    out = tmp_path_factory.mktemp("runs") / "done"
    assert train(out, 10 * PER_CHUNK) == 0
    return out


def test_run_dir_layout(finished_run):
    run = finished_run
    for name in ("config.json", "metrics.jsonl", "summary.json", "learning_curve.png", "tb", "checkpoints"):
        assert (run / name).exists(), name
    assert (run / "learning_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert any(p.name.startswith("events.out.tfevents") for p in (run / "tb").iterdir())

    config = json.loads((run / "config.json").read_text())
    assert config["algo"] == "fake"
    assert config["run"]["env"] == "builtin:point_mass" and config["run"]["total_env_steps"] == 240
    assert config["run"]["log_every_env_steps"] == 48
    assert config["algo_config"]["hidden_sizes"] == [4]
    assert {"jax", "mpo_jax"} <= set(config["versions"])

    recs = records(run)
    assert [r["env_steps"] for r in recs] == [48, 96, 144, 192, 240]
    for r in recs:
        assert {"env_steps", "train/sps", "train/wall_s", "train/iteration", "loss/critic", "dual/fake"} <= set(r)
    assert "train/compile_s" in recs[0]
    evals = [r["env_steps"] for r in recs if "eval/return_mean" in r]
    assert evals == [96, 192, 240]  # every eval interval, and always at the end
    assert {"eval/return_std", "eval/length_mean"} <= set(recs[-1])
    assert recs[-1]["train/iteration"] == 30

    # Checkpoints every 96 steps and at the end, keeping the newest 3.
    assert checkpoint_steps(run) == [96, 192, 240]
    summary = json.loads((run / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["env_steps"] == 240
    assert summary["last_checkpoint"].endswith("checkpoints/240")
    assert summary["final_eval"]["eval/return_mean"] == recs[-1]["eval/return_mean"]


def test_keep_checkpoints(tmp_path):
    out = tmp_path / "keep"
    assert train(out, 5 * PER_CHUNK, "checkpoint_every_env_steps=24", "keep_checkpoints=2") == 0
    assert checkpoint_steps(out) == [96, 120]


def test_resume_continues_the_same_curve(tmp_path, capsys):
    whole, split = tmp_path / "whole", tmp_path / "split"
    assert train(whole, 8 * PER_CHUNK) == 0
    assert train(split, 4 * PER_CHUNK) == 0
    assert records(split)[-1]["env_steps"] == 96
    assert main(["train", "--resume", str(split), "--steps", str(8 * PER_CHUNK), "--no-progress"]) == 0
    assert "resuming" in capsys.readouterr().out

    a, b = records(whole), records(split)
    assert [r["env_steps"] for r in b] == [48, 96, 144, 192]
    assert without_timing(a) == without_timing(b)
    assert "train/compile_s" in b[2]  # recompiled after the restart, reported again
    # Same final state, leaf for leaf (params, optimiser, env state, keys, counters).
    sa, sb = load_state_arrays(whole, 192), load_state_arrays(split, 192)
    assert sa.keys() == sb.keys()
    for k in sa:
        np.testing.assert_array_equal(np.asarray(sa[k]), np.asarray(sb[k]), err_msg=str(k))
    config = json.loads((split / "config.json").read_text())
    assert config["run"]["total_env_steps"] == 192 and len(config["resumes"]) == 1
    assert json.loads((split / "summary.json").read_text())["env_steps"] == 192


def test_resume_drops_records_after_the_checkpoint(tmp_path):
    run = tmp_path / "r"
    assert train(run, 4 * PER_CHUNK) == 0
    with open(run / "metrics.jsonl", "a") as f:  # as if it had logged past its last checkpoint, then died
        f.write(json.dumps({"env_steps": 120, "loss/critic": 1.0}) + "\n")
    assert main(["train", "--resume", str(run), "--steps", "144", "--no-progress"]) == 0
    assert [r["env_steps"] for r in records(run)] == [48, 96, 144]


def test_resume_refuses_a_metrics_file_damaged_before_its_last_line(finished_run, tmp_path, capsys, trace_count):
    # Rewriting it on resume would silently drop the damaged record.
    run = _copy_run(finished_run, tmp_path / "damaged")
    lines = (run / "metrics.jsonl").read_text().splitlines()
    lines[1] = lines[1][: len(lines[1]) // 2]
    (run / "metrics.jsonl").write_text("\n".join(lines) + "\n")
    before = {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}
    n = trace_count["n"]
    assert main(["train", "--resume", str(run), "--steps", "480", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "metrics.jsonl: line(s) 2 are not JSON objects" in err and err.count("\n") == 1, err
    assert trace_count["n"] == n
    assert {p: p.read_bytes() for p in run.rglob("*") if p.is_file()} == before


def test_a_chunk_far_beyond_the_step_budget_is_refused_before_compilation(tmp_path, capsys):
    # 8 envs x unroll 5000 x 10 iterations = 400k env steps per chunk for a 2000-step run.
    out = tmp_path / "big_chunk"
    argv = ["train", "--algo", "vmpo", "--env", "builtin:pendulum", "--steps", "2000", "--num-envs", "8",
            "--out", str(out), "--no-progress", "--set", "unroll_length=5000"]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "one chunk is 400000 env steps (iterations_per_chunk=10 x 40000 env steps per iteration)" in err, err
    assert "lower the env steps per iteration (num_envs, unroll_length)" in err and err.count("\n") == 1
    assert not out.exists()
    # 10 iterations of 800 given explicitly: refused, naming an iterations_per_chunk that fits ...
    assert main(argv[:-1] + ["unroll_length=100", "--set", "iterations_per_chunk=10"]) == 2
    err = capsys.readouterr().err
    assert "lower iterations_per_chunk (>= 1; 5 fits)" in err, err
    from mpo_jax.runs.prepare import prepare_new_run

    prepared = prepare_new_run(algo="vmpo", env="builtin:pendulum", steps=2000, num_envs=8, out=out,
                               overrides=["unroll_length=100", "iterations_per_chunk=5"])
    assert prepared.trainer.env_steps_per_chunk == 4000 and prepared.notes == ()
    # ... while a default or preset value (it only sets where chunks end) is lowered to fit, and said so.
    prepared = prepare_new_run(algo="vmpo", env="builtin:pendulum", steps=2000, num_envs=8, out=out,
                               overrides=["unroll_length=100"], preset="gpu")
    assert prepared.algo_config.iterations_per_chunk == 5 and prepared.trainer.env_steps_per_chunk == 4000
    assert prepared.notes == ("iterations_per_chunk lowered from 10 to 5 so that one chunk fits the 2000 "
                              "training env steps",)
    # The GPU preset's V-MPO defaults (2048 envs x 32 x 10 = 655k per chunk) with a smaller budget.
    prepared = prepare_new_run(algo="vmpo", env="builtin:cartpole", steps=200_000, out=out, preset="gpu")
    assert prepared.trainer.env_steps_per_chunk <= 400_000


def test_a_torn_save_is_cleaned_up_on_resume(finished_run, tmp_path):
    """A save killed halfway leaves orbax's temporary directory; the next writer removes it
    and the real checkpoints are untouched."""
    run = _copy_run(finished_run, tmp_path / "torn")
    torn = run / "checkpoints" / "264.orbax-checkpoint-tmp-1765900000000000"
    (torn / "state").mkdir(parents=True)
    (torn / "state" / "partial").write_bytes(b"\0" * 16)
    assert main(["train", "--resume", str(run), "--steps", "288", "--no-progress"]) == 0
    assert not torn.exists()
    assert checkpoint_steps(run)[-1] == 288


def test_resume_of_finished_run_is_a_no_op(finished_run, capsys):
    before = (finished_run / "metrics.jsonl").read_text()
    assert main(["train", "--resume", str(finished_run), "--no-progress"]) == 0
    assert "nothing to do" in capsys.readouterr().out
    assert (finished_run / "metrics.jsonl").read_text() == before


def test_nan_stops_with_exit_3_and_keeps_last_good_checkpoint(tmp_path, capsys):
    run = tmp_path / "nan"
    # Iterations 1-3 are chunk 1 (24 steps), ... iteration 10 lies in chunk 4 (ends at 96, iteration 12).
    rc = train(run, 10 * PER_CHUNK, "nan_at_iteration=10", "checkpoint_every_env_steps=24", "keep_checkpoints=1")
    assert rc == 3
    err = capsys.readouterr().err
    good = (run / "checkpoints" / "72").absolute()
    assert (f"NaN detected in metric 'loss/critic' in the chunk of iterations 10-12 (env step 96); "
            f"last good checkpoint: {good}") in err
    assert checkpoint_steps(run) == [72]  # the NaN state was not saved, the good one survived
    summary = json.loads((run / "summary.json").read_text())
    assert summary["status"] == "nan"
    assert summary["nan"] == {"where": "metric", "metric": "loss/critic", "value": "nan", "iteration": 12,
                              "first_iteration": 10, "env_steps": 96, "last_good_checkpoint": str(good)}
    assert "NaN detected" in summary["message"]
    assert all(r["env_steps"] <= 72 for r in records(run))
    # The surviving checkpoint is usable.
    assert main(["eval", str(run), "--json"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["env_steps"] == 72


def test_nan_state_behind_finite_metrics_is_not_checkpointed(tmp_path, capsys):
    """The last update of a chunk diverges: its metrics (taken before the update) are
    finite, the state to be saved is not. The run stops there and keeps the last good
    checkpoint, which restores to finite parameters."""
    run = tmp_path / "nan_state"
    # Iteration 6 ends chunk 2 (env step 48), which would checkpoint.
    rc = train(run, 10 * PER_CHUNK, "nan_params_at_iteration=6", "checkpoint_every_env_steps=24")
    assert rc == 3
    err = capsys.readouterr().err
    good = (run / "checkpoints" / "24").absolute()
    assert "NaN detected in training state '.params['h']' in the chunk of iterations 4-6 (env step 48)" in err
    assert f"last good checkpoint: {good}" in err
    assert checkpoint_steps(run) == [24]
    assert json.loads((run / "summary.json").read_text())["nan"]["where"] == "training state"
    assert main(["eval", str(run), "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["env_steps"] == 24 and np.isfinite(out["eval/return_mean"])


def test_nan_before_any_checkpoint(tmp_path, capsys):
    assert train(tmp_path / "n0", 240, "nan_at_iteration=10") == 3  # NaN in the chunk that would checkpoint at 96
    assert "last good checkpoint: none" in capsys.readouterr().err


def test_existing_run_dir_is_refused(finished_run, capsys, trace_count):
    before = (finished_run / "metrics.jsonl").read_text()
    n = trace_count["n"]
    assert train(finished_run, 48) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "already holds a run" in err and "--resume" in err
    assert (finished_run / "metrics.jsonl").read_text() == before
    assert trace_count["n"] == n


def test_a_run_whose_init_fails_says_so_and_is_not_mistaken_for_a_resumable_one(tmp_path, capsys):
    from mpo_jax.runs import loop, prepare

    out = tmp_path / "broken"
    prepared = prepare.prepare_new_run(algo="fake", out=out, overrides=INTERVALS)

    def failing_init(key):
        raise RuntimeError("env reset failed")

    prepared.trainer = prepared.trainer._replace(init=failing_init)
    with pytest.raises(RuntimeError, match="env reset failed"):
        loop.train(prepared)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "error" and summary["message"] == "init failed: RuntimeError: env reset failed"
    assert train(out, 48) == 2
    err = capsys.readouterr().err
    assert "already holds a run that saved no checkpoint" in err and "delete that directory" in err
    assert main(["train", "--resume", str(out), "--no-progress"]) == 2
    assert "no checkpoints/ directory" in capsys.readouterr().err


def test_a_budget_between_chunks_is_rounded_up_and_says_so(tmp_path, capsys):
    assert train(tmp_path / "r", 2 * PER_CHUNK + 2) == 0
    assert f"from 0 to {2 * PER_CHUNK + 2}; whole chunks end at {3 * PER_CHUNK})" in capsys.readouterr().out
    assert records(tmp_path / "r")[-1]["env_steps"] == 3 * PER_CHUNK


def test_non_empty_dir_is_refused(tmp_path, capsys):
    (tmp_path / "x").mkdir()
    (tmp_path / "x" / "notes.txt").write_text("keep me")
    assert train(tmp_path / "x", 48) == 2
    assert "non-empty directory" in capsys.readouterr().err


def test_eval_command(finished_run, capsys):
    assert main(["eval", str(finished_run), "--episodes-envs", "5"]) == 0
    out = capsys.readouterr().out
    assert "checkpoint" in out and "eval/return_mean" in out and "5 eval envs" in out
    assert main(["eval", str(finished_run), "--json", "--step", "192"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["env_steps"] == 192 and np.isfinite(result["eval/return_mean"])


def _copy_run(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _as_written_before_manifests(run: Path) -> None:
    """Removes the checksum manifests, as in a run saved before they existed (tests that
    edit a checkpoint's files to look like an older version's do this too)."""
    for manifest in (run / "checkpoints").glob("*/mpo_jax_checksums.json"):
        manifest.unlink()


@pytest.mark.parametrize("what", ["everything", "array data"])
def test_corrupt_checkpoint_without_a_manifest_is_reported(finished_run, tmp_path, capsys, trace_count, what):
    # A checkpoint written before checksum manifests existed: orbax's own read fails.
    run = _copy_run(finished_run, tmp_path / "corrupt")
    _as_written_before_manifests(run)
    state_dir = run / "checkpoints" / "240" / "state"
    for path in (state_dir.rglob("*") if what == "everything" else (state_dir / "d").rglob("*")):
        if path.is_file():
            path.write_bytes(b"garbage")
    n = trace_count["n"]
    assert main(["train", "--resume", str(run), "--steps", "480", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("mpo-jax: error: checkpoint ") and "corrupt" in err and err.count("\n") == 1
    assert "other checkpoints on disk: 96, 192" in err and "Traceback" not in err
    assert main(["eval", str(run)]) == 2
    assert "corrupt" in capsys.readouterr().err
    assert trace_count["n"] == n


def _zero_bytes_in_largest_file(checkpoint: Path, count: int = 64) -> Path:
    largest = max((p for p in checkpoint.rglob("*") if p.is_file() and p.name != "mpo_jax_checksums.json"),
                  key=lambda p: p.stat().st_size)
    data = bytearray(largest.read_bytes())
    start = max(0, len(data) // 2 - count // 2)
    data[start:start + count] = bytes(min(count, len(data)))
    largest.write_bytes(bytes(data))
    return largest


def test_a_corrupt_newest_checkpoint_is_skipped_for_the_newest_that_verifies(finished_run, tmp_path, capsys):
    """64 zeroed bytes in the largest file of the newest checkpoint (orbax would read it
    without complaint): eval and resume use the one before and say so in one line; the
    resume moves the damaged one to corrupt_checkpoints/ and trains to the end."""
    run = _copy_run(finished_run, tmp_path / "zeroed")
    assert all((run / "checkpoints" / str(s) / "mpo_jax_checksums.json").is_file() for s in (96, 192, 240))
    damaged = _zero_bytes_in_largest_file(run / "checkpoints" / "240")
    capsys.readouterr()
    assert main(["eval", str(run), "--json"]) == 0
    captured = capsys.readouterr()
    result = json.loads(captured.out)
    assert result["env_steps"] == 192 and result["skipped_checkpoints"][0]["checkpoint"].endswith("/240")
    (line,) = captured.err.splitlines()
    assert "skipped corrupt checkpoint" in line and str(damaged.relative_to(run / "checkpoints" / "240")) in line
    assert line.endswith("using " + str(run / "checkpoints" / "192"))
    assert main(["eval", str(run), "--step", "240"]) == 2  # an explicit step is not replaced
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "checkpoint" in err and "corrupt" in err and "other checkpoints: 96, 192" in err

    assert main(["train", "--resume", str(run), "--steps", "480", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "skipped corrupt checkpoint" in out and "using " + str(run / "checkpoints" / "192") in out
    assert (run / "corrupt_checkpoints" / "240" / damaged.relative_to(run / "checkpoints" / "240")).is_file()
    summary = json.loads((run / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["last_checkpoint"].endswith("/480")
    doc = json.loads((run / "config.json").read_text())
    assert doc["resumes"][-1]["from_checkpoint"].endswith("/192")
    # The curve from 192 on is the one an uninterrupted run trains.
    reference = tmp_path / "reference"
    assert train(reference, 480) == 0
    assert without_timing(records(run)) == without_timing(records(reference))


def test_no_checkpoint_that_verifies_is_a_one_line_error(finished_run, tmp_path, capsys, trace_count):
    run = _copy_run(finished_run, tmp_path / "all_zeroed")
    for step in (96, 192, 240):
        _zero_bytes_in_largest_file(run / "checkpoints" / str(step))
    before = {p: p.read_bytes() for p in run.rglob("*") if p.is_file() and p.name != ".mpo-jax.lock"}
    n = trace_count["n"]
    for argv in (["eval", str(run)], ["train", "--resume", str(run), "--steps", "480", "--no-progress"]):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("mpo-jax: error: no checkpoint of ")
        assert "passes its checksums" in err and all(f"{s}: " in err for s in (96, 192, 240))
    assert trace_count["n"] == n
    assert {p: p.read_bytes() for p in run.rglob("*") if p.is_file() and p.name != ".mpo-jax.lock"} == before


def test_config_edit_that_changes_shapes_is_reported_by_its_key(finished_run, tmp_path, capsys):
    # The recorded config is compared before the state: the edited key, not a leaf-shape dump.
    run = _copy_run(finished_run, tmp_path / "mismatch")
    config = json.loads((run / "config.json").read_text())
    config["algo_config"]["hidden_sizes"] = [7]
    (run / "config.json").write_text(json.dumps(config))
    for argv in (["train", "--resume", str(run), "--steps", "480", "--no-progress"], ["eval", str(run)]):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert "algo_config.hidden_sizes: [4] -> [7]" in err and "does not match" not in err, err
        assert err.count("\n") == 1 and "Traceback" not in err


def test_checkpoint_without_a_config_record_falls_back_to_the_shape_check(finished_run, tmp_path, capsys):
    # Checkpoints that predate the config record: the state's shapes are still checked.
    run = _copy_run(finished_run, tmp_path / "old_host")
    _as_written_before_manifests(run)
    host_dir = run / "checkpoints" / "240" / "host"
    host_file = host_dir / "metadata"  # orbax JsonCheckpointHandler's file
    host = json.loads(host_file.read_text())
    host.pop("config")
    host_file.write_text(json.dumps(host))
    config = json.loads((run / "config.json").read_text())
    config["algo_config"]["hidden_sizes"] = [7]
    (run / "config.json").write_text(json.dumps(config))
    assert main(["train", "--resume", str(run), "--steps", "480", "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "does not match" in err and "params.h" in err and "(4,)" in err and "(7,)" in err


@pytest.mark.parametrize("edit, message", [
    (lambda c: c["algo_config"].update(learning_rate=0.5), "algo_config.learning_rate: 0.05 -> 0.5"),
    (lambda c: c["run"].update(seed=7), "run.seed: 0 -> 7"),
    (lambda c: c["algo_config"].pop("iterations_per_chunk"), None),  # same as the default: accepted
    (lambda c: c["algo_config"].pop("unroll_length") and c["algo_config"].update(iterations_per_chunk=2),
     "algo_config.iterations_per_chunk: 3 -> 2"),
    (lambda c: c.update(format_version=99), "format_version 99; this mpo_jax reads format_version 1 to 1"),
    (lambda c: c.update(algo="mpo"), "'algo' is 'mpo' but run.algo is 'fake'; the two must agree"),
    (lambda c: c.update(algo="mpo") or c["run"].update(algo="mpo"),
     "'algo' is 'mpo' but its algo_config is a fake config (was 'algo' edited?)"),
])
def test_hand_edited_config_is_refused_on_resume(finished_run, tmp_path, capsys, trace_count, edit, message):
    # Edits that keep the state's shapes would otherwise change the curve without a word.
    run = _copy_run(finished_run, tmp_path / "edited")
    config = json.loads((run / "config.json").read_text())
    edit(config)
    (run / "config.json").write_text(json.dumps(config))
    before = {p: p.read_bytes() for p in run.rglob("*") if p.is_file()}
    n = trace_count["n"]
    code = main(["train", "--resume", str(run), "--steps", "480", "--no-progress"])
    err = capsys.readouterr().err
    if message is None:
        assert code == 0, err
        return
    assert code == 2 and message in err and err.count("\n") == 1, err
    # eval refuses too: it would evaluate another policy or task than the one trained.
    assert main(["eval", str(run)]) == 2 and message in capsys.readouterr().err
    assert trace_count["n"] == n
    assert {p: p.read_bytes() for p in run.rglob("*") if p.is_file()} == before


def test_a_checkpoint_of_another_algorithm_is_refused_by_its_algo_first(finished_run):
    from mpo_jax.runs.prepare import check_trained_config, load_run
    from mpo_jax.runs.run_dir import RunPaths

    paths, run, _, algo_config, _ = load_run(finished_run)
    where = finished_run / "checkpoints" / "240"
    host = {"config": {"run": {**dataclasses.asdict(run), "algo": "vmpo"}, "algo_config": {"num_minibatches": 8}}}
    with pytest.raises(UsageError) as e:
        check_trained_config(host, run, algo_config, RunPaths(finished_run), where)
    assert str(e.value).startswith(f"checkpoint {where} was trained with algo 'vmpo', but ")
    assert "num_minibatches" not in str(e.value)  # not a dump of every differing key


@pytest.mark.parametrize("content", [b"\xff\xfe{\"run\":", b'{"run": {"algo": "fake"'])
def test_unreadable_config_json_is_a_one_line_error(finished_run, tmp_path, capsys, content):
    run = _copy_run(finished_run, tmp_path / "badjson")
    (run / "config.json").write_bytes(content)  # not UTF-8 / torn
    for argv in (["eval", str(run)], ["train", "--resume", str(run), "--steps", "480", "--no-progress"]):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert "config.json is not valid JSON" in err and err.count("\n") == 1, err


def test_preset_cannot_be_combined_with_resume(finished_run, capsys):
    before = (finished_run / "metrics.jsonl").read_text()
    assert main(["train", "--resume", str(finished_run), "--preset", "gpu", "--steps", "480", "--no-progress"]) == 2
    assert "--preset cannot be combined with --resume" in capsys.readouterr().err
    assert (finished_run / "metrics.jsonl").read_text() == before


def test_eval_of_a_non_finite_policy_exits_3_with_strict_json(tmp_path, capsys):
    run = tmp_path / "nan_eval"
    assert train(run, 2 * PER_CHUNK) == 0
    # Poison the saved parameters as a diverged update would have (the run loop refuses to save
    # such a state itself, so the checkpoint is rewritten here through the store).
    from mpo_jax.runs import loop, prepare

    prepared = prepare.prepare_resume(run, steps=None)
    state = prepared.state._replace(params=jax.tree.map(lambda p: p * np.nan, prepared.state.params))
    (step,) = checkpoint_steps(run)
    shutil.rmtree(run / "checkpoints" / str(step))
    store = prepare.CheckpointStore(run / "checkpoints", keep=2)
    store.save(step, state, prepared.host)
    store.close()
    capsys.readouterr()
    assert main(["eval", str(run), "--json"]) == 3
    captured = capsys.readouterr()
    out = json.loads(captured.out.strip().splitlines()[-1], parse_constant=lambda c: pytest.fail(c))
    assert out["eval/return_mean"] is None
    assert "NaN in 'eval/" in captured.err and "not finite" in captured.err


def test_parallel_default_run_dirs_do_not_collide(tmp_path, monkeypatch, capsys):
    """Seeds launched in the same second get separate directories (seed in the name), and
    the same name taken twice gets a suffix instead of a refusal."""
    import datetime

    from mpo_jax.runs import run_dir

    frozen = datetime.datetime(2026, 1, 2, 3, 4, 5)
    monkeypatch.chdir(tmp_path)
    real = run_dir.default_run_dir
    monkeypatch.setattr("mpo_jax.runs.prepare.default_run_dir", lambda *a, **k: real(*a, now=frozen, **k))
    for seed in ("1", "2", "2"):
        assert main(["train", "--algo", "fake", "--steps", "24", "--seed", seed, "--no-progress"]) == 0
    names = sorted(p.name for p in (tmp_path / "runs").iterdir())
    stamp = "20260102-030405"
    assert names == [f"fake-builtin_point_mass-s1-{stamp}", f"fake-builtin_point_mass-s2-{stamp}",
                     f"fake-builtin_point_mass-s2-{stamp}-2"]
    for name in names:
        assert (tmp_path / "runs" / name / "summary.json").exists()


def test_a_step_budget_past_the_int32_counter_is_refused(tmp_path, capsys, trace_count):
    limit = 2**31 - 1 - PER_CHUNK + 1  # the last chunk may overshoot by PER_CHUNK - 1 steps
    n = trace_count["n"]
    assert main(["train", "--algo", "fake", "--steps", str(limit + 1), "--out", str(tmp_path / "big"),
                 "--no-progress"]) == 2
    assert f"is more than fake's int32 env-step counter can count in chunks of {PER_CHUNK}; allowed: <= {limit}" \
        in capsys.readouterr().err
    assert not (tmp_path / "big").exists() and trace_count["n"] == n
    from mpo_jax.runs import loop, prepare

    prepare.prepare_new_run(algo="fake", steps=limit, out=tmp_path / "ok")  # the largest budget is accepted


def test_out_under_a_file_is_a_usage_error(tmp_path, capsys):
    (tmp_path / "afile").write_text("keep")
    assert main(["train", "--algo", "fake", "--steps", "24", "--out", str(tmp_path / "afile" / "sub"),
                 "--no-progress"]) == 2
    assert "cannot create it" in capsys.readouterr().err
    assert (tmp_path / "afile").read_text() == "keep"


def test_eval_or_resume_of_a_file_says_it_is_a_file(finished_run, tmp_path, capsys):
    for argv in (["eval", str(finished_run / "summary.json")],
                 ["train", "--resume", str(finished_run / "config.json"), "--no-progress"]):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "is a file, not a run directory" in err and "does not exist" not in err


def test_missing_checkpoint_is_reported(finished_run, tmp_path, capsys):
    run = _copy_run(finished_run, tmp_path / "nock")
    shutil.rmtree(run / "checkpoints")
    assert main(["train", "--resume", str(run), "--steps", "480", "--no-progress"]) == 2
    assert "no checkpoints/ directory" in capsys.readouterr().err
    (run / "checkpoints").mkdir()
    assert main(["eval", str(run)]) == 2
    assert "no checkpoint found" in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv, message",
    [
        (["train", "--algo", "nope"], "unknown algorithm 'nope'; available:"),
        (["train", "--algo", "fake", "--env", "builtin:pendulm"], "env 'builtin:pendulm'"),
        (["train", "--algo", "fake", "--set", "learning_rte=0.1"], "did you mean 'learning_rate'"),
        (["train", "--algo", "fake", "--set", "learning_rate=abc"], "learning_rate: could not parse 'abc' as float"),
        (["train", "--algo", "fake", "--set", "learning_rate=-1"], "learning_rate=-1.0 is invalid; allowed: > 0"),
        (["train", "--algo", "fake", "--set", "learning_rate=inf"], "learning_rate: 'inf' is not a finite number"),
        (["train", "--algo", "fake", "--num-envs", "8", "--set", "num_envs=4"],
         "--num-envs 8 and --set num_envs=4 disagree; give only one of them"),
        (["train", "--algo", "fake", "--steps", "96", "--set", "run.total_env_steps=48"],
         "--steps 96 and --set total_env_steps=48 disagree"),
        (["train", "--algo", "fake", "--num-envs", "0"], "num_envs=0 is invalid; allowed: >= 1"),
        (["train", "--algo", "fake", "--num-envs", "65"], "num_envs=65 exceeds max_envs=64"),
        (["train", "--algo", "fake", "--set", "seed=3"], "ambiguous"),
        (["train", "--algo", "fake", "--set", "algo=mpo"], "choose the algorithm with --algo"),
        (["train", "--algo", "fake", "--set", "run.nope=1"], "unknown run config key 'nope'"),
        (["train", "--resume", "/nonexistent/run"], "does not exist"),
        (["train", "--resume", "/tmp", "--env", "builtin:point_mass"], "--env cannot be combined with --resume"),
        (["eval", "/nonexistent/run"], "does not exist"),
    ],
)
def test_bad_input_exits_2_with_one_line(argv, message, tmp_path, capsys, trace_count):
    n = trace_count["n"]
    assert main([*argv, *(["--out", str(tmp_path / "o")] if argv[0] == "train" and "--resume" not in argv else [])]) == 2
    err = capsys.readouterr().err
    assert message in err, err
    assert err.startswith("mpo-jax: error: ") and err.count("\n") == 1
    assert "Traceback" not in err
    assert trace_count["n"] == n  # nothing was traced / compiled
    assert not (tmp_path / "o").exists()  # and nothing was written


def test_ambiguous_key_resolved_with_prefix(tmp_path):
    from mpo_jax.runs.prepare import prepare_new_run

    prepared = prepare_new_run(algo="fake", out=tmp_path / "pref", overrides=["run.seed=5", "algo.seed=7"])
    assert prepared.run_config.seed == 5 and prepared.algo_config.seed == 7
    assert not (tmp_path / "pref").exists()  # preparing writes nothing


def test_resume_steps_must_grow(finished_run, capsys):
    assert main(["train", "--resume", str(finished_run), "--steps", "100"]) == 2
    assert "not beyond the 240 env steps" in capsys.readouterr().err


def test_argparse_errors_return_2(capsys):
    assert main(["train", "--steps", "many"]) == 2
    assert "could not parse 'many' as an integer" in capsys.readouterr().err
    assert main(["--help"]) == 0


def test_default_run_dir(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert main(["train", "--algo", "fake", "--steps", "24", "--no-progress"]) == 0
    (run,) = (tmp_path / "runs").iterdir()
    assert run.name.startswith("fake-builtin_point_mass-")
    assert (run / "summary.json").exists()


def test_bare_train_defaults_to_mpo_on_inverted_pendulum(monkeypatch):
    """``mpo-jax train`` with no arguments: MPO, brax:inverted_pendulum, MPO's run defaults,
    and on this CPU-only machine the ``cpu`` preset's small networks.
    Stops at the env factory so nothing heavy is imported or compiled."""
    from mpo_jax.agents import registry
    from mpo_jax.runs import loop, prepare

    mpo = registry.get_algorithm("mpo")
    seen = []

    def stop(task, num_envs, **kwargs):
        seen.append((task, num_envs, kwargs))
        raise ValueError("stop here")

    monkeypatch.setattr(prepare, "env_factory", stop)
    with pytest.raises(UsageError, match="stop here"):
        prepare.prepare_new_run(preset="auto")
    task, num_envs, kwargs = seen[0]
    assert task == "brax:inverted_pendulum"
    assert num_envs == dict(mpo.default_run_overrides).get("num_envs", 256)
    assert kwargs["impl"] == "jax" and kwargs["episode_length"] is None
    from mpo_jax.configs import ConfigError, resolve_preset

    name, preset = resolve_preset(mpo, "auto")
    assert name == "cpu" and preset["algo"]["policy_hidden_sizes"] == (64, 64)
    with pytest.raises(ConfigError, match="unknown preset 'tpu'"):
        resolve_preset(mpo, "tpu")


def test_list_envs_calls_env_registry(monkeypatch, capsys):
    import mpo_jax.envs.registry as env_registry

    monkeypatch.setattr(env_registry, "print_env_list", lambda: print("builtin:point_mass"))
    assert main(["list-envs"]) == 0
    assert "builtin:point_mass" in capsys.readouterr().out


def test_list_algos(capsys):
    assert main(["list-algos"]) == 0
    assert "fake" in capsys.readouterr().out.split()


def test_python_dash_m_help():
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-m", "mpo_jax", "--help"], capture_output=True, text=True, env=env,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "train" in proc.stdout and "eval" in proc.stdout and "list-envs" in proc.stdout
    proc = subprocess.run([sys.executable, "-m", "mpo_jax", "train", "--algo", "nope"], capture_output=True,
                          text=True, env=env, timeout=120)
    assert proc.returncode == 2 and "unknown algorithm 'nope'" in proc.stderr and "Traceback" not in proc.stderr


def test_a_field_added_after_the_checkpoint_is_accepted_at_its_default(finished_run, tmp_path, capsys):
    # A newer mpo_jax with one more config field: the older checkpoint's record lacks it.
    run = _copy_run(finished_run, tmp_path / "new_field")
    _as_written_before_manifests(run)
    host_file = run / "checkpoints" / "240" / "host" / "metadata"
    host = json.loads(host_file.read_text())
    del host["config"]["algo_config"]["nan_at_iteration"]  # as if the field did not exist then
    host_file.write_text(json.dumps(host))
    assert main(["eval", str(run)]) == 0, capsys.readouterr().err
    capsys.readouterr()
    # At a value other than its default it changes the run: refused, naming it.
    config = json.loads((run / "config.json").read_text())
    config["algo_config"]["nan_at_iteration"] = 5
    (run / "config.json").write_text(json.dumps(config))
    assert main(["eval", str(run)]) == 2
    assert "algo_config.nan_at_iteration: None -> 5" in capsys.readouterr().err


def test_a_vmpo_run_saved_before_dual_parametrization_existed_resumes_with_softplus(tmp_path, capsys):
    # V-MPO's duals became log-parametrised; a run directory from before has no such key and
    # raw duals that mean softplus(raw). It must resume (and evaluate) as it was trained.
    from mpo_jax.runs import loop, prepare

    run = tmp_path / "old_vmpo"
    tiny = ["policy_hidden_sizes=[8]", "value_hidden_sizes=[8]", "unroll_length=4", "num_epochs=1",
            "num_minibatches=1", "iterations_per_chunk=2", "dual_parametrization=softplus",
            "log_every_env_steps=32", "eval_every_env_steps=64", "checkpoint_every_env_steps=64", "eval_num_envs=2"]
    assert main(["train", "--algo", "vmpo", "--env", "builtin:point_mass", "--num-envs", "4", "--steps", "64",
                 "--out", str(run), "--no-progress", "--set", *tiny]) == 0
    config = json.loads((run / "config.json").read_text())
    del config["algo_config"]["dual_parametrization"]
    (run / "config.json").write_text(json.dumps(config))
    _as_written_before_manifests(run)
    for host_file in run.glob("checkpoints/*/host/metadata"):
        host = json.loads(host_file.read_text())
        del host["config"]["algo_config"]["dual_parametrization"]
        host_file.write_text(json.dumps(host))
    capsys.readouterr()
    prepared = prepare.prepare_resume(run, steps=128)
    assert prepared.algo_config.dual_parametrization == "softplus"
    # The restored raw duals, projected as the run trained them, are the duals it logged.
    logged = records(run)[-1]["dual/temperature"]
    from mpo_jax import duals

    raw = prepared.state.duals["temperature"]
    np.testing.assert_allclose(float(duals.project(raw, parametrization="softplus")), logged, rtol=0.05)
    assert abs(float(duals.project(raw, parametrization="log")) / logged - 1) > 0.3  # a misreading shows
    assert main(["train", "--resume", str(run), "--steps", "128", "--no-progress"]) == 0
    assert main(["eval", str(run)]) == 0, capsys.readouterr().err


def test_max_wall_s_stops_with_a_last_evaluation_and_resume_continues_the_same_curve(tmp_path, capsys):
    whole, limited = tmp_path / "whole", tmp_path / "limited"
    assert train(whole, 8 * PER_CHUNK) == 0
    # Any limit has passed once two chunks have run (compilation counts): the run stops at 48.
    assert train(limited, 8 * PER_CHUNK, "--max-wall-s", "0.001") == 0
    out = capsys.readouterr().out
    assert "stopped at env step 48 of 192: past the wall-clock limit of 0.001 s" in out
    assert f"mpo-jax train --resume {limited}" in out
    summary = json.loads((limited / "summary.json").read_text())
    assert summary["status"] == "time_limit" and summary["env_steps"] == 48
    assert checkpoint_steps(limited) == [48]
    last = records(limited)[-1]
    assert last["env_steps"] == 48 and "eval/return_mean" in last  # not an eval point of the cadence (96)

    assert main(["train", "--resume", str(limited), "--no-progress"]) == 0
    assert json.loads((limited / "summary.json").read_text())["status"] == "completed"
    a, b = without_timing(records(whole)), without_timing(records(limited))
    # The same curve, with one evaluation more at the stop (keys of its own: the others keep theirs).
    assert [{k: v for k, v in r.items() if not k.startswith("eval/")} for r in b] == \
        [{k: v for k, v in r.items() if not k.startswith("eval/")} for r in a]
    assert [r for r in b if r["env_steps"] != 48] == [r for r in a if r["env_steps"] != 48]
    sa, sb = load_state_arrays(whole, 192), load_state_arrays(limited, 192)
    for k in sa:
        np.testing.assert_array_equal(np.asarray(sa[k]), np.asarray(sb[k]), err_msg=str(k))


def test_eval_at_start_evaluates_the_initial_policy_first(tmp_path):
    run = tmp_path / "r"
    assert train(run, 4 * PER_CHUNK, "eval_at_start=true") == 0
    recs = records(run)
    assert recs[0]["env_steps"] == 0 and "eval/return_mean" in recs[0] and "train/compile_s" in recs[0]
    assert "train/sps" not in recs[0]
    assert [r["env_steps"] for r in recs] == [0, 48, 96]


def test_the_algorithms_advice_is_shown_once_per_run(tmp_path, capsys):
    """An algorithm's ``advice`` reads every logged point; each topic shows once, though its
    text (quoting the metrics) differs from point to point."""
    from mpo_jax.agents import registry
    from tests.cli.conftest import FakeConfig, make_fake_trainer

    seen = []

    def advice(config, metrics):
        seen.append(metrics["env_steps"])
        if "dual/fake" not in metrics:
            return None
        return "rate", f"learning_rate={config.learning_rate} looks odd at {metrics['env_steps']} env steps"

    registry.register_algorithm("fake_advised", FakeConfig, make_fake_trainer, advice=advice,
                                default_run_overrides={"env": "builtin:point_mass", "num_envs": 4,
                                                       "eval_num_envs": 3, "episode_length": 10})
    try:
        assert main(["train", "--algo", "fake_advised", "--steps", "96", "--out", str(tmp_path / "r"),
                     "--no-progress", "--set", *INTERVALS]) == 0
    finally:
        registry.unregister_algorithm("fake_advised")
    assert seen == [48, 96]  # every logged point
    out = capsys.readouterr()
    assert (out.out + out.err).count("note: learning_rate=") == 1


def test_a_run_whose_state_cannot_be_described_ahead_compiles_after_init(tmp_path, monkeypatch, capsys):
    """The chunk and the evaluation compile beside init from ``abstract_init``; where that
    fails (an init that cannot be traced ahead), the run compiles them after init and gives
    the same curve."""
    from mpo_jax.runs import loop

    ahead, after = tmp_path / "ahead", tmp_path / "after"
    assert train(ahead, 4 * PER_CHUNK) == 0
    assert "compiling train_chunk and the evaluation beside it" in capsys.readouterr().out

    def refuse(self, keys):
        raise RuntimeError("not traceable ahead")

    monkeypatch.setattr(loop.OneRun, "abstract_init", refuse)
    assert train(after, 4 * PER_CHUNK) == 0
    out = capsys.readouterr().out
    assert "beside it ..." not in out and "compiling train_chunk and the evaluation ..." in out
    assert without_timing(records(after)) == without_timing(records(ahead))


@pytest.mark.parametrize("members,program_cache", [(1, False), (1, True), (2, False)])
def test_programs_compiled_from_the_abstract_state_serve_the_first_calls(tmp_path, members, program_cache,
                                                                           compile_count):
    """A new run compiles its chunk and evaluation from ``abstract_init`` while init runs: the
    executables must be the ones the calls with the concrete state then use. A plain jitted
    init returns uncommitted arrays and the program cache's committed ones; described with the
    other placement, the first calls would compile again."""
    import jax

    from mpo_jax import program_cache as pc
    from mpo_jax.runs import loop, prepare
    from mpo_jax.sweep.batched import make_batched_trainer

    seed, task = 3, "builtin:point_mass"
    prepared = [prepare.prepare_new_run(algo="fake", env=task, steps=4 * PER_CHUNK, seed=seed + i,
                                        out=tmp_path / f"r{i}", overrides=INTERVALS) for i in range(members)]
    p = prepared[0]
    if members == 1:
        trainer = p.trainer
        if program_cache:
            trainer = pc.cached_trainer(trainer, tmp_path / "cache", {"test": "abstract"})
            assert isinstance(trainer.init, pc.CachedProgram)
        program = loop.OneRun(trainer)
    else:
        program = make_batched_trainer(prepared)
    keys = [jax.random.PRNGKey(seed + i) for i in range(members)]
    eval_keys = [loop.eval_key(seed + i, 0) for i in range(members)]
    abstract = program.abstract_init(keys)
    assert program.compile_chunk(abstract) is not None
    assert program.compile_evaluate(abstract, eval_keys) is not None
    state = program.init(keys)
    assert [(a.shape, a.dtype) for a in jax.tree.leaves(abstract)] == [(x.shape, x.dtype)
                                                                        for x in jax.tree.leaves(state)]
    before = compile_count()
    jax.block_until_ready(program.evaluate(state, eval_keys))
    state, metrics = program.train_chunk(state)
    jax.block_until_ready(metrics)
    assert compile_count() == before
