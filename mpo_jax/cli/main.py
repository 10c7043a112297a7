"""``mpo-jax``: train, resume and evaluate runs; list environments.

Examples::

    mpo-jax train                                   # MPO on brax:inverted_pendulum (MJX), default settings
    mpo-jax train --env builtin:pendulum --steps 200000 --set critic_learning_rate=1e-4
    mpo-jax train --resume runs/mpo-brax_inverted_pendulum-s0-20261214-101500 --steps 2e6
    mpo-jax eval runs/mpo-brax_inverted_pendulum-s0-20261214-101500 --episodes-envs 64
    mpo-jax list-envs
    mpo-jax sweep experiments/mpo_dmc.toml --out runs/sweeps/mpo_dmc
    mpo-jax report runs/sweeps/mpo_dmc runs/mpo-dmc_CheetahRun-s0-20261214-101500 --out reports/mpo_dmc

Exit codes: 0 done (or stopped by --max-wall-s), 2 bad input (reported before anything compiles), 3 a training
metric became NaN/inf, 4 a sweep finished with failed runs, 74 a file could not be
written, 130 stopped by SIGINT (Ctrl-C), 143 stopped by SIGTERM (both with a checkpoint).
"""

from __future__ import annotations

import argparse
import math
import sys
from typing import Sequence

from mpo_jax import compile_cache
from mpo_jax.runs import errors
from mpo_jax.runs.errors import RunWriteError, UsageError
from mpo_jax.runs.progress import quiet_third_party_logs
from mpo_jax.runs.stop_signals import catch_stop_signals

PROG = "mpo-jax"


def _count(text: str) -> int:
    """An int that may be written 1000000, 1_000_000 or 1e6."""
    try:
        return int(text, 10)
    except ValueError:
        pass
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"could not parse {text!r} as an integer") from None
    if not (math.isfinite(value) and value.is_integer()):
        raise argparse.ArgumentTypeError(f"could not parse {text!r} as an integer")
    return int(value)


def _non_negative_count(text: str) -> int:
    value = _count(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"{value} is invalid; allowed: an integer >= 0 (0: no limit)")
    return value


def _wall_seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"could not parse {text!r} as a number of seconds") from None
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"{text!r} is invalid; allowed: seconds >= 0 (0: no limit)")
    return value


def _video_size(text: str) -> tuple[int, int]:
    w, x, h = text.lower().partition("x")
    try:
        if not x:
            raise ValueError
        return int(w), int(h)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is invalid; allowed: WIDTHxHEIGHT in pixels, e.g. 320x240") from None


def _video_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--video-episodes", type=_count, metavar="K",
                   help="episodes per video, one after another (default 1; at most the eval envs)")
    p.add_argument("--video-size", type=_video_size, metavar="WxH", help="frame size in pixels (default 256x256)")


