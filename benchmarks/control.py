"""Trajectory optimisation benchmark: iLQR and LQR-FLM, cost against iterations and
samples, solve time with compilation reported separately.

    python -m benchmarks.control --out control.json
    python -m benchmarks.control --no-mjx            # builtin tasks only

Tasks named ``mjx_tasks.*`` step MuJoCo MJX models (``mpo_jax.control.mjx_tasks``);
their compiles take tens of seconds on a CPU.
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp

from benchmarks import common


def _problem(task: str, horizon: int):
    """``task``: a constructor of ``mpo_jax.control.tasks`` or ``mjx_tasks.<constructor>``."""
    import importlib

    module, _, name = task.rpartition(".")
    return getattr(importlib.import_module(f"mpo_jax.control.{module or 'tasks'}"), name)(horizon=horizon)


def ilqr_run(task: str, horizon: int, iterations: int, batch: int) -> dict:
    from mpo_jax.control.ilqr import ILQRConfig, make_ilqr

    problem = _problem(task, horizon)
    solve = make_ilqr(problem.dynamics, problem.cost, problem.final_cost, ILQRConfig(max_iterations=iterations))
    x0 = problem.x0 + 0.01 * jax.random.normal(jax.random.PRNGKey(0), (batch, problem.state_size))
    us = 0.1 * jax.random.normal(jax.random.PRNGKey(1), (batch, problem.horizon, problem.action_size))
    batched = jax.jit(jax.vmap(solve))
    t0 = time.perf_counter()
    compiled = batched.lower(x0, us).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(x0, us))
    t0 = time.perf_counter()
    result = jax.block_until_ready(compiled(x0, us))
    solve_s = time.perf_counter() - t0
    history = jnp.mean(result.cost_history, axis=0)
    return {"method": "ilqr", "task": task, "horizon": horizon, "initial_states": batch,
            "iterations": iterations, "compile_s": compile_s, "solve_s": solve_s,
            "converged": [bool(c) for c in result.converged],
            "iterations_run": [int(n) for n in result.num_iterations],
            "cost_history": [float(c) for c in history], "device": common.device_name()}


def lqr_flm_run(task: str, horizon: int, iterations: int, samples: int) -> dict:
    from mpo_jax.control import lqr_flm

    problem = _problem(task, horizon)
    config = lqr_flm.LQRFLMConfig(num_samples=samples, epsilon=1.0, adapt_epsilon=True)
    step = jax.jit(lqr_flm.make_lqr_flm_step(problem, config))
    state = lqr_flm.initial_state(problem, 0.3, config)
    key = jax.random.PRNGKey(0)
    t0 = time.perf_counter()
    compiled = step.lower(key, state).compile()
    compile_s = time.perf_counter() - t0
    costs, times = [], []
    for _ in range(iterations):
        key, sub = jax.random.split(key)
        t0 = time.perf_counter()
        state, m = jax.block_until_ready(compiled(sub, state))
        times.append(time.perf_counter() - t0)
        costs.append(float(m.sample_cost))
    return {"method": "lqr-flm", "task": task, "horizon": horizon, "samples_per_iteration": samples,
            "iterations": iterations, "compile_s": compile_s, "iteration_s": sorted(times)[len(times) // 2],
            "cost_history": costs, "device": common.device_name()}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    common.add_out_argument(p, "control.json")
    p.add_argument("--ilqr-iterations", type=int, default=100)
    p.add_argument("--flm-iterations", type=int, default=10)
    p.add_argument("--no-mjx", action="store_true", help="skip the MuJoCo MJX problems")
    args = p.parse_args(argv)
    common.claim_out(p, args.out, args.overwrite)
    rows = [
        ilqr_run("pendulum_swingup", 100, args.ilqr_iterations, 1),
        ilqr_run("pendulum_swingup", 100, args.ilqr_iterations, 8),
        ilqr_run("cartpole_swingup", 80, args.ilqr_iterations, 1),
        lqr_flm_run("point_mass", 30, args.flm_iterations, 8),
        lqr_flm_run("pendulum_swingup", 100, args.flm_iterations, 16),
    ]
    if not args.no_mjx:
        rows += [
            ilqr_run("mjx_tasks.pendulum_swingup", 60, args.ilqr_iterations, 1),
            ilqr_run("mjx_tasks.cartpole_swingup", 80, args.ilqr_iterations, 1),
        ]
    common.write_json(args.out, rows)
    print(f"device: {common.device_name()}")
    for r in rows:
        h = r["cost_history"]
        marks = [0, len(h) // 4, len(h) // 2, len(h) - 1]
        per = f"solve {r['solve_s']:.3f}s" if "solve_s" in r else f"{r['iteration_s'] * 1e3:.1f} ms/iteration"
        size = f"x{r['initial_states']} starts" if "initial_states" in r else f"{r['samples_per_iteration']} rollouts/it"
        stop = (f"  converged {sum(r['converged'])}/{len(r['converged'])} after {max(r['iterations_run'])} its"
                if "converged" in r else "")
        print(f"{r['method']:<8}{r['task']:<28}T={r['horizon']:<4}{size:<16}compile {r['compile_s']:.1f}s  {per}  "
              "cost " + " -> ".join(f"[{i}] {h[i]:.1f}" for i in marks) + stop)


if __name__ == "__main__":
    main()
