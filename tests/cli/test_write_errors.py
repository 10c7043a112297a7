"""A write that fails (file-size limit, full disk, read-only directory) ends a run with one
line naming the file and the cause, exit 74, and the checkpoints already on disk intact.

How each case is produced: these tests run as root, for whom ``chmod`` does not stop a
write, so no test relies on permissions. A file-size limit (``RLIMIT_FSIZE``, set by the
child process ``tests/cli/fake_cli.py`` itself before it imports anything) makes real writes fail with ``EFBIG`` deep inside
orbax, tensorstore and the metrics writers, as a full disk (``ENOSPC``) would; the
read-only directory of a resume is simulated by making ``Path.write_text`` (the atomic
writer's first step) or the lock file's ``os.open`` raise the ``OSError`` that such a
directory gives.
"""

from __future__ import annotations

import errno
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from mpo_jax.runs import run_lock
from mpo_jax.runs.checkpoint import verify_manifest, write_failure
from mpo_jax.runs.errors import RunWriteError
from mpo_jax.cli.main import main

FAKE_CLI = str(Path(__file__).with_name("fake_cli.py"))
ROOT = Path(__file__).resolve().parents[2]


def _train_limited(out: Path, limit_bytes: int, steps: int, *sets: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, FAKE_CLI, "train", "--algo", "fake", "--steps", str(steps), "--out", str(out),
         "--no-progress", "--set", *sets],
        capture_output=True, text=True, cwd=ROOT, timeout=300,
        env=dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=str(ROOT), FAKE_FSIZE_LIMIT=str(limit_bytes)))


def _records(run: Path) -> list[dict]:
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines() if line.strip()]


def test_a_file_size_limit_mid_run_stops_it_with_one_line_and_the_last_checkpoint_named(tmp_path, capsys):
    out = tmp_path / "run"
    proc = _train_limited(out, 4096, 2400, "log_every_env_steps=48", "eval_every_env_steps=480",
                          "checkpoint_every_env_steps=240")
    assert proc.returncode == 74, proc.stderr
    (line,) = proc.stderr.splitlines()
    assert line.startswith(f"mpo-jax: cannot write {out}/") and "(File too large) at env step " in line
    assert "raise the file-size limit (ulimit -f)" in line and f"mpo-jax train --resume {out}" in line
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "error" and summary["write_error"]["reason"] == "File too large"
    last = Path(summary["last_checkpoint"])
    assert f"last good checkpoint: {last};" in line
    assert last.parent == out / "checkpoints" and verify_manifest(last) is None
    assert (last / "mpo_jax_checksums.json").is_file()
    step = int(last.name)
    # Without the limit the run continues from that checkpoint to the end.
    assert main(["train", "--resume", str(out), "--no-progress"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "completed" and summary["env_steps"] == 2400
    resumed = json.loads((out / "config.json").read_text())["resumes"][0]["from_checkpoint"]
    assert resumed == str(last) and step >= 240
    steps = [r["env_steps"] for r in _records(out)]
    assert steps == list(range(48, 2401, 48))


def test_a_checkpoint_that_cannot_be_written_is_one_line_without_orbax_tracebacks(tmp_path):
    """Every checkpoint (an incompressible 160 kB parameter) is over the 64 kB limit: orbax's
    background write fails; the run says so once, names the checkpoint, and stops."""
    out = tmp_path / "run"
    proc = _train_limited(out, 64 * 1024, 2400, "log_every_env_steps=480", "eval_every_env_steps=480",
                          "checkpoint_every_env_steps=480", "ballast=40000")
    assert proc.returncode == 74, proc.stderr
    (line,) = proc.stderr.splitlines()  # no "ERROR:absl", no traceback, no "Event loop is closed"
    assert line.startswith(f"mpo-jax: cannot write {out / 'checkpoints' / '480'} (File too large) at env step ")
    assert "no checkpoint was saved" in line and "ulimit -f" in line
    assert not [p for p in (out / "checkpoints").iterdir() if p.name.isdigit()]
    assert json.loads((out / "summary.json").read_text())["last_checkpoint"] is None


@pytest.fixture
def finished(tmp_path):
    run = tmp_path / "run"
    assert main(["train", "--algo", "fake", "--steps", "96", "--out", str(run), "--no-progress"]) == 0
    return run


def _tree(run: Path) -> dict[str, bytes]:
    return {str(p.relative_to(run)): p.read_bytes() for p in sorted(run.rglob("*"))
            if p.is_file() and p.name != run_lock.LOCK_NAME}


@pytest.mark.parametrize("where", ["config.json", "lock file"])
def test_a_read_only_run_directory_on_resume_is_one_line_and_changes_nothing(finished, monkeypatch, capsys, where):
    before = _tree(finished)
    if where == "config.json":  # a directory without write permission: its temporary file cannot be created
        real = Path.write_text

        def write_text(self, *args, **kwargs):
            if self.parent == finished:
                raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(self))
            return real(self, *args, **kwargs)

        monkeypatch.setattr(Path, "write_text", write_text)
        failing, reason = finished / "config.json", "Permission denied"
    else:  # a read-only filesystem: not even the lock file opens for writing
        real_open = os.open

        def os_open(path, flags, *args, **kwargs):
            if Path(path).name == run_lock.LOCK_NAME and flags & (os.O_RDWR | os.O_WRONLY):
                raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(path))
            return real_open(path, flags, *args, **kwargs)

        monkeypatch.setattr(run_lock.os, "open", os_open)
        failing, reason = finished / run_lock.LOCK_NAME, "Read-only file system"
    capsys.readouterr()
    assert main(["train", "--resume", str(finished), "--steps", "192", "--no-progress"]) == 74
    (line,) = capsys.readouterr().err.splitlines()
    assert line == (f"mpo-jax: cannot write {failing} ({reason}); the run did not start: make the directory "
                    "writable, then run the same command again")
    assert _tree(finished) == before


def test_orbax_write_failures_are_recognised_by_their_os_error_code(tmp_path):
    text = ('OUT_OF_RANGE: Error writing "params.w/0" in OCDBT database at local file "/x/": Failed to write '
            "83347 bytes to file 18: File too large [os_error_code='27']")
    failure = write_failure(ValueError(text), tmp_path / "480")
    assert isinstance(failure, RunWriteError) and failure.errno == errno.EFBIG
    assert str(failure) == f"cannot write {tmp_path / '480'} (File too large)"
    assert write_failure(ValueError("a shape mismatch"), tmp_path) is None
    nested = RuntimeError("save failed")
    nested.__cause__ = OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    assert write_failure(nested, tmp_path).hint() == "free disk space (or raise the quota)"
