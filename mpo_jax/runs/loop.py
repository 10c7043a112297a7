"""The host loop between jitted training chunks, and what a run writes.

``train`` takes a :class:`~mpo_jax.runs.prepare.PreparedRun`, holds its directory's
lock (:mod:`mpo_jax.runs.run_lock`) and loops
``state, metrics = trainer.train_chunk(state)`` until
``run_config.total_env_steps``; between chunks it checks the metrics for NaN/inf,
logs, evaluates and checkpoints at their intervals (and always at the end), and it
writes ``config.json``, ``metrics.jsonl``, ``tb/``, ``checkpoints/``,
``learning_curve.png`` and ``summary.json``.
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
from typing import Any, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mpo_jax.configs import RunConfig, config_to_dict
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
    "TrainResult",
    "aot_compile",
    "close_sinks",
    "crossed",
    "eval_key",
    "finish_run",
    "first_non_finite_leaf",
    "move_corrupt",
    "nan_report",
    "newest_checkpoint",
    "read_counter",
    "train",
    "write_config_doc",
    "write_error_message",
    "write_outputs",
]

_EVAL_STREAM = 0x45564C  # "EVL"
# Counter value of the stream of training-time videos (folded with the env step of each).
_VIDEO_COUNTER = 2**31 - 2


def eval_key(seed: int, counter: int) -> jax.Array:
    """Key of the ``counter``-th evaluation of a run with ``seed`` (raw uint32 key)."""
    return jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(seed), _EVAL_STREAM), counter)


@dataclasses.dataclass
class TrainResult:
    """What :func:`train` returns; ``exit_code`` is the CLI's exit status."""

    status: str  # "completed" | "nan" | "interrupted"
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
    jit's cache, so the next call does not compile again); None if ``fn`` is not jitted."""
    lower = getattr(fn, "lower", None)
    if lower is None:
        return None
    t0 = time.perf_counter()
    lower(*args).compile()
    return time.perf_counter() - t0


class _CompileAhead:
    """:func:`aot_compile` of ``fn(*args)`` in a daemon thread; :meth:`result` waits for it and
    returns its seconds (None for a function that is not jitted) or raises what it raised."""

    def __init__(self, fn: Any, *args: Any):
        self._out: list[Any] = []
        self._thread = threading.Thread(target=self._run, args=(fn, args), name="mpo-jax-compile", daemon=True)
        self._thread.start()

    def _run(self, fn: Any, args: tuple) -> None:
        try:
            self._out.append((aot_compile(fn, *args), None))
        except BaseException as e:  # handed to the caller by result()
            self._out.append((None, e))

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


