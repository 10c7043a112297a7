"""Scores across tasks and seeds: normalised returns, the interquartile mean (IQM) and its
stratified bootstrap confidence interval.

Pure numpy (no JAX). A *run* is one dict with ``algo`` (any group label), ``task``,
optionally ``seed``, and ``curve = [(env_steps, return, wall_s), ...]``: the records
written by ``benchmarks.learn`` and ``mpo-jax report``'s reading of run directories.

The interquartile mean follows Agarwal et al. (2021, "Deep RL at the edge of the
statistical precipice"): pool the normalised scores of all runs of all tasks, drop
the lowest and highest ``floor(n / 4)`` and average the rest (``scipy.stats.trim_mean``
with 0.25). Its confidence interval is a percentile bootstrap stratified by task:
each replicate resamples, with replacement, the runs of every task separately, so
each task keeps its number of runs.
"""

from __future__ import annotations

from typing import Iterable, Mapping, Sequence

import numpy as np

__all__ = ["DEFAULT_SCORE_RANGES", "aggregate", "common_grid", "curve_arrays", "format_summary", "group_runs",
           "iqm", "iqm_with_ci", "normalise", "on_grid", "parse_score_ranges", "score_range",
           "stratified_bootstrap"]

# Known return ranges for score normalisation: DM Control Suite rewards are in [0, 1]
# per step over 1000-step episodes.
DEFAULT_SCORE_RANGES: dict[str, tuple[float, float]] = {"dmc": (0.0, 1000.0)}


def iqm(scores: np.ndarray, axis: int = -1) -> np.ndarray:
    """Interquartile mean along ``axis``: the mean after dropping ``floor(n/4)`` lowest and highest.

    Args:
      scores: ``[..., n, ...]`` array; ``n`` is the size of ``axis`` (>= 1).

    Returns:
      the array without ``axis``. For ``n < 4`` nothing is dropped (the plain mean).
    """
    x = np.sort(np.asarray(scores, dtype=np.float64), axis=axis)
    n = x.shape[axis]
    if n == 0:
        raise ValueError("iqm of an empty set of scores")
    cut = n // 4
    return np.take(x, np.arange(cut, n - cut), axis=axis).mean(axis=axis)


def stratified_bootstrap(scores_by_task: Sequence[np.ndarray], statistic=iqm, reps: int = 2000,
                         seed: int = 0) -> np.ndarray:
    """Bootstrap replicates of ``statistic`` over the pooled runs, resampling runs within each task.

    Args:
      scores_by_task: one array per task, ``[n_t, ...]`` (runs first; trailing axes,
        e.g. points of a curve, are resampled together so a run stays one unit).
      statistic: ``f(pooled, axis) -> value`` reducing the pooled-runs axis;
        called with pooled ``[reps, sum(n_t), ...]`` and ``axis=1``.
      reps: bootstrap replicates.

    Returns:
      ``[reps, ...]`` replicates of the statistic.
    """
    if not scores_by_task:
        raise ValueError("no tasks to bootstrap over")
    if reps < 1:
        raise ValueError(f"reps must be >= 1, got {reps}")
    rng = np.random.default_rng(seed)
    parts = []
    for s in scores_by_task:
        s = np.asarray(s, dtype=np.float64)
        if s.shape[0] == 0:
            raise ValueError("a task with no runs")
        idx = rng.integers(0, s.shape[0], size=(reps, s.shape[0]))
        parts.append(s[idx])  # [reps, n_t, ...]
    return statistic(np.concatenate(parts, axis=1), axis=1)


