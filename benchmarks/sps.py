"""Training steps/sec against the simulator's ceiling and against Brax's trainers, in one process.

For each (task, num_envs): (a) the raw vmapped env step rate with uniform random
actions in one jitted ``lax.scan`` (the ceiling); for each of ``--algos``, (b) our
training rate in env steps/sec after a warm-up chunk, with the chunk's compile time
reported separately; for each of ``--peers``, (c) Brax's own PPO / SAC trainer on
the same task with MuJoCo Playground's tuned config (``num_envs`` set to the row's
unless ``--peer-num-envs tuned``), its rate taken from the progress callbacks after
the first (compiling) epoch. Prints a table of absolute figures with the ratios
ours/ceiling and ours/peer; the JSON (``--out``) is rewritten after every
measurement, so a run cut short keeps what it measured.

Suggested H100 command (~5 min; Brax PPO's compile is most of it):

    python -m benchmarks.sps --algos mpo,vmpo --envs dmc:CheetahRun --num-envs 1024 --chunks 3 --peers ppo,sac --peer-steps ppo=3000000,sac=200000 --out results/sps.json

CPU smoke run:

    python -m benchmarks.sps --algos mpo --envs builtin:pendulum --num-envs 8 --preset cpu \\
        --set iterations_per_chunk=2 --chunks 1 --peers none --out /tmp/sps.json
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from benchmarks import common, profile

# Default budgets of a peer's short timing run: PPO trains in epochs of
# num_minibatches x batch_size x unroll_length env steps (983,040 with the DMC
# config), SAC's epochs are num_timesteps / (num_evals - 1).
DEFAULT_PEER_STEPS = {"ppo": 3 * 983_040, "sac": 200_000}


def parse_list(text: str, name: str, cast=str) -> list:
    items = [t.strip() for t in text.split(",") if t.strip()]
    if not items:
        raise ValueError(f"--{name} is empty")
    try:
        return [cast(t) for t in items]
    except ValueError as e:
        raise ValueError(f"--{name} {text!r}: {e}") from None


def parse_peer_steps(text: str, peers: list[str]) -> dict[str, int]:
    """``ppo=N,sac=M`` (or one integer for all peers) -> ``{peer: steps}``."""
    out = {p: DEFAULT_PEER_STEPS[p] for p in peers}
    if not text:
        return out
    for item in text.split(","):
        key, eq, val = item.partition("=")
        if not eq:
            return {p: int(item) for p in peers}
        if key not in common.PEERS:
            raise ValueError(f"--peer-steps {item!r}: unknown peer {key!r}; allowed: {', '.join(common.PEERS)}")
        out[key] = int(val)
    return out


def peer_updates(peer: str, result: dict) -> int | None:
    """Gradient steps of a Brax peer over its traced epoch (``profiled_steps`` env steps), from
    its config: SAC makes ``grad_updates_per_step`` per step of its ``num_envs`` envs; PPO
    ``num_minibatches x num_updates_per_batch`` per ``batch_size x num_minibatches x
    unroll_length`` env steps (each times ``action_repeat``)."""
    c, steps = result.get("config", {}), result.get("profiled_steps")
    try:
        repeat = int(c.get("action_repeat", 1))
        if peer == "sac":
            return int(steps // (int(c["num_envs"]) * repeat) * int(c["grad_updates_per_step"]))
        per = int(c["batch_size"]) * int(c["num_minibatches"]) * int(c["unroll_length"]) * repeat
        return int(steps // per * int(c["num_minibatches"]) * int(c["num_updates_per_batch"]))
    except (KeyError, TypeError, ValueError):
        return None


def peer_overrides(peer: str, num_envs: int, mode: str, num_evals: int) -> dict:
    """Config overrides of a peer's timing run (see the module docstring)."""
    over: dict = {"num_evals": num_evals}
    if mode == "same":
        over["num_envs"] = num_envs
    if peer == "ppo":
        over["num_resets_per_eval"] = 0  # one training epoch between callbacks
    return over


def ratio(a, b) -> float:
    if a is None or b is None or not (math.isfinite(a) and math.isfinite(b)) or b == 0:
        return float("nan")
    return a / b


def _fmt_ratio(x) -> str:
    return f"{x:.3f}" if x is not None and math.isfinite(x) else "-"


