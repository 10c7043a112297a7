"""The host loop between jitted training chunks, and what a run writes.

:func:`train_members` is the one loop: it drives a *program* of K >= 1 members that
advance together, ``state, metrics = program.train_chunk(state)``, until
``total_env_steps``; between chunks it checks each member's metrics for NaN/inf, logs,
evaluates and checkpoints at the run's intervals (and always at the end), and writes
each member's ``config.json``, ``metrics.jsonl``, ``tb/``, ``checkpoints/``,
``learning_curve.png`` and ``summary.json``. Its programs:

* :class:`OneRun`: one run's trainer as it is (any number of devices), K = 1. That is
  :func:`train`, which claims and locks the run directory first (``mpo-jax train``, a
  sweep that trains its runs one by one, a library caller).
* :class:`mpo_jax.sweep.batched.BatchedTrainer`: K runs vmapped into one XLA program
  (a sweep's batch, :func:`mpo_jax.sweep.batched.train_batch`).

What is shown differs (:class:`RunDisplay`: a run's progress bar or lines;
:class:`BatchDisplay`: one line for the batch); what is computed and written does not,
so a run's curve is the same whichever way it was trained.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import math
import os
import shutil
import threading
import time
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mpo_jax.configs import RunConfig, config_to_dict
from mpo_jax.rollout import DIVERGED
from mpo_jax.runs import errors, run_lock, stop_signals, tracking
from mpo_jax.runs.checkpoint import CheckpointStore
from mpo_jax.runs.errors import RunWriteError, one_line
from mpo_jax.runs.metrics import (
    MetricsWriter,
    eval_points,
    first_non_finite,
    float_dict,
    read_metrics,
    truncate_metrics,
)
from mpo_jax.runs.plots import plot_learning_curve
from mpo_jax.runs.prepare import PreparedRun, trained_config
from mpo_jax.runs.progress import PlainProgress, Progress
from mpo_jax.runs.run_dir import RunPaths, claim_run_dir, versions, write_config, write_json

__all__ = [
    "BatchDisplay",
    "OneRun",
    "RunDisplay",
    "TrainResult",
    "aot_compile",
    "close_sinks",
    "crossed",
    "eval_key",
    "first_non_finite_leaf",
    "move_corrupt",
    "nan_report",
    "newest_checkpoint",
    "read_counter",
    "train",
    "train_members",
    "write_config_doc",
    "write_error_message",
    "write_outputs",
]

_EVAL_STREAM = 0x45564C  # "EVL"
# Counter value of the stream of training-time videos (folded with the env step of each).
_VIDEO_COUNTER = 2**31 - 2
# Counter value of the stream of evaluations off the run's cadence (the last one before a
# wall-clock limit stops the run), folded with the env step: they leave the counter of the
# regular evaluations as it was, so a stopped run resumed evaluates as an unstopped one.
_OFF_CADENCE_COUNTER = 2**31 - 3


def eval_key(seed: int, counter: int) -> jax.Array:
    """Key of the ``counter``-th evaluation of a run with ``seed`` (raw uint32 key)."""
    return jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(seed), _EVAL_STREAM), counter)


@dataclasses.dataclass
class TrainResult:
    """What :func:`train` returns; ``exit_code`` is the CLI's exit status."""

    status: str  # "completed" | "time_limit" | "nan" | "interrupted" | "error"
    exit_code: int
    run_dir: Path
    env_steps: int
    iteration: int | None
    summary: dict[str, Any]
    message: str = ""


def read_counter(state: Any, name: str) -> int | None:
    value = getattr(state, name, None)
    if value is None and isinstance(state, Mapping):
        value = state.get(name)
    if value is None:
        return None
    return int(np.asarray(jax.device_get(value)).reshape(-1)[0])


def crossed(before: int, after: int, every: int) -> bool:
    return after // every > before // every


@jax.jit
def _leaves_finite(leaves: list[Any]) -> Any:
    return jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves])


def first_non_finite_leaf(tree: Any) -> tuple[str, float] | None:
    """``(path, value)`` of the first floating-point leaf of ``tree`` holding a NaN or inf.

    One jitted reduction per leaf on the device, so a state with a large replay
    buffer is not copied to the host; only a failing leaf is fetched, to name the
    offending value. Integer and boolean leaves cannot hold a NaN and are skipped.
    """
    flat = [(path, x) for path, x in jax.tree_util.tree_flatten_with_path(tree)[0]
            if jnp.issubdtype(jnp.result_type(x), jnp.inexact)]
    if not flat:
        return None
    ok = np.asarray(jax.device_get(_leaves_finite([x for _, x in flat])))
    if ok.all():
        return None
    path, x = flat[int(np.argmin(ok))]
    arr = np.asarray(jax.device_get(x))
    return jax.tree_util.keystr(path), float(arr[~np.isfinite(arr)].reshape(-1)[0])


def aot_compile(fn: Any, *args: Any) -> float | None:
    """Seconds to lower and compile jitted ``fn`` for ``args`` (the executable lands in
    jit's cache, so the next call does not compile again); None if ``fn`` is not jitted. A
    :class:`~mpo_jax.program_cache.CachedProgram` loads (or traces and stores) its program first."""
    precompile = getattr(fn, "precompile", None)
    if precompile is not None:
        return precompile(*args)
    lower = getattr(fn, "lower", None)
    if lower is None:
        return None
    t0 = time.perf_counter()
    lower(*args).compile()
    return time.perf_counter() - t0


def abstract_call(fn: Any, *args: Any) -> Any:
    """What ``fn(*args)`` returns, as ``jax.ShapeDtypeStruct`` leaves, without running it (its
    trace is kept, so the call that follows does not trace again). A program lowered for these
    compiles to the executable that a call with the concrete results then finds in jit's cache,
    so the leaves carry a placement exactly where the call's arrays will be committed to a
    device: a :class:`~mpo_jax.program_cache.CachedProgram` says so itself
    (``abstract_call``); a jitted function's outputs are uncommitted, and so have none."""
    describe = getattr(fn, "abstract_call", None)
    return describe(*args) if describe is not None else jax.eval_shape(fn, *args)


