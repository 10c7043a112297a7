"""Several runs trained together as one vmapped XLA program.

The runs of a batch differ only in seed and in vmappable float fields (see
:mod:`mpo_jax.sweep.vmappable`). ``make_trainer`` is called *inside* the vmapped
functions with those fields as traced scalars::

    init  = jit(vmap(lambda hp, key: build(hp).init(key)))
    chunk = jit(vmap(lambda hp, state: build(hp).train_chunk(state)))
    evalu = jit(vmap(lambda hp, state, key: build(hp).evaluate(state, key)))

so one compile serves every agent. The host loop mirrors
:func:`mpo_jax.runs.loop.train` (same intervals, metrics records, eval keys,
checkpoints and ``summary.json``), once per member: each member writes its own
run directory (holding its lock), and a member whose metrics turn NaN/inf is marked
``nan`` and ignored from then on while the others keep training. A stop signal
(:mod:`mpo_jax.runs.stop_signals`) ends the batch after the current chunk with a
checkpoint of every running member; a failed write ends it with each member's
newest checkpoint named.
"""

from __future__ import annotations

import time
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp

from mpo_jax.runs import errors, loop, prepare, run_lock, stop_signals
from mpo_jax.runs.checkpoint import CheckpointStore
from mpo_jax.runs.errors import one_line
from mpo_jax.runs.loop import TrainResult
from mpo_jax.runs.prepare import PreparedRun
from mpo_jax.runs.errors import RunWriteError
from mpo_jax.runs.metrics import MetricsWriter, first_non_finite, float_dict, truncate_metrics
from mpo_jax.runs.progress import PlainProgress
from mpo_jax.sweep.vmappable import replace_unchecked, vmappable_fields

__all__ = ["BatchedTrainer", "make_batched_trainer", "train_batch"]


class BatchedTrainer:
    """Jitted, vmapped ``init`` / ``train_chunk`` / ``evaluate`` over K agents.

    Attributes:
      hparams: ``{field: [K] float32}`` - the traced fields (those whose values differ).
      init: ``keys [K, 2] -> state`` (every leaf gets a leading ``[K]`` axis).
      train_chunk: ``state -> (state, metrics)``, metrics ``{name: [K]}``; donates ``state``.
      evaluate: ``(state, keys [K, 2]) -> {name: [K]}``.
    """

    def __init__(self, algorithm: Any, configs: Sequence[Any], env: Any, eval_env: Any):
        base = configs[0]
        fields = vmappable_fields(algorithm.name, type(base))
        differing = sorted(f for f in fields if len({getattr(c, f) for c in configs}) > 1)
        self.hparams = {f: jnp.asarray([float(getattr(c, f)) for c in configs], jnp.float32) for f in differing}
        self.size = len(configs)

        def build(hp):
            return algorithm.make_trainer(replace_unchecked(base, hp), env, eval_env)

        self._init = jax.jit(jax.vmap(lambda hp, key: build(hp).init(key)))
        self._chunk = jax.jit(jax.vmap(lambda hp, state: build(hp).train_chunk(state)), donate_argnums=1)
        self._evaluate = jax.jit(jax.vmap(lambda hp, state, key: build(hp).evaluate(state, key)))

    def init(self, keys: jax.Array) -> Any:
        return self._init(self.hparams, keys)

    def train_chunk(self, state: Any) -> tuple[Any, dict[str, jax.Array]]:
        return self._chunk(self.hparams, state)

    def evaluate(self, state: Any, keys: jax.Array) -> dict[str, jax.Array]:
        return self._evaluate(self.hparams, state, keys)

    def compile_chunk(self, state: Any) -> float:
        """Seconds to compile ``train_chunk`` for ``state`` (lands in jit's cache)."""
        return loop.aot_compile(self._chunk, self.hparams, state)

    def compile_evaluate(self, state: Any, keys: jax.Array) -> float:
        return loop.aot_compile(self._evaluate, self.hparams, state, keys)


def make_batched_trainer(members: Sequence[PreparedRun]) -> BatchedTrainer:
    """The :class:`BatchedTrainer` of prepared runs that share one batch key."""
    run = members[0].run_config
    kwargs = prepare.env_kwargs(run)
    env = prepare.env_factory(run.env, run.num_envs, **kwargs)
    eval_env = prepare.env_factory(run.env, run.eval_num_envs, **kwargs)
    return BatchedTrainer(members[0].algorithm, [m.algo_config for m in members], env, eval_env)


