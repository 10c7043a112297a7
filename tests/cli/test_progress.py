"""The live view of a training run: steps/s, ETA and the last evaluation, as a bar on a
terminal and as plain lines everywhere else."""

from __future__ import annotations

import io
import json
import os
import pty
import re
import select
import subprocess
import sys
from pathlib import Path

import pytest

from mpo_jax.cli.main import main
from mpo_jax.runs.progress import (
    EtaClock,
    PlainProgress,
    RichProgress,
    format_duration,
    format_log_line,
    make_progress,
)

FAKE_CLI = Path(__file__).with_name("fake_cli.py")
ANSI = re.compile(r"\x1b\[[0-9;?]*[A-Za-z]")


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_format_duration():
    assert [format_duration(s) for s in (0, 44.6, 60, 125, 3599, 3600, 3725, 86400 + 4 * 3600 + 59)] == [
        "0s", "45s", "1m00s", "2m05s", "59m59s", "1h00m", "1h02m", "1d04h"]


def test_eta_is_the_wall_clock_rate_since_the_first_chunk():
    clock = FakeClock()
    eta = EtaClock(clock)
    eta.start(1000)
    assert eta.seconds_left() is None
    clock.t = 50.0  # the first chunk (its time includes warm-up) only sets the reference
    eta.observe(100)
    assert eta.seconds_left() is None
    clock.t = 60.0
    eta.observe(300)  # 200 steps in 10 s: 700 left at 20/s
    assert eta.seconds_left() == pytest.approx(35.0)
    clock.t = 100.0
    eta.observe(500)  # 400 steps in 50 s (an evaluation was slow): 500 left at 8/s
    assert eta.seconds_left() == pytest.approx(62.5)
    eta.observe(1000)
    assert eta.seconds_left() == 0.0


def test_plain_lines_show_eta_and_the_last_evaluation_and_nothing_is_redrawn():
    clock, stream = FakeClock(), io.StringIO()
    progress = PlainProgress(stream, clock=clock)
    progress.start(1000, 0)
    progress.update(100, sps=50.0)
    clock.t = 10.0
    progress.log_point({"env_steps": 200, "train/sps": 10.0, "loss/critic": 0.5})
    clock.t = 20.0
    progress.log_point({"env_steps": 300, "eval/return_mean": 5.25, "eval/return_std": 1.0})
    clock.t = 30.0
    progress.log_point({"env_steps": 400})
    progress.log_point({"env_steps": 1000, "eval/return_mean": 7.0})
    lines = stream.getvalue().splitlines()
    assert lines[0] == "env_steps 200/1k (20%)  sps 10  eta 1m20s  loss/critic 0.5"  # 800 left at 10/s
    assert lines[1] == "env_steps 300/1k (30%)  eta 1m10s  eval 5.2 +- 1.0"
    assert lines[2] == "env_steps 400/1k (40%)  eta 1m00s  last eval 5.2 @300"
    assert lines[3] == "env_steps 1k/1k (100%)  eval 7.0"  # no eta at the end
    assert "\r" not in stream.getvalue() and not ANSI.search(stream.getvalue())
    # A resumed run shows the evaluation it had before, until its next one.
    stream = io.StringIO()
    progress = PlainProgress(stream)
    progress.start(1000, 500, last_eval=(480, 2.5))
    progress.log_point({"env_steps": 520})
    assert stream.getvalue() == "env_steps 520/1k (52%)  last eval 2.5 @480\n"
    assert "last eval" not in format_log_line({"env_steps": 5}, 10)


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_a_bar_only_on_a_terminal(monkeypatch):
    monkeypatch.setenv("TERM", "xterm-256color")
    assert isinstance(make_progress(enabled=True, stream=_Tty()), RichProgress)
    assert isinstance(make_progress(enabled=False, stream=_Tty()), PlainProgress)  # --no-progress
    assert isinstance(make_progress(enabled=True, stream=io.StringIO()), PlainProgress)  # a pipe or a file
    closed = io.StringIO()
    closed.close()
    assert isinstance(make_progress(enabled=True, stream=closed), PlainProgress)
    monkeypatch.setenv("TERM", "dumb")
    assert isinstance(make_progress(enabled=True, stream=_Tty()), PlainProgress)


