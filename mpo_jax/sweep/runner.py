"""Running a sweep: plan, skip what is finished, train in batches, report.

::

    OUT/
      sweep.json            the sweep as parsed and its expanded run list
      runs/<run name>/      one run directory per run (the layout of ``mpo-jax train``)
      summary.csv / .md     one row per run (status, final and best eval return, axes)
      final_returns.png     final eval return of every run, per task
      learning_curves.png   eval return vs env steps per variant (mean over seeds), per task

Runs whose ``summary.json`` says ``completed`` are skipped when the same sweep is
started again (unless the sweep's ``steps`` grew beyond what they trained: then they
continue), and so are failed ones (``nan``, ``error``) unless ``retry_failed``; a
finished run is skipped only while its ``config.json`` still holds the config the sweep
asks for (steps aside): one trained with another config, or for which the sweep now
gives an invalid config, is reported ``invalid`` with the differing keys and its files
are kept. An ``invalid`` run (a config that could not be built) is validated again on
every start. A run that was interrupted, or whose batch or Ray trial failed, continues
from its latest checkpoint to the sweep's ``steps``; one that has no checkpoint starts
afresh. ``retry_failed`` continues an ``error`` run from its latest checkpoint and
starts a ``nan`` run afresh, after moving its old directory to ``OUT/retried/``.
A run directory holding checkpoints is never deleted: when its config differs from the
sweep's (other than in ``steps``), or its newest checkpoint cannot be read, the run is
reported ``invalid`` with the reason and its files stay as they are.
The sweep holds the lock of ``OUT`` (:mod:`mpo_jax.runs.run_lock`) while it runs, and each
run the lock of its own directory while it trains. SIGTERM or SIGINT ends the runs in
progress after their current chunk, each with a checkpoint, and trains nothing more;
starting the sweep again continues them.
Every run is validated (``prepare_new_run``) before anything compiles; an invalid
run is reported as ``invalid`` and the others go on. Runs whose configs differ only
in seed and vmappable fields, and that train on one device, form a *batch* trained as
one vmapped program (:mod:`mpo_jax.sweep.batched`); a batch that raises falls back to
training its runs one by one, so one broken run cannot take the others down.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path
from typing import Any, Callable, Sequence

from mpo_jax.runs import loop, prepare, run_lock, stop_signals
from mpo_jax.runs.errors import one_line
from mpo_jax.runs.errors import UsageError
from mpo_jax.runs.progress import PlainProgress, Progress
from mpo_jax.runs.run_dir import RunPaths, entries, read_config, write_json
from mpo_jax.configs import config_diff, config_to_dict, saved_defaults
from mpo_jax.sweep.spec import RunSpec, Sweep, expand
from mpo_jax.sweep.vmappable import batch_key

__all__ = ["KeptRunError", "SweepResult", "execute_unit", "plan_units", "read_status", "run_sweep"]

FINISHED_OK = ("completed",)
FAILED = ("nan", "error", "invalid")
# Failed runs that a restart skips unless retry_failed (an ``invalid`` one is validated again).
FINISHED_FAILED = ("nan", "error")
_KEEP = "its files are kept; delete the directory (or use another --out) to start this run afresh"


class KeptRunError(UsageError):
    """A run directory holding checkpoints that the sweep cannot continue. Unlike other
    invalid runs, nothing is written into it: the sweep reports it as ``invalid`` in its
    summary, and the next start checks it again."""


@dataclasses.dataclass
class SweepResult:
    out: Path
    runs: list[RunSpec]
    rows: list[dict[str, Any]]
    skipped: list[str]
    trained: list[str]
    files: dict[str, str]
    stopped_by: int | None = None  # the stop signal that ended the sweep early (its runs continue at the next start)

    @property
    def counts(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for row in self.rows:
            out[row["status"]] = out.get(row["status"], 0) + 1
        return out


def _run_progress() -> Progress:
    """Progress of one sequentially trained run (a module attribute so tests can swap it)."""
    return PlainProgress()


def read_status(run_dir: Path) -> str | None:
    """The ``status`` in a run directory's ``summary.json`` (None: no readable summary)."""
    path = RunPaths(run_dir).summary
    try:
        return json.loads(path.read_text()).get("status")
    except (OSError, json.JSONDecodeError, AttributeError):
        return None


def run_dir_of(out: Path, spec: RunSpec) -> Path:
    return out / "runs" / spec.name