def format_table(rows: list[dict]) -> str:
    """Rows of ours and peers -> a text table with ours/ceiling and ours/<peer> ratios."""
    head = (f"{'task':<20}{'envs':>7} {'who':<10}{'env steps/s':>13}{'compile':>9}"
            f"{'/ceiling':>10}{'/brax_ppo':>10}{'/brax_sac':>10}")
    lines = [head, "-" * len(head)]
    for r in rows:
        if r["kind"] == "ceiling":
            who, sps, comp = "ceiling", r["raw_sps"], r["raw_compile_s"]
        else:
            who, sps = r["algo"], r["train_sps"]
            comp = r.get("compile_s", r.get("first_epoch_wall_s"))
        cells = ["", "", ""]
        if r["kind"] == "ours":
            cells = [_fmt_ratio(r.get(k)) for k in ("ratio_to_ceiling", "ratio_to_brax_ppo", "ratio_to_brax_sac")]
        comp_s = f"{comp:.1f}s" if comp is not None and math.isfinite(comp) else "-"
        lines.append(f"{r['task']:<20}{r['num_envs']:>7} {who:<10}{sps:>13,.0f}{comp_s:>9}"
                     f"{cells[0]:>10}{cells[1]:>10}{cells[2]:>10}")
    lines.append("compile: ceiling = scan compile; ours = chunk compile; peers = wall time to the first "
                 "epoch's callback (compile + one epoch + evals)")
    return "\n".join(lines)


