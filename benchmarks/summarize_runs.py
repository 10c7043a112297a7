"""One line per run of a sweep (or run) directory: the last evaluation and the diagnostics beside it.

    python -m benchmarks.summarize_runs runs/sweeps/NAME [more dirs ...]

Columns: run name, env steps, eval return (policy mean), greedy-critic return, the policy's mean std,
the fraction of saturated mean components, kl/mean, training steps/s.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from benchmarks.results_csv import run_dirs

KEYS = (("eval/return_mean", "return", "{:8.1f}"), ("eval/greedy_q_return_mean", "greedy_q", "{:8.1f}"),
        ("policy/std_mean", "std", "{:6.3f}"), ("policy/mean_saturated", "sat", "{:5.2f}"),
        ("kl/mean", "kl_mean", "{:8.2e}"), ("train/sps", "sps", "{:8.0f}"))


def last_values(metrics_path: Path) -> dict:
    last: dict = {}
    for line in metrics_path.read_text().splitlines():
        try:
            last.update(json.loads(line))
        except json.JSONDecodeError:
            continue
    return last


def main(argv=None) -> int:
    paths = (argv if argv is not None else sys.argv[1:]) or ["."]
    print(f"{'run':58s} {'steps':>8s} " + " ".join(f"{name:>8s}" for _, name, _ in KEYS))
    for path in paths:
        for d in run_dirs(Path(path)):
            v = last_values(d / "metrics.jsonl")
            cells = [fmt.format(v[k]) if isinstance(v.get(k), (int, float)) else f"{'-':>8s}" for k, _, fmt in KEYS]
            print(f"{d.name[:58]:58s} {v.get('env_steps', 0):8d} " + " ".join(cells))
    return 0


if __name__ == "__main__":
    sys.exit(main())
