"""One writer per run directory (``mpo_jax.runs.run_lock``), with real processes where it matters.

The subprocesses run ``tests/cli/fake_cli.py`` (the CLI with the tests' ``fake`` algorithm).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mpo_jax.runs import run_lock
from mpo_jax.cli.main import main

FAKE_CLI = str(Path(__file__).with_name("fake_cli.py"))
ROOT = Path(__file__).resolve().parents[2]
SETS = ["--set", "log_every_env_steps=48", "eval_every_env_steps=240", "checkpoint_every_env_steps=240"]


def _env(**extra: str) -> dict[str, str]:
    return dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(ROOT), **extra)


def _cli(*argv: str, **env: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, FAKE_CLI, *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=_env(**env), cwd=ROOT)


def _wait_for(predicate, timeout: float = 120.0, proc: subprocess.Popen | None = None) -> None:
    end = time.monotonic() + timeout
    while not predicate():
        if proc is not None and proc.poll() is not None:
            pytest.fail(f"the process ended (rc {proc.returncode}) first: {proc.stderr.read()}")
        if time.monotonic() > end:
            pytest.fail("timed out")
        time.sleep(0.05)


def _records(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]


def test_two_processes_started_together_into_one_out_one_is_refused_with_the_others_pid(tmp_path):
    """The reported case: ``train --seed 3 --out X & train --seed 4 --out X & wait``. Whichever
    locks X first trains; the other exits 2 at once with one line naming the winner's pid,
    having written nothing, and X holds only the winner's run."""
    out = tmp_path / "X"
    # 100 chunks of at least 0.05 s: the winner still trains when the other has started up.
    procs = {seed: _cli("train", "--algo", "fake", "--steps", "2400", "--seed", str(seed), "--out", str(out),
                        "--no-progress", *SETS, FAKE_CHUNK_SLEEP="0.05") for seed in (3, 4)}
    results = {seed: (p.wait(timeout=300), p.stdout.read(), p.stderr.read()) for seed, p in procs.items()}
    assert sorted(rc for rc, _, _ in results.values()) == [0, 2], results
    (winner,) = [seed for seed, (rc, _, _) in results.items() if rc == 0]
    (loser,) = [seed for seed, (rc, _, _) in results.items() if rc == 2]
    err = results[loser][2]
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert f"pid {procs[winner].pid}" in err and "is in use" in err and "this host" in err
    config = json.loads((out / "config.json").read_text())
    assert config["run"]["seed"] == winner
    steps = [r["env_steps"] for r in _records(out)]
    assert steps == sorted(set(steps)) and steps[-1] == 2400  # one run's records, none twice
    assert json.loads((out / "summary.json").read_text())["status"] == "completed"


def test_a_resume_or_a_new_run_while_a_run_trains_is_refused_and_eval_still_works(tmp_path, capsys):
    """While one process trains X (a real subprocess): ``--resume X`` and ``--out X`` from a
    second process exit 2 naming its pid, before anything is written; ``eval X`` works."""
    out = tmp_path / "X"
    proc = _cli("train", "--algo", "fake", "--steps", "100000", "--out", str(out), "--no-progress", *SETS,
                FAKE_CHUNK_SLEEP="0.02")
    try:
        _wait_for(lambda: (out / "checkpoints" / "240" / "mpo_jax_checksums.json").is_file(), proc=proc)
        second = _cli("train", "--resume", str(out), "--steps", "200000", "--no-progress")
        rc, err = second.wait(timeout=120), second.stderr.read()
        assert rc == 2 and err.count("\n") == 1 and f"pid {proc.pid}" in err and "kill -TERM" in err, err
        doc = json.loads((out / "config.json").read_text())
        assert "resumes" not in doc and doc["run"]["total_env_steps"] == 100000  # nothing written
        # In this process (the fake algorithm is registered here too): a new run into X ...
        assert main(["train", "--algo", "fake", "--steps", "240", "--out", str(out), "--no-progress"]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"pid {proc.pid}" in err
        # ... and eval, which takes no lock.
        assert main(["eval", str(out), "--json"]) == 0
        assert json.loads(capsys.readouterr().out)["env_steps"] >= 240
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=120)
    assert proc.returncode == 143


def test_the_lock_of_a_killed_process_does_not_block_the_next_run(tmp_path, capsys):
    """A holder killed with SIGKILL leaves its lock file, whose flock the OS released: the
    next resume goes ahead (and rewrites the file with its own pid). So does a lock file
    with no live holder and content that is not ours."""
    run = tmp_path / "run"
    assert main(["train", "--algo", "fake", "--steps", "48", "--out", str(run), "--no-progress"]) == 0
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from mpo_jax.runs.run_lock import acquire; "
         "acquire(sys.argv[1]); print('locked', flush=True); time.sleep(600)", str(run)],
        stdout=subprocess.PIPE, text=True, env=_env(), cwd=ROOT)
    try:
        assert holder.stdout.readline().strip() == "locked"
        assert run_lock.holder(run)["pid"] == holder.pid
        assert main(["train", "--resume", str(run), "--steps", "96", "--no-progress"]) == 2
        assert f"pid {holder.pid}" in capsys.readouterr().err
    finally:
        holder.kill()
        holder.wait()
    assert run_lock.holder(run) is None  # the file is still there, but nobody holds it
    assert json.loads((run / run_lock.LOCK_NAME).read_text())["pid"] == holder.pid
    assert main(["train", "--resume", str(run), "--steps", "96", "--no-progress"]) == 0
    (run / run_lock.LOCK_NAME).write_text("not json")
    assert main(["train", "--resume", str(run), "--steps", "144", "--no-progress"]) == 0
    assert json.loads((run / run_lock.LOCK_NAME).read_text())["pid"] == os.getpid()


def test_a_stale_lock_file_alone_does_not_make_a_directory_non_empty(tmp_path):
    out = tmp_path / "X"
    out.mkdir()
    run_lock.acquire(out).release()  # what a run killed before writing config.json leaves
    assert main(["train", "--algo", "fake", "--steps", "48", "--out", str(out), "--no-progress"]) == 0


def test_a_sweep_directory_is_locked_while_a_sweep_runs(tmp_path, capsys):
    sweep_file = tmp_path / "s.toml"
    sweep_file.write_text('name = "s"\nalgo = "fake"\npreset = "none"\ntasks = ["builtin:point_mass"]\n'
                          "steps = 48\nseeds = 1\n")
    out = tmp_path / "sweep"
    out.mkdir()
    with run_lock.acquire(out, "sweep"):
        assert main(["sweep", str(sweep_file), "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"pid {os.getpid()}" in err and "mpo-jax sweep" in err
        assert [p.name for p in out.iterdir()] == [run_lock.LOCK_NAME]  # nothing written
    assert main(["sweep", str(sweep_file), "--out", str(out)]) == 0
