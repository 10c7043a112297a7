"""SIGTERM / SIGINT stop a run after its current chunk with a checkpoint (``mpo_jax.runs.stop_signals``).

The runs are real subprocesses of ``tests/cli/fake_cli.py`` (the CLI with the tests' ``fake``
algorithm), signalled once their first log point is in ``metrics.jsonl``.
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

from mpo_jax.runs import stop_signals
from mpo_jax.runs.checkpoint import verify_manifest
from mpo_jax.cli.main import main

FAKE_CLI = str(Path(__file__).with_name("fake_cli.py"))
ROOT = Path(__file__).resolve().parents[2]
TOTAL = 2400  # 100 chunks of 24 env steps
SETS = ["--set", "log_every_env_steps=48", "eval_every_env_steps=240", "checkpoint_every_env_steps=100000"]


def _start(out: Path, **env: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, FAKE_CLI, "train", "--algo", "fake", "--steps", str(TOTAL), "--out", str(out),
         "--no-progress", *SETS],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
        env=dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(ROOT), **env))


def _wait_for_first_log_point(proc: subprocess.Popen, out: Path, timeout: float = 120.0) -> None:
    end = time.monotonic() + timeout
    while not ((out / "metrics.jsonl").is_file() and (out / "metrics.jsonl").read_text().strip()):
        if proc.poll() is not None:
            pytest.fail(f"the run ended (rc {proc.returncode}) before its first log point: {proc.stderr.read()}")
        if time.monotonic() > end:
            pytest.fail("no log point in time")
        time.sleep(0.02)


def _records(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]


@pytest.mark.parametrize("signum, code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_signal_stops_the_run_with_a_checkpoint_and_resume_continues_to_the_end(tmp_path, capsys, signum, code):
    out = tmp_path / "run"
    proc = _start(out, FAKE_CHUNK_SLEEP="0.02")
    _wait_for_first_log_point(proc, out)
    proc.send_signal(signum)
    rc = proc.wait(timeout=120)
    err = proc.stderr.read()
    assert rc == code, err
    summary = json.loads((out / "summary.json").read_text())
    step = summary["env_steps"]
    assert summary["status"] == "interrupted" and 48 <= step < TOTAL
    # The checkpoint interval is far beyond the run: the only checkpoint is the one at the stop.
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == [str(step)]
    assert summary["last_checkpoint"] == str(out / "checkpoints" / str(step))
    assert (out / "checkpoints" / str(step) / "mpo_jax_checksums.json").is_file()
    assert verify_manifest(out / "checkpoints" / str(step)) is None
    name = signal.Signals(signum).name
    lines = err.splitlines()
    assert lines[0].startswith(f"mpo-jax: {name} received: stopping after the current chunk")
    assert lines[1] == (f"mpo-jax: stopped by {name} at env step {step}; checkpoint {out / 'checkpoints' / str(step)}; "
                        f"continue with: mpo-jax train --resume {out}") and len(lines) == 2
    if signum != signal.SIGTERM:
        return
    assert main(["train", "--resume", str(out), "--no-progress"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["env_steps"] == TOTAL
    steps = [r["env_steps"] for r in _records(out)]
    assert steps == list(range(48, TOTAL + 1, 48)), "the resumed curve continues without gaps or repeats"


def test_a_second_signal_exits_at_once_even_inside_a_long_c_call(tmp_path):
    """Each chunk spends 3 s in one C call that runs no Python signal handler: the second
    SIGTERM still ends the process within a fraction of that (the watcher thread)."""
    out = tmp_path / "run"
    mark = tmp_path / "busy_chunk"
    proc = _start(out, FAKE_CHUNK_BUSY="3", FAKE_BUSY_MARK=str(mark))
    _wait_for_first_log_point(proc, out)
    # Between two chunks the Python handler would take the first signal and the run would
    # stop before the second one came: wait until the next chunk has entered its C call.
    logged = int(mark.read_text() or 0)
    end = time.monotonic() + 120
    while int(mark.read_text() or 0) <= logged:
        assert proc.poll() is None and time.monotonic() < end, proc.stderr.read() if proc.poll() is not None else "no chunk"
        time.sleep(0.02)
    proc.send_signal(signal.SIGTERM)
    time.sleep(0.3)
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    rc = proc.wait(timeout=120)
    waited = time.monotonic() - t0
    err = proc.stderr.read()
    assert rc == 143 and waited < 1.5, (waited, err)
    assert "second SIGTERM: exiting at once (exit code 143)" in err and "Traceback" not in err


def test_stop_requests_are_recorded_not_raised_and_forgotten_afterwards():
    previous = signal.getsignal(signal.SIGTERM)
    with stop_signals.catch_stop_signals(announce=False):
        assert stop_signals.requested() is None
        os.kill(os.getpid(), signal.SIGTERM)  # the handler only records it
        deadline = time.monotonic() + 5
        while stop_signals.requested() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        assert stop_signals.requested() == signal.SIGTERM
    assert stop_signals.requested() is None and signal.getsignal(signal.SIGTERM) is previous
    assert stop_signals.exit_code(signal.SIGINT) == 130 and stop_signals.signal_name(signal.SIGTERM) == "SIGTERM"
