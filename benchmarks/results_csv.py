"""Learning curves as CSV rows, one row per evaluation: ``algo,task,seed,env_steps,wall_s,return,card,commit``.

Reads what our runs and the peers' runs leave behind and writes (or appends to) one CSV
file, so that every evaluation of every run can be re-plotted without this project's
code:

* a run directory of ``mpo-jax train`` or a sweep directory of ``mpo-jax sweep``
  (``runs/*/``): every ``eval/return_mean`` (or ``--metric``) of ``metrics.jsonl`` with its ``env_steps``
  and ``train/wall_s`` (seconds since the run started, compilation included);
* a JSON file of ``benchmarks.learn`` / ``learn_vs_sac`` / ``learn_vs_ppo``: each run's
  ``curve`` of ``(env_steps, return, wall_s)``; the Brax peers are named ``sac`` /
  ``ppo``.

``algo`` is the name the CLI uses (``mpo``, ``vmpo``, ...); ``task`` the env string
(``dmc:CheetahRun``). Runs of different configs of one algorithm belong in different
files (the columns do not say the config; the file name does).

    python -m benchmarks.results_csv SWEEP_DIR [PEERS.json ...] --card H100 --commit abc1234 \\
        --out benchmarks/results/mpo_cheetahrun.csv [--append]

An ``--out`` containing ``{variant}`` writes one file per variant of a sweep: the run
name between the task and the seed (``dmc_CheetahRun__epsilon_mean=0.05__s1`` ->
``epsilon_mean=0.05``, written ``epsilon_mean-0.05`` in the file name; ``base`` for a run
without axes).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import re
import sys
from pathlib import Path
from typing import Iterable, Iterator

COLUMNS = ("algo", "task", "seed", "env_steps", "wall_s", "return", "card", "commit")
PEER_NAMES = {"brax_sac": "sac", "brax_ppo": "ppo"}


DEFAULT_METRIC = "eval/return_mean"


def run_dir_rows(run_dir: Path, metric: str = DEFAULT_METRIC) -> Iterator[dict]:
    """The evaluations of one run directory (``config.json`` + ``metrics.jsonl``): ``metric`` of
    every record that has it (``eval/sampled_return_mean``: the evaluation of sampled actions)."""
    config = json.loads((run_dir / "config.json").read_text())
    run = config["run"]
    seen = set()
    for line in (run_dir / "metrics.jsonl").read_text().splitlines():
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError:  # a torn last line of an interrupted run
            continue
        if metric not in record or record["env_steps"] in seen:
            continue
        seen.add(record["env_steps"])  # a resumed run may log its last evaluation twice
        yield {"algo": config["algo"], "task": run["env"], "seed": run["seed"], "env_steps": record["env_steps"],
               "wall_s": record.get("train/wall_s", math.nan), "return": record[metric],
               "variant": variant_of(run_dir.name)}


def variant_of(run_name: str) -> str:
    """``<task>__<axis values>__s<seed>`` -> ``<axis values>`` (``base`` when there are none)."""
    parts = run_name.split("__")[1:]
    if parts and re.fullmatch(r"s\d+", parts[-1]):
        parts = parts[:-1]
    return "__".join(parts) or "base"


def run_dirs(path: Path) -> list[Path]:
    """``path`` itself if it is a run directory, else the run directories of a sweep under it."""
    if (path / "metrics.jsonl").exists():
        return [path]
    found = sorted(p.parent for p in path.glob("runs/*/metrics.jsonl"))
    if not found:
        raise ValueError(f"{path}: neither a run directory (metrics.jsonl) nor a sweep directory (runs/*/)")
    return found


def benchmark_rows(path: Path) -> Iterator[dict]:
    """The evaluations of every run in a benchmark JSON file (a list of runs, or ``{"runs": [...]}``)."""
    data = json.loads(path.read_text())
    runs = data["runs"] if isinstance(data, dict) else data
    for run in runs:
        algo = PEER_NAMES.get(run["algo"], run["algo"])
        for point in run.get("curve", []):
            steps, ret = point[0], point[1]
            wall = point[2] if len(point) > 2 else math.nan
            yield {"algo": algo, "task": run["task"], "seed": run.get("seed", 0), "env_steps": steps,
                   "wall_s": wall, "return": ret}


def collect(inputs: Iterable[str], metric: str = DEFAULT_METRIC) -> list[dict]:
    rows: list[dict] = []
    for item in inputs:
        path = Path(item)
        if path.is_dir():
            for d in run_dirs(path):
                rows.extend(run_dir_rows(d, metric))
        elif path.suffix == ".json":
            if metric != DEFAULT_METRIC:
                raise ValueError(f"{path}: --metric reads run directories only; a benchmark JSON file holds "
                                 f"one return per evaluation (the peers' deterministic evaluation)")
            rows.extend(benchmark_rows(path))
        else:
            raise ValueError(f"{path}: expected a run or sweep directory or a benchmark .json file")
    return rows


def write_rows(rows: list[dict], out: Path, card: str, commit: str, append: bool = False) -> int:
    """Writes ``rows`` to ``out``; an ``out`` with ``{variant}`` in its name gets one file per variant."""
    if "{variant}" in out.name:
        groups: dict[str, list[dict]] = {}
        for row in rows:
            groups.setdefault(row.get("variant", "base"), []).append(row)
        safe = lambda v: re.sub(r"[^A-Za-z0-9._-]+", "-", v)  # epsilon_mean=0.05 -> epsilon_mean-0.05
        return sum(write_rows(g, out.with_name(out.name.replace("{variant}", safe(v))), card, commit, append)
                   for v, g in groups.items())
    out.parent.mkdir(parents=True, exist_ok=True)
    new_file = not (append and out.exists())
    with out.open("w" if new_file else "a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
        if new_file:
            writer.writeheader()
        for row in rows:
            writer.writerow({**row, "wall_s": f"{float(row['wall_s']):.1f}", "return": f"{float(row['return']):.2f}",
                             "card": card, "commit": commit})
    return len(rows)


def read_rows(path: str | Path) -> list[dict]:
    """The rows of a results CSV with numeric columns as numbers."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        r["seed"], r["env_steps"] = int(r["seed"]), int(r["env_steps"])
        r["wall_s"], r["return"] = float(r["wall_s"]), float(r["return"])
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("inputs", nargs="+", help="run directories, sweep directories, benchmark JSON files")
    p.add_argument("--out", required=True)
    p.add_argument("--card", required=True, help="the accelerator the runs used, e.g. H100 or H200")
    p.add_argument("--commit", required=True, help="the code's commit")
    p.add_argument("--append", action="store_true", help="add to an existing file instead of replacing it")
    p.add_argument("--metric", default=DEFAULT_METRIC,
                   help="the run directories' metric written as the return column (default eval/return_mean, "
                        "the policy mean's evaluation; eval/sampled_return_mean: sampled actions)")
    args = p.parse_args(argv)
    try:
        rows = collect(args.inputs, args.metric)
    except (ValueError, KeyError, OSError, json.JSONDecodeError) as e:
        print(f"results_csv: {e}", file=sys.stderr)
        return 2
    n = write_rows(rows, Path(args.out), args.card, args.commit, args.append)
    print(f"{n} rows -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
