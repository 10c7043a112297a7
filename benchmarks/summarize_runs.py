"""One line per run of a sweep (or run) directory: the last evaluation and the diagnostics beside it.

    python -m benchmarks.summarize_runs runs/sweeps/NAME [more dirs ...]

Columns: run name (sweep directory : run), env steps, eval return (policy mean) and its worst episode,
greedy-critic return (MPO), sampled-action return, the policy's mean std, the fraction of saturated mean components, kl/mean, training steps/s; then one
line with every evaluation's return (env steps in thousands : return).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from benchmarks.results_csv import run_dirs

KEYS = (("eval/return_mean", "return", "{:8.1f}"), ("eval/return_min", "min", "{:8.1f}"),
        ("eval/greedy_q_return_mean", "greedy_q", "{:8.1f}"),
        ("eval/sampled_return_mean", "sampled", "{:8.1f}"),
        ("policy/std_mean", "std", "{:6.3f}"), ("policy/mean_saturated", "sat", "{:5.2f}"),
        ("kl/mean", "kl_mean", "{:8.2e}"), ("train/sps", "sps", "{:8.0f}"))


def records(metrics_path: Path) -> list[dict]:
    out = []
    for line in metrics_path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def last_values(metrics_path: Path) -> dict:
    last: dict = {}
    for record in records(metrics_path):
        last.update(record)
    return last


def eval_curve(metrics_path: Path) -> str:
    return " ".join(f"{r['env_steps'] // 1000}k:{r['eval/return_mean']:.0f}" for r in records(metrics_path)
                    if isinstance(r.get("eval/return_mean"), (int, float)) and "env_steps" in r)


def main(argv=None) -> int:
    paths = (argv if argv is not None else sys.argv[1:]) or ["."]
    print(f"{'run':58s} {'steps':>8s} " + " ".join(f"{name:>8s}" for _, name, _ in KEYS))
    for path in paths:
        for d in run_dirs(Path(path)):
            v = last_values(d / "metrics.jsonl")
            cells = [fmt.format(v[k]) if isinstance(v.get(k), (int, float)) else f"{'-':>8s}" for k, _, fmt in KEYS]
            label = d.name if d == Path(path) else f"{Path(path).name}:{d.name}"
            print(f"{label[:58]:58s} {v.get('env_steps', 0):8d} " + " ".join(cells))
            print(f"    evals {eval_curve(d / 'metrics.jsonl')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