def _write_failure(run_dir: Path, spec: RunSpec, status: str, message: str) -> None:
    run_dir.mkdir(parents=True, exist_ok=True)
    write_json(RunPaths(run_dir).summary, {"run_dir": str(run_dir), "algo": spec.algo, "env": spec.task,
                                           "status": status, "message": message})


def prepare_spec(spec: RunSpec, run_dir: Path) -> prepare.PreparedRun:
    """The prepared new run of one run of a sweep, written to ``run_dir`` (nothing compiles)."""
    return prepare.prepare_new_run(algo=spec.algo, env=spec.task, steps=spec.steps, seed=spec.seed, out=run_dir,
                                  overrides=spec.overrides, preset=spec.preset)


def check_launcher(sweep: Sweep, launcher: str) -> None:
    """Refuses an unknown launcher, and ``preset = "auto"`` with Ray (also for ``--dry-run``)."""
    if launcher not in ("local", "ray"):
        raise UsageError(f"unknown launcher {launcher!r}; allowed: local, ray")
    if launcher == "ray" and sweep.preset == "auto":
        # auto picks by the JAX backend of the process that prepares a run: the head
        # (this process) and each Ray worker could pick differently.
        raise UsageError(f"sweep {sweep.name!r}: preset \"auto\" is not allowed with --launcher ray (it would be "
                         "chosen by each machine's accelerator, so the head and the workers could build different "
                         "configs); give preset = \"gpu\", \"cpu\" or \"none\" in the sweep file")


def check_sweep_out(sweep: Sweep, out: Path) -> bool:
    """Refuses, before anything is written, an ``out`` that cannot take this sweep: a
    file, a training run's directory, a non-empty directory that holds no sweep, or the
    directory of a sweep of another name. Returns whether ``out`` is new (or empty).
    """
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} exists and is not a directory; choose another --out")
    if out.is_dir():
        run_lock.check_unlocked(out)
    if (out / "config.json").exists():
        raise UsageError(f"--out {out} is a training run's directory (it holds config.json), not a sweep's; "
                         "choose another --out")
    recorded = out / "sweep.json"
    if recorded.exists():
        try:
            name = json.loads(recorded.read_text())["sweep"]["name"]
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise UsageError(f"{recorded} cannot be read ({type(e).__name__}: {e}); it is kept as it is. To "
                             f"continue the sweep here, write {{\"sweep\": {{\"name\": \"{sweep.name}\"}}}} into it (the "
                             "start rewrites it in full); or choose another --out") from None
        if name != sweep.name:
            raise UsageError(f"--out {out} holds the sweep {name!r}, not {sweep.name!r}; choose another --out "
                             "(a sweep continues only in its own directory)")
        return False
    if out.is_dir() and entries(out):
        raise UsageError(f"--out {out} is a non-empty directory that holds no sweep (no sweep.json); choose an "
                         "empty or new directory")
    return True


def _refuse_if_no_run_is_valid(sweep: Sweep, out: Path, runs: Sequence[RunSpec]) -> None:
    """Refuses a sweep none of whose runs is valid (a misspelt task or a bad ``[config]``
    value), naming the first problem, rather than filling a new directory with ``invalid``
    runs. Stops at the first valid run."""
    first: tuple[RunSpec, UsageError] | None = None
    for spec in runs:
        try:
            prepare_spec(spec, validation_dir(run_dir_of(out, spec)))  # validates; creates nothing
            return
        except UsageError as e:
            first = first or (spec, e)
    if first is not None:
        raise UsageError(f"sweep {sweep.name!r}: none of its {len(runs)} runs is valid; the first, "
                         f"{first[0].name}: {first[1]}")


def validation_dir(run_dir: Path) -> Path:
    """A directory name that never exists, for validating a run without creating anything."""
    return run_dir.with_name(f".{run_dir.name}.check")


def _fresh_dir(run_dir: Path) -> None:
    """Removes the directory of a run that holds no checkpoint, so that it starts afresh."""
    if run_dir.exists():
        shutil.rmtree(run_dir)


def _set_aside(run_dir: Path) -> Path:
    """Moves the directory of a failed run that is retried afresh to
    ``OUT/retried/<name>.<n>`` (nothing is deleted); returns where it went."""
    base = run_dir.parent.parent / "retried"
    base.mkdir(parents=True, exist_ok=True)
    n = 1
    while (base / f"{run_dir.name}.{n}").exists():
        n += 1
    target = base / f"{run_dir.name}.{n}"
    run_dir.rename(target)
    return target


