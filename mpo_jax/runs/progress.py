"""What the user sees while a run trains: a rich progress bar on a terminal, plain lines otherwise.

Both show env steps, steps per second, the time left (ETA) and the last evaluation. The
bar needs a terminal; on anything else (a pipe, a log file, CI, ``TERM=dumb``) or with
``--no-progress`` every log point is one plain line, with nothing redrawn.
"""

from __future__ import annotations

import math
import os
import sys
import time
from typing import Any, Callable, Mapping, TextIO


def _fmt_steps(n: float) -> str:
    for unit, div in (("G", 1e9), ("M", 1e6), ("k", 1e3)):
        if abs(n) >= div:
            return f"{n / div:.3g}{unit}"
    return f"{n:.0f}"


def format_duration(seconds: float) -> str:
    """``45s``, ``2m05s``, ``1h02m``, ``3d04h``."""
    s = max(0, int(round(seconds)))
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    if s < 86400:
        return f"{s // 3600}h{s % 3600 // 60:02d}m"
    return f"{s // 86400}d{s % 86400 // 3600:02d}h"


def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


class EtaClock:
    """Time left, from the wall-clock rate of env steps since the first chunk ended.

    The rate counts everything a chunk costs in the loop (training, evaluations,
    checkpoints, logging) but not the compilation before the first chunk, so the
    estimate is what the rest of the run will take at the pace seen so far.
    """

    def __init__(self, clock: Callable[[], float] = time.monotonic):
        self._clock = clock
        self._total = 0
        self._first: tuple[float, int] | None = None
        self._last: tuple[float, int] | None = None

    def start(self, total: int) -> None:
        self._total, self._first, self._last = int(total), None, None

    def observe(self, env_steps: int) -> None:
        """Notes that the run is at ``env_steps`` now (after a chunk)."""
        now = self._clock()
        if self._first is None:
            self._first = (now, int(env_steps))
        elif env_steps > self._first[1]:
            self._last = (now, int(env_steps))

    def seconds_left(self) -> float | None:
        """None until two chunks have ended."""
        if self._first is None or self._last is None:
            return None
        (t0, s0), (t1, s1) = self._first, self._last
        if t1 <= t0:
            return None
        rate = (s1 - s0) / (t1 - t0)
        return max(0.0, self._total - s1) / rate if rate > 0 else None


def format_log_line(record: Mapping[str, Any], total: int, eta_s: float | None = None,
                    last_eval: tuple[int, float] | None = None) -> str:
    """``env_steps 12.8k/60k (21%)  it 50  sps 3.1k  eta 2m05s  eval 812.4 +- 12.0  loss/critic 0.0123 ...``.

    A record without an evaluation shows ``last_eval`` (``(env_steps, return)``) instead:
    ``last eval 790.2 @9.6k``.
    """
    steps = int(record.get("env_steps", 0))
    parts = [f"env_steps {_fmt_steps(steps)}/{_fmt_steps(total)} ({100.0 * steps / max(total, 1):.0f}%)"]
    if "train/iteration" in record:
        parts.append(f"it {record['train/iteration']}")
    sps = record.get("train/sps")
    if isinstance(sps, (int, float)):
        parts.append(f"sps {_fmt_steps(sps)}")
    if eta_s is not None and math.isfinite(eta_s) and steps < total:
        parts.append(f"eta {format_duration(eta_s)}")
    if "train/compile_s" in record:
        parts.append(f"compile {record['train/compile_s']:.1f}s")
    ret = record.get("eval/return_mean")
    if isinstance(ret, (int, float)):
        std = record.get("eval/return_std")
        parts.append(f"eval {ret:.1f}" + (f" +- {std:.1f}" if isinstance(std, (int, float)) else ""))
    elif last_eval is not None:
        parts.append(f"last eval {last_eval[1]:.1f} @{_fmt_steps(last_eval[0])}")
    train_ret = record.get("train/episode_return")
    if isinstance(train_ret, (int, float)):
        parts.append(f"train_return {train_ret:.1f}")
    # The quantities that say whether an MPO-style learner is healthy: critic fit,
    # temperature and the KLs against their bounds; then whatever losses remain.
    preferred = ["loss/critic", "loss/value", "dual/temperature", "kl/q_pi", "kl/mean"]
    shown = [k for k in preferred if k in record]
    shown += [k for k in record if k.startswith("loss/") and k not in shown]
    for key in shown[:4]:
        value = record[key]
        if isinstance(value, (int, float)):
            parts.append(f"{key} {value:.4g}")
    return "  ".join(parts)


class Progress:
    """Reports log points. ``start`` once, ``update`` after every chunk, ``log_point`` at
    log points, ``message`` for notes, ``close`` at the end.

    ``start``'s ``last_eval`` is ``(env_steps, return)`` of the last evaluation before
    this process (a resumed run), shown until the next one."""

    def start(self, total: int, completed: int, last_eval: tuple[int, float] | None = None) -> None:
        pass

    def update(self, env_steps: int, sps: float | None = None, eval_return: float | None = None) -> None:
        pass

    def log_point(self, record: Mapping[str, Any]) -> None:
        pass

    def message(self, text: str) -> None:
        pass

    def close(self) -> None:
        pass


