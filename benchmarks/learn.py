"""Learning benchmark: return against env steps and wall clock, ours and Brax's peers, several seeds.

``run`` trains each (seed, task, algorithm) in turn - seeds outermost, so a run cut
short still covers every task for its first seeds - and rewrites the JSON list of
runs (``--out``) after each one; ``--resume`` skips the (algo, task, seed) already in
it, and refuses to start when one of ours there was recorded with another config or env
count than the command plans (the skip would mix two configs). Ours runs at its peer's
batch shape (``common.matched_setup``: MPO at Brax SAC's ``num_envs``, on-policy
algorithms at Brax PPO's ``num_envs`` and ``unroll_length``);
peers use MuJoCo Playground's tuned DMC configs. Then, like ``aggregate``, it writes
the aggregate: per algorithm the interquartile mean (IQM) of normalised scores
(DMC returns / 1000) with a stratified bootstrap CI against env steps and at the
end (``benchmarks.aggregate``), and plots per-task curves with seed bands and the
aggregate IQM.

``aggregate`` combines JSON files of runs written by separate device calls
(``benchmarks.learn``, ``learn_vs_sac``, ``learn_vs_ppo``, e.g.
``benchmarks/learn_cheetah_mpo.json``).

Suggested H100 command (~5 min, one seed of MPO and Brax SAC on two tasks at 100k steps;
repeat with --seeds 1, 2 ... and --resume, or in separate calls to other files, then aggregate):

    python -m benchmarks.learn run --algos mpo --peers sac --envs dmc:CartpoleSwingup,dmc:CheetahRun --seeds 0 --steps 100000 --out results/learn_s0.json

CPU smoke run and aggregation:

    python -m benchmarks.learn run --algos mpo --peers none --envs builtin:pendulum --seeds 0,1 \\
        --steps 2000 --num-envs 8 --preset cpu --set iterations_per_chunk=10 --set min_replay_size=200 \\
        --score-range builtin:pendulum=0:200 --out /tmp/learn.json
    python -m benchmarks.learn aggregate /tmp/learn.json benchmarks/learn_cheetah_mpo.json \\
        --score-range builtin:pendulum=0:200 --out /tmp/learn_agg.json
"""

from __future__ import annotations

import argparse
import json
import os

from benchmarks import aggregate as agg
from benchmarks import common

DMC_TASKS = ("dmc:CartpoleSwingup", "dmc:CheetahRun", "dmc:WalkerWalk", "dmc:ReacherEasy", "dmc:FingerSpin")
DEFAULT_STEPS = {"mpo": 400_000, "vmpo": 20_000_000, "trpo": 20_000_000, "npg": 20_000_000,
                 "brax_sac": 400_000, "brax_ppo": 20_000_000}


def parse_per_algo(text: str, names: list[str], name: str, defaults: dict | None = None) -> dict[str, int | None]:
    """``400000`` (all) or ``mpo=400000,brax_sac=400000`` -> ``{name: int}``; unnamed ones keep ``defaults``.

    Raises:
      ValueError: a name not in ``names`` or a value that is not a positive integer.
    """
    out = {n: (defaults or {}).get(n) for n in names}
    if not text:
        return out
    for item in text.split(","):
        key, eq, val = item.rpartition("=")
        try:
            v = int(val)
            if v < 1:
                raise ValueError
        except ValueError:
            raise ValueError(f"--{name} {item!r}: expected a positive integer") from None
        if not eq:
            out = {n: v for n in names}
        elif key not in out:
            raise ValueError(f"--{name} {item!r}: {key!r} is not one of {', '.join(names)}")
        else:
            out[key] = v
    return out


def aggregate_and_plot(paths: list[str], out: str, score_ranges: dict, num_points: int, reps: int,
                       alpha: float, tasks: list[str] | None = None, algos: list[str] | None = None,
                       at: list[float] | None = None) -> dict:
    """Loads runs, aggregates them, writes ``out`` (JSON) and ``<out>_curves.png`` / ``<out>_iqm.png``."""
    runs = agg.load_runs(paths)
    if tasks:
        runs = [r for r in runs if r["task"] in tasks]
    if algos:
        runs = [r for r in runs if r["algo"] in algos]
    if not runs:
        raise ValueError(f"no runs with a curve in {', '.join(paths)}"
                         + (" after the --tasks/--algos filters" if tasks or algos else ""))
    result = agg.aggregate(runs, score_ranges, num_points=num_points, reps=reps, alpha=alpha, at=at or ())
    result["sources"] = list(paths)
    stem = os.path.splitext(out)[0]
    result["plots"] = {"curves": stem + "_curves.png", "iqm": stem + "_iqm.png"}
    common.write_json(out, result)
    agg.plot_curves(runs, result["plots"]["curves"])
    agg.plot_iqm(result, result["plots"]["iqm"])
    print(agg.format_summary(result))
    print(f"aggregate JSON: {out}; plots: {result['plots']['curves']}, {result['plots']['iqm']}")
    return result


