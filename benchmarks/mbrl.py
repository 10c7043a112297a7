"""Model-based RL (learned observation-and-reward ensemble + MPPI, :mod:`mpo_jax.control.model_based_rl`)
on an env task: return against env steps, one CSV row per round and seed.

    python -m benchmarks.mbrl --env dmc:CartpoleSwingup --seeds 0,1 --rounds 15 \\
        --out benchmarks/results/cartpoleswingup_mbrl.csv

Each round runs ``--num-envs`` episodes side by side; the first ``--random-rounds`` act at
random, every later one plans with MPPI on a model refitted to all transitions so far. A
round's row holds the mean return of its episodes (the task's reward over each whole episode),
the env steps so far and the seconds since the seed's run started (compilation included). Rows
are written as each round ends (``--out`` rewritten), so a run cut short keeps what it
reached. ``algo`` is ``mbrl``.

``--distill N`` then runs N DAgger iterations with the planner (on the last round's model) as the expert
(:func:`mpo_jax.control.model_based_rl.distill`): a policy network fitted to the planner's actions acts, the
planner labels the states it visits. Those rows have ``algo`` ``mbrl_policy`` and count the policy's episodes
after the rounds' env steps. ``--distill-episodes`` and ``--distill-window`` take comma-separated variants
(episodes per iteration, newest labels fitted), ``--distill-cold-labels`` 0 and/or 1 (labels from cold
plans), ``--distill-warm-start`` 0 and/or 1 (each fit from the last policy); with more than one variant
each distils from the same rounds and its rows have ``algo`` ``mbrl_policy_e<episodes>_w<window>``
(``_cold`` appended for cold labels, ``_warm`` for warm-started fits).
"""

from __future__ import annotations

import argparse
import csv
import subprocess
import sys
from pathlib import Path

from benchmarks.results_csv import COLUMNS


def _card() -> str:
    import jax

    kind = jax.devices()[0].device_kind
    for name in ("H100", "H200", "A100"):
        if name in kind:
            return name
    return "CPU" if jax.devices()[0].platform == "cpu" else kind


