"""On-policy algorithms (V-MPO, TRPO) against Brax's PPO (Playground's tuned DMC config), one process.

Ours runs at PPO's batch shape: the same ``num_envs`` and ``unroll_length`` as the
tuned config (2048 envs, unroll 30 for the DMC tasks) unless overridden. Several
algorithms share one PPO run per task; ``--ceiling`` adds the raw vmapped env rate
(random actions) at the same ``num_envs``, so one call gives the benchmark table's
ceiling, ours and peer columns.

    python -m benchmarks.learn_vs_ppo --algo vmpo,trpo --envs dmc:CartpoleSwingup,dmc:CheetahRun \\
        --steps 20000000 --out results/vmpo_vs_ppo.json [--ceiling] [--skip-peer] \\
        [--max-wall-s 90 --peer-max-wall-s 200] [--set [algo:]key=value ...]
"""

from __future__ import annotations

import argparse

from benchmarks import common


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--envs", default="dmc:CartpoleSwingup,dmc:CheetahRun,dmc:WalkerWalk")
    p.add_argument("--steps", type=int, default=20_000_000)
    p.add_argument("--algo", default="vmpo", help="comma-separated on-policy algorithms (vmpo, trpo, npg)")
    p.add_argument("--num-envs", type=int, default=None,
                   help="ours and Brax PPO (default: the PPO config's num_envs)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--skip-peer", action="store_true")
    p.add_argument("--ceiling", action="store_true", help="also measure the raw env step rate at num_envs")
    p.add_argument("--max-wall-s", type=float, default=None,
                   help="per run of ours: stop after this many seconds, keeping the curve so far")
    p.add_argument("--peer-max-wall-s", type=float, default=None,
                   help="the same for Brax PPO, whose first epoch includes its 1.5-3 min compile "
                        "(default: --max-wall-s)")
    p.add_argument("--set", action="append", default=[], help="[algo:]key=value")
    common.add_out_argument(p, "learn_ppo.json")
    args = p.parse_args(argv)
    common.claim_out(p, args.out, args.overwrite)

    from mpo_jax.configs import config_to_dict

    algos = [a for a in args.algo.split(",") if a]
    off = [a for a in algos if common.off_policy(a)]
    if off:
        raise SystemExit(f"--algo {','.join(off)}: off-policy; learn_vs_ppo compares on-policy algorithms "
                         "(vmpo, trpo, npg); use benchmarks.learn_vs_sac for mpo")
    common.check_steps_and_envs(p, args.steps, args.num_envs)
    peer_envs = {} if args.num_envs is None else {"num_envs": args.num_envs}  # PPO at the same num_envs as ours
    plans = {}  # (algo, task) -> (num_envs, config): every --set, algorithm and peer run checked before any compile
    try:
        per_algo = common.split_sets(args.set, algos)
        for task in args.envs.split(","):
            for a in algos:
                n, sets = common.matched_setup(a, task, per_algo[a], args.num_envs)
                plans[(a, task)] = (n, common.make_config(a, sets))
                common.check_config_for_env(a, plans[(a, task)][1], n)
            if not args.skip_peer:
                common.check_peer_run("ppo", task, args.steps, peer_envs)
    except (ValueError, KeyError) as e:
        common.usage_error(p, e)
    results = []
    device = common.device_name()
    partial = common.partial_writer(args.out, results, device)
    common.stop_on_sigterm()  # `timeout` cuts a run short: what it has is still written
    try:
        for task in args.envs.split(","):
            if args.ceiling:
                num_envs, _ = common.matched_setup(algos[0], task, [], args.num_envs)
                ceiling = common.raw_env_rate(task, num_envs, seed=args.seed)
                results.append({"algo": "ceiling", "device": device, **ceiling})
                print(f"[ceiling {task}] {ceiling['raw_sps']:,.0f} env steps/s at {num_envs} envs", flush=True)
                common.write_json(args.out, results)
            for a in algos:
                num_envs, config = plans[(a, task)]
                ours = common.run_ours(a, task, num_envs, args.steps, seed=args.seed,
                                       overrides=config_to_dict(config), eval_every=max(args.steps // 8, 1),
                                       max_wall_s=args.max_wall_s, on_update=partial)
                common.finish_run(args.out, results, ours, device)
            if not args.skip_peer:
                peer = common.run_brax_ppo(task, args.steps, seed=args.seed,
                                          max_wall_s=args.peer_max_wall_s or args.max_wall_s, on_update=partial,
                                          **common.ppo_epoch_overrides(task, args.steps, 9, peer_envs))
                common.finish_run(args.out, results, peer, device)
    except common.Terminated:
        print("terminated (SIGTERM) between runs; results so far are in " + args.out, flush=True)

    runs = [r for r in results if r["algo"] != "ceiling"]
    for a in algos:
        common.print_comparison([r for r in runs if r["algo"] in (a, "brax_ppo")], a, "brax_ppo")
    for c in (r for r in results if r["algo"] == "ceiling"):
        print(f"ceiling {c['task']}: {c['raw_sps']:,.0f} env steps/s at {c['num_envs']} envs")


if __name__ == "__main__":
    main()