def _video_options(args: argparse.Namespace) -> dict:
    size = args.video_size or (None, None)
    return {"episodes": args.video_episodes, "width": size[0], "height": size[1]}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="KL-regularised policy optimisation (MPO, V-MPO, ...) trained on the accelerator.",
        epilog="Exit codes: 0 done (or stopped by --max-wall-s), 2 bad input, 3 NaN in training, 4 sweep with failed runs, 74 a file could not "
        "be written, 130 stopped by SIGINT, 143 stopped by SIGTERM (a checkpoint is saved where it stopped).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    t = sub.add_parser(
        "train",
        help="train a new run, or continue one with --resume",
        description="Train an agent. With no arguments: MPO on brax:inverted_pendulum (the "
        "algorithm's default run settings; each algorithm names its own default task), into runs/<algo>-<env>-s<seed>-<timestamp>.",
    )
    t.add_argument("--algo", help="algorithm name (default: mpo)")
    t.add_argument("--env", help="task, e.g. dmc:CartpoleBalance, brax:ant, builtin:pendulum (see list-envs)")
    t.add_argument("--steps", type=_count, metavar="N", help="total environment steps of the run (e.g. 1e6)")
    t.add_argument("--seed", type=_count, metavar="S", help="random seed")
    t.add_argument("--num-envs", type=_count, metavar="E", help="parallel training environments")
    t.add_argument("--devices", type=_count, metavar="N",
                   help="data-parallel devices (mpo, vmpo); 0 = all (default); num_envs must be a multiple")
    t.add_argument("--coordinator", metavar="HOST:PORT",
                   help="multi-host: address of process 0 for jax.distributed.initialize "
                   "(or MPO_JAX_COORDINATOR_ADDRESS)")
    t.add_argument("--num-processes", type=_count, metavar="P",
                   help="multi-host: number of processes (or MPO_JAX_NUM_PROCESSES)")
    t.add_argument("--process-id", type=_count, metavar="I",
                   help="multi-host: this process's id, 0 .. P-1 (or MPO_JAX_PROCESS_ID)")
    t.add_argument("--out", metavar="DIR", help="run directory (must be new or empty)")
    t.add_argument(
        "--set", dest="overrides", action="extend", nargs="+", default=[], metavar="KEY=VALUE",
        help="override a run or algorithm config field (repeatable); run.KEY / algo.KEY disambiguate",
    )
    t.add_argument("--preset", default=None, metavar="NAME",
                   help="bundle of defaults: auto (the default: cpu without an accelerator, else gpu), cpu, gpu, "
                   "none; --set values override it")
    t.add_argument("--resume", metavar="RUN_DIR", help="continue this run from its latest checkpoint")
    t.add_argument("--max-wall-s", type=_wall_seconds, metavar="SECONDS",
                   help="stop after the first chunk that ends this many seconds after the start of training "
                   "(init and compilation included; at least two chunks are trained), with a last evaluation "
                   "and a checkpoint; --resume continues the run (0: no limit, the default)")
    t.add_argument("--logger", metavar="LIST",
                   help="where log points go besides metrics.jsonl (always written): a comma-separated list of "
                   "jsonl, tensorboard, wandb (default: jsonl,tensorboard; on --resume: the run's own). wandb: pip "
                   "install 'mpo_jax[wandb]'; WANDB_PROJECT, WANDB_ENTITY, WANDB_MODE=offline apply")
    t.add_argument("--video-every-env-steps", type=_non_negative_count, metavar="N",
                   help="a video of evaluation episodes at every N env steps and at the end, into RUN/videos/ "
                   "(GIF), TensorBoard and W&B (0: none; a resume keeps the run's setting)")
    _video_flags(t)
    t.add_argument("--no-progress", action="store_true",
                   help="no progress bar; print a line per log point (as when stdout is not a terminal): "
                   "env steps, steps/s, ETA, the last evaluation, losses")

    e = sub.add_parser("eval", help="evaluate the deterministic policy of a run's latest checkpoint")
    e.add_argument("run_dir", metavar="RUN_DIR")
    e.add_argument("--episodes-envs", type=_count, metavar="K",
                   help="parallel eval environments, one episode each (default: the run's eval_num_envs)")
    e.add_argument("--step", type=_count, metavar="N", help="checkpoint env step (default: latest)")
    e.add_argument("--json", action="store_true", help="print the result as one JSON object")
    e.add_argument("--video", nargs="?", const="", default=None, metavar="PATH",
                   help="also render the first evaluation episodes into a video: PATH.gif or PATH.mp4 (MP4: pip "
                   "install 'mpo_jax[video]'); default RUN/videos/eval-<env_steps>.gif")
    _video_flags(e)

    c = sub.add_parser("control", help="trajectory optimisation: iLQR, LQR with fitted local models (LQR-FLM), "
                       "guided policy search (GPS: a neural policy trained from LQR-FLM's local controllers), "
                       "DAgger or PLATO (a neural policy imitating iLQR experts), iLQR-MPC or MPPI, iLQR-MPC on a "
                       "learned dynamics model (mbmpc), model-based RL with MPPI on a learned model of an env "
                       "task (mbrl)")
    c.add_argument("--method", default="ilqr", help="ilqr, lqr-flm, gps, dagger, plato, mpc, mppi, mbmpc or mbrl")
    c.add_argument("--env", default="builtin:pendulum",
                   help="builtin:pendulum, builtin:cartpole_swingup, builtin:point_mass, "
                        "mjx:pendulum or mjx:cartpole_swingup (MuJoCo MJX dynamics); mbrl: any continuous-action "
                        "task of list-envs (e.g. dmc:CartpoleSwingup)")
    c.add_argument("--iterations", type=_count, default=50, metavar="N", help="iterations; mbrl: rounds")
    c.add_argument("--horizon", type=_count, default=None, metavar="T",
                   help="the problem's horizon (default 100; not for mbrl, whose episodes are the task's own)")
    c.add_argument("--action-repeat", type=_count, default=None, metavar="R",
                   help="mbrl: env steps each planned action is held for (default 8)")
    c.add_argument("--seed", type=_count, default=0, metavar="S")
    # None = not given: a method's options are refused with another method rather than ignored.
    c.add_argument("--epsilon", type=float, default=None,
                   help="lqr-flm, gps: KL bound per iteration and local controller (default 1.0)")
    c.add_argument("--samples", type=_count, default=None, metavar="N",
                   help="lqr-flm, gps, dagger, plato: rollouts per iteration (per condition but for lqr-flm); "
                        "mppi, mbrl: sampled plans per update; mbmpc: random rollouts before the first model fit "
                        "(default: the method's config, lqr-flm 8, gps 5, dagger/plato 4, mppi 128, mbmpc 16, "
                        "mbrl 256)")
    c.add_argument("--fixed-epsilon", action="store_true", default=None, help="lqr-flm: do not adapt the KL bound")
    c.add_argument("--conditions", type=_count, default=None, metavar="M",
                   help="gps, dagger, plato: initial states the policy is trained from (default 4); mpc, mppi: "
                        "starts controlled as one vmapped batch (default 1); mbmpc: closed-loop starts per round "
                        "(default 4); mbrl: episodes side by side per round (default 4)")
    c.add_argument("--expert", default=None, choices=("ilqr", "mpc"),
                   help="dagger: the expert labelling the visited states: ilqr (one iLQR controller per "
                        "condition, the default) or mpc (receding-horizon iLQR re-planning from every state)")
    c.add_argument("--plan-horizon", type=_count, default=None, metavar="H",
                   help="dagger --expert mpc: the MPC expert's planning horizon (default: --horizon); mbrl: "
                        "MPPI's horizon in planning steps of --action-repeat env steps (default 15)")
    c.add_argument("--distill", type=_count, default=None, metavar="N",
                   help="mbrl: after the rounds, N DAgger iterations distilling the planner (on the last round's "
                        "model) into a policy network that acts alone (default 0: none)")
    c.add_argument("--plan-iterations", type=_count, default=None, metavar="N",
                   help="dagger --expert mpc: iLQR iterations per control step (default 2)")
    c.add_argument("--plan-restarts", type=_count, default=None, metavar="R",
                   help="mpc, dagger --expert mpc: cold iLQR plans (10 iterations each, from fixed small random "
                        "controls) per control step besides the warm-started one; the cheapest plan is applied "
                        "(default 0)")
    c.add_argument("--cold-plans", action="store_true", default=None,
                   help="dagger --expert mpc: plan every step afresh instead of from the shifted plan")
    c.add_argument("--policy-start", action="store_true", default=None,
                   help="dagger --expert mpc: from iteration 1 on, warm-start each step from the cheaper of the "
                        "expert's shifted plan and the learner's own plan from the state")
    c.add_argument("--compare-plans", action="store_true", default=None,
                   help="dagger --expert mpc --policy-start: plan from both warm starts and label with the plan "
                        "that costs less after the step's iLQR iterations (twice the planning)")
    c.add_argument("--keep", default=None, choices=("last", "best"),
                   help="dagger: the policy the summary reports: the last iteration's (default) or the one whose "
                        "worst cost ratio to the expert over the conditions and 8 validation starts is lowest")
    c.add_argument("--angle-inputs", action="store_true", default=None,
                   help="dagger, plato: the learner sees (sin, cos) of the task's angles")
    c.add_argument("--observe", default=None, metavar="WHAT",
                   help="dagger --expert mpc: what the learner sees of the state: state (the default) or "
                        "positions (the task's position coordinates, no velocities); the expert plans on the state")
    c.add_argument("--stack", type=_count, default=None, metavar="K",
                   help="dagger --expert mpc: observation frames stacked into the learner's input, the latest "
                        "last (default 1; after a reset the first frame fills the stack)")
    c.add_argument("--obs-noise", type=float, default=None, metavar="STD",
                   help="dagger --expert mpc: std of Gaussian noise on every value the learner observes (default 0)")
    c.add_argument("--frame-rates", action="store_true", default=None,
                   help="dagger --stack K (K >= 2): the learner's features are the latest frame and the differences "
                        "of consecutive frames over the control interval (finite-difference velocities)")
    c.add_argument("--hidden", type=lambda v: tuple(int(h) for h in v.split(",") if h), default=None,
                   metavar="H1,H2", help="dagger, plato: the learner's hidden layers (default 32,32; '' linear)")
    c.add_argument("--sgd-steps", type=_count, default=None, metavar="N",
                   help="dagger, plato: Adam steps per iteration (default 300)")
    c.add_argument("--beta-decay", type=float, default=None,
                   help="dagger: the expert's probability in iteration k is beta_decay^k (default 0.5)")
    c.add_argument("--start-std", type=float, default=None,
                   help="dagger, plato: std of each rollout's start around its condition (default 0.05)")
    c.add_argument("--out", metavar="DIR", help="run directory (must be new or empty)")
    w = sub.add_parser("sweep", help="train every run of a sweep file (grid / random axes, tasks, seeds)",
                       description="Train a sweep: vmapped batches where configs differ only in seed and float "
                       "hyper-parameters, one run directory per run, summary table and plots. Starting the same "
                       "sweep again skips finished runs.")
    w.add_argument("file", metavar="FILE", help="sweep file (.toml, .yaml)")
    w.add_argument("--out", metavar="DIR", help="sweep directory (default: runs/sweeps/<sweep name>)")
    w.add_argument("--no-vmap", action="store_true", help="train every run on its own, one after another")
    w.add_argument("--max-batch", type=_non_negative_count, metavar="K",
                   help="at most K agents per vmapped program (0: no limit)")
    w.add_argument("--retry-failed", action="store_true", help="train failed runs again instead of skipping them")
    w.add_argument("--dry-run", action="store_true", help="list the runs and batches, train nothing")
    w.add_argument("--launcher", default="local", choices=("local", "ray"),
                   help="local: this process; ray: one Ray trial per batch and accelerator")
    w.add_argument("--address", metavar="ADDR",
                   help="Ray cluster address (auto, ray://head:10001); default: start a local Ray instance")
    w.add_argument("--gpus-per-trial", type=float, metavar="G",
                   help="GPUs each Ray trial reserves (default: 1 when the cluster has GPUs)")
    r = sub.add_parser("report", help="an HTML page comparing runs and sweeps (curves, IQM with CIs, returns, configs)",
                       description="Write a self-contained HTML page (and PNGs) comparing runs: learning curves "
                       "against env steps and wall clock, the IQM of normalised scores across seeds and tasks "
                       "with stratified bootstrap CIs, final and best returns, and the config differences.")
    r.add_argument("inputs", nargs="+", metavar="RUN_OR_SWEEP", help="run directories and sweep directories")
    r.add_argument("--out", required=True, metavar="DIR",
                   help="report directory (new, empty, or an earlier report's: its report files are replaced)")
    r.add_argument("--score-range", action="append", default=[], metavar="TASK=MIN:MAX",
                   help="return range a task (or a prefix: dmc=0:1000) is normalised with (repeatable); "
                   "default: dmc 0:1000, other tasks the lowest and highest return in the report")
    r.add_argument("--title", help="page title (default: the groups compared)")
    r.add_argument("--reps", type=_count, default=2000, metavar="N", help="bootstrap replicates (default 2000)")
    r.add_argument("--points", type=_count, default=20, metavar="N",
                   help="env-step grid points of the IQM curve (default 20)")
    for p in (t, e, c, w):
        p.add_argument("--no-compile-cache", action="store_true",
                       help="do not use JAX's persistent compilation cache (on by default: a second run of "
                       "the same shapes loads its compiled programs from disk; see mpo_jax.compile_cache)")
    sub.add_parser("list-envs", help="list the available environments")
    sub.add_parser("list-algos", help="list the available algorithms")
    return parser


