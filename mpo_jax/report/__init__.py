"""``mpo-jax report``: a self-contained HTML page comparing runs and sweeps.

::

    OUT/
      report.html          the page: learning curves, IQM with bootstrap CIs, returns, config differences
      report.json          the numbers behind it (runs, curves, groups, IQM, score ranges)
      learning_curves.png  eval return against env steps and wall clock, per task
      iqm.png              IQM of normalised scores per group (against env steps; final, with CIs)
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Mapping, Sequence

from mpo_jax.runs.errors import RunWriteError, UsageError
from mpo_jax.runs.run_dir import atomic_write_bytes
from mpo_jax.report import stats
from mpo_jax.report.runs import ReportRun, collect_runs, config_differences

__all__ = ["REPORT_FILES", "check_report_out", "score_ranges_for", "write_report"]

REPORT_FILES = ("report.html", "report.json", "learning_curves.png", "iqm.png")
_MARK = "mpo_jax report"


def check_report_out(out: Path) -> None:
    """Refuses an ``out`` that is a file or a non-empty directory other than an earlier
    report's (whose files this report replaces): nothing else is ever overwritten."""
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} exists and is not a directory; choose a new or empty directory")
    if not out.is_dir():
        return
    present = [p.name for p in out.iterdir()]
    if not present:
        return
    try:
        earlier = json.loads((out / "report.json").read_text()).get("kind") == _MARK
    except (OSError, ValueError, AttributeError):
        earlier = False
    others = sorted(set(present) - set(REPORT_FILES) - {f".{n}.tmp" for n in REPORT_FILES})
    if not earlier or others:
        shown = ", ".join(others[:3] or present[:3]) + (" ..." if len(others or present) > 3 else "")
        raise UsageError(f"--out {out} holds files that are not an earlier report's ({shown}); choose a new or "
                         "empty directory, or an earlier report's directory (its report files are replaced)")


def score_ranges_for(runs: Sequence[ReportRun], given: Mapping[str, tuple[float, float]]) -> dict[str, dict[str, Any]]:
    """Per task: ``{"min", "max", "source"}``, the return range its scores are normalised with.

    ``--score-range`` entries and known suites (``dmc``: 0 to 1000) first; otherwise the
    lowest and highest finite eval return of that task's runs in this report.
    """
    out: dict[str, dict[str, Any]] = {}
    for task in dict.fromkeys(r.task for r in runs if r.evaluated):
        try:
            lo, hi = stats.score_range(task, given)
            exact = task in given or task.split(":", 1)[0] in given
            out[task] = {"min": lo, "max": hi, "source": "--score-range" if exact else "known range"}
            continue
        except ValueError:
            pass
        values = [v for r in runs if r.task == task for _, v, _ in r.curve if math.isfinite(v)]
        if not values:
            out[task] = {"min": 0.0, "max": 1.0, "source": "no finite return: placeholder 0 to 1"}
            continue
        lo, hi = min(values), max(values)
        if hi <= lo:
            hi = lo + 1.0
        out[task] = {"min": lo, "max": hi, "source": "lowest and highest eval return in this report"}
    return out


def _clean(obj: Any) -> Any:
    """JSON-ready: non-finite floats become None, numpy scalars plain numbers."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if hasattr(obj, "item") and not isinstance(obj, (str, bytes)):
        try:
            obj = obj.item()
        except (TypeError, ValueError):
            return str(obj)
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def write_report(inputs: Sequence[str | Path], out: str | Path, score_ranges: Mapping[str, tuple[float, float]] = {},
                 title: str | None = None, reps: int = 2000, alpha: float = 0.05, num_points: int = 20) -> dict[str, Any]:
    """Reads the runs of ``inputs`` and writes the report into ``out``.

    Returns:
      ``{"out", "files": {name: path}, "runs", "groups", "warnings"}``.

    Raises:
      UsageError: a bad input path, a bad ``out``, or a bad number (before anything is written).
      RunWriteError: a report file could not be written.
    """
    if reps < 1:
        raise UsageError(f"--reps {reps} is invalid; allowed: an integer >= 1")
    if not 0 < alpha < 1:
        raise UsageError(f"--alpha {alpha} is invalid; allowed: 0 < alpha < 1")
    if num_points < 2:
        raise UsageError(f"--points {num_points} is invalid; allowed: an integer >= 2")
    out = Path(out)
    check_report_out(out)
    runs = collect_runs(inputs)
    from mpo_jax.report import figures, page

    evaluated = [r for r in runs if r.evaluated]
    warnings = []
    waiting = [r.name for r in runs if not r.evaluated]
    if waiting:
        warnings.append(f"{len(waiting)} run(s) without an evaluation yet, listed but not in the curves or the IQM: "
                        + ", ".join(waiting[:8]) + (" ..." if len(waiting) > 8 else ""))
    ranges = score_ranges_for(runs, score_ranges)
    agg = None
    if evaluated:
        agg = stats.aggregate([{"algo": r.group, "task": r.task, "seed": r.seed, "curve": r.curve} for r in evaluated],
                              {t: (v["min"], v["max"]) for t, v in ranges.items()}, num_points=num_points,
                              reps=reps, alpha=alpha)
        warnings.extend(agg["warnings"])
    observed = [t for t, v in ranges.items() if v["source"].startswith("lowest")]
    if observed:
        warnings.append(f"no known score range for {', '.join(observed)}: scores are normalised by the lowest and "
                        "highest eval return in this report (so they change with the runs compared); give "
                        "--score-range TASK=MIN:MAX for fixed ones")
    colors = figures.group_colors([r.group for r in runs])
    figs: dict[str, bytes] = {}
    if evaluated:
        figs["learning_curves"] = figures.png_bytes(figures.learning_curves(runs, colors))
        if agg is not None:
            figs["iqm"] = figures.png_bytes(figures.iqm_figure(agg, colors))
    differing, shared = config_differences(runs)
    title = title or ("Comparison of " + ", ".join(dict.fromkeys(r.group for r in runs)))
    data = _clean({"kind": _MARK, "title": title, "inputs": [str(p) for p in inputs],
                   "runs": [r.to_dict() for r in runs], "aggregate": agg, "score_ranges": ranges,
                   "config_differences": differing, "shared_config": shared, "warnings": warnings})
    text = page.render(runs, agg, ranges, figs, colors, differing, shared, warnings, [str(p) for p in inputs],
                       title, {k: data[k] for k in ("title", "runs", "aggregate", "score_ranges")})
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise RunWriteError(out, e) from None
    atomic_write_bytes(out / "report.json", (json.dumps(data, indent=1, allow_nan=False) + "\n").encode())  # first: marks OUT
    files = {"json": str(out / "report.json")}
    for name, png in figs.items():
        atomic_write_bytes(out / f"{name}.png", png)
        files[name] = str(out / f"{name}.png")
    for name in ("learning_curves", "iqm"):  # an earlier report's figure of something this one lacks
        if name not in figs and (out / f"{name}.png").exists():
            try:
                (out / f"{name}.png").unlink()
            except OSError as e:
                raise RunWriteError(out / f"{name}.png", e) from None
    atomic_write_bytes(out / "report.html", text.encode("utf-8"))
    files["html"] = str(out / "report.html")
    return {"out": str(out), "files": files, "runs": len(runs), "groups": len({r.group for r in runs}),
            "warnings": warnings}