def train(prepared: PreparedRun, progress: Progress | None = None) -> TrainResult:
    """Trains a prepared run to ``run_config.total_env_steps``.

    Writes ``config.json``, ``metrics.jsonl``, ``tb/``, ``checkpoints/``,
    ``learning_curve.png`` and ``summary.json`` under ``prepared.paths.root``, holding
    the directory's lock (:mod:`mpo_jax.runs.run_lock`) all the while.

    Returns:
      A :class:`TrainResult`: status "completed" (exit 0), "nan" (exit 3: a metric was
      non-finite; that state is not checkpointed), "interrupted" (a stop signal, see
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
        return _train_locked(prepared, progress)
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


def _train_locked(prepared: PreparedRun, progress: Progress) -> TrainResult:
    paths, run, trainer = prepared.paths, prepared.run_config, prepared.trainer
    per_chunk = int(trainer.env_steps_per_chunk)
    wandb_run, refused = _start_wandb(prepared)
    if refused is not None:
        return refused
    if wandb_run is not None:
        progress.message(f"logging to {wandb_run.where}")

    def drop_wandb() -> None:  # the run did not get to its metrics writer, which finishes it
        if wandb_run is not None:
            try:
                wandb_run.finish(failed=True)
            except Exception:
                pass

    try:
        write_config_doc(prepared)
        move_corrupt(paths, prepared.corrupt_checkpoints)
        if prepared.resumed:
            truncate_metrics(paths.metrics, int((prepared.host or {}).get("env_steps", 0)))
    except RunWriteError as e:
        drop_wandb()
        return _not_started(prepared, e)

    t_process = time.perf_counter()
    if prepared.resumed:
        state, host = prepared.state, dict(prepared.host or {})
        prepared.state = None  # do not keep a second reference to (possibly donated) buffers
        env_steps = int(host.get("env_steps", read_counter(state, "env_steps") or 0))
        last_checkpoint: Path | None = prepared.resume_checkpoint
        saved_at: int | None = env_steps
    else:
        try:
            progress.message("initialising (env reset, parameters, replay prefill where the algorithm has one) ...")
            state = trainer.init(jax.random.PRNGKey(run.seed))
        except BaseException as e:  # e.g. the first env reset or replay prefill fails: say so in the run dir
            drop_wandb()
            stopped = isinstance(e, KeyboardInterrupt)
            write_json(paths.summary, {"run_dir": str(paths.root), "algo": run.algo, "env": run.env,
                                       "status": "interrupted" if stopped else "error", "env_steps": 0,
                                       "message": "interrupted in init" if stopped
                                       else f"init failed: {type(e).__name__}: {one_line(e)}"})
            raise
        host = {}
        env_steps = read_counter(state, "env_steps") or 0
        last_checkpoint = None
        saved_at = None
    host["config"] = trained_config(run, prepared.algo_config)
    host.setdefault("eval_counter", 0)
    host.setdefault("wall_s", 0.0)
    host.setdefault("last_logged_env_steps", None)
    host.setdefault("best_eval_return", None)
    host.setdefault("last_eval", None)
    iteration = read_counter(state, "iteration")
    wall_base = float(host["wall_s"])

    def wall_now() -> float:
        return wall_base + (time.perf_counter() - t_process)

    summary: dict[str, Any] = {"run_dir": str(paths.root), "algo": run.algo, "env": run.env,
                               "total_env_steps": run.total_env_steps, "env_steps_per_chunk": per_chunk}
    try:
        writer = MetricsWriter(paths.metrics, paths.tensorboard if "tensorboard" in prepared.loggers else None,
                               purge_after_step=env_steps if prepared.resumed else None, wandb=wandb_run,
                               note=progress.message)
    except RunWriteError as e:
        return _not_started(prepared, e)
    if not prepared.resumed:
        try:
            writer.write_config(env_steps, {"algo": run.algo, "run": config_to_dict(run),
                                            "algo_config": config_to_dict(prepared.algo_config)})
        except RunWriteError as e:
            writer.mark_failed()
            try:
                writer.close()
            except RunWriteError:
                pass
            return _not_started(prepared, e)
    try:
        store = CheckpointStore(paths.checkpoints, keep=run.keep_checkpoints)
    except RunWriteError as e:
        writer.mark_failed()
        writer.close()
        return _not_started(prepared, e)
    shown_eval = None
    if prepared.resumed:  # the last evaluation before this process, shown until the next one
        points = eval_points(read_metrics(paths.metrics))
        shown_eval = (points[-1][0], points[-1][1]) if points else None
    progress.start(run.total_env_steps, env_steps, last_eval=shown_eval)
    status, exit_code, message = "completed", errors.EXIT_OK, ""
    write_error: RunWriteError | None = None
    compile_s: float | None = None

    recorder = prepared.video

    def record_video(at: int) -> None:
        """A video of the policy at env step ``at`` into videos/, TensorBoard and W&B."""
        from mpo_jax.runs import video

        _, frames, returns = recorder.record(state, jax.random.fold_in(eval_key(run.seed, _VIDEO_COUNTER), at))
        path = video.free_path(paths.videos / f"train-{at}.gif")
        gif = video.write_video(path, frames, recorder.renderer.fps)
        writer.write_video(at, "video/eval", path, gif, frames[0].shape[:2])
        progress.message(f"video {path} ({len(frames)} frames, return " + ", ".join(f"{r:.1f}" for r in returns) + ")")

    def stop(sig: int) -> tuple[str, int, str]:
        """Status, exit code and message of a run stopped by ``sig``, with a checkpoint of
        the current state (unless this step has one, or the state is not finite)."""
        nonlocal last_checkpoint, saved_at, state
        if saved_at != env_steps:
            bad = first_non_finite_leaf(state)
            if bad is not None:
                state = None
                return nan_report(bad, (iteration, iteration), env_steps, last_checkpoint, summary,
                                  where="training state")
            host.update(env_steps=env_steps, iteration=iteration, wall_s=wall_now())
            last_checkpoint, saved_at = store.save(env_steps, state, host), env_steps
        return ("interrupted", stop_signals.exit_code(sig),
                f"stopped by {stop_signals.signal_name(sig)} at env step {env_steps}; checkpoint {last_checkpoint}; "
                f"continue with: mpo-jax train --resume {paths.root}")

    try:
        if env_steps >= run.total_env_steps:
            message = f"run already at {env_steps} env steps >= total_env_steps {run.total_env_steps}; nothing to do"
            progress.message(message)
        else:
            end = env_steps + -(-(run.total_env_steps - env_steps) // per_chunk) * per_chunk
            rounded = f"; whole chunks end at {end}" if end != run.total_env_steps else ""
            start = f"{env_steps}" if prepared.resumed or not env_steps else f"{env_steps} (collected before learning)"
            progress.message(
                f"{'resuming' if prepared.resumed else 'training'} {run.algo} on {run.env} -> {paths.root} "
                f"({per_chunk} env steps per chunk, from {start} to {run.total_env_steps}{rounded})"
            )
            for note in prepared.notes:
                progress.message(note)
            # The evaluation compiles in a second thread while this one compiles the chunk (XLA
            # releases the GIL: on a multi-core host the two take about as long as the longer one);
            # it finishes before the first chunk runs, which donates the state it was lowered with.
            progress.message("compiling train_chunk and the evaluation ...")
            eval_compile = _CompileAhead(trainer.evaluate, state, eval_key(run.seed, int(host["eval_counter"])))
            compile_s = aot_compile(trainer.train_chunk, state)
            eval_compile_s = eval_compile.result()
            if compile_s is not None:
                progress.message(f"compiled train_chunk in {compile_s:.1f}s"
                                 + (f", the evaluation in {eval_compile_s:.1f}s beside it" if eval_compile_s else ""))
            first_chunk_is_compile = compile_s is None
            summary["compile_s"] = compile_s
            pending_first_record = {"train/compile_s": compile_s} if compile_s is not None else {}
            eval_compiled = False
            sps_steps, sps_time = 0, 0.0
            warmup: tuple[int, float] | None = None
            sig = stop_signals.requested()
            if sig is not None:  # came during init or compilation
                status, exit_code, message = stop(sig)
            while sig is None and env_steps < run.total_env_steps:
                before = env_steps
                t0 = time.perf_counter()
                new_state, metrics = trainer.train_chunk(state)
                jax.block_until_ready((new_state, metrics))
                chunk_s = time.perf_counter() - t0
                metrics = jax.device_get(metrics)
                env_steps = read_counter(new_state, "env_steps")
                env_steps = before + per_chunk if env_steps is None else env_steps
                counted = read_counter(new_state, "iteration")
                iteration_before, iteration = iteration, (counted if counted is not None else iteration)
                bad = first_non_finite(metrics)
                if bad is not None:
                    state = None
                    status, exit_code, message = nan_report(bad, (iteration_before, iteration), env_steps,
                                                            last_checkpoint, summary)
                    break
                state = new_state
                del new_state
                if first_chunk_is_compile:
                    compile_s, first_chunk_is_compile = chunk_s, False
                    summary["compile_s"] = compile_s
                    pending_first_record = {"train/compile_s": compile_s}
                elif warmup is None:
                    # The first execution pays one-time costs (allocation, first
                    # transfers): it only counts when it is all a log window holds.
                    warmup = (env_steps - before, chunk_s)
                else:
                    sps_steps += env_steps - before
                    sps_time += chunk_s
                final = env_steps >= run.total_env_steps
                do_log = final or crossed(before, env_steps, run.log_every_env_steps)
                do_eval = final or crossed(before, env_steps, run.eval_every_env_steps)
                do_ckpt = final or crossed(before, env_steps, run.checkpoint_every_env_steps)
                if sps_time > 0:
                    sps = sps_steps / sps_time
                elif warmup is not None and warmup[1] > 0:
                    sps = warmup[0] / warmup[1]
                else:
                    sps = None
                eval_metrics: dict[str, float] = {}
                if do_eval:
                    key = eval_key(run.seed, int(host["eval_counter"]))
                    record_eval_compile = None
                    if not eval_compiled:
                        record_eval_compile = eval_compile_s
                        eval_compiled = True
                    t_eval = time.perf_counter()
                    eval_metrics = float_dict(jax.device_get(trainer.evaluate(state, key)))
                    eval_metrics["eval/wall_s"] = time.perf_counter() - t_eval
                    if record_eval_compile is not None:
                        eval_metrics["eval/compile_s"] = record_eval_compile
                    host["eval_counter"] = int(host["eval_counter"]) + 1
                    bad = first_non_finite({k: v for k, v in eval_metrics.items() if k.startswith("eval/")})
                    if bad is not None:
                        state = None
                        status, exit_code, message = nan_report(bad, (iteration_before, iteration), env_steps,
                                                                last_checkpoint, summary)
                        break
                    host["last_eval"] = {k: v for k, v in eval_metrics.items() if not k.endswith(("_s",))}
                    ret = eval_metrics.get("eval/return_mean")
                    if ret is not None and (host["best_eval_return"] is None or ret > host["best_eval_return"]):
                        host["best_eval_return"] = ret
                if do_log or do_eval:
                    record: dict[str, Any] = {"env_steps": env_steps}
                    if iteration is not None:
                        record["train/iteration"] = iteration
                    record["train/sps"] = sps
                    record["train/wall_s"] = wall_now()
                    record.update(pending_first_record)
                    pending_first_record = {}
                    record.update(float_dict(metrics))
                    record.update(eval_metrics)
                    writer.write(record)
                    progress.log_point(record)
                    host["last_logged_env_steps"] = env_steps
                    sps_steps, sps_time = 0, 0.0
                last_eval = host["last_eval"] or {}
                progress.update(env_steps, sps, last_eval.get("eval/return_mean"))
                if recorder is not None and (final or crossed(before, env_steps, recorder.settings.every_env_steps)):
                    record_video(env_steps)
                if do_ckpt:
                    # The metrics are computed before each update, so the chunk's last
                    # update can leave NaN parameters, duals or optimiser moments behind
                    # finite metrics: such a state is never saved as a checkpoint.
                    bad = first_non_finite_leaf(state)
                    if bad is not None:
                        state = None
                        status, exit_code, message = nan_report(bad, (iteration_before, iteration), env_steps,
                                                                last_checkpoint, summary, where="training state")
                        break
                    host.update(env_steps=env_steps, iteration=iteration, wall_s=wall_now())
                    last_checkpoint, saved_at = store.save(env_steps, state, host), env_steps
                sig = stop_signals.requested() if not final else None
                if sig is not None:
                    status, exit_code, message = stop(sig)
    except KeyboardInterrupt:  # no stop-signal handler installed (a library caller): no checkpoint here
        status, exit_code = "interrupted", errors.EXIT_INTERRUPTED
        message = f"interrupted at env step {env_steps}; last checkpoint: {last_checkpoint or 'none'}"
    except RunWriteError as e:
        write_error = e
    except BaseException as e:
        summary.update(status="error", message=f"{type(e).__name__}: {one_line(e)}", env_steps=env_steps)
        writer.mark_failed()
        finish_run(paths, run, writer, store, progress, summary, host)
        if recorder is not None:
            recorder.close()
        raise
    if status == "nan" or write_error is not None:
        writer.mark_failed()
    writer.summarize({"status": status if write_error is None else "error", "env_steps": env_steps,
                      "best_eval_return": host.get("best_eval_return")})
    closing_error = close_sinks(writer, store, progress)  # always: pending saves land (or fail) first
    if recorder is not None:
        recorder.close()
    write_error = write_error or closing_error
    if write_error is not None:
        last_checkpoint = newest_checkpoint(paths)
        status, exit_code = "error", errors.EXIT_IO
        message = write_error_message(write_error, env_steps, last_checkpoint, paths.root)
        summary["write_error"] = {"path": write_error.path, "reason": write_error.reason}
    summary.update(
        status=status,
        message=message,
        env_steps=env_steps,
        iteration=iteration,
        wall_s=wall_now(),
        final_eval=host.get("last_eval"),
        best_eval_return=host.get("best_eval_return"),
        last_checkpoint=str(last_checkpoint) if last_checkpoint else None,
    )
    summary_error = write_outputs(paths, run, summary)
    if summary_error is not None:
        if write_error is None:
            status, exit_code = "error", errors.EXIT_IO
            message = (f"{summary_error} after training to env step {env_steps}; the checkpoints are saved "
                       f"(last: {last_checkpoint or 'none'}); {summary_error.hint()}")
        else:
            message += f" ({paths.summary.name} could not be written either)"
    if status == "completed" and not message:
        ret = (host.get("last_eval") or {}).get("eval/return_mean")
        message = f"done: {env_steps} env steps" + (f", eval return {ret:.2f}" if ret is not None else "") + f"; run dir {paths.root}"
        progress.message(message)
    return TrainResult(status, exit_code, paths.root, env_steps, iteration, summary, message)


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


def close_sinks(writer: MetricsWriter, store: CheckpointStore, progress: Progress) -> RunWriteError | None:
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


def finish_run(paths: RunPaths, run: RunConfig, writer: MetricsWriter, store: CheckpointStore, progress: Progress,
               summary: dict[str, Any], host: dict[str, Any]) -> RunWriteError | None:
    """:func:`close_sinks` then :func:`write_outputs`; returns the first failed write
    (the summary then names it: status ``error``, ``write_error``, the newest checkpoint
    on disk)."""
    error = close_sinks(writer, store, progress)
    if error is not None:
        last = newest_checkpoint(paths)
        summary.update(status="error", write_error={"path": error.path, "reason": error.reason},
                       message=write_error_message(error, int(summary.get("env_steps") or 0), last, paths.root),
                       last_checkpoint=str(last) if last else None)
    summary_error = write_outputs(paths, run, summary)
    return error or summary_error
