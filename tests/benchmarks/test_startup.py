"""benchmarks/startup.py stopped by SIGTERM (what `timeout` sends) ends its run and still writes its JSON."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def test_sigterm_ends_the_case_and_writes_what_was_reached(tmp_path):
    out = tmp_path / "startup.json"
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    env = {**os.environ, "TMPDIR": str(tmp), "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(
        [sys.executable, "-m", "benchmarks.startup", "--algo", "mpo", "--env", "builtin:pendulum",
         "--preset", "cpu", "--steps", "100000", "--cases", "cold,warm", "--out", str(out)],
        cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    # The handler is installed before the work directory exists; signal once the first case has started.
    deadline = time.time() + 120
    while not any(p.name.startswith("mpo_jax_startup_") for p in tmp.iterdir()):
        assert proc.poll() is None and time.time() < deadline, proc.communicate()[0]
        time.sleep(0.1)
    proc.send_signal(signal.SIGTERM)
    output, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0, output
    result = json.loads(out.read_text())
    assert result["terminated"] is True
    assert [r["case"] for r in result["rows"]] == ["cold"]  # the warm case never started
    assert result["rows"][0]["terminated"] is True
    assert "cold: stopped by SIGTERM" in output