class _Tracker:
    """The ETA and the last evaluation, shared by both displays."""

    def __init__(self, clock: Callable[[], float] = time.monotonic):
        self.total = 0
        self.eta = EtaClock(clock)
        self.last_eval: tuple[int, float] | None = None

    def start(self, total: int, last_eval: tuple[int, float] | None) -> None:
        self.total = int(total)
        self.eta.start(total)
        self.last_eval = last_eval

    def record(self, record: Mapping[str, Any]) -> tuple[int, float] | None:
        """Notes a log point (it comes before the chunk's ``update``); returns the
        evaluation shown for it when it has none."""
        shown = self.last_eval
        steps = record.get("env_steps")
        if _number(steps):
            self.eta.observe(int(steps))
            ret = record.get("eval/return_mean")
            if _number(ret):
                self.last_eval = (int(steps), float(ret))
        return shown


class PlainProgress(Progress):
    """One line per log point on ``stream`` (for logs, CI and non-terminals): nothing is
    redrawn, so the output reads the same in a file as on a screen."""

    def __init__(self, stream: TextIO | None = None, clock: Callable[[], float] = time.monotonic):
        self._stream = stream
        self._track = _Tracker(clock)

    @property
    def stream(self) -> TextIO:
        return self._stream if self._stream is not None else sys.stdout

    def start(self, total: int, completed: int, last_eval: tuple[int, float] | None = None) -> None:
        self._track.start(total, last_eval)

    def update(self, env_steps: int, sps: float | None = None, eval_return: float | None = None) -> None:
        self._track.eta.observe(env_steps)

    def log_point(self, record: Mapping[str, Any]) -> None:
        shown = self._track.record(record)
        print(format_log_line(record, self._track.total, self._track.eta.seconds_left(), shown),
              file=self.stream, flush=True)

    def message(self, text: str) -> None:
        print(text, file=self.stream, flush=True)


class RichProgress(Progress):
    """A rich progress bar with env steps, steps/sec, the last evaluation (return and
    env step), elapsed time and ETA; notes and evaluation lines are printed above it."""

    def __init__(self, stream: TextIO | None = None, clock: Callable[[], float] = time.monotonic):
        from rich.console import Console

        self._console = Console(file=stream) if stream is not None else Console()
        self._progress = None
        self._task = None
        self._track = _Tracker(clock)

    def start(self, total: int, completed: int, last_eval: tuple[int, float] | None = None) -> None:
        from rich.progress import BarColumn, MofNCompleteColumn, Progress as RProgress, TextColumn, TimeElapsedColumn

        self._track.start(total, last_eval)
        self._progress = RProgress(
            TextColumn("[bold]train"),
            BarColumn(),
            MofNCompleteColumn(),
            TextColumn("env steps"),
            TextColumn("{task.fields[sps]}"),
            TextColumn("{task.fields[ret]}"),
            TimeElapsedColumn(),
            TextColumn("{task.fields[eta]}"),
            console=self._console,
            transient=False,
        )
        self._progress.start()
        self._task = self._progress.add_task("train", total=total, completed=completed, sps="sps -",
                                             ret=self._eval_text(None), eta="eta -")

    def _eval_text(self, eval_return: float | None) -> str:
        last = self._track.last_eval
        if last is not None:
            return f"eval {last[1]:.1f} @{_fmt_steps(last[0])}"
        return f"eval {eval_return:.1f}" if eval_return is not None else "eval -"

    def update(self, env_steps: int, sps: float | None = None, eval_return: float | None = None) -> None:
        if self._progress is None:
            return
        self._track.eta.observe(env_steps)
        left = self._track.eta.seconds_left()
        fields = {"ret": self._eval_text(eval_return),
                  "eta": f"eta {format_duration(left)}" if left is not None else "eta -"}
        if sps is not None:
            fields["sps"] = f"sps {_fmt_steps(sps)}"
        self._progress.update(self._task, completed=min(env_steps, self._track.total), **fields)

    def log_point(self, record: Mapping[str, Any]) -> None:
        shown = self._track.record(record)
        if "eval/return_mean" in record and self._progress is not None:
            line = format_log_line(record, self._track.total, self._track.eta.seconds_left(), shown)
            self._progress.console.print(line, highlight=False)

    def message(self, text: str) -> None:
        (self._progress.console if self._progress is not None else self._console).print(text, highlight=False)

    def close(self) -> None:
        if self._progress is not None:
            self._progress.stop()
            self._progress = None


def is_terminal(stream: TextIO) -> bool:
    """Whether a live, redrawn display suits ``stream``: a terminal that is not ``TERM=dumb``."""
    try:
        tty = bool(stream.isatty())
    except (AttributeError, ValueError):  # no isatty, or a closed file
        return False
    return tty and os.environ.get("TERM", "") != "dumb"


def make_progress(enabled: bool = True, stream: TextIO | None = None) -> Progress:
    """A :class:`RichProgress` when ``enabled`` and ``stream`` (default stdout) is a
    terminal (:func:`is_terminal`), else a :class:`PlainProgress`."""
    target = stream if stream is not None else sys.stdout
    if enabled and is_terminal(target):
        return RichProgress(stream)
    return PlainProgress(stream)


def quiet_third_party_logs() -> None:
    """Silences absl's and orbax's logging below errors: a failed background write is
    logged by orbax with a traceback, and the run loop reports it in one line instead."""
    import logging

    try:
        from absl import logging as absl_logging

        absl_logging.set_verbosity(absl_logging.ERROR)
    except ImportError:  # pragma: no cover
        pass
    logging.getLogger("absl").setLevel(logging.CRITICAL)