def update_ratios(rows: list[dict]) -> None:
    """Fills ``ratio_to_ceiling`` / ``ratio_to_brax_*`` of our rows from rows of the same (task, num_envs)."""
    for r in rows:
        if r["kind"] != "ours":
            continue
        same = [o for o in rows if o["task"] == r["task"] and o["num_envs_requested"] == r["num_envs_requested"]]
        for o in same:
            if o["kind"] == "ceiling":
                r["ratio_to_ceiling"] = ratio(r["train_sps"], o["raw_sps"])
            elif o["kind"] == "peer":
                r[f"ratio_to_{o['algo']}"] = ratio(r["train_sps"], o["train_sps"])


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--algos", default="mpo", help="comma-separated: ours (mpo, vmpo, trpo, npg)")
    p.add_argument("--envs", default="dmc:CheetahRun,brax:ant")
    p.add_argument("--num-envs", default="128", help="comma-separated env batch sizes")
    p.add_argument("--chunks", type=int, default=4, help="chunks timed after the compile and a warm-up chunk")
    p.add_argument("--ceiling-steps", type=int, default=100, help="scan length of the raw env rate")
    p.add_argument("--preset", default=None, help="algorithm preset applied before --set (e.g. cpu)")
    p.add_argument("--set", action="append", default=[],
                   help="[algo:]key=value config override; a plain key goes to every algo that has it")
    p.add_argument("--peers", default="ppo,sac", help="comma-separated Brax peers (ppo, sac) or 'none'")
    p.add_argument("--peer-steps", default="", help="peer budgets, e.g. ppo=3000000,sac=200000 (default: "
                   f"{','.join(f'{k}={v}' for k, v in DEFAULT_PEER_STEPS.items())})")
    p.add_argument("--peer-evals", type=int, default=4,
                   help="peer num_evals: callbacks at step 0 and after each of (num_evals - 1) epochs")
    p.add_argument("--peer-num-envs", choices=("same", "tuned"), default="same",
                   help="peers at the row's num_envs (same) or at the tuned config's (tuned)")
    p.add_argument("--peer-set", action="append", default=[],
                   help="peer:key=value override of a peer's tuned config (e.g. ppo:batch_size=64)")
    p.add_argument("--skip-ceiling", action="store_true")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--profile", default=None, metavar="DIR",
                   help="also trace our timed chunks (run again after the timing) and a peer's second epoch "
                        "into DIR/<who>_<task>_<envs> and store per-program kernel summaries in the JSON "
                        "(benchmarks/profile.py); a traced peer's rate includes the tracer's cost")
    common.add_out_argument(p, "sps.json")
    args = p.parse_args(argv)
    common.claim_out(p, args.out, args.overwrite)

    try:
        algos = parse_list(args.algos, "algos") if args.algos != "none" else []
        envs = parse_list(args.envs, "envs")
        num_envs_list = parse_list(args.num_envs, "num-envs", int)
        peers = [] if args.peers == "none" else parse_list(args.peers, "peers")
        bad = [q for q in peers if q not in common.PEERS]
        if bad:
            raise ValueError(f"--peers: unknown {bad}; allowed: {', '.join(common.PEERS)} or none")
        if args.chunks < 1 or args.peer_evals < 3 or args.ceiling_steps < 1 or any(n < 1 for n in num_envs_list):
            raise ValueError("--chunks, --ceiling-steps and --num-envs must be >= 1 and --peer-evals >= 3 "
                             "(two timed epochs)")
        from mpo_jax.envs import check_task

        for task in envs:
            check_task(task)
        peer_steps = parse_peer_steps(args.peer_steps, peers)
        peer_sets = common.parse_peer_sets(args.peer_set, peers)
        sets = common.split_sets(args.set, algos)
        configs = {a: common.make_config(a, sets[a], args.preset) for a in algos}
        for a in algos:
            for n in num_envs_list:
                common.check_config_for_env(a, configs[a], n)
        for task in envs:
            for q in peers:
                for n in num_envs_list:
                    over = {**peer_overrides(q, n, args.peer_num_envs, args.peer_evals), **peer_sets[q]}
                    common.check_peer_run(q, task, peer_steps[q], over)
    except ValueError as e:
        p.error(str(e))

    from mpo_jax.configs import config_to_dict

    device = common.device_name()
    rows: list[dict] = []

    def profile_dir(who: str, task: str, num_envs: int) -> str | None:
        if args.profile is None:
            return None
        return str(Path(args.profile) / f"{who}_{task.replace(':', '_')}_{num_envs}")

    def record(row: dict) -> None:
        row.setdefault("device", device)
        rows.append(row)
        update_ratios(rows)
        common.write_json(args.out, rows)

    for task in envs:
        for num_envs in num_envs_list:
            base = {"task": task, "num_envs_requested": num_envs}
            if not args.skip_ceiling:
                c = common.raw_env_rate(task, num_envs, num_steps=args.ceiling_steps, seed=args.seed)
                record({**base, **c, "kind": "ceiling", "scan_steps": args.ceiling_steps})
                print(f"[ceiling] {task} envs={num_envs}: {c['raw_sps']:,.0f} steps/s "
                      f"(compile {c['raw_compile_s']:.1f}s)", flush=True)
            for algo in algos:
                m = common.measure_train_rate(algo, task, num_envs, args.chunks, configs[algo], seed=args.seed,
                                              profile_dir=profile_dir(algo, task, num_envs))
                record({**base, **m, "kind": "ours", "algo": algo, "num_envs": num_envs,
                        "peak_bytes_in_use": common.peak_device_memory(),
                        "config": config_to_dict(configs[algo]), "overrides": sets[algo],
                        "preset": args.preset})
                print(f"[{algo}] {task} envs={num_envs}: {m['train_sps']:,.0f} env steps/s, "
                      f"compile {m['compile_s']:.1f}s, init+prefill {m['init_prefill_s']:.1f}s", flush=True)
                if "profile" in m:
                    profile.print_summary(algo, m["profile"], per=m["profiled_updates"])
                if "profile_error" in m:
                    print(f"[{algo}] profile failed: {m['profile_error']}", flush=True)
            for q in peers:
                over = {**peer_overrides(q, num_envs, args.peer_num_envs, args.peer_evals), **peer_sets[q]}
                r = common.run_brax_peer(q, task, peer_steps[q], seed=args.seed,
                                         profile_dir=profile_dir(f"brax_{q}", task, num_envs), **over)
                record({**base, **r, "kind": "peer", "budget_steps": peer_steps[q], "peer_overrides": over})
                print(f"[brax_{q}] {task} envs={r['num_envs']}: {r['train_sps']:,.0f} env steps/s over "
                      f"{r['timed_epochs']} epochs after the first (first epoch callback at "
                      f"{r['first_epoch_wall_s']:.1f}s)", flush=True)
                if "profile" in r:
                    profile.print_summary(f"brax_{q}", r["profile"], per=peer_updates(q, r))
                if "profile_error" in r:
                    print(f"[brax_{q}] profile failed: {r['profile_error']}", flush=True)

    print()
    print(format_table(rows))
    print(f"device: {device}; JSON: {args.out}")
    return rows


if __name__ == "__main__":
    main()