def _initialize_distributed(args: argparse.Namespace) -> None:
    """``jax.distributed.initialize`` for a multi-host run, before anything uses a device."""
    from mpo_jax import parallel

    try:
        parallel.initialize_distributed(args.coordinator, args.num_processes, args.process_id)
    except ValueError as e:
        raise UsageError(str(e)) from None


def _train(args: argparse.Namespace) -> int:
    from mpo_jax.runs import loop, prepare
    from mpo_jax.runs.progress import make_progress

    _initialize_distributed(args)
    video = {"every_env_steps": args.video_every_env_steps, **_video_options(args)}
    if args.resume or any(v is not None for v in video.values()):
        from mpo_jax.runs.video import choose_gl_backend

        choose_gl_backend()  # before mujoco is imported (by a brax: or dmc: env)
    if args.resume:
        conflicting = [flag for flag, value in (
            ("--algo", args.algo), ("--env", args.env), ("--seed", args.seed),
            ("--num-envs", args.num_envs), ("--out", args.out), ("--set", args.overrides or None),
            ("--preset", args.preset),
        ) if value is not None]
        if conflicting:
            raise UsageError(
                f"{conflicting[0]} cannot be combined with --resume: a resumed run keeps its saved "
                "config (only --steps and --devices may change)"
            )
        prepared = prepare.prepare_resume(args.resume, steps=args.steps, devices=args.devices, loggers=args.logger,
                                         video=video)
    else:
        prepared = prepare.prepare_new_run(
            algo=args.algo, env=args.env, steps=args.steps, seed=args.seed,
            num_envs=args.num_envs, out=args.out, overrides=args.overrides, preset=args.preset or "auto",
            devices=args.devices, loggers=args.logger, video=video,
        )
    result = loop.train(prepared, progress=make_progress(enabled=not args.no_progress), max_wall_s=args.max_wall_s or None)
    if result.exit_code != errors.EXIT_OK:
        print(f"{PROG}: {result.message}", file=sys.stderr)
    return result.exit_code