def _member(tree: Any, i: int) -> Any:
    return jax.tree.map(lambda x: x[i], tree)


def train_batch(members: Sequence[PreparedRun], log: Callable[[str], None] | None = None) -> list[TrainResult]:
    """Trains prepared runs (one batch key, same ``total_env_steps``) as one program.

    Each member's run directory gets what :func:`mpo_jax.runs.loop.train` writes
    (config.json, metrics.jsonl, tb/, checkpoints/, learning_curve.png,
    summary.json). Returns one :class:`TrainResult` per member, in order.

    Raises:
      RunLockedError: another process writes a member's directory (nothing was written).
    """
    log = log or PlainProgress().message
    members = list(members)
    locks: list[run_lock.RunLock] = []
    try:
        for m in members:
            m.paths.root.mkdir(parents=True, exist_ok=True)
            locks.append(run_lock.acquire(m.paths.root, "sweep"))
    except BaseException:
        for lock in locks:
            lock.release()
        raise
    try:
        return _train_batch_locked(members, log)
    finally:
        for lock in locks:
            lock.release()


def _train_batch_locked(members: list[PreparedRun], log: Callable[[str], None]) -> list[TrainResult]:

    k = len(members)
    run = members[0].run_config
    per_chunk = int(members[0].trainer.env_steps_per_chunk)
    trainer = make_batched_trainer(members)
    for m in members:
        loop.write_config_doc(m)
        loop.move_corrupt(m.paths, m.corrupt_checkpoints)

    t_process = time.perf_counter()
    resumed = members[0].resumed
    if any(m.resumed != resumed for m in members):
        raise ValueError("a batch cannot mix new runs and resumed runs")
    status = ["running"] * k
    stopped_at: list[Any] = [None] * k  # (env_steps, iteration) where a member stopped early
    messages = [""] * k
    summaries = [{"run_dir": str(m.paths.root), "algo": run.algo, "env": run.env,
                  "total_env_steps": run.total_env_steps, "env_steps_per_chunk": per_chunk, "batch_size": k,
                  "batched_fields": sorted(trainer.hparams)} for m in members]
    if resumed:
        # Continue from each member's checkpoint (all at the same env step).
        hosts = [dict(m.host or {}) for m in members]
        starts = {int(h.get("env_steps", 0)) for h in hosts}
        if len(starts) != 1:
            raise ValueError(f"resumed members of a batch are at different env steps: {sorted(starts)}")
        env_steps = starts.pop()
        iteration = hosts[0].get("iteration")
        state = jax.tree.map(lambda *xs: jnp.stack(xs), *[m.state for m in members])
        last_ckpt: list[Any] = [m.resume_checkpoint for m in members]
        for m in members:
            m.state = None
            truncate_metrics(m.paths.metrics, env_steps)
    else:
        keys = jnp.stack([jax.random.PRNGKey(m.run_config.seed) for m in members])
        state = trainer.init(keys)
        env_steps = loop.read_counter(_member(state, 0), "env_steps") or 0
        iteration = loop.read_counter(_member(state, 0), "iteration")
        hosts = [{} for _ in members]
        last_ckpt = [None] * k
    for h, m in zip(hosts, members):
        h["config"] = prepare.trained_config(m.run_config, m.algo_config)
        for name, default in (("eval_counter", 0), ("wall_s", 0.0), ("last_logged_env_steps", None),
                              ("best_eval_return", None), ("last_eval", None)):
            h.setdefault(name, default)
    wall_base = [float(h["wall_s"]) for h in hosts]
    purge = env_steps if resumed else None
    writers = [MetricsWriter(m.paths.metrics, m.paths.tensorboard, purge_after_step=purge) for m in members]
    stores = [CheckpointStore(m.paths.checkpoints, keep=run.keep_checkpoints) for m in members]

    def wall_now(i: int) -> float:
        return wall_base[i] + (time.perf_counter() - t_process)

    def finish(i: int) -> RunWriteError | None:
        return loop.finish_run(members[i].paths, run, writers[i], stores[i], PlainProgress(), summaries[i],
                                 hosts[i])

    saved_at: list[int | None] = [env_steps if resumed else None] * k
    codes = [errors.EXIT_OK] * k

    def stop_members(sig: int) -> None:
        """Every running member checkpoints its state at ``env_steps`` (unless it has one
        there) and stops: status ``interrupted``."""
        for i in range(k):
            if status[i] != "running":
                continue
            if saved_at[i] != env_steps:
                member_state = _member(state, i)
                bad = loop.first_non_finite_leaf(member_state)
                if bad is not None:
                    status[i], codes[i], messages[i] = loop.nan_report(bad, (iteration, iteration), env_steps,
                                                                          last_ckpt[i], summaries[i],
                                                                          where="training state")
                    stopped_at[i] = (env_steps, iteration)
                    continue
                hosts[i].update(env_steps=env_steps, iteration=iteration, wall_s=wall_now(i))
                last_ckpt[i], saved_at[i] = stores[i].save(env_steps, member_state, hosts[i]), env_steps
            status[i], codes[i] = "interrupted", stop_signals.exit_code(sig)
            messages[i] = (f"stopped by {stop_signals.signal_name(sig)} at env step {env_steps}; checkpoint "
                           f"{last_ckpt[i]}; it continues from there when the sweep starts again")

    try:
        log(f"{'resuming' if resumed else 'training'} {k} {run.algo} agents on {run.env} as one program "
            f"(batched fields: {', '.join(sorted(trainer.hparams)) or 'seed only'}; {per_chunk} env steps per chunk "
            f"each, from {env_steps} to {run.total_env_steps})")
        compile_s = trainer.compile_chunk(state)
        log(f"compiled the batched train_chunk in {compile_s:.1f}s")
        for s in summaries:
            s["compile_s"] = compile_s
        pending_first = {"train/compile_s": compile_s}
        eval_compile_s = None
        warm = False
        sig = stop_signals.requested()
        if sig is not None:  # came during init or compilation
            stop_members(sig)
        while env_steps < run.total_env_steps and "running" in status:
            before = env_steps
            t0 = time.perf_counter()
            state, metrics = trainer.train_chunk(state)
            jax.block_until_ready((state, metrics))
            chunk_s = time.perf_counter() - t0
            metrics = jax.device_get(metrics)
            counted = loop.read_counter(_member(state, 0), "env_steps")
            env_steps = before + per_chunk if counted is None else counted
            counted_it = loop.read_counter(_member(state, 0), "iteration")
            iteration_before = iteration
            iteration = counted_it if counted_it is not None else iteration
            iterations = (iteration_before, iteration)
            sps = per_chunk / chunk_s if (warm and chunk_s > 0) else None
            warm = True
            final = env_steps >= run.total_env_steps
            do_log = final or loop.crossed(before, env_steps, run.log_every_env_steps)
            do_eval = final or loop.crossed(before, env_steps, run.eval_every_env_steps)
            do_ckpt = final or loop.crossed(before, env_steps, run.checkpoint_every_env_steps)
            member_metrics = [{name: v[i] for name, v in metrics.items()} for i in range(k)]
            for i in range(k):
                bad = first_non_finite(member_metrics[i]) if status[i] == "running" else None
                if bad is not None:
                    status[i], _, messages[i] = loop.nan_report(bad, iterations, env_steps, last_ckpt[i], summaries[i])
                    stopped_at[i] = (env_steps, iteration)
                    log(f"{members[i].paths.root.name}: {messages[i]}")
            eval_metrics: list[dict[str, float]] = [{} for _ in range(k)]
            if do_eval:
                eval_keys = jnp.stack([loop.eval_key(m.run_config.seed, int(h["eval_counter"]))
                                       for m, h in zip(members, hosts)])
                if eval_compile_s is None:
                    eval_compile_s = trainer.compile_evaluate(state, eval_keys)
                t_eval = time.perf_counter()
                out = jax.device_get(trainer.evaluate(state, eval_keys))
                eval_wall = time.perf_counter() - t_eval
                for i in range(k):
                    if status[i] != "running":
                        continue
                    em = float_dict({name: v[i] for name, v in out.items()})
                    hosts[i]["eval_counter"] = int(hosts[i]["eval_counter"]) + 1
                    bad = first_non_finite(em)
                    if bad is not None:
                        status[i], _, messages[i] = loop.nan_report(bad, iterations, env_steps, last_ckpt[i],
                                                                       summaries[i])
                        stopped_at[i] = (env_steps, iteration)
                        log(f"{members[i].paths.root.name}: {messages[i]}")
                        continue
                    em["eval/wall_s"] = eval_wall
                    if hosts[i]["eval_counter"] == 1 and eval_compile_s is not None:
                        em["eval/compile_s"] = eval_compile_s
                    hosts[i]["last_eval"] = {key: v for key, v in em.items() if not key.endswith("_s")}
                    ret = em.get("eval/return_mean")
                    best = hosts[i]["best_eval_return"]
                    if ret is not None and (best is None or ret > best):
                        hosts[i]["best_eval_return"] = ret
                    eval_metrics[i] = em
            for i in range(k):
                if status[i] != "running":
                    continue
                if do_log or do_eval:
                    record: dict[str, Any] = {"env_steps": env_steps}
                    if iteration is not None:
                        record["train/iteration"] = iteration
                    record["train/sps"] = sps
                    record["train/wall_s"] = wall_now(i)
                    record["train/batch_agents"] = k
                    record.update(pending_first)
                    record.update(float_dict(member_metrics[i]))
                    record.update(eval_metrics[i])
                    writers[i].write(record)
                    hosts[i]["last_logged_env_steps"] = env_steps
                if do_ckpt:
                    member_state = _member(state, i)
                    # As in a single run: a state left non-finite by the chunk's last update is never saved.
                    bad = loop.first_non_finite_leaf(member_state)
                    if bad is not None:
                        status[i], _, messages[i] = loop.nan_report(bad, iterations, env_steps, last_ckpt[i],
                                                                       summaries[i], where="training state")
                        stopped_at[i] = (env_steps, iteration)
                        log(f"{members[i].paths.root.name}: {messages[i]}")
                        continue
                    hosts[i].update(env_steps=env_steps, iteration=iteration, wall_s=wall_now(i))
                    last_ckpt[i], saved_at[i] = stores[i].save(env_steps, member_state, hosts[i]), env_steps
            if do_log or do_eval:
                pending_first = {}
                returns = [h["last_eval"]["eval/return_mean"] if (h["last_eval"] and status[i] == "running") else None
                           for i, h in enumerate(hosts)]
                shown = ", ".join("-" if r is None else f"{r:.1f}" for r in returns)
                log(f"{run.env} x{k}: {env_steps}/{run.total_env_steps} env steps"
                    + (f", {sps:.0f} sps per agent" if sps else "") + (f"; eval returns [{shown}]" if do_eval else ""))
            sig = stop_signals.requested() if not final else None
            if sig is not None:
                stop_members(sig)
                break
    except RunWriteError as e:  # a full disk or a limit: every member stops; each names its newest checkpoint
        for i in range(k):
            if status[i] == "running":
                last = loop.newest_checkpoint(members[i].paths)
                status[i], codes[i] = "error", errors.EXIT_IO
                messages[i] = loop.write_error_message(e, env_steps, last, members[i].paths.root)
                summaries[i]["write_error"] = {"path": e.path, "reason": e.reason}
                last_ckpt[i] = last
    except KeyboardInterrupt:
        for i in range(k):
            if status[i] == "running":
                status[i] = "interrupted"
                messages[i] = f"interrupted at env step {env_steps}; last checkpoint: {last_ckpt[i] or 'none'}"
    except BaseException as e:
        for i in range(k):
            summaries[i].update(status="error", message=f"{type(e).__name__}: {one_line(e)}",
                                env_steps=env_steps)
            finish(i)
        raise
    results = []
    for i, m in enumerate(members):
        if status[i] == "running":
            status[i] = "completed"
        steps_i, iteration_i = stopped_at[i] or (env_steps, iteration)
        summaries[i].update(
            status=status[i], message=messages[i], env_steps=steps_i, iteration=iteration_i, wall_s=wall_now(i),
            final_eval=hosts[i].get("last_eval"), best_eval_return=hosts[i].get("best_eval_return"),
            last_checkpoint=str(last_ckpt[i]) if last_ckpt[i] else None,
        )
        failed = finish(i)
        if failed is not None and status[i] != "error":  # finish_run has rewritten the summary to say so
            status[i], codes[i], messages[i] = "error", errors.EXIT_IO, summaries[i]["message"]
        code = codes[i] if codes[i] != errors.EXIT_OK else {
            "completed": errors.EXIT_OK, "nan": errors.EXIT_NAN, "error": errors.EXIT_IO}.get(status[i],
                                                                                             errors.EXIT_INTERRUPTED)
        results.append(TrainResult(status[i], code, m.paths.root, steps_i, iteration_i, summaries[i], messages[i]))
    return results
