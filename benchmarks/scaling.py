"""Scaling curves: training steps/sec and peak device memory as ``num_envs`` and the networks grow.

Two sweeps per (algorithm, task): ``--num-envs`` at the config's own networks, and
``--hidden`` (every ``*_hidden_sizes`` field of the config set to each spec) at
``--hidden-num-envs`` envs. Each point is measured like ``benchmarks.sps`` (chunk
compiled ahead of time, one warm-up chunk, ``--chunks`` timed) in a fresh
subprocess, so ``peak_bytes_in_use`` (``jax.local_devices()[0].memory_stats()``;
None on CPU) is that point's own peak, not the largest one so far
(``--in-process`` trades that for less start-up time). XLA's static estimate of
the chunk program's memory is recorded too. The JSON (``--out``) is rewritten after
every point and a PNG (``--plot``, default ``<out>.png``) after every point too; a point
that fails (e.g. out of memory) is recorded with its error and the sweep goes on.

Suggested H100 command (~5 min: about a minute per point with MJX init and compile):

    python -m benchmarks.scaling --algos mpo --envs dmc:CheetahRun --num-envs 256,2048,16384 --hidden 64,1024 --hidden-num-envs 2048 --chunks 2 --set iterations_per_chunk=50 --point-timeout 150 --out results/scaling.json

CPU smoke run:

    python -m benchmarks.scaling --algos mpo --envs builtin:pendulum --num-envs 8,16 --hidden 16,32 \\
        --hidden-num-envs 8 --preset cpu --set iterations_per_chunk=2 --chunks 1 --out /tmp/scaling.json
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

from benchmarks import common

_REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def parse_hidden(text: str) -> list[str]:
    """``64,256x256,1024`` -> specs; each spec is ``W`` (W at the config's depth) or ``W1xW2x...``.

    Raises:
      ValueError: a spec that is not positive integers joined by ``x``.
    """
    specs = [t.strip() for t in text.split(",") if t.strip()]
    for s in specs:
        parts = s.split("x")
        if not all(p.isdigit() and int(p) > 0 for p in parts):
            raise ValueError(f"--hidden spec {s!r}: expected W or W1xW2x... with positive integers")
    return specs


def hidden_overrides(config, spec: str) -> list[str]:
    """``key=value`` sets putting every ``*_hidden_sizes`` field of ``config`` to ``spec``.

    ``W`` keeps each field's own depth (``(256, 256, 256)`` -> ``(W, W, W)``);
    ``W1xW2`` sets the same layers on every field.
    """
    fields = common.hidden_size_fields(config)
    if not fields:
        raise ValueError(f"{type(config).__name__} has no *_hidden_sizes fields to scale")
    out = []
    for f in fields:
        if "x" in spec:
            sizes = [int(p) for p in spec.split("x")]
        else:
            sizes = [int(spec)] * len(getattr(config, f))
        out.append(f"{f}={','.join(map(str, sizes))}")
    return out


def measure_point(point: dict) -> dict:
    """One sweep point in this process: the config, :func:`common.measure_train_rate`
    and the device's peak memory."""
    from mpo_jax.configs import config_to_dict

    config = common.make_config(point["algo"], point["sets"], point["preset"])
    m = common.measure_train_rate(point["algo"], point["task"], point["num_envs"], point["chunks"], config,
                                  seed=point.get("seed", 0))
    return {**m, "peak_bytes_in_use": common.peak_device_memory(), "device": common.device_name(),
            "config": config_to_dict(config)}


def measure_isolated(point: dict, timeout_s: float | None = None) -> dict:
    """:func:`measure_point` in a fresh Python process (its own device memory peak)."""
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "point.json")
        env = dict(os.environ)
        env["PYTHONPATH"] = _REPO + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        proc = subprocess.run([sys.executable, "-m", "benchmarks.scaling", "--point", json.dumps(point),
                               "--point-out", out], cwd=_REPO, env=env, timeout=timeout_s,
                              stdout=None, stderr=subprocess.PIPE, text=True)
        if proc.returncode != 0 or not os.path.exists(out):
            tail = proc.stderr.strip().splitlines()[-3:]
            raise RuntimeError(f"exit {proc.returncode}: {' | '.join(tail)}")
        with open(out) as f:
            return json.load(f)