def _config_diff(want: prepare.PreparedRun, have: prepare.PreparedRun) -> list[str]:
    """``key: have -> want`` for every run or algorithm config field that differs."""
    return (config_diff(config_to_dict(have.run_config), config_to_dict(want.run_config), "run.")
            + config_diff(config_to_dict(have.algo_config), config_to_dict(want.algo_config)))


def _as_json(d: dict[str, Any]) -> dict[str, Any]:
    return json.loads(json.dumps(d, default=str))  # tuples -> lists, as config.json holds them


def _finished_mismatch(spec: RunSpec, run_dir: Path) -> str | None:
    """Why the finished run in ``run_dir`` is not the run ``spec`` asks for: the sweep's
    config for it is now invalid, or ``config.json`` differs from it in a field other
    than ``total_env_steps``. None when it is that run (or, for a failure before
    training began, there is no ``config.json`` to compare). Creates nothing."""
    try:
        wanted = prepare_spec(spec, validation_dir(run_dir))
    except UsageError as e:
        return f"{e} ({run_dir} holds a finished run; {_KEEP})"
    paths = RunPaths(run_dir)
    if not paths.config.is_file():
        return None
    try:
        have_run, have_algo, _ = read_config(paths)
    except UsageError as e:
        return f"cannot compare {run_dir} with the sweep: {e}; {_KEEP}"
    want_run = _as_json(config_to_dict(wanted.run_config))
    have_run_d = _as_json(config_to_dict(have_run))
    for d in (want_run, have_run_d):
        d.pop("total_env_steps", None)  # a change of steps continues the run instead
    diff = (config_diff(have_run_d, want_run, "run.")
            + config_diff(_as_json({**saved_defaults(type(wanted.algo_config)), **have_algo}),
                          _as_json(config_to_dict(wanted.algo_config))))
    if diff:
        return f"{run_dir} was trained with another config ({'; '.join(diff)}); {_KEEP}"
    return None


def _prepare_or_resume(spec: RunSpec, run_dir: Path) -> prepare.PreparedRun:
    """The run ``spec`` asks for, prepared in ``run_dir``:

    - a ``nan`` run (only reached with ``retry_failed``): started afresh, its old
      directory moved to ``OUT/retried/``;
    - nothing there, or a run with no checkpoint (a new, ``invalid`` or crashed one):
      validated, then started afresh (the old directory is removed only once the new
      config is known to be valid);
    - any other run with checkpoints (interrupted, its batch or trial failed, an
      ``error`` retried, or a completed one whose ``total_env_steps`` the sweep raised):
      continued from its latest checkpoint to the sweep's ``steps``.

    Raises:
      KeptRunError: the directory holds a run that cannot be continued (another
        config, an unreadable newest checkpoint, already beyond the sweep's ``steps``),
        or the sweep's config for it is invalid while it holds files of an earlier
        start; the directory is left exactly as it is.
      UsageError: the config is invalid (nothing of value in ``run_dir``).
    """
    paths = RunPaths(run_dir)
    try:
        run_lock.check_unlocked(run_dir)  # another process trains it: neither move nor delete it
    except run_lock.RunLockedError as e:
        raise KeptRunError(str(e)) from None
    status = read_status(run_dir)
    try:
        wanted = prepare_spec(spec, validation_dir(run_dir))  # validates; creates nothing
    except UsageError as e:
        holds_files = run_dir.is_dir() and bool(entries(run_dir)) and status != "invalid"
        if holds_files:
            raise KeptRunError(f"{e} ({run_dir} holds files of an earlier start; {_KEEP})") from None
        raise
    fresh = dataclasses.replace(wanted, paths=RunPaths(run_dir))  # the trainer does not depend on the directory
    if status == "nan":
        _set_aside(run_dir)
        return fresh
    if not (paths.config.is_file() and paths.has_checkpoint()):
        _fresh_dir(run_dir)
        return fresh
    try:
        resumed = prepare.prepare_resume(run_dir)
    except UsageError as e:
        raise KeptRunError(f"cannot continue {run_dir}: {e}; {_KEEP}") from None
    done = _start_step(resumed)
    total = wanted.run_config.total_env_steps
    if done >= total:
        raise KeptRunError(f"{run_dir} has a checkpoint at {done} env steps, not below the sweep's steps {total}; {_KEEP}")
    resumed.run_config = dataclasses.replace(resumed.run_config, total_env_steps=total)
    diff = _config_diff(wanted, resumed)
    if diff:
        raise KeptRunError(f"{run_dir} was trained with another config ({'; '.join(diff)}); {_KEEP}")
    return resumed