class _CompileAhead:
    """``compile_fn(*args)`` (seconds to compile, or None) in a daemon thread; :meth:`result`
    waits for it and returns what it returned or raises what it raised."""

    def __init__(self, fn: Any, *args: Any):
        self._out: list[Any] = []
        self._thread = threading.Thread(target=self._run, args=(fn, args), name="mpo-jax-compile", daemon=True)
        self._thread.start()

    def _run(self, fn: Any, args: tuple) -> None:
        try:
            self._out.append((fn(*args), None))
        except BaseException as e:  # handed to the caller by result()
            self._out.append((None, e))

    def done(self) -> bool:
        return not self._thread.is_alive()

    def result(self) -> float | None:
        self._thread.join()
        seconds, error = self._out[0]
        if error is not None:
            raise error
        return seconds


def write_config_doc(prepared: PreparedRun) -> None:
    run = prepared.run_config
    tracked: dict[str, Any] = {"loggers": list(prepared.loggers)}
    if prepared.wandb is not None:
        tracked["wandb"] = dict(prepared.wandb)
    tracked["video"] = prepared.video.settings.to_dict() if prepared.video is not None else None
    if not (prepared.resumed and prepared.config_doc is not None):
        write_config(prepared.paths, run, prepared.algo_config, extra={
            "devices": [str(d.device_kind) for d in jax.devices()],
            "env_steps_per_chunk": int(prepared.trainer.env_steps_per_chunk),
            **tracked,
        })
        return
    # A resumed run keeps its original document and records the resume.
    doc = dict(prepared.config_doc)
    doc.update(tracked)
    doc["run"] = config_to_dict(run)
    doc.setdefault("resumes", []).append({
        "at": datetime.datetime.now().isoformat(timespec="seconds"),
        "from_checkpoint": str(prepared.resume_checkpoint),
        "total_env_steps": run.total_env_steps,
        "versions": versions(),
    })
    write_json(prepared.paths.config, doc)


def train(prepared: PreparedRun, progress: Progress | None = None, max_wall_s: float | None = None) -> TrainResult:
    """Trains a prepared run to ``run_config.total_env_steps``, or until ``max_wall_s``.

    Writes ``config.json``, ``metrics.jsonl``, ``tb/``, ``checkpoints/``,
    ``learning_curve.png`` and ``summary.json`` under ``prepared.paths.root``, holding
    the directory's lock (:mod:`mpo_jax.runs.run_lock`) all the while.

    ``max_wall_s`` (None: no limit) ends the run early, with a last evaluation and a
    checkpoint, at the first chunk end after that many seconds of this process (from
    init; compilation included) once this process has trained two chunks. That evaluation,
    when it is not due anyway, has keys of its own: the regular evaluations keep their
    keys, so the run resumed evaluates as if it had never stopped.

    Returns:
      A :class:`TrainResult`: status "completed" (exit 0), "time_limit" (exit 0: stopped
      by ``max_wall_s`` before ``total_env_steps``; ``--resume`` continues it), "nan" (exit
      3: a metric was non-finite; that state is not checkpointed), "interrupted" (a stop signal, see
      :mod:`mpo_jax.runs.stop_signals`: a checkpoint at the step it stopped, exit 128 +
      the signal's number; or a bare ``KeyboardInterrupt``, exit 130, no checkpoint) or
      "error" with exit 74 when a file of the run could not be written.

    Raises:
      RunLockedError: another process is writing the run directory (nothing was written).
    """
    paths, run = prepared.paths, prepared.run_config
    progress = progress or PlainProgress()
    if prepared.resumed:
        done_steps = int((prepared.host or {}).get("env_steps", read_counter(prepared.state, "env_steps") or 0))
        if done_steps >= run.total_env_steps:
            # Nothing to train: leave the run directory exactly as it is.
            message = (f"run already at {done_steps} env steps >= total_env_steps {run.total_env_steps}; "
                       "nothing to do (give a larger --steps to continue)")
            progress.message(message)
            try:
                summary = json.loads(paths.summary.read_text()) if paths.summary.exists() else {}
            except (OSError, ValueError):  # a torn summary.json does not change that the run is done
                summary = {}
            return TrainResult("completed", errors.EXIT_OK, paths.root, done_steps,
                               (prepared.host or {}).get("iteration"), summary, message)
    sig = stop_signals.requested()
    if sig is not None:  # asked to stop while the run was being prepared: write nothing
        start = int((prepared.host or {}).get("env_steps", 0)) if prepared.resumed else 0
        message = (f"stopped by {stop_signals.signal_name(sig)} before training began; "
                   f"{'the run is as it was' if prepared.resumed else 'nothing was written'}")
        return TrainResult("interrupted", stop_signals.exit_code(sig), paths.root, start, None, {}, message)
    root = claim_run_dir(paths.root, unique=prepared.default_dir and not prepared.resumed)
    if root != paths.root:
        prepared.paths = paths = RunPaths(root)
    try:
        # Multi-host runs share one directory: process 0 holds its lock for all of them.
        lock = run_lock.acquire(root, "train") if jax.process_index() == 0 else None
    except RunWriteError as e:
        return _not_started(prepared, e)
    try:
        return _train_locked(prepared, progress, max_wall_s)
    finally:
        if lock is not None:
            lock.release()


def _not_started(prepared: PreparedRun, e: RunWriteError) -> TrainResult:
    """The result of a run refused by a failed write before its first chunk (nothing of
    an earlier run changed: config.json and metrics.jsonl are replaced atomically)."""
    again = (f"run the same command again" if prepared.resumed or not prepared.default_dir
             else "start it again")
    message = f"{e}; the run did not start: {e.hint()}, then {again}"
    start = int((prepared.host or {}).get("env_steps", 0)) if prepared.resumed else 0
    return TrainResult("error", errors.EXIT_IO, prepared.paths.root, start, None, {}, message)