def test_the_bar_shows_sps_eta_and_the_last_evaluation():
    from rich.console import Console

    clock, stream = FakeClock(), io.StringIO()
    progress = RichProgress(stream, clock=clock)
    progress._console = Console(file=stream, width=200, force_terminal=False)
    progress.start(1000, 0, last_eval=(0, 1.0))
    progress.update(100, sps=2000.0)
    clock.t = 5.0
    progress.log_point({"env_steps": 300, "eval/return_mean": 4.5})
    progress.update(300, sps=2500.0, eval_return=4.5)
    progress.close()
    out = ANSI.sub("", stream.getvalue())
    assert "env_steps 300/1k (30%)  eta 18s  eval 4.5" in out  # the evaluation's line above the bar (700 at 40/s)
    bar = [line for line in out.splitlines() if line.startswith("train")][-1]
    assert "300/1000 env steps" in bar and "sps 2.5k" in bar and "eval 4.5 @300" in bar and "eta 18s" in bar


def _log_lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.startswith("env_steps ")]


def test_train_prints_plain_lines_with_eta_and_last_eval_when_stdout_is_not_a_terminal(tmp_path, capsys):
    run = tmp_path / "run"
    argv = ["train", "--algo", "fake", "--steps", "192", "--out", str(run),
            "--set", "log_every_env_steps=48", "eval_every_env_steps=96"]
    assert main(argv) == 0  # no --no-progress: capsys's stdout is not a terminal
    out = capsys.readouterr().out
    lines = _log_lines(out)
    assert [line.split()[1] for line in lines] == ["48/192", "96/192", "144/192", "192/192"]
    evals = [json.loads(r) for r in (run / "metrics.jsonl").read_text().splitlines()]
    evals = [(r["env_steps"], r["eval/return_mean"]) for r in evals if "eval/return_mean" in r]
    assert re.search(r"  eta \d+s  ", lines[1]) and "  eta " in lines[2] and "eta" not in lines[3]
    assert "eval" not in lines[0] and f"eval {evals[0][1]:.1f}" in lines[1]
    assert f"last eval {evals[0][1]:.1f} @96" in lines[2]
    assert "\r" not in out and not ANSI.search(out)
    # Resumed, the first line (240: no evaluation) names the evaluation from before the restart.
    assert main(["train", "--resume", str(run), "--steps", "288"]) == 0
    lines = _log_lines(capsys.readouterr().out)
    assert [line.split()[1] for line in lines] == ["240/288", "288/288"]
    assert f"last eval {evals[-1][1]:.1f} @192" in lines[0], lines


def test_train_on_a_terminal_draws_the_bar(tmp_path):
    """A pseudo-terminal as stdout: rich draws its bar (redrawn in place) with the same numbers."""
    leader, follower = pty.openpty()
    env = {**os.environ, "COLUMNS": "220", "TERM": "xterm-256color", "JAX_PLATFORMS": "cpu"}
    proc = subprocess.Popen([sys.executable, str(FAKE_CLI), "train", "--algo", "fake", "--steps", "240",
                             "--out", str(tmp_path / "tty"), "--set", "log_every_env_steps=48",
                             "eval_every_env_steps=96"],
                            stdin=subprocess.DEVNULL, stdout=follower, stderr=follower, env=env, close_fds=True)
    os.close(follower)
    chunks = []
    try:
        while True:
            ready, _, _ = select.select([leader], [], [], 120)
            if not ready:
                break
            try:
                data = os.read(leader, 65536)
            except OSError:  # the process closed the terminal
                break
            if not data:
                break
            chunks.append(data)
    finally:
        os.close(leader)
        assert proc.wait(timeout=120) == 0
    raw = b"".join(chunks).decode(errors="replace")
    text = ANSI.sub("", raw)
    assert ANSI.search(raw)  # a live display, not plain lines
    assert re.search(r"train .*240/240 env steps +sps \S+ +eval -?\d+\.\d @240 +\d+:\d\d:\d\d", text), text[-2000:]
    assert re.search(r"eta (\d+s|\d+m\d\ds)", text)
    assert "env_steps 96/240 (40%)" in text  # evaluation lines above the bar
    assert "env_steps 48/240" not in text  # log points without an evaluation only update the bar