def _add_aggregate_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--score-range", action="append", default=[],
                   help="TASK=MIN:MAX (or PREFIX=MIN:MAX) return range for normalisation; dmc: 0:1000 built in")
    p.add_argument("--points", type=int, default=10, help="env-step grid points of the IQM curve")
    p.add_argument("--reps", type=int, default=2000, help="bootstrap replicates")
    p.add_argument("--alpha", type=float, default=0.05, help="CI level 1 - alpha")


def _resumed_with_another_config(runs: list[dict], plans: dict, seeds: list[int]) -> list[str]:
    """``"algo task seed=S: key: old -> new"`` for every recorded run of ours that ``--resume``
    would skip although this command plans another config or env count for it (a skip would
    mix two configs under one algorithm name). Keys missing from an older record compare at
    their saved defaults (``mpo_jax.configs.saved_defaults``)."""
    from mpo_jax.configs import config_diff, config_to_dict, saved_defaults

    out = []
    for r in runs:
        key = (r.get("algo"), r.get("task"))
        if key not in plans or r.get("seed") not in seeds or not isinstance(r.get("config"), dict):
            continue
        n, config = plans[key]
        want = json.loads(json.dumps(config_to_dict(config)))
        have = json.loads(json.dumps({**saved_defaults(type(config)), **r["config"]}))
        diff = config_diff(have, want)
        if r.get("num_envs") not in (None, n):
            diff.insert(0, f"num_envs: {r['num_envs']} -> {n}")
        if diff:
            out.append(f"{key[0]} {key[1]} seed={r['seed']}: {', '.join(diff)}")
    return out


