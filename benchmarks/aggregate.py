"""Aggregate learning curves over tasks and seeds: normalised scores, IQM, stratified bootstrap CIs.

Pure numpy (no JAX), so runs recorded by separate device calls can be combined on
any machine. A *run* is one dict with ``algo``, ``task``, optionally ``seed``, and
``curve = [(env_steps, return, wall_s), ...]`` - the records written by
``benchmarks.learn``, ``benchmarks.learn_vs_sac`` and ``benchmarks.learn_vs_ppo``.

The interquartile mean follows Agarwal et al. (2021, "Deep RL at the edge of the
statistical precipice"): pool the normalised scores of all runs of all tasks, drop
the lowest and highest ``floor(n / 4)`` and average the rest (``scipy.stats.trim_mean``
with 0.25). Its confidence interval is a percentile bootstrap stratified by task:
each replicate resamples, with replacement, the runs of every task separately, so
each task keeps its number of runs.

The statistics live in :mod:`mpo_jax.report.stats` (``mpo-jax report`` uses them too) and
are re-exported here; this module adds reading the scripts' JSON files and their figures.
"""

from __future__ import annotations

import json
import os
from typing import Mapping, Sequence

import numpy as np

from mpo_jax.report.stats import (  # noqa: F401  (re-exported: benchmarks.learn and its tests use agg.*)
    DEFAULT_SCORE_RANGES,
    _scores,
    aggregate,
    common_grid,
    curve_arrays,
    format_summary,
    group_runs,
    iqm,
    iqm_with_ci,
    normalise,
    on_grid,
    parse_score_ranges,
    score_range,
    stratified_bootstrap,
)


def split_label(path: str) -> tuple[str, str | None]:
    """``"FILE=LABEL"`` -> ``(FILE, LABEL)``; a plain path (or one that exists with its ``=``) -> ``(path, None)``."""
    if "=" in path and not os.path.exists(path):
        file, label = path.rsplit("=", 1)
        if label:
            return file, label
    return path, None


def read_results_csv(path: str) -> list[dict]:
    """Runs from a ``benchmarks/results`` CSV (one row per evaluation, the columns
    ``algo,task,seed,env_steps,wall_s,return,card,commit``): one run per
    ``(algo, task, seed)``, its curve in the rows' order of env steps."""
    import csv

    need = {"algo", "task", "seed", "env_steps", "wall_s", "return"}
    runs: dict[tuple, dict] = {}
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        missing = need - set(reader.fieldnames or ())
        if missing:
            raise ValueError(f"{path}: not a results CSV (missing column(s) {', '.join(sorted(missing))}; "
                             f"expected {','.join(sorted(need))},card,commit)")
        for line, row in enumerate(reader, start=2):
            try:
                point = (int(row["env_steps"]), float(row["return"]), float(row["wall_s"]))
            except (TypeError, ValueError):
                raise ValueError(f"{path}:{line}: env_steps, return and wall_s must be numbers, got "
                                 f"{row['env_steps']!r}, {row['return']!r}, {row['wall_s']!r}") from None
            key = (row["algo"], row["task"], row["seed"])
            run = runs.setdefault(key, {"algo": row["algo"], "task": row["task"], "seed": row["seed"], "curve": [],
                                        "device": row.get("card"), "commit": row.get("commit")})
            run["curve"].append(point)
    return list(runs.values())


