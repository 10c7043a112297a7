"""Start-up cost of a run as a user sees it: seconds from pressing enter to the first log point and
to the first evaluation, with JAX's persistent compilation cache cold, then warm, then off.

    python -m benchmarks.startup --algo mpo --env brax:inverted_pendulum --steps 5248 --out results/startup.json
    python -m benchmarks.startup --algo vmpo --env dmc:CartpoleBalance --steps 10240 --out results/startup_vmpo.json
    python -m benchmarks.startup --algo vmpo --env dmc:CheetahRun --preset gpu --steps 655360 --out results/startup_gpu.json

Each case runs ``python -m mpo_jax train`` in a fresh process for ``--steps`` env steps: one chunk (MPO:
its replay prefill plus one chunk), after which the run evaluates and ends. A budget that does not fit
is refused by the CLI with the chunk size in the message. The script polls
the run's ``metrics.jsonl``; the cold and warm cases share one new cache directory, "off" passes
``--no-compile-cache``. Besides the wall times the table shows what the run itself recorded:
``train/compile_s`` (the training chunk) and ``eval/compile_s`` (the evaluation).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks import common

CASES = ("cold", "warm", "off")


def _first_records(metrics: Path) -> tuple[dict | None, dict | None]:
    first = first_eval = None
    if not metrics.is_file():
        return None, None
    for line in metrics.read_text().splitlines():
        try:
            record = json.loads(line)
        except json.JSONDecodeError:  # a line being written
            continue
        first = first or record
        if "eval/return_mean" in record:
            first_eval = record
            break
    return first, first_eval


def run_case(case: str, args: argparse.Namespace, cache: Path, work: Path) -> dict:
    out = work / f"run_{case}"
    cmd = [sys.executable, "-m", "mpo_jax", "train", "--algo", args.algo, "--env", args.env, "--out", str(out),
           "--no-progress", "--steps", str(args.steps)]
    if args.preset:
        cmd += ["--preset", args.preset]
    if args.num_envs:
        cmd += ["--num-envs", str(args.num_envs)]
    if args.set:
        cmd += ["--set", *args.set]
    if case == "off":
        cmd.append("--no-compile-cache")
    env = {k: v for k, v in os.environ.items() if k != "MPO_JAX_NO_COMPILE_CACHE"}
    env["MPO_JAX_COMPILE_CACHE_DIR"] = str(cache)
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)
    t_first = t_eval = None
    while True:
        done = proc.poll() is not None
        first, first_eval = _first_records(out / "metrics.jsonl")
        now = time.perf_counter() - t0
        if first is not None and t_first is None:
            t_first = now
            print(f"{case}: first log point at {now:.1f} s", flush=True)
        if first_eval is not None and t_eval is None:
            t_eval = now
            print(f"{case}: first evaluation at {now:.1f} s", flush=True)
        if done:
            break
        if common.sigterm_pending():  # `timeout` ran out: end the run, keep what was seen
            proc.terminate()
            proc.wait()
            return {"case": case, "first_log_s": t_first, "first_eval_s": t_eval, "process_s": now,
                    "train_compile_s": (first or {}).get("train/compile_s"),
                    "eval_compile_s": (first_eval or {}).get("eval/compile_s"), "terminated": True}
        time.sleep(0.05)
    err = proc.stderr.read()
    if proc.returncode != 0:
        raise SystemExit(f"{case}: mpo-jax train exited {proc.returncode}: {err.strip().splitlines()[-1:]}")
    first, first_eval = _first_records(out / "metrics.jsonl")
    return {"case": case, "first_log_s": t_first, "first_eval_s": t_eval, "process_s": time.perf_counter() - t0,
            "train_compile_s": (first or {}).get("train/compile_s"),
            "eval_compile_s": (first_eval or {}).get("eval/compile_s"),
            "cache_entries": len(list(cache.iterdir())) if cache.is_dir() else 0}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--algo", default="mpo")
    p.add_argument("--env", default="brax:inverted_pendulum")
    p.add_argument("--preset", default=None)
    p.add_argument("--num-envs", type=int, default=None)
    p.add_argument("--steps", type=int, required=True,
                   help="run length in env steps: one training chunk (MPO: its replay prefill plus one chunk), "
                   "then the final evaluation")
    p.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE")
    p.add_argument("--cases", default=",".join(CASES), help="comma-separated subset of cold,warm,off (in order)")
    p.add_argument("--out", default=None, help="results JSON")
    args = p.parse_args(argv)
    cases = [c for c in args.cases.split(",") if c]
    unknown = sorted(set(cases) - set(CASES))
    if unknown:
        p.error(f"--cases: unknown {unknown}; allowed: {', '.join(CASES)}")
    import jax  # the device this process sees is the one its children use

    device = f"{jax.devices()[0].platform}:{jax.devices()[0].device_kind}"
    rows = []
    common.stop_on_sigterm()
    with tempfile.TemporaryDirectory(prefix="mpo_jax_startup_") as tmp:
        work = Path(tmp)
        cache = work / "cache"
        for case in cases:
            rows.append(run_case(case, args, cache, work))
            r = rows[-1]
            if r.get("terminated"):
                print(f"{case}: stopped by SIGTERM at {r['process_s']:.1f} s", flush=True)
                break
            print(f"{case:5s} first log {r['first_log_s']:6.1f} s  first eval {r['first_eval_s'] or float('nan'):6.1f} s  "
                  f"process {r['process_s']:6.1f} s  train compile {r['train_compile_s'] or float('nan'):6.2f} s  "
                  f"eval compile {r['eval_compile_s'] or float('nan'):6.2f} s  cache entries {r['cache_entries']}",
                  flush=True)
    result = {"algo": args.algo, "env": args.env, "preset": args.preset, "num_envs": args.num_envs,
              "terminated": any(r.get("terminated") for r in rows),
              "set": args.set, "steps": args.steps, "device": device, "rows": rows}
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
