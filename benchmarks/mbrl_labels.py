"""What limits distilling the model-based planner into a policy: noisy labels or too few of them.

After the rounds of :func:`mpo_jax.control.model_based_rl.run`, on the last round's model:

* label noise: ``--states`` states of the last round, each planned from a cold start with ``--keys``
  independent keys; the variance of the first action at a fixed state (the planner's own sampling
  noise) against the variance of the labels over all states, and the squared gap between the round's
  warm-started labels and the mean of the cold ones (what the warm start adds);
* a learning curve: a fresh policy (``DistillConfig``'s defaults) fitted to the first N of the earlier
  planned rounds' (state, planner action) pairs, newest round first, its squared error on its own rows
  and on the last round's, held out.

    python -m benchmarks.mbrl_labels --env dmc:CartpoleSwingup --seed 0 --out labels.json

A held-out error far above the label noise that falls with N says the policy needs more labelled
states; one near the noise says the labels themselves are the limit.
"""

from __future__ import annotations

import argparse
import json
import sys
import time


def label_noise(records, task, low, high, config, states: int, keys: int, episodes=None) -> dict:
    """Label noise at ``states`` states of ``episodes`` (default: the last round's), planned on the
    last round's model."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from mpo_jax.control import model_based_rl as mbrl
    from mpo_jax.control import mpc

    last = records[-1]
    O, A, H = int(task.obs_size), int(task.action_size), int(config.planner.horizon)
    lo, hi = jnp.asarray(low, jnp.float32), jnp.asarray(high, jnp.float32)
    controller = mpc.make_mppi(mbrl.model_problem(last.model, O, A, lo, hi, H, config.disagreement_penalty),
                               config.planner)

    @jax.jit
    def cold(obs, key):
        x = jnp.concatenate([obs, jnp.zeros((1,), jnp.float32)])
        u, _, _ = mbrl.cold_plan(controller, x, key, H, A)
        return jnp.clip(u, lo, hi)

    episodes = last.episodes if episodes is None else episodes
    idx = np.random.default_rng(0).choice(episodes.obs.shape[0], size=min(states, episodes.obs.shape[0]),
                                          replace=False)
    obs = jnp.asarray(episodes.obs[idx])
    actions = np.stack([np.asarray(jax.vmap(cold)(obs, jax.random.split(jax.random.PRNGKey(100 + k), len(idx))))
                        for k in range(keys)])  # [K, N, A]
    return {"states": int(len(idx)), "keys": keys,
            "label_var_at_a_state": float(np.mean(np.var(actions, axis=0))),
            "label_var_over_states": float(np.var(actions.reshape(-1, A))),
            "warm_label_gap_to_cold_mean": float(np.mean((episodes.labels[idx] - actions.mean(0)) ** 2))}


def fit_curve(records, low, high, sizes: list[int]) -> dict:
    import jax
    import jax.numpy as jnp
    import numpy as np

    from mpo_jax.control import model_based_rl as mbrl

    lo, hi = jnp.asarray(low, jnp.float32), jnp.asarray(high, jnp.float32)
    planned = [r.episodes for r in records if r.model is not None]
    if len(planned) < 2:
        raise SystemExit("mbrl_labels: the learning curve needs two planned rounds (--rounds >= 3)")
    test = planned[-1]
    pool_obs = np.concatenate([e.obs for e in planned[:-1]][::-1])
    pool_labels = np.concatenate([e.labels for e in planned[:-1]][::-1])
    rows = [n for n in sizes if n < len(pool_obs)] + [len(pool_obs)]
    curve = []
    for n in rows:
        policy, _ = mbrl.fit_policy(jax.random.PRNGKey(7), pool_obs[:n], pool_labels[:n], low, high)
        predict = jax.jit(jax.vmap(lambda o: mbrl.policy_action(policy, o, lo, hi)))
        mse = lambda o, y: float(np.mean((np.asarray(predict(jnp.asarray(o))) - y) ** 2))  # noqa: E731
        curve.append({"rows": int(n), "fit_mse": mse(pool_obs[:n], pool_labels[:n]),
                      "heldout_mse": mse(test.obs, test.labels)})
    return {"heldout_rows": int(len(test.obs)), "heldout_label_var": float(np.var(test.labels)),
            "curve": curve}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env", default="dmc:CartpoleSwingup")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--rounds", type=int, default=10,
                   help="ModelBasedRLConfig.rounds (default 10); the settings not given are the library's defaults")
    p.add_argument("--num-envs", type=int, default=None, help="episodes side by side per round")
    p.add_argument("--horizon", type=int, default=None, help="MPPI's planning steps")
    p.add_argument("--samples", type=int, default=None, help="MPPI samples per update")
    p.add_argument("--min-sgd-steps", type=int, default=None, help="floor on each model fit's minibatch steps")
    p.add_argument("--states", type=int, default=128, help="last-round states planned from cold starts")
    p.add_argument("--keys", type=int, default=8, help="independent cold plans per state")
    p.add_argument("--sizes", default="200,400,800,1600,3200", help="labelled rows of the learning curve")
    p.add_argument("--policy-states", action="store_true",
                   help="also one DAgger iteration (fitted on the last two planned rounds) and the label noise at "
                        "the states its policy visits, against the labels of the planner's warm-started shadow plan")
    p.add_argument("--out", default=None, help="JSON file of the results")
    args = p.parse_args(argv)
    import dataclasses

    from benchmarks import common
    from mpo_jax.control import model_based_rl as mbrl

    try:
        sizes = [int(s) for s in args.sizes.split(",") if s.strip()]
        if args.states < 1 or args.keys < 2 or not sizes or min(sizes) < 1:
            raise ValueError("--states >= 1, --keys >= 2 and --sizes positive integers")
        default = mbrl.ModelBasedRLConfig()
        planner = dataclasses.replace(default.planner, **{k: v for k, v in (("horizon", args.horizon),
                                                                           ("num_samples", args.samples))
                                                          if v is not None})
        given = {k: v for k, v in (("num_envs", args.num_envs), ("min_sgd_steps", args.min_sgd_steps))
                 if v is not None}
        config = dataclasses.replace(default, rounds=args.rounds, planner=planner, **given)
    except ValueError as e:
        p.error(str(e))
    start = time.perf_counter()
    # The env the rounds build, built once more here.
    task, episode_length, P, low, high = mbrl._task(args.env, config, {})
    records = mbrl.run(args.env, config, seed=args.seed, on_round=lambda r: print(
        f"{args.env} seed {args.seed} round {r.round}: return {float(r.returns.mean()):.1f}", flush=True))
    out = {"env": args.env, "seed": args.seed, "rounds": args.rounds,
           "round_returns": [float(r.returns.mean()) for r in records],
           "noise": label_noise(records, task, low, high, config, args.states, args.keys),
           "fit": fit_curve(records, low, high, sorted(set(sizes)))}
    if args.policy_states:
        planned = [r.episodes for r in records if r.model is not None][-2:]
        # The first iteration's policy is fitted on the planned rounds only, so its labels' kind does
        # not matter to it; the shadow labels are the cheaper ones.
        first = next(mbrl.distill(args.env, config, mbrl.DistillConfig(iterations=1, cold_labels=False),
                                  records[-1].model, planned, seed=args.seed))
        import jax

        shadow = mbrl._collect(mbrl.make_episodes(task, config, episode_length, low, high, "policy"),
                               records[-1].model, jax.random.PRNGKey(11), config, P, first.policy)
        out["policy_states"] = {"policy_return": float(first.returns.mean()),
                                "noise": label_noise(records, task, low, high, config, args.states, args.keys,
                                                     shadow)}
    out["wall_s"] = time.perf_counter() - start
    print(json.dumps(out, indent=1))
    if args.out:
        common.write_json(args.out, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