def write_error_message(e: RunWriteError, env_steps: int, last_checkpoint: Path | None, root: Path) -> str:
    """One line for a run stopped by a failed write: what failed, where the run stopped,
    the last checkpoint on disk and how to continue."""
    if last_checkpoint is not None:
        nxt = f"last good checkpoint: {last_checkpoint}; {e.hint()}, then continue with: mpo-jax train --resume {root}"
    else:
        nxt = f"no checkpoint was saved; {e.hint()}, then start the run again"
    return f"{e} at env step {env_steps}: the run stopped; {nxt}"


def newest_checkpoint(paths: RunPaths) -> Path | None:
    """The newest checkpoint orbax committed (``checkpoints/<step>/``), or None."""
    if not paths.checkpoints.is_dir():
        return None
    steps = sorted(int(p.name) for p in paths.checkpoints.iterdir() if p.name.isdigit() and p.is_dir())
    return paths.checkpoints / str(steps[-1]) if steps else None


def move_corrupt(paths: RunPaths, checkpoints: Sequence[Path]) -> None:
    """Moves checkpoints that failed their checksums to ``corrupt_checkpoints/`` (the
    resumed run saves those steps again; orbax would refuse an existing step)."""
    for where in checkpoints:
        if not where.is_dir():
            continue
        dest = paths.corrupt_checkpoints / where.name
        n = 2
        while dest.exists():
            dest, n = paths.corrupt_checkpoints / f"{where.name}-{n}", n + 1
        try:
            dest.parent.mkdir(exist_ok=True)
            os.rename(where, dest)
        except OSError as e:
            raise RunWriteError(dest, e) from None


def _start_wandb(prepared: PreparedRun) -> tuple[tracking.WandbRun | None, TrainResult | None]:
    """``(the run's W&B run, None)``, or ``(None, the result of a run that did not start)``
    when W&B refuses it (then nothing of this attempt is left in the run directory)."""
    if prepared.wandb is None or "wandb" not in prepared.loggers or jax.process_index() != 0:
        return None, None
    root, run = prepared.paths.root, prepared.run_config
    existed = (root / "wandb").exists()
    config = {"algo": run.algo, "run": config_to_dict(run), "algo_config": config_to_dict(prepared.algo_config)}
    try:
        wandb_run = tracking.WandbRun(root, prepared.wandb["id"], root.name, prepared.wandb.get("project"), config,
                                      prepared.resumed)
    except tracking.WandbStartError as e:
        if not existed:  # what this attempt wrote (a resumed run keeps its earlier W&B files)
            shutil.rmtree(root / "wandb", ignore_errors=True)
        start = int((prepared.host or {}).get("env_steps", 0)) if prepared.resumed else 0
        message = (f"W&B could not start the run ({e}); nothing was trained: run `wandb login` or set "
                   "WANDB_API_KEY, or log offline with WANDB_MODE=offline (upload later with wandb sync), or leave "
                   "wandb out of --logger")
        return None, TrainResult("error", errors.EXIT_USAGE, root, start, None, {}, message)
    prepared.wandb = {**prepared.wandb, "project": wandb_run.project}
    return wandb_run, None


class OneRun:
    """One run's :class:`~mpo_jax.agents.base.Trainer` as the loop's program of one member.

    The loop drives a *program* of K >= 1 members that advance together, one
    ``train_chunk`` call for all of them. A program has:

    * ``size`` (K), ``env_steps_per_chunk`` (per member), ``summary_fields`` (added to each
      member's ``summary.json``) and ``record_fields`` (added to each metrics record);
    * ``init(keys)``, ``train_chunk(state)``, ``evaluate(state, keys)`` with one key per member;
    * ``member(tree, i)``: member ``i``'s part of a state, and ``stack(trees)`` its inverse;
      ``split(metrics)``: one metrics dict per member;
    * ``compile_chunk(state)`` / ``compile_evaluate(state, keys)``: seconds to compile
      ahead of the first call (None when the function is not jitted); ``state`` may be the
      concrete state or :meth:`abstract_init`'s description of it;
    * ``abstract_init(keys)``: what ``init(keys)`` returns as shapes, dtypes and shardings
      (``jax.ShapeDtypeStruct`` leaves), without running it, or None where that cannot be
      told ahead (a state sharded over several devices); the loop compiles the chunk and the
      evaluation from it while ``init`` compiles and runs;
    * ``programs_loaded()``: how many traced programs came from the program cache (for the message).

    Here K = 1 and the state is the trainer's own (no member axis); the vmapped program
    of several runs is :class:`mpo_jax.sweep.batched.BatchedTrainer`.
    """

    size = 1
    summary_fields: Mapping[str, Any] = {}
    record_fields: Mapping[str, Any] = {}

    def __init__(self, trainer: Any):
        self.trainer = trainer
        self.env_steps_per_chunk = int(trainer.env_steps_per_chunk)

    def init(self, keys: Sequence[jax.Array]) -> Any:
        return self.trainer.init(keys[0])

    def train_chunk(self, state: Any) -> tuple[Any, Any]:
        return self.trainer.train_chunk(state)

    def evaluate(self, state: Any, keys: Sequence[jax.Array]) -> Any:
        return self.trainer.evaluate(state, keys[0])

    def member(self, tree: Any, i: int) -> Any:
        return tree

    def stack(self, trees: Sequence[Any]) -> Any:
        return trees[0]

    def split(self, metrics: Mapping[str, Any]) -> list[Mapping[str, Any]]:
        return [metrics]

    def abstract_init(self, keys: Sequence[jax.Array]) -> Any:
        if getattr(self.trainer, "state_sharding", None) is not None:  # data-parallel: laid out by the trainer
            return None
        return abstract_call(self.trainer.init, keys[0])

    def compile_chunk(self, state: Any) -> float | None:
        return aot_compile(self.trainer.train_chunk, state)

    def compile_evaluate(self, state: Any, keys: Sequence[jax.Array]) -> float | None:
        return aot_compile(self.trainer.evaluate, state, keys[0])

    def programs_loaded(self) -> int:
        """How many of the trainer's traced programs came from :mod:`mpo_jax.program_cache`."""
        return sum(int(getattr(f, "hits", 0)) for f in (self.trainer.init, self.trainer.train_chunk,
                                                         self.trainer.evaluate))