def memory_mib(row: dict) -> tuple[float | None, str]:
    """A point's memory in MiB and its kind: the device peak where measured, else XLA's
    estimate of the chunk program (arguments + outputs - aliased + temporaries)."""
    if row.get("peak_bytes_in_use") is not None:
        # In one process the allocator's peak only grows: it is the largest point so far.
        return row["peak_bytes_in_use"] / 2**20, "cumulative peak" if row.get("in_process") else "device peak"
    pm = row.get("program_memory")
    if pm:
        b = (pm.get("argument_size_in_bytes", 0) + pm.get("output_size_in_bytes", 0)
             - pm.get("alias_size_in_bytes", 0) + pm.get("temp_size_in_bytes", 0))
        return b / 2**20, "XLA estimate"
    return None, ""


def plot(rows: list[dict], path: str) -> None:
    """2x2 PNG: env steps/sec and memory against num_envs (top) and hidden spec (bottom)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 8))
    for row_i, sweep in enumerate(("num_envs", "hidden")):
        pts = [r for r in rows if r["sweep"] == sweep and "train_sps" in r]
        groups: dict[tuple, list[dict]] = {}
        for r in pts:
            groups.setdefault((r["algo"], r["task"]), []).append(r)
        for (algo, task), g in groups.items():
            if sweep == "num_envs":
                g = sorted(g, key=lambda r: r["num_envs"])
                xs = [r["num_envs"] for r in g]
            else:
                xs = list(range(len(g)))
            label = f"{algo} {task}"
            axes[row_i, 0].plot(xs, [r["train_sps"] for r in g], "o-", label=label)
            mem = [memory_mib(r) for r in g]
            kind = next((k for v, k in mem if v is not None), "")
            axes[row_i, 1].plot(xs, [v if v is not None else float("nan") for v, _ in mem],
                                "o-" if kind == "device peak" else "o--", label=f"{label} ({kind})")
            if sweep == "hidden":
                for ax in axes[row_i]:
                    ax.set_xticks(xs, [r["hidden"] for r in g])
        for ax in axes[row_i]:
            if sweep == "num_envs":
                ax.set_xscale("log", base=2)
            ax.set_xlabel("num_envs" if sweep == "num_envs" else
                          f"hidden sizes (at {pts[0]['num_envs'] if pts else '?'} envs)")
            if pts:
                ax.legend(fontsize=7)
            ax.grid(alpha=0.3)
        axes[row_i, 0].set_ylabel("training env steps/s")
        axes[row_i, 0].set_yscale("log")
        axes[row_i, 1].set_ylabel("memory (MiB)")
        axes[row_i, 1].ticklabel_format(axis="y", style="plain", useOffset=False)
    dev = rows[0].get("device", "?") if rows else "?"
    fig.suptitle(f"Training throughput and memory scaling ({dev})")
    fig.tight_layout()
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def build_points(args, algos, envs, sets) -> list[dict]:
    """Sweep points in run order: per (task, algo), the num_envs sweep then the hidden sweep."""
    points = []
    for task in envs:
        for algo in algos:
            base = {"algo": algo, "task": task, "chunks": args.chunks, "preset": args.preset, "seed": args.seed}
            for n in args.num_envs:
                points.append({**base, "sweep": "num_envs", "num_envs": n, "hidden": "default",
                               "sets": list(sets[algo])})
            config = common.make_config(algo, sets[algo], args.preset)
            for spec in args.hidden:
                points.append({**base, "sweep": "hidden", "num_envs": args.hidden_num_envs, "hidden": spec,
                               "sets": list(sets[algo]) + hidden_overrides(config, spec)})
    return points


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--algos", default="mpo")
    p.add_argument("--envs", default="dmc:CheetahRun")
    p.add_argument("--num-envs", default="256,1024,4096,16384", help="num_envs sweep ('' to skip)")
    p.add_argument("--hidden", default="64,256,1024",
                   help="hidden-size sweep: W (config's depth) or W1xW2x..., comma-separated ('' to skip)")
    p.add_argument("--hidden-num-envs", type=int, default=1024, help="num_envs of the hidden-size sweep")
    p.add_argument("--chunks", type=int, default=2, help="chunks timed after the compile and a warm-up chunk")
    p.add_argument("--preset", default=None)
    p.add_argument("--set", action="append", default=[], help="[algo:]key=value config override")
    p.add_argument("--in-process", action="store_true", help="no subprocess per point (peak memory is cumulative)")
    p.add_argument("--point-timeout", type=float, default=None, help="seconds per subprocess point")
    p.add_argument("--seed", type=int, default=0)
    common.add_out_argument(p, "scaling.json")
    p.add_argument("--plot", default=None, help="PNG path (default: --out with .png)")
    p.add_argument("--point", default=None, help=argparse.SUPPRESS)
    p.add_argument("--point-out", default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)

    if args.point is not None:  # child process of measure_isolated
        common.write_json(args.point_out, measure_point(json.loads(args.point)))
        return None
    common.claim_out(p, args.out, args.overwrite)

    algos = [a for a in args.algos.split(",") if a]
    envs = [e for e in args.envs.split(",") if e]
    try:
        args.num_envs = [int(n) for n in args.num_envs.split(",") if n.strip()]
        args.hidden = parse_hidden(args.hidden)
        if not algos or not envs:
            raise ValueError("--algos and --envs must name at least one entry")
        if not args.num_envs and not args.hidden:
            raise ValueError("both sweeps are empty (--num-envs '' and --hidden '')")
        if any(n < 1 for n in args.num_envs) or args.hidden_num_envs < 1 or args.chunks < 1:
            raise ValueError("--num-envs, --hidden-num-envs and --chunks must be >= 1")
        if args.point_timeout is not None and not args.point_timeout > 0:
            raise ValueError(f"--point-timeout {args.point_timeout}: must be > 0 seconds")
        from mpo_jax.envs import check_task

        for task in envs:
            check_task(task)
        sets = common.split_sets(args.set, algos)
        points = build_points(args, algos, envs, sets)
        for pt in points:  # configs validate before anything compiles
            common.check_config_for_env(pt["algo"], common.make_config(pt["algo"], pt["sets"], pt["preset"]),
                                         pt["num_envs"])
    except ValueError as e:
        p.error(str(e))

    png = args.plot or os.path.splitext(args.out)[0] + ".png"
    rows: list[dict] = []
    for i, pt in enumerate(points):
        label = f"[{i + 1}/{len(points)}] {pt['algo']} {pt['task']} envs={pt['num_envs']} hidden={pt['hidden']}"
        print(label, flush=True)
        try:
            m = measure_point(pt) if args.in_process else measure_isolated(pt, args.point_timeout)
        except Exception as e:  # noqa: BLE001 - a failed point (OOM, timeout) must not end the sweep
            m = {"error": f"{type(e).__name__}: {e}"[:2000]}
            print(f"   failed: {m['error']}", flush=True)
        row = {**{k: pt[k] for k in ("sweep", "algo", "task", "num_envs", "hidden", "sets", "preset")}, **m,
               "in_process": bool(args.in_process)}
        rows.append(row)
        common.write_json(args.out, rows)
        try:
            plot(rows, png)
        except Exception as e:  # noqa: BLE001 - e.g. no matplotlib on the device: the JSON is what counts
            print(f"   plot not written: {type(e).__name__}: {e}", flush=True)
        if "train_sps" in m:
            mem, kind = memory_mib(row)
            print(f"   {m['train_sps']:,.0f} env steps/s, compile {m['compile_s']:.1f}s, memory "
                  f"{'-' if mem is None else f'{mem:,.0f} MiB'} ({kind})", flush=True)
    print(f"\n{'sweep':<9}{'algo':<6}{'task':<20}{'envs':>7} {'hidden':<10}{'env steps/s':>13}{'MiB':>9}")
    for r in rows:
        mem, _ = memory_mib(r)
        sps = f"{r['train_sps']:,.0f}" if "train_sps" in r else "failed"
        print(f"{r['sweep']:<9}{r['algo']:<6}{r['task']:<20}{r['num_envs']:>7} {r['hidden']:<10}{sps:>13}"
              f"{'-' if mem is None else f'{mem:,.0f}':>9}")
    print(f"JSON: {args.out}  PNG: {png}")
    return rows


if __name__ == "__main__":
    main()
