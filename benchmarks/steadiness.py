"""How steady are learning curves? Count the evaluations that fall far below the run's own best.

A *drop* is an evaluation whose return is below ``frac`` times the best evaluation of the
same run so far, counted once that best has reached ``min_best`` (before that, a noisy
start is not a collapse). The *worst drawdown* of a run is the largest ``1 - return / best
so far`` over the same evaluations. Both read the results CSVs (or the scripts' JSON
files) that ``benchmarks.aggregate`` reads, ``FILE=LABEL`` included::

    python -m benchmarks.steadiness benchmarks/results/cheetahrun_15m_vmpo_*.csv \\
        benchmarks/results/cheetahrun_40m_ppo.csv --min-best 300

Without ``--min-best`` each task's threshold is half the best evaluation any run of that
task reached in the files given, so it scales with the task's returns.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections import defaultdict
from typing import Mapping, Sequence

from benchmarks.aggregate import load_runs, split_label


def run_drops(curve: Sequence[Sequence[float]], min_best: float, frac: float = 0.5) -> tuple[int, float]:
    """``(drops, worst_drawdown)`` of one curve ``[(env_steps, return, ...), ...]`` (in step order)."""
    if not 0.0 < frac < 1.0:
        raise ValueError(f"frac must lie in (0, 1), got {frac}")
    best = float("-inf")
    drops, worst = 0, 0.0
    for point in sorted(curve, key=lambda p: p[0]):
        ret = float(point[1])
        if best >= min_best and best > 0:
            if ret < frac * best:
                drops += 1
            worst = max(worst, 1.0 - ret / best)
        best = max(best, ret)
    return drops, worst


def steadiness(runs: Sequence[Mapping], min_best: float | None = None, frac: float = 0.5) -> list[dict]:
    """One row per (algo, task): runs, drops, runs with a drop, per-run drops and worst drawdowns."""
    best_of_task: dict[str, float] = defaultdict(lambda: float("-inf"))
    for r in runs:
        best_of_task[r["task"]] = max(best_of_task[r["task"]], max(float(p[1]) for p in r["curve"]))
    groups: dict[tuple[str, str], list[Mapping]] = defaultdict(list)
    for r in runs:
        groups[(r["algo"], r["task"])].append(r)
    rows = []
    for (algo, task), members in sorted(groups.items()):
        threshold = min_best if min_best is not None else 0.5 * best_of_task[task]
        per_run = []
        for r in sorted(members, key=lambda r: str(r.get("seed"))):
            d, w = run_drops(r["curve"], threshold, frac)
            per_run.append({"seed": r.get("seed"), "drops": d, "worst_drawdown": w})
        rows.append({
            "algo": algo, "task": task, "min_best": threshold, "frac": frac, "runs": len(per_run),
            "drops": sum(p["drops"] for p in per_run),
            "runs_with_drops": sum(p["drops"] > 0 for p in per_run),
            "per_run": per_run,
        })
    return rows


def format_rows(rows: Sequence[Mapping]) -> str:
    lines = [f"{'algo':<34} {'task':<26} {'runs':>4} {'drops':>5} {'with':>4}  per run (drops / worst drawdown)"]
    for row in rows:
        detail = ", ".join(f"s{p['seed']}: {p['drops']} / {p['worst_drawdown']:.0%}" for p in row["per_run"])
        lines.append(f"{row['algo']:<34} {row['task']:<26} {row['runs']:>4} {row['drops']:>5} "
                     f"{row['runs_with_drops']:>4}  {detail}")
    lines.append(f"(a drop: an evaluation below {rows[0]['frac']:g} x the run's best so far, once that best "
                 f"reached the threshold: " + ", ".join(sorted({f"{r['task']} {r['min_best']:.4g}" for r in rows}))
                 + ")" if rows else "(no runs)")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.steadiness", description=__doc__.split("\n")[0])
    parser.add_argument("files", nargs="+", help="results CSVs or runs JSON files, one row each (FILE=LABEL names the row)")
    parser.add_argument("--min-best", type=float, default=None,
                        help="count drops once the run's best reached this (default: half the task's best run)")
    parser.add_argument("--frac", type=float, default=0.5, help="a drop is below FRAC x the best so far (default 0.5)")
    args = parser.parse_args(argv)
    if not 0.0 < args.frac < 1.0:
        parser.error(f"--frac must lie in (0, 1), got {args.frac}")
    # Each file is its own row (a file holds one variant), named by its stem unless FILE=LABEL names it.
    files = [f if split_label(f)[1] else f"{f}={os.path.splitext(os.path.basename(f))[0]}" for f in args.files]
    try:
        runs = load_runs(files)
    except (OSError, ValueError) as e:
        print(f"steadiness: {e}", file=sys.stderr)
        return 2
    if not runs:
        print("steadiness: no runs with curves in " + ", ".join(args.files), file=sys.stderr)
        return 2
    print(format_rows(steadiness(runs, args.min_best, args.frac)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