class RunDisplay:
    """What the loop shows of one run: its :class:`~mpo_jax.runs.progress.Progress`
    (a bar or plain lines), every log point, and the run's own messages."""

    def __init__(self, progress: Progress):
        self.progress = progress

    def message(self, text: str) -> None:
        self.progress.message(text)

    def start(self, total: int, env_steps: int, last_evals: Sequence[Any]) -> None:
        self.progress.start(total, env_steps, last_eval=last_evals[0])

    def member_stopped(self, name: str, message: str) -> None:
        pass  # the caller shows the run's result message

    def log_point(self, i: int, record: Mapping[str, Any]) -> None:
        self.progress.log_point(record)

    def chunk_done(self, env_steps: int, total: int, sps: float | None, returns: Sequence[float | None],
                   logged: bool, evaluated: bool) -> None:
        self.progress.update(env_steps, sps, returns[0])

    def close(self) -> None:
        self.progress.close()


class BatchDisplay(RunDisplay):
    """What the loop shows of several runs trained as one program: one line per log
    point for all of them (``log``), and each member's stop as it happens."""

    def __init__(self, log: Callable[[str], None], env: str):
        super().__init__(PlainProgress())
        self.log, self.env = log, env

    def message(self, text: str) -> None:
        self.log(text)

    def start(self, total: int, env_steps: int, last_evals: Sequence[Any]) -> None:
        pass

    def member_stopped(self, name: str, message: str) -> None:
        self.log(f"{name}: {message}")

    def log_point(self, i: int, record: Mapping[str, Any]) -> None:
        pass

    def chunk_done(self, env_steps: int, total: int, sps: float | None, returns: Sequence[float | None],
                   logged: bool, evaluated: bool) -> None:
        if not (logged or evaluated):
            return
        shown = ", ".join("-" if r is None else f"{r:.1f}" for r in returns)
        self.log(f"{self.env} x{len(returns)}: {env_steps}/{total} env steps"
                 + (f", {sps:.0f} sps per agent" if sps else "") + (f"; eval returns [{shown}]" if evaluated else ""))

    def close(self) -> None:
        pass


def resume_with_cli(prepared: PreparedRun) -> str:
    """How a stopped run continues, said in its stop message."""
    return f"continue with: mpo-jax train --resume {prepared.paths.root}"


def _train_locked(prepared: PreparedRun, progress: Progress, max_wall_s: float | None) -> TrainResult:
    return train_members([prepared], OneRun(prepared.trainer), RunDisplay(progress), max_wall_s=max_wall_s)[0]


@dataclasses.dataclass
class _Member:
    """The host side of one member of the loop: its files, host state and outcome."""

    prepared: PreparedRun
    wandb: Any = None
    writer: MetricsWriter | None = None
    store: CheckpointStore | None = None
    host: dict[str, Any] = dataclasses.field(default_factory=dict)
    summary: dict[str, Any] = dataclasses.field(default_factory=dict)
    status: str = "running"
    code: int = errors.EXIT_OK
    message: str = ""
    last_checkpoint: Path | None = None
    saved_at: int | None = None
    stopped_at: tuple[int, int | None] | None = None  # (env_steps, iteration) where it stopped early
    write_error: RunWriteError | None = None
    result: TrainResult | None = None  # set when the member never started
    advised: set[str] = dataclasses.field(default_factory=set)  # topics of the algorithm's advice already shown

    @property
    def running(self) -> bool:
        return self.status == "running"

    def drop_wandb(self) -> None:
        """Ends the W&B run of a member that never got to its metrics writer (which finishes it)."""
        if self.wandb is not None:
            try:
                self.wandb.finish(failed=True)
            except Exception:
                pass
            self.wandb = None

    def not_started(self, e: RunWriteError) -> None:
        self.status = "not started"
        self.result = _not_started(self.prepared, e)


