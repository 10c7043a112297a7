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
continue), and so are failed ones (``nan``, ``error``, ``invalid``) unless
``retry_failed``, which starts them afresh. A run that was interrupted continues from
its latest checkpoint to the sweep's ``steps``. A run directory holding checkpoints is
never deleted: when its config differs from the sweep's (other than in ``steps``), or
its newest checkpoint cannot be read, the run is reported ``invalid`` with the reason
and its files stay as they are.
Every run is validated (``prepare_new_run``) before anything compiles; an invalid
run is reported as ``invalid`` and the others go on. Runs whose configs differ only
in seed and vmappable fields form a *batch* trained as one vmapped program
(:mod:`mpo_jax.sweep.batched`); a batch that raises falls back to training its
runs one by one, so one broken run cannot take the others down.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path
from typing import Any, Callable, Sequence

from mpo_jax.cli import driver
from mpo_jax.cli.errors import UsageError
from mpo_jax.cli.progress import PlainProgress, Progress
from mpo_jax.cli.run_dir import RunPaths, write_json
from mpo_jax.configs import config_diff, config_to_dict
from mpo_jax.sweep.spec import RunSpec, Sweep, expand
from mpo_jax.sweep.vmappable import batch_key

__all__ = ["KeptRunError", "SweepResult", "execute_unit", "plan_units", "read_status", "run_sweep"]

FINISHED_OK = ("completed",)
FAILED = ("nan", "error", "invalid")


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


def _prepare(spec: RunSpec, run_dir: Path) -> driver.PreparedRun:
    return driver.prepare_new_run(algo=spec.algo, env=spec.task, steps=spec.steps, seed=spec.seed, out=run_dir,
                                  overrides=spec.overrides, preset=spec.preset)


def _fresh_dir(run_dir: Path) -> None:
    """Removes the directory of a run that holds no checkpoint (or a failed run that is
    retried), so that it starts afresh."""
    if run_dir.exists():
        shutil.rmtree(run_dir)


def _config_diff(want: driver.PreparedRun, have: driver.PreparedRun) -> list[str]:
    """``key: have -> want`` for every run or algorithm config field that differs."""
    return (config_diff(config_to_dict(have.run_config), config_to_dict(want.run_config), "run.")
            + config_diff(config_to_dict(have.algo_config), config_to_dict(want.algo_config)))


def _prepare_or_resume(spec: RunSpec, run_dir: Path) -> driver.PreparedRun:
    """The run ``spec`` asks for, prepared in ``run_dir``:

    - nothing there, a run with no checkpoint yet, or a failed run (``nan``, ``error``,
      ``invalid``; only reached with ``retry_failed``): started afresh;
    - an interrupted run, or a completed one whose ``total_env_steps`` the sweep raised:
      continued from its latest checkpoint to the sweep's ``steps``.

    Raises:
      UsageError: the config is invalid, or the directory holds checkpoints that cannot
        be continued (another config, an unreadable newest checkpoint, or already beyond
        the sweep's ``steps``); the directory is left exactly as it is.
    """
    paths = RunPaths(run_dir)
    if read_status(run_dir) in FAILED or not (paths.config.is_file() and paths.has_checkpoint()):
        _fresh_dir(run_dir)
        return _prepare(spec, run_dir)
    wanted = _prepare(spec, run_dir.with_name(f".{run_dir.name}.check"))  # validates; creates nothing
    keep = "its files are kept; delete the directory (or use another --out) to start this run afresh"
    try:
        resumed = driver.prepare_resume(run_dir)
    except UsageError as e:
        raise KeptRunError(f"cannot continue {run_dir}: {e}; {keep}") from None
    done = _start_step(resumed)
    total = wanted.run_config.total_env_steps
    if done >= total:
        raise KeptRunError(f"{run_dir} has a checkpoint at {done} env steps, not below the sweep's steps {total}; {keep}")
    resumed.run_config = dataclasses.replace(resumed.run_config, total_env_steps=total)
    diff = _config_diff(wanted, resumed)
    if diff:
        raise KeptRunError(f"{run_dir} was trained with another config ({'; '.join(diff)}); {keep}")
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
    if read_status(run_dir) == "error" and paths.has_checkpoint():
        doc = json.loads(paths.summary.read_text())
        doc.update(status="interrupted", message=f"its batch failed: {doc.get('message', '')}")
        write_json(paths.summary, doc)


def _report_invalid(run_dir: Path, spec: RunSpec, e: UsageError, log: Callable[[str], None]) -> None:
    """Logs a run that cannot start; writes its ``invalid`` summary unless the directory
    holds a run that is kept (:class:`KeptRunError`)."""
    log(f"{spec.name}: invalid: {e}")
    if not isinstance(e, KeptRunError):
        _write_failure(run_dir, spec, "invalid", str(e))