def cmd_run(args, p) -> list[dict]:
    common.claim_out(p, args.out, args.overwrite, resume=args.resume)
    algos = [a for a in args.algos.split(",") if a] if args.algos != "none" else []
    peers = [q for q in args.peers.split(",") if q] if args.peers != "none" else []
    envs = [e for e in args.envs.split(",") if e]
    try:
        seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
        bad = [q for q in peers if q not in common.PEERS]
        if bad:
            raise ValueError(f"--peers: unknown {bad}; allowed: {', '.join(common.PEERS)} or none")
        if not (algos or peers) or not envs or not seeds:
            raise ValueError("need at least one of --algos/--peers, one --envs task and one --seeds entry")
        names = algos + [f"brax_{q}" for q in peers]
        steps = parse_per_algo(args.steps, names, "steps", DEFAULT_STEPS)
        missing = [n for n, v in steps.items() if v is None]
        if missing:
            raise ValueError(f"--steps: no default budget for {missing}; give e.g. --steps {missing[0]}=100000")
        num_envs = parse_per_algo(args.num_envs, names, "num-envs")
        sets = common.split_sets(args.set, algos)
        peer_sets = common.parse_peer_sets(args.peer_set, peers)
        ranges = agg.parse_score_ranges(args.score_range)
        plans = {}
        for task in envs:
            agg.score_range(task, ranges)  # fail now, not after training
            for q in peers:
                over = dict(peer_sets[q], **({"num_envs": num_envs[f"brax_{q}"]} if num_envs[f"brax_{q}"] else {}))
                common.check_peer_run(q, task, steps[f"brax_{q}"], over)
            for a in algos:
                n, s = common.matched_setup(a, task, sets[a], num_envs[a])
                plans[(a, task)] = (n, common.make_config(a, s, args.preset))
                common.check_config_for_env(a, plans[(a, task)][1], n)
    except ValueError as e:
        p.error(str(e))

    from mpo_jax.configs import config_to_dict

    runs: list[dict] = []
    if args.resume and os.path.exists(args.out):
        with open(args.out) as f:
            # a run cut short (SIGTERM: terminated; killed: partial) trains again from the start
            runs = [r for r in json.load(f) if not r.get("terminated") and not r.get("partial")]
    done = {(r["algo"], r["task"], r.get("seed")) for r in runs}
    stale = _resumed_with_another_config(runs, plans, seeds)
    if stale:
        p.error(f"--resume: {args.out} holds runs trained with another config than this command asks for "
                f"({'; '.join(stale[:3])}{'; ...' if len(stale) > 3 else ''}); give the same --set / --preset / "
                "--num-envs, or another --out")
    device = common.device_name()
    # `timeout` (SIGTERM) ends the run in progress at its next safe point: it is recorded with
    # what it reached (terminated: true) and no further run starts; the run in progress is in
    # the JSON after each of its evaluations (partial: true) in case the process dies outright.
    partial = common.partial_writer(args.out, runs, device)
    common.stop_on_sigterm()
    try:
        for seed in seeds:
            for task in envs:
                for a in algos:
                    if (a, task, seed) in done:
                        print(f"[skip] {a} {task} seed={seed}: in {args.out}")
                        continue
                    n, config = plans[(a, task)]
                    r = common.run_ours(a, task, n, steps[a], seed=seed, config=config,
                                        eval_every=max(steps[a] // args.evals, 1), eval_num_envs=args.eval_num_envs,
                                        on_update=partial)
                    r["config"] = config_to_dict(config)
                    common.finish_run(args.out, runs, r, device)
                for q in peers:
                    if (f"brax_{q}", task, seed) in done:
                        print(f"[skip] brax_{q} {task} seed={seed}: in {args.out}")
                        continue
                    over = {"num_evals": args.evals + 1, **peer_sets[q]}
                    if num_envs[f"brax_{q}"]:
                        over["num_envs"] = num_envs[f"brax_{q}"]
                    if q == "ppo":
                        over = common.ppo_epoch_overrides(task, steps["brax_ppo"], args.evals + 1, over)
                    common.finish_run(args.out, runs,
                                      common.run_brax_peer(q, task, steps[f"brax_{q}"], seed=seed, on_update=partial,
                                                           **over), device)
    except common.Terminated:
        print(f"terminated (SIGTERM); the runs so far are in {args.out}", flush=True)
    print(f"runs JSON: {args.out}")
    try:
        aggregate_and_plot([args.out], args.agg_out or os.path.splitext(args.out)[0] + "_aggregate.json",
                           ranges, args.points, args.reps, args.alpha)
    except ValueError as e:  # e.g. stopped before any run had an evaluation
        print(f"no aggregate: {e}", flush=True)
    return runs


def cmd_aggregate(args, p) -> dict:
    common.claim_out(p, args.out, args.overwrite, inputs=args.files)
    try:
        ranges = agg.parse_score_ranges(args.score_range)
        missing = [f for f in args.files if not os.path.exists(agg.split_label(f)[0])]
        if missing:
            raise ValueError(f"no such file(s): {', '.join(missing)}")
        tasks = [t for t in (args.tasks or "").split(",") if t]
        algos = [a for a in (args.algos or "").split(",") if a]
        try:
            at = [float(x) for x in (args.at or "").split(",") if x]
        except ValueError:
            raise ValueError(f"--at takes comma-separated env steps (500000,1000000), got {args.at!r}") from None
        return aggregate_and_plot(args.files, args.out, ranges, args.points, args.reps, args.alpha, tasks, algos,
                                  at)
    except ValueError as e:
        p.error(str(e))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run", help="train and aggregate")
    r.add_argument("--algos", default="mpo", help="ours, comma-separated, or 'none'")
    r.add_argument("--peers", default="sac", help="Brax peers (ppo, sac), comma-separated, or 'none'")
    r.add_argument("--envs", default=",".join(DMC_TASKS))
    r.add_argument("--seeds", default="0,1,2")
    r.add_argument("--steps", default="", help="budget: N for all, or algo=N,... (default: "
                   + ",".join(f"{k}={v}" for k, v in DEFAULT_STEPS.items()) + ")")
    r.add_argument("--num-envs", default="", help="N or algo=N,... (default: the peer-matched batch)")
    r.add_argument("--evals", type=int, default=8, help="evaluations after the one at the start")
    r.add_argument("--eval-num-envs", type=int, default=16, help="episodes per evaluation of ours")
    r.add_argument("--preset", default=None, help="algorithm preset applied before --set (e.g. cpu)")
    r.add_argument("--set", action="append", default=[], help="[algo:]key=value config override of ours")
    r.add_argument("--peer-set", action="append", default=[], help="peer:key=value override of a peer's config")
    r.add_argument("--resume", action="store_true",
                   help="skip (algo, task, seed) already in --out (refused if recorded with another config)")
    common.add_out_argument(r, "learn.json")
    r.add_argument("--agg-out", default=None, help="aggregate JSON (default: <out>_aggregate.json)")
    _add_aggregate_flags(r)
    a = sub.add_parser("aggregate", help="aggregate JSON files of runs or benchmarks/results CSVs")
    a.add_argument("files", nargs="+", help="JSON run files or results CSVs; FILE=LABEL renames its runs' algo")
    a.add_argument("--at", default=None, help="also the IQM at these env steps (comma-separated, e.g. 500000,1000000)")
    a.add_argument("--tasks", default=None, help="only these tasks (comma-separated)")
    a.add_argument("--algos", default=None, help="only these algorithms (comma-separated)")
    common.add_out_argument(a, "learn_aggregate.json")
    _add_aggregate_flags(a)
    args = p.parse_args(argv)
    if args.reps < 1 or args.points < 1 or not 0 < args.alpha < 1:
        p.error("--reps and --points must be >= 1 and --alpha in (0, 1)")
    if args.cmd == "run":
        if args.evals < 1:
            p.error("--evals must be >= 1")
        return cmd_run(args, p)
    return cmd_aggregate(args, p)


if __name__ == "__main__":
    main()
