"""Reading run and sweep directories for ``mpo-jax report``: curves, configs, groups.

A report compares *runs* (directories written by ``mpo-jax train``, or the runs of a
``mpo-jax sweep``). Runs are grouped by what they learn with: runs of one group differ
only in seed, task and bookkeeping fields (budget, log / eval / checkpoint intervals,
devices); the IQM of a group pools its seeds and tasks.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from mpo_jax.runs.errors import UsageError
from mpo_jax.runs.metrics import STEP_KEY, read_metrics
from mpo_jax.runs.run_dir import RunPaths

__all__ = ["BOOKKEEPING_FIELDS", "ReportRun", "assign_groups", "collect_runs", "config_differences", "read_run"]

RETURN_KEY = "eval/return_mean"
# Run config fields that do not change what a run learns: left out of the group label
# (they still appear in the table of config differences).
BOOKKEEPING_FIELDS = ("run.algo", "run.seed", "run.env", "run.total_env_steps", "run.devices", "run.eval_num_envs",
                      "run.log_every_env_steps", "run.eval_every_env_steps", "run.checkpoint_every_env_steps",
                      "run.keep_checkpoints")
MISSING = "-"  # shown for a config key a run does not have


@dataclasses.dataclass
class ReportRun:
    """One run as the report shows it.

    Attributes:
      name: unique label (the directory name, with its parent's where two would clash).
      path: the run directory.
      algo, task, seed: from ``config.json`` (or the sweep's run list when it has none).
      config: flat ``{"run.<field>": value, "algo.<field>": value}``; empty without ``config.json``.
      curve: ``(env_steps, eval return mean, train wall seconds)`` of every evaluation; a
        non-finite return (a diverged run) is NaN, a missing wall time NaN.
      status: ``summary.json``'s status; ``running`` without one (training, or killed);
        ``not started`` for a sweep run without a directory.
      env_steps, wall_s: the last log point's.
      group: set by :func:`assign_groups`.
    """

    name: str
    path: Path
    algo: str
    task: str
    seed: int | None
    config: dict[str, Any]
    curve: list[tuple[int, float, float]]
    status: str
    env_steps: int | None = None
    wall_s: float | None = None
    message: str = ""
    group: str = ""

    @property
    def evaluated(self) -> bool:
        return bool(self.curve)

    @property
    def final_return(self) -> float | None:
        return self.curve[-1][1] if self.curve else None

    @property
    def best(self) -> tuple[int, float] | None:
        """``(env_steps, return)`` of the best finite evaluation."""
        finite = [(s, r) for s, r, _ in self.curve if math.isfinite(r)]
        return max(finite, key=lambda p: p[1]) if finite else None

    def to_dict(self) -> dict[str, Any]:
        best = self.best
        return {"name": self.name, "path": str(self.path), "group": self.group, "algo": self.algo, "task": self.task,
                "seed": self.seed, "status": self.status, "env_steps": self.env_steps, "wall_s": self.wall_s,
                "evaluations": len(self.curve), "final_return": _finite_or_none(self.final_return),
                "best_return": None if best is None else best[1], "best_env_steps": None if best is None else best[0],
                "curve": [[s, _finite_or_none(r), _finite_or_none(w)] for s, r, w in self.curve],
                "config": self.config, "message": self.message}


def _finite_or_none(x: float | None) -> float | None:
    return x if x is not None and math.isfinite(x) else None


def _number(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return None
    return float(value)


def _flat_config(doc: Mapping[str, Any]) -> dict[str, Any]:
    out = {f"run.{k}": v for k, v in sorted(doc.get("run", {}).items())}
    out.update({f"algo.{k}": v for k, v in sorted(doc.get("algo_config", {}).items())})
    return out


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def read_run(path: Path, name: str | None = None, fallback: Mapping[str, Any] | None = None) -> ReportRun:
    """A run directory as a :class:`ReportRun`.

    Args:
      path: the run directory.
      name: its label (default: the directory name).
      fallback: ``algo``, ``task``, ``seed`` for a run without ``config.json`` (a sweep
        run that never started or had an invalid config); without it that is an error.

    Raises:
      UsageError: ``path`` is not a training run's directory.
    """
    paths = RunPaths(path)
    name = name or path.name
    summary = _read_json(paths.summary)
    summary = summary if isinstance(summary, dict) else {}
    if not path.is_dir():
        if fallback is None:
            raise UsageError(f"{path} does not exist" if not path.exists() else f"{path} is not a directory")
        return ReportRun(name, path, str(fallback.get("algo", "?")), str(fallback.get("task", "?")),
                         fallback.get("seed"), {}, [], "not started")
    doc = _read_json(paths.config) if paths.config.is_file() else None
    if doc is None:
        if fallback is None:
            what = "its config.json is not valid JSON" if paths.config.is_file() else "it has no config.json"
            raise UsageError(f"{path} is not a run directory ({what}); give run directories (mpo-jax train) or "
                             "sweep directories (mpo-jax sweep, with sweep.json)")
        return ReportRun(name, path, str(fallback.get("algo", "?")), str(fallback.get("task", "?")),
                         fallback.get("seed"), {}, [], str(summary.get("status", "not started")),
                         message=str(summary.get("message", "")))
    if not isinstance(doc, dict) or doc.get("kind") == "control":
        raise UsageError(f"{path} is a run of mpo-jax control, which has no evaluation curve; report compares "
                         "training runs (mpo-jax train, mpo-jax sweep)")
    if not isinstance(doc.get("run"), dict) or not isinstance(doc.get("algo_config"), dict):
        raise UsageError(f"{paths.config} lacks the 'run' and 'algo_config' sections of an mpo_jax run")
    run = doc["run"]
    records = read_metrics(paths.metrics)
    curve = []
    for r in records:
        if RETURN_KEY not in r or not isinstance(r.get(STEP_KEY), int):
            continue
        ret, wall = _number(r[RETURN_KEY]), _number(r.get("train/wall_s"))
        # A null return is a NaN / inf the writer could not store: the run diverged there.
        curve.append((int(r[STEP_KEY]), math.nan if ret is None else ret, math.nan if wall is None else wall))
    last = records[-1] if records else {}
    status = summary.get("status") or ("running" if records or paths.has_checkpoint() else "not started")
    seed = run.get("seed")
    return ReportRun(
        name=name, path=path, algo=str(run.get("algo", doc.get("algo", "?"))), task=str(run.get("env", "?")),
        seed=seed if isinstance(seed, int) else None, config=_flat_config(doc), curve=curve, status=str(status),
        env_steps=last.get(STEP_KEY) if isinstance(last.get(STEP_KEY), int) else summary.get("env_steps"),
        wall_s=_number(last.get("train/wall_s")) if last else _number(summary.get("wall_s")),
        message=str(summary.get("message", "") if status != "completed" else ""),
    )


def _sweep_runs(path: Path) -> list[tuple[Path, dict[str, Any] | None]]:
    """``(run directory, sweep's record of it)`` of a sweep directory: the runs its
    ``sweep.json`` lists, then any other run directory under ``runs/``."""
    doc = _read_json(path / "sweep.json")
    listed = doc.get("runs") if isinstance(doc, dict) else None
    if not isinstance(listed, list):
        raise UsageError(f"{path / 'sweep.json'} is not a sweep record (no 'runs' list); give run directories or "
                         "the directory of an mpo-jax sweep")
    out: list[tuple[Path, dict[str, Any] | None]] = []
    seen = set()
    for spec in listed:
        if isinstance(spec, dict) and isinstance(spec.get("name"), str):
            out.append((path / "runs" / spec["name"], spec))
            seen.add(spec["name"])
    runs_dir = path / "runs"
    if runs_dir.is_dir():
        for sub in sorted(runs_dir.iterdir()):
            if sub.name not in seen and (sub / "config.json").is_file():
                out.append((sub, None))
    return out


def collect_runs(paths: Sequence[str | Path]) -> list[ReportRun]:
    """The runs of ``paths`` (run directories and sweep directories), in the order given.

    A run given twice (directly and through its sweep) is read once.

    Raises:
      UsageError: a path that does not exist or is neither a run nor a sweep directory.
    """
    if not paths:
        raise UsageError("report needs at least one run or sweep directory")
    found: list[tuple[Path, dict[str, Any] | None]] = []
    for p in map(Path, paths):
        if not p.exists():
            raise UsageError(f"{p} does not exist; give run directories (mpo-jax train) or sweep directories "
                             "(mpo-jax sweep)")
        if (p / "sweep.json").is_file():
            found.extend(_sweep_runs(p))
        elif p.is_dir() and not (p / "config.json").exists() and (p / "runs").is_dir():
            raise UsageError(f"{p} has a runs/ directory but no sweep.json; give the run directories themselves "
                             f"({p}/runs/*) or a sweep directory")
        else:
            found.append((p, None))
    unique: list[tuple[Path, dict[str, Any] | None]] = []
    seen: set[Path] = set()
    for p, spec in found:
        key = p.resolve()
        if key not in seen:
            seen.add(key)
            unique.append((p, spec))
    names = _unique_names([p for p, _ in unique])
    runs = [read_run(p, name, fallback=None if spec is None else
                     {"algo": spec.get("algo"), "task": spec.get("task"), "seed": spec.get("seed")})
            for (p, spec), name in zip(unique, names)]
    assign_groups(runs)
    return runs


def _unique_names(paths: Sequence[Path]) -> list[str]:
    """Directory names, prefixed by the parents that tell apart two alike ones
    (``sweepA/runs/x`` and ``sweepB/runs/x`` become ``sweepA/x`` and ``sweepB/x``)."""
    names = [p.name or str(p) for p in paths]
    for i, p in enumerate(paths):
        if names.count(names[i]) > 1:
            parents = [q for q in p.resolve().parents if q.name not in ("runs", "")]
            names[i] = f"{parents[0].name}/{p.name}" if parents else str(p)
    counts: dict[str, int] = {}
    out = []
    for n in names:
        counts[n] = counts.get(n, 0) + 1
        out.append(n if counts[n] == 1 else f"{n}#{counts[n]}")
    return out


def _text(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_text(v) for v in value) + "]"
    if isinstance(value, dict):
        return json.dumps(value, sort_keys=True)
    return str(value)


def differing_keys(configs: Iterable[Mapping[str, Any]], ignore: Iterable[str] = ()) -> list[str]:
    """Keys whose value is not the same in every config (a missing key counts as a value)."""
    configs = list(configs)
    ignore = set(ignore)
    keys = sorted({k for c in configs for k in c} - ignore)
    return [k for k in keys if len({json.dumps(c.get(k, MISSING), sort_keys=True, default=str)
                                     for c in configs}) > 1]


def assign_groups(runs: Sequence[ReportRun]) -> None:
    """Sets each run's ``group``: its algorithm, and the values of the keys that tell its
    configs apart from those of the other runs of that algorithm (bookkeeping fields,
    seed and task left out), e.g. ``mpo epsilon=0.05``."""
    by_algo: dict[str, list[ReportRun]] = {}
    for r in runs:
        by_algo.setdefault(r.algo, []).append(r)
    for algo, members in by_algo.items():
        with_config = [r for r in members if r.config]
        keys = differing_keys([r.config for r in with_config], BOOKKEEPING_FIELDS)
        for r in members:
            if not r.config:
                r.group = f"{algo} (no config)"
                continue
            parts = [f"{k.split('.', 1)[1]}={_text(r.config.get(k, MISSING))}" for k in keys]
            r.group = " ".join([algo, *parts])


def config_differences(runs: Sequence[ReportRun]) -> tuple[list[str], dict[str, Any]]:
    """``(keys that differ between the runs, {key: value} shared by all)`` over the runs
    that have a config."""
    configs = [r.config for r in runs if r.config]
    if not configs:
        return [], {}
    keys = differing_keys(configs)
    shared = {k: configs[0][k] for k in sorted(configs[0]) if k not in keys}
    return keys, shared


def value_text(value: Any) -> str:
    """A config value as the report prints it."""
    return _text(value)