def _commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _ints(text: str, flag: str) -> tuple[int, ...]:
    try:
        values = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise SystemExit(f"mbrl: {flag} takes comma-separated integers, got {text!r}")
    if not values:
        raise SystemExit(f"mbrl: {flag} is empty")
    return values


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.mbrl", description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="dmc:CartpoleSwingup")
    p.add_argument("--seeds", default="0")
    p.add_argument("--rounds", type=int, default=15)
    p.add_argument("--random-rounds", type=int, default=1)
    p.add_argument("--num-envs", type=int, default=4)
    p.add_argument("--action-repeat", type=int, default=8)
    p.add_argument("--horizon", type=int, default=15, help="planning steps (of --action-repeat env steps each)")
    p.add_argument("--samples", type=int, default=256, help="MPPI samples per update")
    p.add_argument("--temperature", type=float, default=0.5)
    p.add_argument("--noise-std", type=float, default=0.5)
    p.add_argument("--iterations", type=int, default=2, help="MPPI updates per planning step")
    p.add_argument("--ensemble", type=int, default=3)
    p.add_argument("--hidden", default="128,128")
    p.add_argument("--epochs", type=int, default=40)
    p.add_argument("--min-sgd-steps", type=int, default=2000, help="floor on each fit's minibatch steps")
    p.add_argument("--disagreement-penalty", type=float, default=0.0,
                   help="reward units off a planned step per unit of the ensemble's disagreement")
    p.add_argument("--distill", type=int, default=0, metavar="N",
                   help="DAgger iterations distilling the planner into a policy after the rounds (default 0)")
    p.add_argument("--distill-rounds", type=int, default=2,
                   help="planned rounds whose (state, planner action) pairs start the distillation")
    p.add_argument("--distill-episodes", default="0",
                   help="the policy's episodes per DAgger iteration, comma-separated variants (0: --num-envs)")
    p.add_argument("--distill-window", default="0",
                   help="fit on the newest N labels, comma-separated variants (0: all labels)")
    p.add_argument("--distill-cold-labels", default="1",
                   help="1 (default, as DistillConfig): the planner labels the policy's states from cold starts; 0: "
                        "from its warm-started shadow plan; comma-separated variants, e.g. 0,1")
    p.add_argument("--distill-warm-start", default="0",
                   help="1: each policy fit starts from the previous iteration's policy; 0 (default, as "
                        "DistillConfig): from a fresh one; comma-separated variants, e.g. 0,1")
    p.add_argument("--distill-sgd-steps", type=int, default=None,
                   help="Adam steps of each policy fit (default: DistillConfig's)")
    p.add_argument("--distill-hidden", default=None,
                   help="the policy's hidden layer sizes, comma-separated (default: DistillConfig's 64,64)")
    p.add_argument("--card", default=None, help="the card column (default: from the JAX device)")
    p.add_argument("--commit", default=None, help="the commit column (default: git rev-parse --short HEAD)")
    p.add_argument("--out", default=None, help="CSV file of the rows (rewritten after every round)")
    args = p.parse_args(argv)

    from mpo_jax.control import dynamics_model as dm
    from mpo_jax.control import model_based_rl as mbrl
    from mpo_jax.control import mpc

    seeds = _ints(args.seeds, "--seeds")
    try:
        config = mbrl.ModelBasedRLConfig(
            rounds=args.rounds, random_rounds=args.random_rounds, num_envs=args.num_envs,
            action_repeat=args.action_repeat,
            planner=mpc.MPPIConfig(horizon=args.horizon, num_samples=args.samples, temperature=args.temperature,
                                   noise_std=args.noise_std, iterations=args.iterations),
            model=dm.ModelConfig(ensemble_size=args.ensemble, hidden_sizes=_ints(args.hidden, "--hidden"),
                                 epochs=args.epochs),
            min_sgd_steps=args.min_sgd_steps, disagreement_penalty=args.disagreement_penalty)
    except ValueError as e:
        raise SystemExit(f"mbrl: {e}")
    variants = []  # (algo column, DistillConfig): one per (episodes, window, cold labels, warm start) variant
    if args.distill:
        colds = _ints(args.distill_cold_labels, "--distill-cold-labels")
        warms = _ints(args.distill_warm_start, "--distill-warm-start")
        if any(c not in (0, 1) for c in colds + warms):
            raise SystemExit(f"mbrl: --distill-cold-labels and --distill-warm-start take 0 and/or 1, got "
                             f"{args.distill_cold_labels!r}, {args.distill_warm_start!r}")
        pairs = [(e, w, c, ws) for e in _ints(args.distill_episodes, "--distill-episodes")
                 for w in _ints(args.distill_window, "--distill-window") for c in colds for ws in warms]
        try:
            for e, w, c, ws in pairs:
                name = "mbrl_policy" if len(pairs) == 1 else (f"mbrl_policy_e{e}_w{w}" + ("_cold" if c else "")
                                                              + ("_warm" if ws else ""))
                fit = {} if args.distill_sgd_steps is None else {"sgd_steps": args.distill_sgd_steps}
                if args.distill_hidden is not None:
                    fit["hidden_sizes"] = _ints(args.distill_hidden, "--distill-hidden")
                variants.append((name, mbrl.DistillConfig(iterations=args.distill, episodes=e, label_window=w,
                                                          cold_labels=bool(c), warm_start=bool(ws), **fit)))
        except ValueError as e:
            raise SystemExit(f"mbrl: {e}")
    card, commit = args.card or _card(), args.commit or _commit()
    rows: list[dict] = []

    def write() -> None:
        if args.out:
            Path(args.out).parent.mkdir(parents=True, exist_ok=True)
            with open(args.out, "w", newline="") as f:
                w = csv.DictWriter(f, fieldnames=COLUMNS)
                w.writeheader()
                w.writerows(rows)

    for seed in seeds:
        def on_round(r, seed=seed):
            ret = float(r.returns.mean())
            rows.append({"algo": "mbrl", "task": args.env, "seed": seed, "env_steps": r.env_steps,
                         "wall_s": round(r.wall_s, 1), "return": round(ret, 2), "card": card, "commit": commit})
            write()
            print(f"{args.env} seed {seed} round {r.round}: {r.env_steps} env steps, {r.wall_s:.0f} s, return "
                  f"{ret:.1f} (episodes {', '.join(f'{x:.0f}' for x in r.returns)}), model loss {r.model_loss:.4f}, "
                  f"plan cost {r.plan_cost:.2f}", flush=True)

        try:
            records = mbrl.run(args.env, config, seed=seed, on_round=on_round)
            planned = [r.episodes for r in records if r.model is not None][-args.distill_rounds:]
            for name, distill_config in variants:
                for d in mbrl.distill(args.env, config, distill_config, records[-1].model, planned, seed=seed):
                    ret = float(d.returns.mean())
                    rows.append({"algo": name, "task": args.env, "seed": seed,
                                 "env_steps": records[-1].env_steps + d.env_steps,
                                 "wall_s": round(records[-1].wall_s + d.wall_s, 1), "return": round(ret, 2),
                                 "card": card, "commit": commit})
                    write()
                    print(f"{args.env} seed {seed} {name} {d.iteration}: policy return {ret:.1f} (episodes "
                          f"{', '.join(f'{x:.0f}' for x in d.returns)}), fitted on {d.labels} labels, fit loss "
                          f"{d.fit_loss:.4f}, squared gap to the planner on its states {d.label_error:.4f}",
                          flush=True)
        except ValueError as e:
            raise SystemExit(f"mbrl: {e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