def _steps_raised(spec: RunSpec, run_dir: Path) -> bool:
    """A completed run that trained fewer env steps than the sweep now asks for."""
    if spec.steps is None or read_status(run_dir) != "completed":
        return False
    try:
        done = json.loads(RunPaths(run_dir).summary.read_text()).get("env_steps")
    except (OSError, json.JSONDecodeError, AttributeError):
        return False
    return isinstance(done, int) and done < spec.steps


def _unmark_failed(run_dir: Path) -> None:
    """After a failed batch: a member that holds checkpoints gets an ``interrupted``
    status in place of the batch's ``error``, so that it continues from its latest
    checkpoint rather than starting afresh."""
    paths = RunPaths(run_dir)
    if read_status(run_dir) == "error" and paths.has_checkpoint() and run_lock.holder(run_dir) is None:
        doc = json.loads(paths.summary.read_text())
        doc.update(status="interrupted", message=f"its batch failed: {doc.get('message', '')}")
        write_json(paths.summary, doc)


def _mark_crashed(run_dir: Path, spec: RunSpec, message: str, before: bytes | None) -> str:
    """After a Ray trial died: the status of one of its runs. A run whose summary the
    trial rewrote (it finished before the crash) keeps it; any other gets an
    ``interrupted`` summary (the summary it had before, now stale, kept inside it), so
    that the next start continues it from its latest checkpoint, or starts it afresh
    when it has none. Nothing else in the directory changes."""
    paths = RunPaths(run_dir)
    now = paths.summary.read_bytes() if paths.summary.is_file() else None
    if now is not None and now != before and read_status(run_dir) is not None:
        return read_status(run_dir)
    nxt = ("continues from its latest checkpoint" if paths.config.is_file() and paths.has_checkpoint()
           else "starts afresh")
    doc: dict[str, Any] = {"run_dir": str(run_dir), "algo": spec.algo, "env": spec.task, "status": "interrupted",
                           "message": f"its Ray trial failed ({message}); it {nxt} at the next start"}
    if now is not None:
        try:
            doc["previous_summary"] = json.loads(now)
        except ValueError:
            pass
    run_dir.mkdir(parents=True, exist_ok=True)
    write_json(paths.summary, doc)
    return "interrupted"


def _single_device(p: prepare.PreparedRun) -> bool:
    """Whether a prepared run trains on one device: a vmapped batch builds its trainers
    without ``devices``, so runs on several (``devices`` 0 or > 1 on a multi-device
    host, for an algorithm with a data-parallel trainer) train one by one."""
    try:
        return prepare.resolve_devices(p.algorithm, p.run_config) == 1
    except UsageError:
        return False


def _report_invalid(run_dir: Path, spec: RunSpec, e: UsageError, log: Callable[[str], None]) -> None:
    """Logs a run that cannot start; writes its ``invalid`` summary unless the directory
    holds a run that is kept (:class:`KeptRunError`)."""
    log(f"{spec.name}: invalid: {e}")
    if not isinstance(e, KeptRunError):
        _write_failure(run_dir, spec, "invalid", str(e))


def _start_step(p: prepare.PreparedRun) -> int:
    return int((p.host or {}).get("env_steps", 0)) if p.resumed else 0


def _train_sequential(spec: RunSpec, prepared: prepare.PreparedRun, log: Callable[[str], None]) -> str:
    try:
        result = loop.train(prepared, progress=_run_progress())
    except KeyboardInterrupt:
        raise
    except run_lock.RunLockedError as e:  # its directory is another process's: write nothing into it
        log(f"{spec.name}: invalid: {e}")
        return "invalid"
    except Exception as e:  # train() has written summary.json with status "error"
        message = f"{type(e).__name__}: {one_line(e)}"
        log(f"{spec.name}: failed: {message}")
        if read_status(prepared.paths.root) != "error":
            _write_failure(prepared.paths.root, spec, "error", message)
        return "error"
    if result.status != "completed":
        log(f"{spec.name}: {result.status}: {result.message}")
    return result.status