def _eval(args: argparse.Namespace) -> int:
    from mpo_jax.runs import evaluate

    from mpo_jax.runs.metrics import first_non_finite

    video = None
    if args.video is not None:
        from mpo_jax.runs.video import choose_gl_backend

        choose_gl_backend()  # before mujoco is imported (by a brax: or dmc: env)
        video = {"path": args.video or None, **_video_options(args)}
    elif args.video_episodes is not None or args.video_size is not None:
        raise UsageError("--video-episodes and --video-size go with --video")
    result = evaluate.evaluate_run(args.run_dir, num_envs=args.episodes_envs, step=args.step, video=video)
    if "note" in result:
        print(f"{PROG}: {result['note']}", file=sys.stderr)
    print(evaluate.format_eval_json(result) if args.json else evaluate.format_eval(result))
    bad = first_non_finite({k: v for k, v in result.items() if k.startswith("eval/")})
    if bad is not None:
        kind = "NaN" if bad[1] != bad[1] else "Inf"
        print(f"{PROG}: {kind} in '{bad[0]}' evaluating {result['checkpoint']}: that checkpoint's policy is not "
              "finite", file=sys.stderr)
        return errors.EXIT_NAN
    return errors.EXIT_OK


def _sweep(args: argparse.Namespace) -> int:
    import dataclasses

    from mpo_jax.sweep import expand, load_sweep, run_sweep
    from mpo_jax.sweep.runner import (check_launcher, check_sweep_out, plan_units, prepare_spec, run_dir_of,
                                      validation_dir)

    sweep = load_sweep(args.file)
    if args.max_batch is not None:
        sweep = dataclasses.replace(sweep, max_batch=args.max_batch)
    out = args.out or f"runs/sweeps/{sweep.name}"
    if args.launcher != "ray" and (args.address or args.gpus_per_trial is not None):
        raise UsageError("--address and --gpus-per-trial need --launcher ray")
    check_launcher(sweep, args.launcher)
    if args.dry_run:
        from pathlib import Path

        runs = expand(sweep)
        check_sweep_out(sweep, Path(out))  # each run is validated below
        prepared = [(r, prepare_spec(r, validation_dir(run_dir_of(Path(out), r)))) for r in runs]
        units = plan_units(prepared, sweep.vmap and not args.no_vmap, sweep.max_batch)
        print(f"{len(runs)} run{'s' * (len(runs) != 1)} in {len(units)} program{'s' * (len(units) != 1)} -> {out}")
        for i, unit in enumerate(units):
            print(f"program {i}: {len(unit)} run(s)")
            for spec, _ in unit:
                print(f"  {run_dir_of(Path(out), spec)}  {' '.join(spec.overrides[-len(spec.hparams):]) if spec.hparams else ''}")
        return errors.EXIT_OK
    result = run_sweep(sweep, out, vmap=False if args.no_vmap else None, launcher=args.launcher,
                       address=args.address, retry_failed=args.retry_failed, gpus_per_trial=args.gpus_per_trial)
    if result.stopped_by is not None:
        from mpo_jax.runs.stop_signals import exit_code, signal_name

        left = [r["run"] for r in result.rows if r["status"] not in ("completed", "nan", "error", "invalid")]
        print(f"{PROG}: sweep stopped by {signal_name(result.stopped_by)}: {len(left)} run(s) not finished (each "
              f"continues from its latest checkpoint); continue with: {PROG} sweep {args.file} --out {out}",
              file=sys.stderr)
        return exit_code(result.stopped_by)
    failed = [r for r in result.rows if r["status"] != "completed"]
    for r in failed:
        print(f"{PROG}: {r['run']}: {r['status']}: {r['message']}", file=sys.stderr)
    return errors.EXIT_OK if not failed else errors.EXIT_SWEEP_FAILED