def load_runs(paths: Sequence[str]) -> list[dict]:
    """Runs (dicts with ``algo``, ``task``, ``curve``) from JSON files of lists of records
    or from ``benchmarks/results`` CSV files (:func:`read_results_csv`). ``FILE=LABEL``
    gives every run of that file the algorithm name ``LABEL`` (two variants of one
    algorithm, recorded in separate CSVs, then aggregate side by side).

    Records without a non-empty ``curve`` (e.g. steps/sec rows) are skipped, and so are
    ``partial`` ones (a run still in progress when its script was killed: the scripts
    replace that record by the finished run). A run without ``seed`` gets
    ``"<file>#<index>"`` so it stays distinct. When the same ``(algo, task, seed)``
    appears more than once, the last one read wins (a rerun).
    """
    by_key: dict[tuple, dict] = {}
    for spec in paths:
        path, label = split_label(spec)
        if path.endswith(".csv"):
            records = read_results_csv(path)
        else:
            with open(path) as f:
                data = json.load(f)
            records = data.get("runs", []) if isinstance(data, dict) else data
            if not isinstance(records, list):
                raise ValueError(f"{path}: expected a JSON list of run records")
        if label:
            records = [{**r, "algo": label} if isinstance(r, dict) else r for r in records]
        for i, r in enumerate(records):
            if not isinstance(r, dict) or not r.get("curve") or "algo" not in r or "task" not in r:
                continue
            if r.get("partial"):
                print(f"[aggregate] {path}: skips the unfinished {r['algo']} run on {r['task']} "
                      f"(record {i}, marked partial)")
                continue
            seed = r.get("seed", f"{os.path.basename(path)}#{i}")
            key = (r["algo"], r["task"], seed)
            if key in by_key:
                print(f"[aggregate] {path}: replaces an earlier run of {key}")
            by_key[key] = {**r, "seed": seed, "source": path}
    return list(by_key.values())


def plot_curves(runs: Sequence[Mapping], path: str, num_points: int = 50) -> None:
    """Per-task PNG: return against env steps (top row) and wall clock (bottom row); per
    algorithm the mean over seeds with a min-max band (single runs: the raw curve)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    grouped = group_runs(runs)
    tasks = sorted({r["task"] for r in runs})
    fig, axes = plt.subplots(2, max(len(tasks), 1), figsize=(4.5 * max(len(tasks), 1), 7), squeeze=False)
    for j, task in enumerate(tasks):
        for i, (axis, xlabel) in enumerate(((0, "env steps"), (2, "wall clock (s, compile included)"))):
            ax = axes[i, j]
            for k, algo in enumerate(sorted(grouped)):
                rs = grouped[algo].get(task, [])
                if not rs:
                    continue
                color = f"C{k}"
                grid = common_grid(rs, num_points, axis)
                if len(rs) == 1 or grid.size < 2:
                    for r in rs:
                        cols = curve_arrays(r)
                        ax.plot(cols[axis], cols[1], color=color, label=f"{algo} (n={len(rs)})" if r is rs[0] else None)
                    continue
                ys = np.stack([on_grid(r, grid, axis) for r in rs])
                ax.plot(grid, ys.mean(0), color=color, label=f"{algo} (n={len(rs)})")
                ax.fill_between(grid, ys.min(0), ys.max(0), color=color, alpha=0.2)
            ax.set_xlabel(xlabel)
            ax.set_ylabel("eval return")
            ax.grid(alpha=0.3)
            if i == 0:
                ax.set_title(task)
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=7)
    fig.tight_layout()
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_iqm(agg: Mapping, path: str) -> None:
    """PNG of each algorithm's IQM of normalised scores against env steps with its CI band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    ends = []
    for k, (algo, e) in enumerate(agg["algos"].items()):
        if not e["steps"]:
            continue
        ends.append(max(e["steps"]))
        ax.plot(e["steps"], e["iqm"], color=f"C{k}", label=f"{algo} ({len(e['tasks'])} tasks)")
        ax.fill_between(e["steps"], e["ci_low"], e["ci_high"], color=f"C{k}", alpha=0.2)
    positive = [x for x in ends if x > 0]
    if len(positive) > 1 and max(positive) / min(positive) > 20:
        ax.set_xscale("symlog", linthresh=min(positive) / 10)
    ax.set_xlabel("env steps")
    ax.set_ylabel(f"IQM normalised score ({100 * (1 - agg['alpha']):.0f}% CI)")
    ax.grid(alpha=0.3)
    if ends:
        ax.legend(fontsize=8)
    if "warning" in agg:
        ax.set_title(agg["warning"], fontsize=7)
    fig.tight_layout()
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)



if __name__ == "__main__":
    raise SystemExit("benchmarks.aggregate is a library; its command line is "
                     "`python -m benchmarks.learn aggregate FILES... --out OUT` (see --help there)")