def iqm_with_ci(scores_by_task: Sequence[np.ndarray], reps: int = 2000, alpha: float = 0.05,
                seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """IQM of the pooled runs and its ``1 - alpha`` percentile stratified-bootstrap interval.

    Args:
      scores_by_task: as :func:`stratified_bootstrap`, ``[n_t, ...]`` per task.

    Returns:
      ``(point, low, high)``, each shaped like the trailing axes.
    """
    if not 0 < alpha < 1:
        raise ValueError(f"alpha must be in (0, 1), got {alpha}")
    pooled = np.concatenate([np.asarray(s, dtype=np.float64) for s in scores_by_task], axis=0)
    point = iqm(pooled, axis=0)
    boot = stratified_bootstrap(scores_by_task, iqm, reps, seed)
    low, high = np.percentile(boot, [100 * alpha / 2, 100 * (1 - alpha / 2)], axis=0)
    return point, low, high


def score_range(task: str, ranges: Mapping[str, tuple[float, float]] | None = None) -> tuple[float, float]:
    """``(min, max)`` return used to normalise ``task``: an exact task entry, else its prefix's.

    Raises:
      ValueError: no range known for the task (the message says how to give one).
    """
    merged = {**DEFAULT_SCORE_RANGES, **(ranges or {})}
    if task in merged:
        lo, hi = merged[task]
    elif task.split(":", 1)[0] in merged:
        lo, hi = merged[task.split(":", 1)[0]]
    else:
        raise ValueError(f"no score range for {task!r} (known: {', '.join(sorted(merged))}); "
                         f"give one with --score-range {task}=MIN:MAX")
    if not hi > lo:
        raise ValueError(f"score range of {task!r} must have max > min, got ({lo}, {hi})")
    return float(lo), float(hi)


def parse_score_ranges(entries: Iterable[str]) -> dict[str, tuple[float, float]]:
    """``["builtin:pendulum=0:200", "dmc=0:1000"]`` -> ``{task_or_prefix: (min, max)}``."""
    out = {}
    for e in entries:
        key, eq, rng = e.rpartition("=")
        lo, colon, hi = rng.partition(":")
        try:
            if not (eq and colon and key):
                raise ValueError
            out[key] = (float(lo), float(hi))
        except ValueError:
            raise ValueError(f"--score-range {e!r}: expected TASK=MIN:MAX (e.g. dmc:CheetahRun=0:1000)") from None
        if not out[key][1] > out[key][0]:
            raise ValueError(f"--score-range {e!r}: MAX must be greater than MIN")
    return out


def normalise(returns, lo: float, hi: float) -> np.ndarray:
    """``(returns - lo) / (hi - lo)``."""
    return (np.asarray(returns, dtype=np.float64) - lo) / (hi - lo)


def curve_arrays(run: Mapping, keep_nonfinite: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(steps, returns, wall_s)`` of a run's curve, sorted by steps; non-finite returns
    are dropped unless ``keep_nonfinite`` (the aggregate keeps them: a diverged run fails)."""
    c = np.asarray([tuple(p)[:3] for p in run["curve"]], dtype=np.float64).reshape(-1, 3)
    if not keep_nonfinite:
        c = c[np.isfinite(c[:, 1])]
    c = c[np.argsort(c[:, 0], kind="stable")]
    return c[:, 0], c[:, 1], c[:, 2]


def _scores(returns, lo: float, hi: float) -> np.ndarray:
    """Normalised scores; a NaN/inf return (a diverged run) scores the range minimum, 0."""
    x = normalise(returns, lo, hi)
    return np.where(np.isfinite(x), x, 0.0)


def group_runs(runs: Sequence[Mapping]) -> dict[str, dict[str, list[Mapping]]]:
    """``{algo: {task: [runs]}}``."""
    out: dict[str, dict[str, list[Mapping]]] = {}
    for r in runs:
        out.setdefault(r["algo"], {}).setdefault(r["task"], []).append(r)
    return out


def common_grid(runs: Sequence[Mapping], num_points: int, axis: int = 0) -> np.ndarray:
    """``num_points`` evenly spaced values of a curve column (0 steps, 2 wall) from the smallest
    first value to the smallest last value: no run is extrapolated past its end; a run whose
    first evaluation comes later (e.g. after a replay prefill) holds its first return before it."""
    cols = [curve_arrays(r, keep_nonfinite=True)[axis] for r in runs]  # a NaN evaluation still counts
    cols = [c for c in cols if c.size]
    if not cols:
        return np.zeros((0,))
    start, stop = min(c[0] for c in cols), min(c[-1] for c in cols)
    if stop < start:
        return np.zeros((0,))
    return np.linspace(start, stop, num_points) if stop > start else np.asarray([start])


def on_grid(run: Mapping, grid: np.ndarray, axis: int = 0, keep_nonfinite: bool = False) -> np.ndarray:
    """The run's returns linearly interpolated at ``grid`` values of column ``axis`` (held
    constant outside the run's range, as ``np.interp`` does; with ``keep_nonfinite`` a
    NaN evaluation makes the neighbouring grid values NaN)."""
    cols = curve_arrays(run, keep_nonfinite)
    return np.interp(grid, cols[axis], cols[1])


def aggregate(runs: Sequence[Mapping], score_ranges: Mapping[str, tuple[float, float]] | None = None,
              num_points: int = 10, reps: int = 2000, alpha: float = 0.05, seed: int = 0,
              at: Sequence[float] = ()) -> dict:
    """Per algorithm: IQM of normalised scores with a stratified bootstrap CI, against env steps
    and at the end of each run.

    Each algorithm gets its own step grid (``num_points`` values every one of its runs
    covers, see :func:`common_grid`); a run's score at a grid point is its return
    interpolated there and normalised with :func:`score_range`. A NaN/inf evaluation
    (a diverged run) scores 0 at the grid points next to it; ``run_ours`` ends a
    diverged run with it, so from there on. ``warning`` names what makes the IQMs
    hard to read: different task sets, unequal runs per task (the pooled IQM weighs a
    task by its number of runs), one run per task (a zero-width CI), and runs whose
    last evaluations lie at very different env steps ("final" mixes them); ``warnings``
    lists them one by one.

    ``at`` adds the IQM and CI at those env steps (returns interpolated between the two
    evaluations around each; a step past the end of any of an algorithm's runs, or before
    its first evaluation, is left out for that algorithm, with a warning), so two
    algorithms can be compared at the same budgets (500k and 1M env steps) whatever
    their grids.

    Returns:
      ``{"algos": {algo: {"tasks", "runs_per_task", "steps", "iqm", "ci_low", "ci_high",
      "final": {"iqm", "ci_low", "ci_high"}, "at": {steps: {"iqm", "ci_low", "ci_high"}}}},
      "alpha", "reps", "score_ranges", "warnings"}``.
    """
    out: dict = {"alpha": alpha, "reps": reps, "score_ranges": {}, "algos": {}}
    warnings: list[str] = []
    for algo, by_task in sorted(group_runs(runs).items()):
        tasks = sorted(by_task)
        ranges = {t: score_range(t, score_ranges) for t in tasks}
        out["score_ranges"].update(ranges)
        all_runs = [r for t in tasks for r in by_task[t]]
        grid = common_grid(all_runs, num_points)
        last = lambda r: curve_arrays(r, keep_nonfinite=True)[1][-1]
        finals = [_scores([last(r) for r in by_task[t]], *ranges[t]) for t in tasks]
        f_point, f_lo, f_hi = iqm_with_ci(finals, reps, alpha, seed)
        ends = [float(curve_arrays(r, keep_nonfinite=True)[0][-1]) for r in all_runs]
        entry = {
            "tasks": tasks,
            "runs_per_task": {t: len(by_task[t]) for t in tasks},
            "final": {"iqm": float(f_point), "ci_low": float(f_lo), "ci_high": float(f_hi),
                      "steps_min": min(ends), "steps_max": max(ends)},
            "steps": grid.tolist(), "iqm": [], "ci_low": [], "ci_high": [],
        }
        if grid.size:
            per_task = [np.stack([_scores(on_grid(r, grid, keep_nonfinite=True), *ranges[t]) for r in by_task[t]])
                        for t in tasks]
            point, lo, hi = iqm_with_ci(per_task, reps, alpha, seed)
            entry.update(iqm=point.tolist(), ci_low=lo.tolist(), ci_high=hi.tolist())
        entry["at"] = {}
        spans = [curve_arrays(r, keep_nonfinite=True)[0] for r in all_runs]
        for step in at:
            short = sum(1 for c in spans if not c.size or not c[0] <= step <= c[-1])
            if short:
                warnings.append(f"{algo}: {short} of {len(all_runs)} runs do not reach {step:.0f} env steps "
                                "(or start after it); left out there")
                continue
            per_task = [np.asarray([_scores(on_grid(r, np.asarray([step]), keep_nonfinite=True), *ranges[t])[0]
                                    for r in by_task[t]]) for t in tasks]
            a_point, a_lo, a_hi = iqm_with_ci(per_task, reps, alpha, seed)
            entry["at"][f"{step:.0f}"] = {"iqm": float(a_point), "ci_low": float(a_lo), "ci_high": float(a_hi)}
        counts = set(entry["runs_per_task"].values())
        if len(counts) > 1:
            warnings.append(f"{algo}: unequal runs per task ({', '.join(f'{t} x{n}' for t, n in entry['runs_per_task'].items())}); "
                            "the pooled IQM weighs each task by its number of runs")
        if counts == {1}:
            warnings.append(f"{algo}: one run per task, so its confidence interval has zero width and says nothing")
        if max(ends) > 1.1 * min(ends):
            warnings.append(f"{algo}: runs end between {min(ends):.0f} and {max(ends):.0f} env steps; "
                            "'final' mixes them")
        out["algos"][algo] = entry
    task_sets = {tuple(e["tasks"]) for e in out["algos"].values()}
    if len(task_sets) > 1:
        warnings.insert(0, "algorithms were aggregated over different task sets; their IQMs are not comparable")
    out["warnings"] = warnings
    if warnings:
        out["warning"] = "; ".join(warnings)
    return out


def format_summary(agg: Mapping) -> str:
    """One line per algorithm: final IQM with its CI, tasks and runs."""
    lines = [f"IQM of normalised final scores, {100 * (1 - agg['alpha']):.0f}% stratified bootstrap CI "
             f"({agg['reps']} replicates):"]
    for algo, e in agg["algos"].items():
        f = e["final"]
        runs = ", ".join(f"{t} x{n}" for t, n in e["runs_per_task"].items())
        at = "".join(f"; at {int(k):,}: {v['iqm']:.3f} [{v['ci_low']:.3f}, {v['ci_high']:.3f}]"
                     for k, v in e.get("at", {}).items())
        lines.append(f"  {algo:<10} {f['iqm']:.3f} [{f['ci_low']:.3f}, {f['ci_high']:.3f}]  ({runs}){at}")
    if "warning" in agg:
        lines.append(f"  warning: {agg['warning']}")
    return "\n".join(lines)