def execute_unit(specs: Sequence[RunSpec], out: str | Path, vmap: bool = True,
                 prepared: Sequence[prepare.PreparedRun] | None = None,
                 log: Callable[[str], None] | None = None) -> dict[str, str]:
    """Trains one unit of work (one batch): vmapped when ``vmap`` and it holds several
    runs, else one after another. Returns ``{run name: status}``.

    ``prepared`` may pass the already validated runs (the local launcher does);
    otherwise (a Ray worker) each run is prepared here.
    """
    from mpo_jax.sweep.batched import train_batch

    log = log or PlainProgress().message
    out = Path(out)
    statuses: dict[str, str] = {}
    ready: list[tuple[RunSpec, prepare.PreparedRun]] = []
    for i, spec in enumerate(specs):
        if prepared is not None:
            ready.append((spec, prepared[i]))
            continue
        run_dir = run_dir_of(out, spec)
        try:
            ready.append((spec, _prepare_or_resume(spec, run_dir)))
        except UsageError as e:
            _report_invalid(run_dir, spec, e, log)
            statuses[spec.name] = "invalid"
    if vmap and len(ready) > 1 and not all(_single_device(p) for _, p in ready):
        log(f"runs {', '.join(spec.name for spec, _ in ready)} train on several devices: one by one, not vmapped")
        vmap = False
    if stop_signals.requested() is not None:  # asked to stop before this unit began: train none of it
        return statuses
    if vmap and len(ready) > 1:
        try:
            results = train_batch([p for _, p in ready], log=log)
        except KeyboardInterrupt:
            raise
        except Exception as e:
            log(f"batch of {len(ready)} runs failed ({type(e).__name__}: {one_line(e)}); "
                "training them one by one")
            retry = []
            for spec, _ in ready:
                run_dir = run_dir_of(out, spec)
                _unmark_failed(run_dir)  # the batch's error may not be this run's: continue it where it can
                try:
                    retry.append((spec, _prepare_or_resume(spec, run_dir)))
                except UsageError as e2:
                    _report_invalid(run_dir, spec, e2, log)
                    statuses[spec.name] = "invalid"
            for spec, p in retry:
                if stop_signals.requested() is not None:
                    break
                statuses[spec.name] = _train_sequential(spec, p, log)
                if statuses[spec.name] == "interrupted":
                    break
        else:
            for (spec, _), result in zip(ready, results):
                statuses[spec.name] = result.status
                if result.status not in FINISHED_OK:
                    log(f"{spec.name}: {result.status}: {result.message}")
        return statuses
    for spec, p in ready:
        if stop_signals.requested() is not None:
            break
        statuses[spec.name] = _train_sequential(spec, p, log)
        if statuses[spec.name] == "interrupted":
            break
    return statuses


def plan_units(pending: Sequence[tuple[RunSpec, prepare.PreparedRun]], vmap: bool,
               max_batch: int = 0) -> list[list[tuple[RunSpec, prepare.PreparedRun]]]:
    """Groups prepared runs into units: one per batch key (cut to ``max_batch``) when
    ``vmap``, else one per run. A run that trains on several devices is a unit of its
    own (a vmapped program runs on one device). Order follows the first run of each unit."""
    if not vmap:
        return [[item] for item in pending]
    groups: dict[tuple[str, int] | int, list[tuple[RunSpec, prepare.PreparedRun]]] = {}
    for i, (spec, p) in enumerate(pending):  # resumed runs share a batch with runs resumed at the same step
        key = (batch_key(p.algorithm.name, p.run_config, p.algo_config), _start_step(p)) if _single_device(p) else i
        groups.setdefault(key, []).append((spec, p))
    units = []
    for members in groups.values():
        size = max_batch if max_batch > 0 else len(members)
        units.extend(members[i:i + size] for i in range(0, len(members), size))
    return units


