"""MPO against Brax's SAC (Playground's tuned DMC config) in the same process.

Both run at SAC's update-to-data ratio: 128 envs, 8 SGD steps of 512 samples per
env step. Records return against env steps and wall-clock, and steps/sec.

    python -m benchmarks.learn_vs_sac --envs dmc:CartpoleSwingup,dmc:CheetahRun \
        --steps 400000 --out results/learn.json [--skip-sac] [--set key=value ...]
"""

from __future__ import annotations

import argparse


from benchmarks import common


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--envs", default="dmc:CartpoleSwingup,dmc:CheetahRun")
    p.add_argument("--steps", type=int, default=400_000)
    p.add_argument("--algo", default="mpo")
    p.add_argument("--num-envs", type=int, default=128, help="ours and Brax SAC (default: SAC's tuned 128)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--skip-sac", action="store_true")
    p.add_argument("--max-wall-s", type=float, default=None,
                   help="per run of ours: stop after this many seconds, keeping the curve so far")
    p.add_argument("--peer-max-wall-s", type=float, default=None,
                   help="the same for Brax SAC (default: --max-wall-s)")
    p.add_argument("--set", action="append", default=[])
    common.add_out_argument(p, "learn_sac.json")
    args = p.parse_args(argv)
    common.claim_out(p, args.out, args.overwrite)

    from mpo_jax.configs import config_to_dict

    common.check_steps_and_envs(p, args.steps, args.num_envs)
    try:  # the algorithm, every --set and the peer runs are checked before anything compiles
        config = common.make_config(args.algo, args.set)
        common.check_config_for_env(args.algo, config, args.num_envs)
        for task in args.envs.split(","):
            if not args.skip_sac:
                common.check_peer_run("sac", task, args.steps, {"num_envs": args.num_envs})
    except (ValueError, KeyError) as e:
        common.usage_error(p, e)
    overrides = config_to_dict(config)
    results = []
    device = common.device_name()
    partial = common.partial_writer(args.out, results, device)
    common.stop_on_sigterm()  # `timeout` cuts a run short: what it has is still written
    try:
        for task in args.envs.split(","):
            ours = common.run_ours(args.algo, task, args.num_envs, args.steps, seed=args.seed,
                                   overrides=overrides, eval_every=max(args.steps // 8, 1),
                                   max_wall_s=args.max_wall_s, on_update=partial)
            common.finish_run(args.out, results, ours, device)
            if not args.skip_sac:
                sac = common.run_brax_sac(task, args.steps, seed=args.seed, num_evals=9, num_envs=args.num_envs,
                                          max_wall_s=args.peer_max_wall_s or args.max_wall_s, on_update=partial)
                common.finish_run(args.out, results, sac, device)
    except common.Terminated:
        print("terminated (SIGTERM) between runs; results so far are in " + args.out, flush=True)

    common.print_comparison(results, args.algo, "brax_sac")

if __name__ == "__main__":
    main()
