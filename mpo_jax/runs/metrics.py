"""Metrics sinks: ``metrics.jsonl`` (one JSON object per log point), TensorBoard (``tb/``) and,
optionally, Weights & Biases (:mod:`mpo_jax.runs.tracking`)."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np

from mpo_jax.runs.errors import RunWriteError

STEP_KEY = "env_steps"


def to_float(value: Any) -> float:
    """A metric (Python, numpy or fetched jax scalar; arrays are averaged) as a float."""
    arr = np.asarray(value)
    if arr.size == 1:
        return float(arr.reshape(()))
    return float(np.mean(arr))


def float_dict(metrics: Mapping[str, Any]) -> dict[str, float]:
    """``metrics`` with every value a Python float (see :func:`to_float`)."""
    return {k: to_float(v) for k, v in metrics.items()}


def first_non_finite(metrics: Mapping[str, Any]) -> tuple[str, float] | None:
    """``(key, value)`` of the first metric (in sorted key order) holding a NaN or inf."""
    for key in sorted(metrics):
        arr = np.asarray(metrics[key])
        if arr.dtype.kind in "fc" and not np.all(np.isfinite(arr)):
            bad = arr[~np.isfinite(arr)].reshape(-1)[0]
            return key, float(bad)
    return None


def _jsonable(value: Any) -> Any:
    if isinstance(value, (bool, int, str)) or value is None:
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    arr = np.asarray(value)
    if arr.dtype.kind in "iub" and arr.size == 1:
        return arr.reshape(()).item()
    f = to_float(arr)
    return f if math.isfinite(f) else None


class MetricsFileError(ValueError):
    """A ``metrics.jsonl`` line other than the last is not a JSON object."""


def _parse_metrics(path: Path) -> tuple[list[dict[str, Any]], list[int], bool]:
    """``(records, bad_line_numbers, last_line_torn)`` of a ``metrics.jsonl``.

    The writer appends whole lines, so only the last one can be cut short (a crash
    mid-write); a bad line anywhere else was damaged after it was written."""
    lines = [(n, line.strip()) for n, line in enumerate(path.read_text(errors="replace").splitlines(), 1)]
    lines = [(n, line) for n, line in lines if line]
    records, bad = [], []
    for n, line in lines:
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            record = None
        if isinstance(record, dict):
            records.append(record)
        else:
            bad.append(n)
    torn_last = bool(bad) and bad[-1] == lines[-1][0]
    return records, (bad[:-1] if torn_last else bad), torn_last


def read_metrics(path: Path) -> list[dict[str, Any]]:
    """Records of a ``metrics.jsonl`` for reading (plots, sweep tables): a missing file
    gives an empty list, a line that is not a JSON object is skipped."""
    if not path.exists():
        return []
    return _parse_metrics(path)[0]


def check_metrics(path: Path) -> None:
    """Raises :class:`MetricsFileError` when a line other than the last of ``path`` is
    damaged: rewriting the file on resume (:func:`truncate_metrics`) would drop it."""
    if path.exists():
        _refuse_damaged(path, _parse_metrics(path)[1])


def _refuse_damaged(path: Path, bad: list[int]) -> None:
    if bad:
        shown = ", ".join(map(str, bad[:5])) + (" ..." if len(bad) > 5 else "")
        raise MetricsFileError(
            f"{path}: line(s) {shown} are not JSON objects (only a torn last line is expected, from a crash); "
            "repair or delete those lines, then resume")


def truncate_metrics(path: Path, max_env_steps: int) -> int:
    """Drops records logged after ``max_env_steps`` (written after the checkpoint a run
    resumes from), so the resumed curve continues without duplicates, and a torn last
    line. Returns how many lines were dropped.

    Raises:
      MetricsFileError: a line before the last is damaged (nothing is rewritten).
    """
    if not path.exists():
        return 0
    records, bad, torn_last = _parse_metrics(path)
    _refuse_damaged(path, bad)
    kept = [r for r in records if int(r.get(STEP_KEY, 0)) <= max_env_steps]
    dropped = len(records) - len(kept) + int(torn_last)
    if not dropped:
        return 0
    from mpo_jax.runs.run_dir import atomic_write_text

    atomic_write_text(path, "".join(json.dumps(r) + "\n" for r in kept))
    return dropped


class _EventFile:
    """A TensorBoard event file (tensorboardX's format) written in the calling thread.

    tensorboardX's ``SummaryWriter`` writes from a background thread: a write that fails
    there (a full disk) kills the thread with a traceback the run cannot report, and the
    writer then blocks forever once its queue is full. Written here, a failure is an
    ``OSError`` of the log point that caused it.
    """

    def __init__(self, logdir: Path, purge_step: int | None):
        from tensorboardX.event_file_writer import EventsWriter
        from tensorboardX.proto.event_pb2 import Event, SessionLog

        self._event = Event
        logdir.mkdir(parents=True, exist_ok=True)
        self._writer = EventsWriter(str(logdir / "events"))
        self.path = Path(self._writer._file_name) if hasattr(self._writer, "_file_name") else logdir
        if purge_step is not None:  # TensorBoard hides older events at steps >= purge_step (as SummaryWriter does)
            now = time.time()
            self._writer.write_event(Event(step=purge_step, wall_time=now, file_version="brain.Event:2"))
            self._writer.write_event(Event(step=purge_step, wall_time=now,
                                           session_log=SessionLog(status=SessionLog.START)))
        self._writer.flush()

    def write(self, step: int, values: Mapping[str, float]) -> None:
        from tensorboardX.summary import scalar

        now = time.time()
        for key, value in values.items():
            self._writer.write_event(self._event(wall_time=now, step=step, summary=scalar(key, value)))
        self._writer.flush()

    def write_text(self, step: int, tag: str, text: str) -> None:
        """A text summary (Markdown; TensorBoard's Text tab)."""
        from tensorboardX.summary import text as text_summary

        self._writer.write_event(self._event(wall_time=time.time(), step=step, summary=text_summary(tag, text)))
        self._writer.flush()

    def write_gif(self, step: int, tag: str, gif: bytes, height: int, width: int) -> None:
        """An animated GIF as an image summary (TensorBoard's Images tab plays it)."""
        from tensorboardX.proto.summary_pb2 import Summary

        image = Summary.Image(height=height, width=width, colorspace=3, encoded_image_string=gif)
        summary = Summary(value=[Summary.Value(tag=tag, image=image)])
        self._writer.write_event(self._event(wall_time=time.time(), step=step, summary=summary))
        self._writer.flush()

    def close(self) -> None:
        self._writer.close()


class MetricsWriter:
    """Appends log points to ``metrics.jsonl`` and mirrors numeric values to TensorBoard
    and W&B (same names; ``env_steps`` is the step).

    Every log point is on disk when :meth:`write` returns; a failed write raises
    :class:`~mpo_jax.runs.errors.RunWriteError` naming the file (after which the writer
    only closes). W&B is a mirror: a call to it that fails is reported once through
    ``note`` and W&B is left out from then on, while the run goes on.

    Args:
      jsonl_path: the ``metrics.jsonl`` file (appended to; created if absent).
      tensorboard_dir: directory for TensorBoard event files, or None for none.
      purge_after_step: on resume, the env step of the restored checkpoint; TensorBoard
        hides older events logged after it, as ``truncate_metrics`` does for the jsonl.
      wandb: a started :class:`~mpo_jax.runs.tracking.WandbRun` (this writer finishes it), or None.
      note: prints a one-line note (default: stderr).
    """

    def __init__(self, jsonl_path: Path, tensorboard_dir: Path | None = None, purge_after_step: int | None = None,
                 wandb: Any = None, note: Any = None):
        self._path = Path(jsonl_path)
        self._jsonl = None
        self._tb: _EventFile | None = None
        self._wandb = wandb
        self._note = note
        self._failed = False
        try:
            self._jsonl = open(jsonl_path, "a", buffering=1)
        except OSError as e:
            self.mark_failed()
            self.close()  # finishes the W&B run
            raise RunWriteError(jsonl_path, e) from None
        if tensorboard_dir is not None:
            purge = None if purge_after_step is None else int(purge_after_step) + 1
            try:
                self._tb = _EventFile(Path(tensorboard_dir), purge)
            except OSError as e:
                self.mark_failed()
                self.close()
                raise RunWriteError(tensorboard_dir, e) from None

    def write(self, record: Mapping[str, Any]) -> dict[str, Any]:
        """Writes one log point; ``record`` must hold ``env_steps``. Returns the JSON-ready
        record (non-finite floats become null)."""
        if STEP_KEY not in record:
            raise KeyError(f"a metrics record needs {STEP_KEY!r}")
        clean = {k: _jsonable(v) for k, v in record.items()}
        try:
            self._jsonl.write(json.dumps(clean) + "\n")
            self._jsonl.flush()
        except OSError as e:
            raise RunWriteError(self._path, e) from None
        if self._tb is not None:
            values = {k: v for k, v in clean.items()
                      if k != STEP_KEY and isinstance(v, (int, float)) and not isinstance(v, bool)}
            try:
                self._tb.write(int(clean[STEP_KEY]), values)
            except OSError as e:
                raise RunWriteError(self._tb.path, e) from None
        if self._wandb is not None:
            values = {k: v for k, v in clean.items() if k != STEP_KEY and v is not None}
            self._mirror("log", lambda: self._wandb.log(int(clean[STEP_KEY]), values))
        return clean

    def _mirror(self, what: str, call: Any) -> None:
        """Calls W&B; a failure is noted once and ends the mirroring (metrics.jsonl has it all)."""
        try:
            call()
        except Exception as e:
            run, self._wandb = self._wandb, None
            self._say(f"W&B {what} failed ({type(e).__name__}: {' '.join(str(e).split())}); the run goes on "
                      "without W&B (metrics.jsonl and TensorBoard have every log point)")
            try:
                run.finish(failed=True)
            except Exception:
                pass

    def _say(self, text: str) -> None:
        if self._note is not None:
            self._note(text)
        else:
            import sys

            print(f"mpo-jax: note: {text}", file=sys.stderr)

    def write_config(self, step: int, config: Mapping[str, Any]) -> None:
        """The run's config as a TensorBoard text summary (W&B gets it when its run starts)."""
        if self._tb is None:
            return
        text = "```\n" + json.dumps(config, indent=2, sort_keys=True, default=str) + "\n```"
        try:
            self._tb.write_text(int(step), "config", text)
        except OSError as e:
            raise RunWriteError(self._tb.path, e) from None

    def write_video(self, step: int, tag: str, path: Path, gif: bytes | None = None,
                    size: tuple[int, int] | None = None) -> None:
        """Mirrors a video file of the run: to W&B (GIF or MP4), and to TensorBoard when
        ``gif`` (its GIF encoding) and ``size`` (``(height, width)``) are given."""
        if self._tb is not None and gif is not None and size is not None:
            try:
                self._tb.write_gif(int(step), tag, gif, *size)
            except OSError as e:
                raise RunWriteError(self._tb.path, e) from None
        if self._wandb is not None:
            self._mirror("video upload", lambda: self._wandb.log_video(int(step), tag, Path(path)))

    def summarize(self, values: Mapping[str, Any]) -> None:
        """Final numbers for W&B's run summary (the run's summary.json has them too)."""
        if self._wandb is not None:
            clean = {k: _jsonable(v) for k, v in values.items()}
            self._mirror("summary", lambda: self._wandb.summarize(clean))

    def mark_failed(self) -> None:
        """The run ends as failed (NaN, an error): W&B marks it so when the writer closes."""
        self._failed = True

    def flush(self) -> None:
        try:
            self._jsonl.flush()
        except OSError as e:
            raise RunWriteError(self._path, e) from None

    def close(self) -> None:
        """Closes both files; raises the first failure (as :class:`RunWriteError`) after
        closing both."""
        error = None
        if self._jsonl is not None and not self._jsonl.closed:
            try:
                self._jsonl.close()  # closes the file even when its last flush fails
            except OSError as e:
                error = RunWriteError(self._path, e)
        if self._tb is not None:
            tb, self._tb = self._tb, None
            try:
                tb.close()
            except OSError as e:
                error = error or RunWriteError(tb.path, e)
        if self._wandb is not None:
            failed = self._failed
            self._mirror("finish", lambda: self._wandb.finish(failed=failed))
            self._wandb = None
        if error is not None:
            raise error

    def __enter__(self) -> "MetricsWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def eval_points(records: Iterable[Mapping[str, Any]], key: str = "eval/return_mean") -> list[tuple[int, float, float | None]]:
    """``(env_steps, value, std)`` for every record that holds ``key``."""
    std_key = key.replace("_mean", "_std") if key.endswith("_mean") else None
    out = []
    for r in records:
        v = r.get(key)
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            std = r.get(std_key) if std_key else None
            out.append((int(r[STEP_KEY]), float(v), float(std) if isinstance(std, (int, float)) else None))
    return out
