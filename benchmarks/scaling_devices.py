"""Training steps/sec on 1, 2, ... N devices (data-parallel MPO and V-MPO), as JSON.

For every (algorithm, task, device count) the trainer is built with
``make_trainer(..., devices=n)``, initialised, compiled ahead of time (reported
as ``compile_s``), run for one warm-up chunk and then timed over ``--chunks``
chunks. ``env_steps_per_s`` is env steps (summed over envs) per second of the
timed chunks; ``sgd_steps_per_s`` is the SGD steps the chunks took per second.

Scaling modes:

* ``--scaling strong`` (default): the global batch is fixed (``--num-envs``; the
  algorithm config unchanged), so the run is the same computation on every device
  count and the speed-up is pure parallel efficiency.
* ``--scaling weak``: ``--num-envs`` envs *per device*; for MPO
  ``batch_sequences`` is multiplied by the device count too, so each device keeps
  the same amount of work.

Device counts default to the powers of two below the device count, and the count
itself (``1,2,4,8`` on 8 GPUs; ``1`` on one). On a CPU, test with forced host
devices::

    XLA_FLAGS=--xla_force_host_platform_device_count=4 python -m benchmarks.scaling_devices \\
        --algos mpo,vmpo --envs builtin:pendulum --num-envs 16 --preset cpu --chunks 2 --out scaling.json

    python -m benchmarks.scaling_devices --algos mpo,vmpo --envs dmc:CheetahRun,brax:ant \\
        --num-envs 1024 --out results/scaling_devices.json        # on a multi-GPU host
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path
from typing import Any, Sequence

import jax

from benchmarks import common


def default_device_counts(available: int) -> list[int]:
    """``1, 2, 4, ...`` below ``available``, then ``available`` itself."""
    counts, n = [], 1
    while n < available:
        counts.append(n)
        n *= 2
    counts.append(available)
    return counts


def parse_counts(text: str | None, available: int) -> list[int]:
    if not text:
        return default_device_counts(available)
    counts = [int(t) for t in text.split(",") if t.strip()]
    bad = [n for n in counts if not 1 <= n <= available]
    if bad:
        raise SystemExit(f"--devices: {bad} not in 1 .. {available} (the devices JAX sees)")
    return counts


def algo_config(algo: str, preset: str | None, overrides: Sequence[str]) -> tuple[Any, Any]:
    from mpo_jax.agents.registry import get_algorithm
    from mpo_jax.configs import apply_overrides

    alg = get_algorithm(algo)
    base = dict(alg.presets.get(preset, {}).get("algo", {})) if preset else {}
    return alg, apply_overrides(alg.config_cls(**base), overrides)


def measure(algo: str, task: str, devices: int, num_envs: int, config: Any, alg: Any, chunks: int,
            eval_envs: int = 2) -> dict[str, Any]:
    """One (algorithm, task, device count) point, timed by
    :func:`benchmarks.common.measure_train_rate` (ahead-of-time compile, one warm-up
    chunk, then ``chunks`` chunks back to back)."""
    del alg  # the registry entry is looked up again by name
    m = common.measure_train_rate(algo, task, num_envs, chunks, config, eval_num_envs=eval_envs, devices=devices)
    return {
        "algo": algo,
        "task": task,
        "devices": devices,
        "num_envs": num_envs,
        "env_steps_per_s": m["train_sps"],
        "sgd_steps_per_s": m["updates_per_s"] or 0.0,
        "chunk_s": m["timed_s"] / chunks,
        "compile_s": m["compile_s"],
        "init_s": m["init_prefill_s"],
        "env_steps_per_chunk": m["env_steps_per_chunk"],
    }


def run(argv: Sequence[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--algos", default="mpo,vmpo")
    p.add_argument("--envs", default="dmc:CheetahRun")
    p.add_argument("--num-envs", type=int, default=256,
                   help="global envs (strong scaling) or envs per device (weak scaling)")
    p.add_argument("--devices", help="comma-separated device counts (default 1, 2, 4, ... and all)")
    p.add_argument("--scaling", choices=("strong", "weak"), default="strong")
    p.add_argument("--chunks", type=int, default=3, help="chunks timed after a warm-up chunk")
    p.add_argument("--preset", help="algorithm preset (e.g. cpu) applied under --set")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="algorithm config override")
    common.add_out_argument(p, "scaling_devices.json")
    args = p.parse_args(argv)
    common.claim_out(p, args.out, args.overwrite)

    counts = parse_counts(args.devices, jax.device_count())
    rows = []
    for task in args.envs.split(","):
        for algo in args.algos.split(","):
            alg, config = algo_config(algo, args.preset, args.set)
            for n in counts:
                num_envs = args.num_envs * n if args.scaling == "weak" else args.num_envs
                cfg = config
                if args.scaling == "weak" and algo == "mpo":
                    cfg = dataclasses.replace(config, batch_sequences=config.batch_sequences * n)
                row = measure(algo, task, n, num_envs, cfg, alg, args.chunks)
                base = next((r for r in rows if r["algo"] == algo and r["task"] == task and r["devices"] == counts[0]), row)
                row["speedup"] = row["env_steps_per_s"] / base["env_steps_per_s"]
                rows.append(row)
                print(f"{algo:5s} {task:22s} devices={n:<2d} envs={num_envs:<6d} "
                      f"{row['env_steps_per_s']:>12,.0f} env steps/s  x{row['speedup']:.2f}  "
                      f"(compile {row['compile_s']:.1f}s)", flush=True)
    result = {
        "device": common.device_name(),
        "device_count": jax.device_count(),
        "scaling": args.scaling,
        "chunks": args.chunks,
        "preset": args.preset,
        "overrides": args.set,
        "rows": rows,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out}")
    return result


def main(argv: Sequence[str] | None = None) -> None:
    run(argv)


if __name__ == "__main__":
    main()