def run_sweep(sweep: Sweep, out: str | Path, *, vmap: bool | None = None, launcher: str = "local",
              address: str | None = None, retry_failed: bool = False, gpus_per_trial: float | None = None,
              log: Callable[[str], None] | None = None) -> SweepResult:
    """Runs (or resumes) ``sweep`` into ``out``; see the module docstring.

    Args:
      vmap: train batches as one program (default: the sweep's ``vmap``).
      launcher: ``"local"`` (this process) or ``"ray"`` (one trial per unit).
      address: Ray cluster address (``"auto"``, ``"ray://host:10001"``); None or
        ``"local"`` starts a local Ray instance.
      retry_failed: train failed runs again instead of skipping them.
      gpus_per_trial: Ray resources per trial (default: 1 if the cluster has GPUs).

    Raises:
      UsageError: a bad sweep (no task, unknown launcher), an ``out`` that cannot take it
        (:func:`check_sweep_out`), or, into a new ``out``, no valid run at all; nothing is
        written then; ``RunLockedError`` (a ``UsageError``) when another process is
        running a sweep into ``out``. Other per-run problems never raise: they are
        reported in the summary.
      RunWriteError: a file of the sweep itself (``sweep.json``, the tables) cannot be written.

    A stop signal (:mod:`mpo_jax.runs.stop_signals`) ends the runs in progress with a
    checkpoint, trains nothing more and returns with ``stopped_by`` set.
      KeyboardInterrupt: after the interrupted run has written its summary.
    """
    from mpo_jax.sweep import report

    log = log or PlainProgress().message
    check_launcher(sweep, launcher)
    vmap = sweep.vmap if vmap is None else vmap
    out = Path(out)
    runs = expand(sweep)
    if check_sweep_out(sweep, out):
        _refuse_if_no_run_is_valid(sweep, out, runs)
    out.mkdir(parents=True, exist_ok=True)
    lock = run_lock.acquire(out, "sweep")  # held while this process writes OUT (refused: nothing written)
    try:
        return _run_sweep_locked(sweep, out, runs, vmap, launcher, address, retry_failed, gpus_per_trial, log)
    finally:
        lock.release()


def _run_sweep_locked(sweep: Sweep, out: Path, runs: list[RunSpec], vmap: bool, launcher: str, address: str | None,
                      retry_failed: bool, gpus_per_trial: float | None, log: Callable[[str], None]) -> SweepResult:
    from mpo_jax.sweep import report

    write_json(out / "sweep.json", {"sweep": sweep.to_dict(), "runs": [r.to_dict() for r in runs]})
    finished = FINISHED_OK + (() if retry_failed else FINISHED_FAILED)
    skipped, pending = [], []
    kept: dict[str, str] = {}  # run name -> why its existing directory cannot be continued
    for spec in runs:
        run_dir = run_dir_of(out, spec)
        if read_status(run_dir) in finished:
            why = _finished_mismatch(spec, run_dir)
            if why is not None:
                log(f"{spec.name}: invalid: {why}")
                kept[spec.name] = why
                continue
            if not _steps_raised(spec, run_dir):
                skipped.append(spec.name)
                continue
        try:
            pending.append((spec, _prepare_or_resume(spec, run_dir)))
        except UsageError as e:
            _report_invalid(run_dir, spec, e, log)
            if isinstance(e, KeptRunError):
                kept[spec.name] = str(e)
    log(f"sweep {sweep.name!r}: {len(runs)} runs, {len(skipped)} already finished, {len(pending)} to train -> {out}")
    units = plan_units(pending, vmap, sweep.max_batch)
    trained: list[str] = []
    interrupted = False
    try:
        if launcher == "local":
            for unit in units:
                if stop_signals.requested() is not None:
                    break
                statuses = execute_unit([s for s, _ in unit], out, vmap, prepared=[p for _, p in unit], log=log)
                trained.extend(statuses)
                if "interrupted" in statuses.values() and stop_signals.requested() is None:
                    interrupted = True  # a KeyboardInterrupt inside a run, without the stop handlers
                    break
        else:
            from mpo_jax.sweep.ray_launcher import run_units_on_ray

            # What each run's summary held before: a crashed trial leaves it stale.
            before = {spec.name: (RunPaths(run_dir_of(out, spec)).summary.read_bytes()
                                  if RunPaths(run_dir_of(out, spec)).summary.is_file() else None)
                      for unit in units for spec, _ in unit}

            def on_crash(unit: Sequence[RunSpec], message: str) -> dict[str, str]:
                return {s.name: _mark_crashed(run_dir_of(out, s), s, message, before[s.name]) for s in unit}

            # Trainers hold jitted closures, so workers prepare their runs again from the specs.
            statuses = run_units_on_ray([[s for s, _ in unit] for unit in units], out, vmap, address=address,
                                        gpus_per_trial=gpus_per_trial, log=log, on_crash=on_crash)
            trained.extend(statuses)
    except KeyboardInterrupt:
        interrupted = True
    rows = report.collect_rows(out, runs)
    for row in rows:
        if row["run"] in kept:
            row.update(status="invalid", message=kept[row["run"]])
    files = report.write_report(out, rows, title=sweep.name)
    result = SweepResult(out, runs, rows, skipped, trained, files, stopped_by=stop_signals.requested())
    counts = ", ".join(f"{n} {s}" for s, n in sorted(result.counts.items()))
    log(f"sweep {sweep.name!r}: {counts}; summary {files.get('markdown')}")
    if interrupted:
        raise KeyboardInterrupt
    return result
