"""Control steps per second of receding-horizon iLQR on the builtin swing-ups (CPU or GPU).

    python -m benchmarks.mpc_rate cartpole_swingup:60:1:5 cartpole_swingup:60:16:3

Each spec is ``task:horizon:batch:repeats``: a 200-step closed loop of ``mpc.make_ilqr_mpc``
(library ``MPCConfig``) on the exact model, vmapped over ``batch`` starts (the task's x0 and draws
with std 0.3 around it), compiled ahead of time; prints one Markdown row with control steps of the
whole batch per second (best and median of ``repeats`` calls), env steps per second, compile time,
mean closed-loop cost and the fraction of starts within 8 degrees of upright over the last 10 steps.
"""

from __future__ import annotations

import sys
import time

import jax
import numpy as np

from mpo_jax.control import mpc, tasks
from mpo_jax.control.gps import default_conditions


def bench(task: str, horizon: int, batch: int, repeats: int = 3, steps: int = 200) -> str:
    problem = getattr(tasks, task)(horizon=horizon)
    controller = mpc.make_ilqr_mpc(problem)
    run = jax.jit(jax.vmap(mpc.make_closed_loop(problem, controller, steps)))
    x0s = default_conditions(problem, batch, 0.3, jax.random.PRNGKey(0))
    us0 = 0.1 * jax.random.normal(jax.random.PRNGKey(1), (batch, horizon, problem.action_size))
    keys = jax.random.split(jax.random.PRNGKey(2), batch)
    start = time.perf_counter()
    compiled = run.lower(x0s, us0, keys).compile()
    compile_s = time.perf_counter() - start
    walls = []
    for _ in range(repeats):
        start = time.perf_counter()
        result = jax.block_until_ready(compiled(x0s, us0, keys))
        walls.append(time.perf_counter() - start)
    angle = np.asarray(result.xs[:, -10:, 0 if task.startswith("pendulum") else 1])
    upright = float(np.mean(np.all(np.cos(angle) > 0.99, axis=1)))
    best, median = min(walls), float(np.median(walls))
    return (f"| {task} | {horizon} | {batch} | {steps / best:.0f} | {steps / median:.0f} | {batch * steps / best:.0f} "
            f"| {compile_s:.1f} s | {float(np.mean(result.cost)):.1f} | {upright:.2f} |")


if __name__ == "__main__":
    for spec in sys.argv[1:]:
        task, horizon, batch, repeats = (spec + ":3").split(":")[:4]
        print(bench(task, int(horizon), int(batch), int(repeats)), flush=True)