def _report(args: argparse.Namespace) -> int:
    from mpo_jax.report import write_report
    from mpo_jax.report.stats import parse_score_ranges

    try:
        ranges = parse_score_ranges(args.score_range)
    except ValueError as e:
        raise UsageError(str(e)) from None
    result = write_report(args.inputs, args.out, ranges, title=args.title, reps=args.reps, num_points=args.points)
    for warning in result["warnings"]:
        print(f"{PROG}: note: {warning}", file=sys.stderr)
    print(f"report of {result['runs']} run{'s' * (result['runs'] != 1)} in {result['groups']} "
          f"group{'s' * (result['groups'] != 1)}: {result['files']['html']}")
    return errors.EXIT_OK


def _list_envs() -> int:
    try:
        from mpo_jax.envs.registry import print_env_list
    except ImportError as e:
        raise UsageError(f"the environment registry could not be imported: {e}") from None
    print_env_list()
    return errors.EXIT_OK


def _list_algos() -> int:
    from mpo_jax.agents import registry

    available = registry.available_algorithms()
    for name in available:
        print(name)
    planned = [n for n in registry.KNOWN_ALGORITHMS if n not in available]
    if planned:
        print(f"(planned: {', '.join(planned)})")
    return errors.EXIT_OK


def _ignore_sigxfsz() -> None:
    """A write past the file-size limit (``ulimit -f``) then fails with ``OSError(EFBIG)``,
    which is reported, instead of killing the process (SIGXFSZ's default action). CPython
    ignores it already; this keeps it so whatever the embedding process did."""
    import signal

    if hasattr(signal, "SIGXFSZ"):
        try:
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        except ValueError:  # not the main thread
            pass