def train_members(prepared: Sequence[PreparedRun], program: Any, display: RunDisplay,
                  resume_hint: Callable[[PreparedRun], str] = resume_with_cli,
                  max_wall_s: float | None = None) -> list[TrainResult]:
    """The host loop: trains the K members of ``program`` to their ``total_env_steps``.

    Every member is a prepared run (all new, or all resumed at the same env step; the
    same intervals and ``total_env_steps``) whose directory the caller has claimed and
    locked. One ``program.train_chunk`` advances them all; between chunks each member's
    metrics are checked for NaN/inf, logged, evaluated (its own key stream,
    :func:`eval_key`) and checkpointed at the run's intervals and always at the end (a
    new run with ``eval_at_start`` is also evaluated before its first chunk).
    A member whose metrics, evaluation or state turn non-finite stops there (status
    ``nan``, that state never saved) while the others go on; a stop signal checkpoints
    every running member and ends the loop; a failed write ends it with each member's
    newest checkpoint named. ``max_wall_s`` (seconds of this process, see :func:`train`)
    makes the first chunk end past it, after at least two chunks, the last one: evaluated
    and checkpointed, each running member ends as ``time_limit``. Returns one
    :class:`TrainResult` per member, in order.
    """
    members = [_Member(p) for p in prepared]
    k = len(members)
    if k != program.size:
        raise ValueError(f"{k} prepared runs for a program of {program.size} members")
    run = prepared[0].run_config
    resumed = prepared[0].resumed
    if any(p.resumed != resumed for p in prepared):
        raise ValueError("one program cannot mix new runs and resumed runs")
    per_chunk = int(program.env_steps_per_chunk)
    for m in members:
        m.wandb, refused = _start_wandb(m.prepared)
        if refused is not None:
            m.status, m.result = "not started", refused
            continue
        if m.wandb is not None:
            display.message(f"logging to {m.wandb.where}")
        try:
            write_config_doc(m.prepared)
            move_corrupt(m.prepared.paths, m.prepared.corrupt_checkpoints)
            if resumed:
                truncate_metrics(m.prepared.paths.metrics, int((m.prepared.host or {}).get("env_steps", 0)))
        except RunWriteError as e:
            m.drop_wandb()
            m.not_started(e)
    if not any(m.running for m in members):
        return [m.result for m in members]

    t_process = time.perf_counter()
    init_s: float | None = None
    early_compile: tuple[_CompileAhead, _CompileAhead] | None = None
    if resumed:
        hosts = [dict(m.prepared.host or {}) for m in members]
        starts = {int(h.get("env_steps", read_counter(m.prepared.state, "env_steps") or 0))
                  for h, m in zip(hosts, members)}
        if len(starts) != 1:
            raise ValueError(f"resumed members of one program are at different env steps: {sorted(starts)}")
        env_steps = starts.pop()
        state = program.stack([m.prepared.state for m in members])
        for m, h in zip(members, hosts):
            m.prepared.state = None  # no second reference to (possibly donated) buffers
            m.host, m.last_checkpoint, m.saved_at = h, m.prepared.resume_checkpoint, env_steps
    else:
        try:
            init_keys = [jax.random.PRNGKey(m.prepared.run_config.seed) for m in members]
            # The chunk and the evaluation need only the state's shapes: they compile in two threads
            # while init compiles and runs (XLA releases the GIL), so a first run waits for the
            # longest of the three compilations rather than for init's and then the others'.
            try:
                abstract = program.abstract_init(init_keys)
            except Exception:  # an init that cannot be traced ahead (host-side steps): compile after it
                abstract = None
            what = "env reset, parameters, replay prefill where the algorithm has one"
            if abstract is not None:
                first_keys = [eval_key(m.prepared.run_config.seed, 0) for m in members]
                early_compile = (_CompileAhead(program.compile_chunk, abstract),
                                 _CompileAhead(program.compile_evaluate, abstract, first_keys))
                display.message(f"initialising ({what}) and compiling train_chunk and the evaluation beside it ...")
            else:
                display.message(f"initialising ({what}) ...")
            t_init = time.perf_counter()
            state = program.init(init_keys)
            init_s = time.perf_counter() - t_init
        except BaseException as e:  # e.g. the first env reset or replay prefill fails: say so in the run dir
            stopped = isinstance(e, KeyboardInterrupt)
            for m in members:
                if not m.running:
                    continue
                m.drop_wandb()
                p = m.prepared
                write_json(p.paths.summary, {"run_dir": str(p.paths.root), "algo": run.algo, "env": run.env,
                                             "status": "interrupted" if stopped else "error", "env_steps": 0,
                                             "message": "interrupted in init" if stopped
                                             else f"init failed: {type(e).__name__}: {one_line(e)}"})
            raise
        env_steps = read_counter(program.member(state, 0), "env_steps") or 0
    iteration = read_counter(program.member(state, 0), "iteration")
    for m in members:
        m.host["config"] = trained_config(m.prepared.run_config, m.prepared.algo_config)
        for name, default in (("eval_counter", 0), ("wall_s", 0.0), ("last_logged_env_steps", None),
                              ("best_eval_return", None), ("last_eval", None), ("diverged_env_steps", 0)):
            m.host.setdefault(name, default)
        m.summary = {"run_dir": str(m.prepared.paths.root), "algo": run.algo, "env": run.env,
                     "total_env_steps": run.total_env_steps, "env_steps_per_chunk": per_chunk,
                     **program.summary_fields}
        if init_s is not None:
            m.summary["init_s"] = init_s
    wall_base = [float(m.host["wall_s"]) for m in members]

    def wall_now(i: int) -> float:
        return wall_base[i] + (time.perf_counter() - t_process)

    for m in members:
        if not m.running:
            continue
        p = m.prepared
        try:
            m.writer = MetricsWriter(p.paths.metrics, p.paths.tensorboard if "tensorboard" in p.loggers else None,
                                     purge_after_step=env_steps if resumed else None, wandb=m.wandb,
                                     note=display.message)
        except RunWriteError as e:
            m.not_started(e)
            continue
        if not resumed:
            try:
                m.writer.write_config(env_steps, {"algo": run.algo, "run": config_to_dict(p.run_config),
                                                  "algo_config": config_to_dict(p.algo_config)})
            except RunWriteError as e:
                m.writer.mark_failed()
                try:
                    m.writer.close()
                except RunWriteError:
                    pass
                m.not_started(e)
                continue
        try:
            m.store = CheckpointStore(p.paths.checkpoints, keep=run.keep_checkpoints)
        except RunWriteError as e:
            m.writer.mark_failed()
            m.writer.close()
            m.not_started(e)
    if not any(m.running for m in members):
        return [m.result for m in members]
    shown = []
    for m in members:
        points = eval_points(read_metrics(m.prepared.paths.metrics)) if resumed and m.running else []
        shown.append((points[-1][0], points[-1][1]) if points else None)  # the last evaluation before this process
    display.start(run.total_env_steps, env_steps, shown)

    def record_video(i: int, at: int) -> None:
        """A video of member ``i``'s policy at env step ``at`` into videos/, TensorBoard and W&B."""
        from mpo_jax.runs import video

        m = members[i]
        recorder, paths = m.prepared.video, m.prepared.paths
        key = jax.random.fold_in(eval_key(m.prepared.run_config.seed, _VIDEO_COUNTER), at)
        _, frames, returns = recorder.record(program.member(state, i), key)
        path = video.free_path(paths.videos / f"train-{at}.gif")
        gif = video.write_video(path, frames, recorder.renderer.fps)
        m.writer.write_video(at, "video/eval", path, gif, frames[0].shape[:2])
        display.message(f"video {path} ({len(frames)} frames, return " + ", ".join(f"{r:.1f}" for r in returns) + ")")

    def advise(i: int, record: Mapping[str, Any]) -> None:
        """The algorithm's advice on member ``i``'s logged point, each topic once per run."""
        m = members[i]
        advice = m.prepared.algorithm.advice
        given = advice(m.prepared.algo_config, record) if advice is not None else None
        if given is not None and given[0] not in m.advised:
            m.advised.add(given[0])
            display.message(f"{m.prepared.paths.root.name}: note: {given[1]}")

    def count_divergence(i: int, chunk: Mapping[str, Any]) -> None:
        """Adds the chunk's diverged env steps (simulator NaN/inf, replaced by terminations in
        the env) to member ``i``'s total, and says so the first time in the run."""
        n = int(np.nan_to_num(np.asarray(chunk.get(DIVERGED, 0.0), np.float64)))
        if n <= 0:
            return
        m = members[i]
        m.host["diverged_env_steps"] = int(m.host["diverged_env_steps"]) + n
        if "diverged" not in m.advised:
            m.advised.add("diverged")
            display.message(
                f"{m.prepared.paths.root.name}: note: {n} env step(s) before env step {env_steps} returned a "
                f"non-finite observation or reward (the simulator diverged); each ended its episode as a "
                f"termination with reward 0 and was reset. Counted per chunk in {DIVERGED}, in all in "
                f"summary.json's diverged_env_steps")

    def stop_non_finite(i: int, bad: tuple[str, float], iterations: tuple[int | None, int | None],
                        where: str = "metric") -> None:
        m = members[i]
        m.status, m.code, m.message = nan_report(bad, iterations, env_steps, m.last_checkpoint, m.summary,
                                                 where=where)
        m.stopped_at = (env_steps, iteration)
        display.member_stopped(m.prepared.paths.root.name, m.message)

    def save(i: int, iterations: tuple[int | None, int | None]) -> None:
        """Checkpoints member ``i`` at ``env_steps``, unless its state is not finite: the
        metrics are computed before each update, so the chunk's last update can leave NaN
        parameters, duals or optimiser moments behind finite metrics; such a state is
        never saved (the member stops as ``nan``)."""
        m = members[i]
        member_state = program.member(state, i)
        bad = first_non_finite_leaf(member_state)
        if bad is not None:
            stop_non_finite(i, bad, iterations, where="training state")
            return
        m.host.update(env_steps=env_steps, iteration=iteration, wall_s=wall_now(i))
        m.last_checkpoint, m.saved_at = m.store.save(env_steps, member_state, m.host), env_steps

    def stop(sig: int) -> None:
        """Every running member checkpoints its state (unless this step has one) and stops."""
        for i, m in enumerate(members):
            if not m.running:
                continue
            if m.saved_at != env_steps:
                save(i, (iteration, iteration))
                if not m.running:
                    continue
            m.status, m.code = "interrupted", stop_signals.exit_code(sig)
            m.message = (f"stopped by {stop_signals.signal_name(sig)} at env step {env_steps}; checkpoint "
                         f"{m.last_checkpoint}; {resume_hint(m.prepared)}")

    eval_compile_s: float | None = None
    eval_compiled = False

    def evaluate_members(iterations: tuple[int | None, int | None], counted: bool = True) -> list[dict[str, float]]:
        """Evaluates every member at ``env_steps``, each with its next key (``counted``) or,
        off the cadence, with a key of its own stream for this env step; returns each running
        member's eval metrics (empty for a member stopped here by a NaN/inf)."""
        nonlocal eval_compiled
        if counted:
            keys = [eval_key(m.prepared.run_config.seed, int(m.host["eval_counter"])) for m in members]
        else:
            keys = [jax.random.fold_in(eval_key(m.prepared.run_config.seed, _OFF_CADENCE_COUNTER), env_steps)
                    for m in members]
        record_eval_compile = None
        if not eval_compiled:
            record_eval_compile = eval_compile_s
            eval_compiled = True
        t_eval = time.perf_counter()
        out = program.split(jax.device_get(program.evaluate(state, keys)))
        eval_wall = time.perf_counter() - t_eval
        eval_metrics: list[dict[str, float]] = [{} for _ in members]
        for i, m in enumerate(members):
            if not m.running:
                continue
            em = float_dict(out[i])
            em["eval/wall_s"] = eval_wall
            if record_eval_compile is not None:
                em["eval/compile_s"] = record_eval_compile
            if counted:
                m.host["eval_counter"] = int(m.host["eval_counter"]) + 1
            bad = first_non_finite({key: v for key, v in em.items() if key.startswith("eval/")})
            if bad is not None:
                stop_non_finite(i, bad, iterations)
                continue
            m.host["last_eval"] = {key: v for key, v in em.items() if not key.endswith("_s")}
            ret = em.get("eval/return_mean")
            if ret is not None and (m.host["best_eval_return"] is None or ret > m.host["best_eval_return"]):
                m.host["best_eval_return"] = ret
            eval_metrics[i] = em
        return eval_metrics

    try:
        if env_steps >= run.total_env_steps:
            for m in members:
                m.message = (f"run already at {env_steps} env steps >= total_env_steps {run.total_env_steps}; "
                             "nothing to do")
            display.message(members[0].message)
        else:
            end = env_steps + -(-(run.total_env_steps - env_steps) // per_chunk) * per_chunk
            rounded = f"; whole chunks end at {end}" if end != run.total_env_steps else ""
            start = f"{env_steps}" if resumed or not env_steps else f"{env_steps} (collected before learning)"
            verb = "resuming" if resumed else "training"
            if k == 1:
                display.message(f"{verb} {run.algo} on {run.env} -> {prepared[0].paths.root} "
                                f"({per_chunk} env steps per chunk, from {start} to {run.total_env_steps}{rounded})")
            else:
                fields = ", ".join(program.summary_fields.get("batched_fields", ())) or "seed only"
                display.message(f"{verb} {k} {run.algo} agents on {run.env} as one program (batched fields: "
                                f"{fields}; {per_chunk} env steps per chunk each, from {start} to "
                                f"{run.total_env_steps}{rounded})")
            for m in members:
                for note in m.prepared.notes:
                    display.message(note if k == 1 else f"{m.prepared.paths.root.name}: {note}")
            # A resumed run: the evaluation compiles in a second thread while this one compiles the
            # chunk (XLA releases the GIL: on a multi-core host the two take about as long as the
            # longer one); it finishes before the first chunk runs, which donates the state it was
            # lowered with. A new run started both beside init.
            if early_compile is not None:  # started beside init (a new run)
                if not all(c.done() for c in early_compile):
                    display.message("compiling train_chunk and the evaluation (begun beside init) ...")
                compile_s, eval_compile_s = (c.result() for c in early_compile)
            else:
                display.message("compiling train_chunk and the evaluation ...")
                first_keys = [eval_key(m.prepared.run_config.seed, int(m.host["eval_counter"])) for m in members]
                eval_compile = _CompileAhead(program.compile_evaluate, state, first_keys)
                compile_s = program.compile_chunk(state)
                eval_compile_s = eval_compile.result()
            if compile_s is not None:
                loaded = program.programs_loaded()
                display.message(f"compiled train_chunk in {compile_s:.1f}s"
                                + (f", the evaluation in {eval_compile_s:.1f}s beside it" if eval_compile_s else "")
                                + ((", both beside init" if eval_compile_s else " beside init") if early_compile else "")
                                + (f" ({loaded} traced programs from the program cache)" if loaded else ""))
            first_chunk_is_compile = compile_s is None
            for m in members:
                m.summary["compile_s"] = compile_s
            pending_first_record = {"train/compile_s": compile_s} if compile_s is not None else {}
            sps_steps, sps_time = 0, 0.0
            warmup: tuple[int, float] | None = None
            chunks_run, out_of_time = 0, False
            sig = stop_signals.requested()
            if sig is not None:  # came during init or compilation
                stop(sig)
            elif run.eval_at_start and not resumed:
                iterations = (iteration, iteration)
                eval_metrics = evaluate_members(iterations)
                for i, m in enumerate(members):
                    if m.running:
                        record = {"env_steps": env_steps, "train/wall_s": wall_now(i), **program.record_fields,
                                  **pending_first_record, **eval_metrics[i]}
                        m.writer.write(record)
                        display.log_point(i, record)
                        m.host["last_logged_env_steps"] = env_steps
                pending_first_record = {}
                returns = [(m.host["last_eval"] or {}).get("eval/return_mean") if m.running else None
                           for m in members]
                display.chunk_done(env_steps, run.total_env_steps, None, returns, True, True)
                sig = stop_signals.requested()
                if sig is not None:
                    stop(sig)
            while sig is None and env_steps < run.total_env_steps and any(m.running for m in members):
                before = env_steps
                t0 = time.perf_counter()
                new_state, metrics = program.train_chunk(state)
                jax.block_until_ready((new_state, metrics))
                chunk_s = time.perf_counter() - t0
                state = new_state
                del new_state
                chunks_run += 1
                metrics = program.split(jax.device_get(metrics))
                counted = read_counter(program.member(state, 0), "env_steps")
                env_steps = before + per_chunk if counted is None else counted
                counted = read_counter(program.member(state, 0), "iteration")
                iteration_before, iteration = iteration, (counted if counted is not None else iteration)
                iterations = (iteration_before, iteration)
                for i, m in enumerate(members):
                    bad = first_non_finite(metrics[i]) if m.running else None
                    if bad is not None:
                        stop_non_finite(i, bad, iterations)
                    elif m.running:
                        count_divergence(i, metrics[i])
                if not any(m.running for m in members):
                    break
                if first_chunk_is_compile:
                    compile_s, first_chunk_is_compile = chunk_s, False
                    for m in members:
                        m.summary["compile_s"] = compile_s
                    pending_first_record = {"train/compile_s": compile_s}
                elif warmup is None:
                    # The first execution pays one-time costs (allocation, first
                    # transfers): it only counts when it is all a log window holds.
                    warmup = (env_steps - before, chunk_s)
                else:
                    sps_steps += env_steps - before
                    sps_time += chunk_s
                out_of_time = (max_wall_s is not None and chunks_run >= 2 and env_steps < run.total_env_steps
                               and time.perf_counter() - t_process > max_wall_s)
                final = env_steps >= run.total_env_steps or out_of_time
                do_log = final or crossed(before, env_steps, run.log_every_env_steps)
                regular_eval = env_steps >= run.total_env_steps or crossed(before, env_steps, run.eval_every_env_steps)
                do_eval = regular_eval or out_of_time
                do_ckpt = final or crossed(before, env_steps, run.checkpoint_every_env_steps)
                if sps_time > 0:
                    sps = sps_steps / sps_time
                elif warmup is not None and warmup[1] > 0:
                    sps = warmup[0] / warmup[1]
                else:
                    sps = None
                eval_metrics: list[dict[str, float]] = [{} for _ in members]
                if do_eval:
                    eval_metrics = evaluate_members(iterations, counted=regular_eval)
                    if not any(m.running for m in members):
                        break
                for i, m in enumerate(members):
                    if not m.running:
                        continue
                    if do_log or do_eval:
                        record: dict[str, Any] = {"env_steps": env_steps}
                        if iteration is not None:
                            record["train/iteration"] = iteration
                        record["train/sps"] = sps
                        record["train/wall_s"] = wall_now(i)
                        record.update(program.record_fields)
                        record.update(pending_first_record)
                        record.update(float_dict(metrics[i]))
                        record.update(eval_metrics[i])
                        m.writer.write(record)
                        display.log_point(i, record)
                        advise(i, record)
                        m.host["last_logged_env_steps"] = env_steps
                    every = m.prepared.video.settings.every_env_steps if m.prepared.video is not None else None
                    if every is not None and (final or crossed(before, env_steps, every)):
                        record_video(i, env_steps)
                    if do_ckpt:
                        save(i, iterations)
                if do_log or do_eval:
                    pending_first_record = {}
                    sps_steps, sps_time = 0, 0.0
                returns = [(m.host["last_eval"] or {}).get("eval/return_mean") if m.running else None
                           for m in members]
                display.chunk_done(env_steps, run.total_env_steps, sps, returns, do_log, do_eval)
                if out_of_time:
                    for m in members:
                        if m.running:
                            m.status = "time_limit"
                            m.message = (f"stopped at env step {env_steps} of {run.total_env_steps}: past the "
                                         f"wall-clock limit of {max_wall_s:g} s; checkpoint {m.last_checkpoint}; "
                                         f"{resume_hint(m.prepared)}")
                    break
                sig = stop_signals.requested() if not final else None
                if sig is not None:
                    stop(sig)
    except KeyboardInterrupt:  # no stop-signal handler installed (a library caller): no checkpoint here
        for m in members:
            if m.running:
                m.status, m.code = "interrupted", errors.EXIT_INTERRUPTED
                m.message = f"interrupted at env step {env_steps}; last checkpoint: {m.last_checkpoint or 'none'}"
    except RunWriteError as e:  # a full disk or a limit: every running member stops
        for m in members:
            if m.running:
                m.write_error = e
    except BaseException as e:
        for i, m in enumerate(members):
            if m.result is not None:
                continue
            m.summary.update(status="error", message=f"{type(e).__name__}: {one_line(e)}", env_steps=env_steps)
            m.writer.mark_failed()
            error = close_sinks(m.writer, m.store)
            if error is not None:
                last = newest_checkpoint(m.prepared.paths)
                m.summary.update(status="error", write_error={"path": error.path, "reason": error.reason},
                                 message=write_error_message(error, env_steps, last, m.prepared.paths.root),
                                 last_checkpoint=str(last) if last else None)
            write_outputs(m.prepared.paths, run, m.summary)
            if m.prepared.video is not None:
                m.prepared.video.close()
        display.close()
        raise
    for m in members:
        if m.result is None:
            if m.running:
                m.status = "completed"
            if m.status == "nan" or m.write_error is not None:
                m.writer.mark_failed()
            m.writer.summarize({"status": m.status if m.write_error is None else "error",
                                "env_steps": (m.stopped_at or (env_steps,))[0],
                                "best_eval_return": m.host.get("best_eval_return"),
                                "diverged_env_steps": int(m.host.get("diverged_env_steps", 0))})
            closing_error = close_sinks(m.writer, m.store)  # always: pending saves land (or fail) first
            if m.prepared.video is not None:
                m.prepared.video.close()
            m.write_error = m.write_error or closing_error
    display.close()
    for i, m in enumerate(members):
        if m.result is not None:
            continue
        paths = m.prepared.paths
        steps_m, iteration_m = m.stopped_at or (env_steps, iteration)
        if m.write_error is not None:
            e = m.write_error
            m.last_checkpoint = newest_checkpoint(paths)
            m.status, m.code = "error", errors.EXIT_IO
            m.message = write_error_message(e, steps_m, m.last_checkpoint, paths.root)
            m.summary["write_error"] = {"path": e.path, "reason": e.reason}
        m.summary.update(
            status=m.status,
            message=m.message,
            env_steps=steps_m,
            iteration=iteration_m,
            wall_s=wall_now(i),
            final_eval=m.host.get("last_eval"),
            best_eval_return=m.host.get("best_eval_return"),
            diverged_env_steps=int(m.host.get("diverged_env_steps", 0)),
            last_checkpoint=str(m.last_checkpoint) if m.last_checkpoint else None,
        )
        summary_error = write_outputs(paths, run, m.summary)
        if summary_error is not None:
            if m.write_error is None:
                m.status, m.code = "error", errors.EXIT_IO
                m.message = (f"{summary_error} after training to env step {steps_m}; the checkpoints are saved "
                             f"(last: {m.last_checkpoint or 'none'}); {summary_error.hint()}")
            else:
                m.message += f" ({paths.summary.name} could not be written either)"
        if m.status == "completed" and not m.message:
            ret = (m.host.get("last_eval") or {}).get("eval/return_mean")
            m.message = (f"done: {steps_m} env steps" + (f", eval return {ret:.2f}" if ret is not None else "")
                         + f"; run dir {paths.root}")
            if k == 1:
                display.message(m.message)
        elif m.status == "time_limit":
            if k == 1:
                display.message(m.message)
            else:
                display.member_stopped(paths.root.name, m.message)
        m.result = TrainResult(m.status, m.code, paths.root, steps_m, iteration_m, m.summary, m.message)
    return [m.result for m in members]


def nan_report(bad: tuple[str, float], iterations: tuple[int | None, int | None], env_steps: int,
               last_checkpoint: Path | None, summary: dict[str, Any], where: str = "metric") -> tuple[str, int, str]:
    """Status, exit code and message of a run stopped by a NaN/inf in ``where``.

    ``iterations`` is the learner-iteration counter before and after the chunk: the
    chunk's metrics are averaged over its iterations, so the first bad one lies in
    ``(before, after]``, and the message names that range.
    """
    key, value = bad
    kind = "NaN" if math.isnan(value) else "Inf"
    before, after = iterations
    if after is None:
        at = "in the last chunk"
    elif before is None or after - before <= 1:
        at = f"at iteration {after}"
    else:
        at = f"in the chunk of iterations {before + 1}-{after}"
    message = (f"{kind} detected in {where} '{key}' {at} (env step {env_steps}); "
               f"last good checkpoint: {last_checkpoint or 'none (no checkpoint was saved before)'}")
    summary["nan"] = {"where": where, "metric": key, "value": str(value), "iteration": after,
                      "first_iteration": None if before is None or after is None else before + 1,
                      "env_steps": env_steps,
                      "last_good_checkpoint": str(last_checkpoint) if last_checkpoint else None}
    return "nan", errors.EXIT_NAN, message


def close_sinks(writer: MetricsWriter, store: CheckpointStore, progress: Progress | None = None) -> RunWriteError | None:
    """Closes the checkpoint store (pending saves land, or fail, before the summary names
    them), the metrics writer and the progress display; returns the first failed write."""
    error: RunWriteError | None = None
    try:
        store.close()
    except RunWriteError as e:
        error = e
    finally:
        try:
            writer.close()
        except RunWriteError as e:
            error = error or e
        finally:
            if progress is not None:
                progress.close()
    return error


def write_outputs(paths: RunPaths, run: RunConfig, summary: dict[str, Any]) -> RunWriteError | None:
    """Draws ``learning_curve.png`` and writes ``summary.json``; returns the failed write of
    ``summary.json`` (a failed plot is only noted in the summary)."""
    try:
        plotted = plot_learning_curve(read_metrics(paths.metrics), paths.plot, title=f"{run.algo} on {run.env}")
    except Exception as e:  # a plot must never lose a run's summary
        plotted = False
        summary["plot_error"] = f"{type(e).__name__}: {one_line(e)}"
    summary["learning_curve"] = str(paths.plot) if plotted else None
    try:
        write_json(paths.summary, summary)
    except RunWriteError as e:
        return e
    return None