def _start_step(p: driver.PreparedRun) -> int:
    return int((p.host or {}).get("env_steps", 0)) if p.resumed else 0


def _train_sequential(spec: RunSpec, prepared: driver.PreparedRun, log: Callable[[str], None]) -> str:
    try:
        result = driver.train(prepared, progress=_run_progress())
    except KeyboardInterrupt:
        raise
    except Exception as e:  # train() has written summary.json with status "error"
        message = f"{type(e).__name__}: {driver.one_line(e)}"
        log(f"{spec.name}: failed: {message}")
        if read_status(prepared.paths.root) != "error":
            _write_failure(prepared.paths.root, spec, "error", message)
        return "error"
    if result.status != "completed":
        log(f"{spec.name}: {result.status}: {result.message}")
    return result.status


def execute_unit(specs: Sequence[RunSpec], out: str | Path, vmap: bool = True,
                 prepared: Sequence[driver.PreparedRun] | None = None,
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
    ready: list[tuple[RunSpec, driver.PreparedRun]] = []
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
    if vmap and len(ready) > 1:
        try:
            results = train_batch([p for _, p in ready], log=log)
        except KeyboardInterrupt:
            raise
        except Exception as e:
            log(f"batch of {len(ready)} runs failed ({type(e).__name__}: {driver.one_line(e)}); "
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
        statuses[spec.name] = _train_sequential(spec, p, log)
        if statuses[spec.name] == "interrupted":
            break
    return statuses


def plan_units(pending: Sequence[tuple[RunSpec, driver.PreparedRun]], vmap: bool,
               max_batch: int = 0) -> list[list[tuple[RunSpec, driver.PreparedRun]]]:
    """Groups prepared runs into units: one per batch key (cut to ``max_batch``) when
    ``vmap``, else one per run. Order follows the first run of each unit."""
    if not vmap:
        return [[item] for item in pending]
    groups: dict[tuple[str, int], list[tuple[RunSpec, driver.PreparedRun]]] = {}
    for spec, p in pending:  # resumed runs share a batch with runs resumed at the same step
        key = (batch_key(p.algorithm.name, p.run_config, p.algo_config), _start_step(p))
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
      UsageError: a bad sweep (no task, unknown launcher). Per-run problems never raise:
        they are reported in the summary.
      KeyboardInterrupt: after the interrupted run has written its summary.
    """
    from mpo_jax.sweep import report

    log = log or PlainProgress().message
    if launcher not in ("local", "ray"):
        raise UsageError(f"unknown launcher {launcher!r}; allowed: local, ray")
    vmap = sweep.vmap if vmap is None else vmap
    out = Path(out)
    runs = expand(sweep)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "sweep.json", {"sweep": sweep.to_dict(), "runs": [r.to_dict() for r in runs]})
    skip_states = FINISHED_OK + (() if retry_failed else FAILED)
    skipped, pending = [], []
    kept: dict[str, str] = {}  # run name -> why its existing directory cannot be continued
    for spec in runs:
        run_dir = run_dir_of(out, spec)
        if read_status(run_dir) in skip_states and not _steps_raised(spec, run_dir):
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
                statuses = execute_unit([s for s, _ in unit], out, vmap, prepared=[p for _, p in unit], log=log)
                trained.extend(statuses)
                if "interrupted" in statuses.values():
                    interrupted = True
                    break
        else:
            from mpo_jax.sweep.ray_launcher import run_units_on_ray

            # Trainers hold jitted closures, so workers prepare their runs again from the specs.
            statuses = run_units_on_ray([[s for s, _ in unit] for unit in units], out, vmap, address=address,
                                        gpus_per_trial=gpus_per_trial, log=log)
            for unit in units:
                for spec, _ in unit:
                    if spec.name in statuses and statuses[spec.name] == "error" and read_status(run_dir_of(out, spec)) is None:
                        _write_failure(run_dir_of(out, spec), spec, "error", "the Ray trial failed")
            trained.extend(statuses)
    except KeyboardInterrupt:
        interrupted = True
    rows = report.collect_rows(out, runs)
    for row in rows:
        if row["run"] in kept:
            row.update(status="invalid", message=kept[row["run"]])
    files = report.write_report(out, rows, title=sweep.name)
    result = SweepResult(out, runs, rows, skipped, trained, files)
    counts = ", ".join(f"{n} {s}" for s, n in sorted(result.counts.items()))
    log(f"sweep {sweep.name!r}: {counts}; summary {files.get('markdown')}")
    if interrupted:
        raise KeyboardInterrupt
    return result

