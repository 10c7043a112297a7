"""The Ray launcher: each unit of a sweep (one batch, or one run) is one Ray task.

A task asks for one accelerator (``num_gpus=1``) when the cluster has GPUs, else one
CPU, so Ray places one trial per device and queues the rest. Workers import
``mpo_jax`` (it must be installed on every node) and write their run directories
under the sweep's ``out``, which must be on a filesystem every node sees for the
summary to include their metrics. A task that dies is reported through ``on_crash``
(the sweep runner marks its unfinished runs ``interrupted``, to continue from their
checkpoints at the next start); the others go on.

A stop signal to this process (SIGTERM, SIGINT: :mod:`mpo_jax.runs.stop_signals`) cancels
the tasks: one not started is dropped (its runs are ``interrupted``), a running one gets
Ray's interrupt, which the worker's own stop handler turns into a stop after the current
chunk with a checkpoint. A worker that receives SIGTERM itself does the same.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Sequence

from mpo_jax.runs import stop_signals
from mpo_jax.runs.errors import UsageError
from mpo_jax.sweep.spec import RunSpec

__all__ = ["run_units_on_ray"]


def _wait_or_cancel(ray, refs: list, log: Callable[[str], None], poll_s: float = 0.5) -> None:
    """Waits for every task; after a stop request, cancels those not done (once) and
    waits for the running ones to save their checkpoints and return."""
    pending, cancelled = list(refs), False
    while pending:
        _, pending = ray.wait(pending, num_returns=len(pending), timeout=poll_s)
        if pending and not cancelled and stop_signals.requested() is not None:
            log(f"ray: stopping {len(pending)} trial(s): each running one saves a checkpoint first")
            for ref in pending:
                ray.cancel(ref)  # not force: a running task is interrupted, not killed
            cancelled = True


def _trial(specs: Sequence[RunSpec], out: str, vmap: bool) -> dict[str, str]:
    from mpo_jax.runs.progress import quiet_third_party_logs
    from mpo_jax.runs.stop_signals import catch_stop_signals
    from mpo_jax.sweep.runner import execute_unit

    quiet_third_party_logs()
    # ray.cancel() interrupts a running task through SIGINT's handler: a stop after the chunk.
    with catch_stop_signals(what="the current chunk of its runs"):
        return execute_unit(specs, out, vmap)


def run_units_on_ray(units: Sequence[Sequence[RunSpec]], out: str | Path, vmap: bool, address: str | None = None,
                     gpus_per_trial: float | None = None, num_cpus: int | None = None,
                     log: Callable[[str], None] = print,
                     on_crash: Callable[[Sequence[RunSpec], str], dict[str, str]] | None = None) -> dict[str, str]:
    """Runs every unit as a Ray task and waits for all; returns ``{run name: status}``.

    Args:
      address: an existing cluster (``"auto"``, ``"ray://head:10001"``, ``"host:6379"``);
        None or ``"local"`` starts a local instance (``num_cpus`` CPUs) for this call
        and shuts it down afterwards.
      gpus_per_trial: GPUs each task reserves (default: 1 if the cluster has any, else 0).
      on_crash: called with a unit and the error text when its task dies; returns the
        statuses of its runs (default: ``error`` for each).
    """
    try:
        import ray
    except ImportError:
        raise UsageError("--launcher ray needs Ray: pip install 'mpo_jax[ray]' (or pip install ray)") from None
    out = str(Path(out).resolve())
    started_here = not ray.is_initialized()
    if started_here:
        kwargs = {"num_cpus": num_cpus} if address in (None, "local") and num_cpus else {}
        ray.init(address=None if address in (None, "local") else address, include_dashboard=False,
                 logging_level="ERROR", **kwargs)
    try:
        gpus = float(ray.cluster_resources().get("GPU", 0.0))
        per = gpus_per_trial if gpus_per_trial is not None else (1.0 if gpus > 0 else 0.0)
        if per > gpus:
            raise UsageError(f"--gpus-per-trial {per} but the Ray cluster has {gpus:g} GPUs")
        remote = ray.remote(num_gpus=per, num_cpus=1, max_retries=0)(_trial)
        log(f"ray: {len(units)} trials on a cluster with {ray.cluster_resources().get('CPU', 0):g} CPUs and "
            f"{gpus:g} GPUs ({per:g} GPU per trial)")
        refs = [remote.remote(list(unit), out, vmap) for unit in units]
        _wait_or_cancel(ray, refs, log)
        statuses: dict[str, str] = {}
        for unit, ref in zip(units, refs):
            try:
                statuses.update(ray.get(ref))
            except Exception as e:  # a RayTaskError / worker crash / a cancelled trial: this unit only
                sig = stop_signals.requested()
                message = (f"stopped by {stop_signals.signal_name(sig)} before it finished" if sig is not None
                           else " ".join(str(e).split())[:500])
                log(f"ray trial of {', '.join(s.name for s in unit)} failed: {message}")
                statuses.update(on_crash(unit, message) if on_crash else {s.name: "error" for s in unit})
        return statuses
    finally:
        if started_here:
            ray.shutdown()