def main(argv: Sequence[str] | None = None) -> int:
    """Runs the CLI on ``argv`` (default ``sys.argv[1:]``) and returns the exit code.

    Bad input is reported on stderr as one line, ``mpo-jax: error: ...``, with exit code 2.
    ``train`` and ``sweep`` turn SIGTERM and SIGINT into a stop at the end of the current
    chunk, with a checkpoint (:mod:`mpo_jax.runs.stop_signals`).
    """
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # --help, or argparse's own usage errors (code 2)
        return int(e.code or 0) if not isinstance(e.code, str) else errors.EXIT_USAGE
    if args.command is None:
        parser.print_help()
        return errors.EXIT_OK
    quiet_third_party_logs()
    _ignore_sigxfsz()
    if args.command in ("train", "eval", "control", "sweep"):
        compile_cache.enable(disabled=args.no_compile_cache)
    try:
        if args.command == "train":
            with catch_stop_signals():
                return _train(args)
        if args.command == "eval":
            return _eval(args)
        if args.command == "control":
            from mpo_jax.cli.control import METHODS, ControlRunConfig, run_control

            # (flag, ControlRunConfig field, value, methods that take it); --fixed-epsilon is None or True.
            # An option given to a method that does not take it is refused by name (an unknown method is
            # left to ControlRunConfig, which lists the methods).
            options = [("--epsilon", "epsilon", args.epsilon, ("lqr-flm", "gps")),
                       ("--samples", "num_samples", args.samples,
                        ("lqr-flm", "gps", "dagger", "plato", "mppi", "mbmpc", "mbrl")),
                       ("--fixed-epsilon", "adapt_epsilon", None if args.fixed_epsilon is None else False,
                        ("lqr-flm",)),
                       ("--conditions", "conditions", args.conditions,
                        ("gps", "dagger", "plato", "mpc", "mppi", "mbmpc", "mbrl")),
                       ("--horizon", "horizon", args.horizon, tuple(m for m in METHODS if m != "mbrl")),
                       ("--action-repeat", "action_repeat", args.action_repeat, ("mbrl",)),
                       ("--distill", "distill", args.distill, ("mbrl",)),
                       ("--expert", "expert", args.expert, ("dagger",)),
                       ("--plan-horizon", "plan_horizon", args.plan_horizon, ("dagger", "mbrl")),
                       ("--plan-iterations", "plan_iterations", args.plan_iterations, ("dagger",)),
                       ("--plan-restarts", "plan_restarts", args.plan_restarts, ("dagger", "mpc")),
                       ("--cold-plans", "warm_start", None if args.cold_plans is None else False, ("dagger",)),
                       ("--policy-start", "policy_start", args.policy_start, ("dagger",)),
                       ("--compare-plans", "compare_plans", args.compare_plans, ("dagger",)),
                       ("--keep", "keep", args.keep, ("dagger", "plato")),
                       ("--angle-inputs", "angle_inputs", args.angle_inputs, ("dagger", "plato")),
                       ("--observe", "observe", args.observe, ("dagger",)),
                       ("--stack", "stack", args.stack, ("dagger",)),
                       ("--obs-noise", "obs_noise", args.obs_noise, ("dagger",)),
                       ("--frame-rates", "frame_rates", args.frame_rates, ("dagger",)),
                       ("--hidden", "hidden_sizes", args.hidden, ("dagger", "plato")),
                       ("--sgd-steps", "sgd_steps", args.sgd_steps, ("dagger", "plato")),
                       ("--beta-decay", "beta_decay", args.beta_decay, ("dagger",)),
                       ("--start-std", "initial_state_std", args.start_std, ("dagger", "plato"))]
            given = [option for option in options if option[2] is not None]
            refused = [option for option in given if args.method in METHODS and args.method not in option[3]]
            if refused:
                flags = ", ".join(f"{flag} ({'/'.join(methods)} only)" for flag, _, _, methods in refused)
                raise UsageError(f"{flags}: not an option of --method {args.method}")
            config = ControlRunConfig(method=args.method, env=args.env, iterations=args.iterations, seed=args.seed,
                                      **{field: value for _, field, value, _ in given})
            return run_control(config, out=args.out)
        if args.command == "sweep":
            with catch_stop_signals(what="the current chunk of each run"):
                return _sweep(args)
        if args.command == "report":
            return _report(args)
        if args.command == "list-envs":
            return _list_envs()
        if args.command == "list-algos":
            return _list_algos()
    except UsageError as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return errors.EXIT_USAGE
    except RunWriteError as e:  # a write outside a training loop (a sweep's tables), which reports its own
        print(f"{PROG}: error: {e}: {e.hint()}", file=sys.stderr)
        return errors.EXIT_IO
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return errors.EXIT_INTERRUPTED
    parser.error(f"unknown command {args.command!r}")  # unreachable: argparse checks choices
    return errors.EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
