"""Code the benchmark scripts share: device info, timing, Brax peers."""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import tempfile
import time
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks import profile


def device_name() -> str:
    d = jax.devices()[0]
    return f"{d.platform}:{getattr(d, 'device_kind', str(d))}"


def install_device_put_replicated_shim() -> None:
    """Brax 0.14's trainers call ``jax.device_put_replicated``, which current JAX removed.

    The shim stacks the pytree on a new leading device axis and places it, which is
    what the removed function did for the single-device case our peers run in.
    """
    if hasattr(jax, "device_put_replicated"):
        return

    def device_put_replicated(x, devices):
        stacked = jax.tree.map(lambda a: jnp.stack([jnp.asarray(a)] * len(devices)), x)
        return jax.device_put(stacked, devices[0]) if len(devices) == 1 else jax.device_put(stacked)

    jax.device_put_replicated = device_put_replicated  # type: ignore[attr-defined]


def timed(fn: Callable[[], Any]) -> tuple[Any, float]:
    start = time.perf_counter()
    out = jax.block_until_ready(fn())
    return out, time.perf_counter() - start


def raw_env_rate(task: str, num_envs: int, num_steps: int = 100, seed: int = 0) -> dict:
    """Ceiling: vmapped env steps/sec with uniform random actions, one jitted ``lax.scan``."""
    from mpo_jax.envs import make_env

    env = make_env(task, num_envs, normalize_observations=False)
    spec = env.spec
    low, high = jnp.asarray(spec.action_low), jnp.asarray(spec.action_high)

    @jax.jit
    def run(state, key):
        def step(s, k):
            a = jax.random.uniform(k, (num_envs, spec.action_size), minval=low, maxval=high)
            s, tr = env.step(s, a)
            return s, tr.reward.sum()

        s, r = jax.lax.scan(step, state, jax.random.split(key, num_steps))
        return s, r.sum()

    state = jax.jit(env.reset)(jax.random.PRNGKey(seed))
    (state, _), compile_s = timed(lambda: run(state, jax.random.PRNGKey(1)))
    best = 0.0
    for i in range(3):
        (state, _), dt = timed(lambda: run(state, jax.random.PRNGKey(2 + i)))
        best = max(best, num_steps * num_envs / dt)
    return {"task": task, "num_envs": num_envs, "raw_sps": best, "raw_compile_s": compile_s}


def load_playground(name: str):
    from mujoco_playground import registry

    return registry.load(name, config_overrides={"impl": "jax"})


PEERS = ("ppo", "sac")


def peer_params(algo: str, task: str, reference_dmc_task: str = "CheetahRun") -> tuple[dict, str]:
    """Tuned hyper-parameters of a Brax peer for ``task`` and where they come from.

    ``dmc:`` tasks use Playground's ``dm_control_suite_params.brax_{algo}_config``.
    ``brax:`` tasks have no tuned Playground config (``locomotion_params`` covers
    Playground's own robots only), so they borrow the DMC config of
    ``reference_dmc_task`` with Brax's 1000-step episodes; the returned source
    string says so.

    Raises:
      ValueError: unknown peer, or a task that is neither ``dmc:`` nor ``brax:``.
    """
    if algo not in PEERS:
        raise ValueError(f"unknown peer {algo!r}; allowed: {', '.join(PEERS)}")
    prefix, _, name = task.partition(":")
    if prefix not in ("dmc", "brax") or not name:
        raise ValueError(f"Brax peers run on dmc:<Name> or brax:<name> tasks; got {task!r}")
    from mujoco_playground.config import dm_control_suite_params

    source_task = name if prefix == "dmc" else reference_dmc_task
    make = dm_control_suite_params.brax_ppo_config if algo == "ppo" else dm_control_suite_params.brax_sac_config
    params = dict(make(source_task))
    if algo == "sac":
        params.pop("num_resets_per_eval", None)  # not an argument of Brax's SAC
    source = f"mujoco_playground dm_control_suite_params.brax_{algo}_config({source_task!r})"
    if prefix == "brax":
        from mpo_jax.envs.brax_adapter import DEFAULT_EPISODE_LENGTH

        params["episode_length"] = DEFAULT_EPISODE_LENGTH
        source += f" (no tuned config for {task}; episode_length={DEFAULT_EPISODE_LENGTH})"
    return params, source


def steady_rate(progress: list[dict]) -> dict:
    """Steps/sec of a Brax peer from its progress callbacks, compilation excluded.

    Args:
      progress: one dict per callback with ``step``, ``wall`` (seconds since the
        trainer started) and, after training epochs, ``sps`` (Brax's
        ``training/sps``) and ``train_wall`` (Brax's ``training/walltime``: the
        cumulative time spent in training epochs, evaluation excluded).

    Returns:
      ``train_sps``: median over the intervals between epoch callbacks, after the
      first (which compiles), of env steps over training time (the change of
      ``training/walltime``); ``nan`` with fewer than two epoch callbacks.
      Brax's own ``training/sps`` is kept as ``reported_sps`` but not used: Brax
      PPO divides the steps of all ``num_resets_per_eval`` epochs between two
      evaluations by the time of one of them, so it overstates the rate by that
      factor. ``wall_sps``: env steps over wall time between the first and the
      last epoch callback (evaluation included). ``first_epoch_wall_s``: wall time
      until the first epoch's callback (compilation + epochs + evaluations).
    """
    epochs = [p for p in progress if p.get("sps") is not None]
    out = {"train_sps": float("nan"), "reported_sps": float("nan"), "wall_sps": float("nan"),
           "first_epoch_wall_s": epochs[0]["wall"] if epochs else float("nan"),
           "timed_epochs": max(len(epochs) - 1, 0)}
    if len(epochs) >= 2:
        out["reported_sps"] = float(np.median([p["sps"] for p in epochs[1:]]))
        rates = []
        for a, b in zip(epochs, epochs[1:]):
            if a.get("train_wall") is None or b.get("train_wall") is None:
                rates.append(b["sps"])  # no walltime metric: Brax's own figure is all there is
            elif b["train_wall"] > a["train_wall"]:
                rates.append((b["step"] - a["step"]) / (b["train_wall"] - a["train_wall"]))
        if rates:
            out["train_sps"] = float(np.median(rates))
        dt = epochs[-1]["wall"] - epochs[0]["wall"]
        if dt > 0:
            out["wall_sps"] = (epochs[-1]["step"] - epochs[0]["step"]) / dt
    return out


def _peer_envs(task: str):
    prefix, _, name = task.partition(":")
    if prefix == "dmc":
        from mujoco_playground import wrapper

        return load_playground(name), load_playground(name), wrapper.wrap_for_brax_training
    import brax.envs

    def make():
        return brax.envs.get_environment(name, backend="mjx")

    return make(), make(), None  # Brax's own training wrappers


class _PeerOutOfTime(Exception):
    pass


class Terminated(Exception):
    """Raised by :func:`check_sigterm` once SIGTERM came (see :func:`stop_on_sigterm`)."""


_sigterm_pending = False


def _on_sigterm(signum, frame) -> None:
    global _sigterm_pending
    if _sigterm_pending:  # a second SIGTERM: stop wherever the main thread is
        raise Terminated
    _sigterm_pending = True


def stop_on_sigterm() -> None:
    """Turns SIGTERM (what ``timeout`` sends) into :class:`Terminated` at the next safe
    point (:func:`check_sigterm`: in the Brax peers' progress callback, between runs; our
    runs take it as the run loop's stop request, see :func:`run_ours`): the run in progress
    returns what it has (``terminated: True``) and the script writes its JSON and stops,
    instead of dying with the run's results unwritten.

    The handler only sets a flag. Raising from it directly, wherever the main thread
    happened to be inside JAX's dispatch and compilation code, crashed the process once
    (a segfault in CI, 2026-12-21). A second SIGTERM still raises at once."""
    import signal

    global _sigterm_pending
    _sigterm_pending = False
    signal.signal(signal.SIGTERM, _on_sigterm)


def sigterm_pending() -> bool:
    """Whether SIGTERM came since :func:`stop_on_sigterm` (for loops that end themselves)."""
    return _sigterm_pending


def check_sigterm() -> None:
    """Raises :class:`Terminated` if SIGTERM came since :func:`stop_on_sigterm` (and
    its handler is still the one installed)."""
    import signal

    if _sigterm_pending and signal.getsignal(signal.SIGTERM) is _on_sigterm:
        raise Terminated


def run_brax_peer(algo: str, task: str, num_timesteps: int, seed: int = 0, max_wall_s: float | None = None,
                  on_update: Callable[[dict], None] | None = None, profile_dir: str | None = None,
                  **overrides) -> dict:
    """Brax's own PPO or SAC trainer with MuJoCo Playground's tuned config, in this process.

    Args:
      algo: ``"ppo"`` or ``"sac"``.
      task: ``dmc:<Name>`` (Playground env) or ``brax:<name>`` (Brax env, MJX
        backend; hyper-parameters from :func:`peer_params`).
      num_timesteps: env steps to train for.
      max_wall_s: stop Brax's trainer at the first progress callback after this many
        seconds once two epochs have run (so the rate is defined; the curve so far is
        kept and ``stopped_early`` is set).
      on_update: called with the result so far after every progress callback (the
        scripts rewrite their JSON with it, so a run cut short still leaves its curve).
      profile_dir: trace the second epoch (from the progress callback after the first, which
        compiles, to the next) into this directory; ``profile`` in the result holds its
        summary (:func:`benchmarks.profile.summarise`: the epoch's training and its evaluation,
        told apart by their programs' names), ``profiled_steps`` the env steps it covers. The
        traced epoch's rate includes the tracer's cost: time rates without it.
      overrides: replace entries of the tuned config (e.g. ``num_evals``, ``num_envs``).
        Evaluation is deterministic (the policy's mode), as ours is, unless
        ``deterministic_eval`` is given here.

    Returns:
      the eval curve ``[(env_steps, return, wall_s)]``, every progress callback,
      the steady-state steps/sec from :func:`steady_rate` (``train_sps``, first
      epoch excluded) and the total wall time (compilation included).
    """
    install_device_put_replicated_shim()
    params, source = peer_params(algo, task)
    if algo == "ppo":
        from brax.training.agents.ppo import networks as peer_networks
        from brax.training.agents.ppo import train as peer

        make_networks = peer_networks.make_ppo_networks
    else:
        from brax.training.agents.sac import networks as peer_networks
        from brax.training.agents.sac import train as peer

        make_networks = peer_networks.make_sac_networks
    params.setdefault("deterministic_eval", True)  # ours evaluates the policy mean
    params.update(num_timesteps=num_timesteps, seed=seed, **overrides)
    network_kwargs = dict(params.pop("network_factory", {}) or {})
    curve: list[tuple[int, float, float]] = []
    progress: list[dict] = []
    start = time.perf_counter()
    stopped_early = terminated = False
    profiling: dict[str, Any] = {}  # "on": the trace runs; "steps": the epoch's first env step; "summary"

    def result() -> dict:
        extra = {}
        if "summary" in profiling:
            extra = {"profile": profiling["summary"], "profiled_steps": profiling["steps"]}
        if "error" in profiling:
            extra["profile_error"] = profiling["error"]
        return {
            **extra,
            "algo": f"brax_{algo}",
            "task": task,
            "seed": seed,
            "num_envs": int(params["num_envs"]),
            "config_source": source,
            "config": {k: (v if isinstance(v, (int, float, str, bool)) else str(v)) for k, v in params.items()},
            "eval": "deterministic" if params["deterministic_eval"] else "sampled",
            "curve": curve,
            "progress": progress,
            **steady_rate(progress),
            "wall_s": time.perf_counter() - start,
            "stopped_early": stopped_early,
            "terminated": terminated,
        }

    def on_progress(step, metrics):
        wall = time.perf_counter() - start
        sps, train_wall = metrics.get("training/sps"), metrics.get("training/walltime")
        progress.append({"step": int(step), "wall": wall, "sps": None if sps is None else float(sps),
                         "train_wall": None if train_wall is None else float(train_wall)})
        if "eval/episode_reward" in metrics:
            curve.append((int(step), float(metrics["eval/episode_reward"]), wall))
        ret = float(metrics.get("eval/episode_reward", float("nan")))
        print(f"[brax_{algo} {task}] step={step} return={ret:.1f} wall={wall:.0f}s", flush=True)
        timed_epochs = sum(p["sps"] is not None for p in progress)
        if profile_dir is not None:
            try:  # a profiler that fails costs the profile, not the run
                if timed_epochs == 1 and not profiling:
                    profiling.update(on=True, steps=int(step))
                    profile.start(profile_dir)
                elif profiling.get("on") and timed_epochs == 2:
                    profiling["on"] = False
                    profile.stop()
                    profiling.update(steps=int(step) - profiling["steps"], summary=profile.summarise(profile_dir))
            except Exception as e:
                profiling.update(on=False, error=f"{type(e).__name__}: {e}")
        if on_update is not None:
            on_update(result())
        check_sigterm()
        if max_wall_s is not None and wall > max_wall_s and timed_epochs >= 2 and step < num_timesteps:
            raise _PeerOutOfTime

    env, eval_env, wrap_env_fn = _peer_envs(task)
    try:
        peer.train(
            environment=env,
            eval_env=eval_env,
            wrap_env_fn=wrap_env_fn,
            network_factory=functools.partial(make_networks, **network_kwargs),
            progress_fn=on_progress,
            **params,
        )
    except _PeerOutOfTime:
        stopped_early = True
        print(f"[brax_{algo} {task}] stopped: past max_wall_s={max_wall_s:.0f}", flush=True)
    except Terminated:
        stopped_early = terminated = True
        print(f"[brax_{algo} {task}] terminated (SIGTERM) at step {progress[-1]['step'] if progress else 0}",
              flush=True)
    finally:
        if profiling.get("on"):  # the run ended inside the traced epoch
            try:
                profile.stop()
            except Exception:
                pass
    return result()


def run_brax_sac(task: str, num_timesteps: int, seed: int = 0, **overrides) -> dict:
    """Brax SAC with Playground's tuned ``brax_sac_config`` (see :func:`run_brax_peer`)."""
    return run_brax_peer("sac", task, num_timesteps, seed, **overrides)


def run_brax_ppo(task: str, num_timesteps: int, seed: int = 0, **overrides) -> dict:
    """Brax PPO with Playground's tuned ``brax_ppo_config`` (see :func:`run_brax_peer`)."""
    return run_brax_peer("ppo", task, num_timesteps, seed, **overrides)


def _run_config(alg, task: str, num_envs: int, total_env_steps: int, seed: int, eval_num_envs: int,
                devices: int, **fields):
    """The run config of one of our runs: :func:`mpo_jax.configs.resolve`'s order (RunConfig's
    defaults, the algorithm's ``default_run_overrides``, then these values), no preset.

    Raises:
      ValueError: a value the run config refuses.
    """
    from mpo_jax.configs import resolve

    flags = {"env": task, "total_env_steps": total_env_steps, "seed": seed, "num_envs": num_envs,
             "eval_num_envs": eval_num_envs, "devices": devices, **fields}
    run, _ = resolve(alg, None, flags)
    return run


# Keys the run loop adds to a metrics record beside the trainer's own metrics.
_LOOP_RECORD_KEYS = ("env_steps", "train/iteration", "train/sps", "train/wall_s", "train/compile_s")


def _number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def ours_result(algo: str, task: str, seed: int, num_envs: int, config: dict, records: list[dict],
                summary: dict | None, env_steps_per_chunk: int, terminated: bool = False) -> dict:
    """:func:`run_ours`'s result, from what the run wrote: its ``metrics.jsonl`` records and
    (once it ended) its ``summary.json``.

    ``curve`` is ``(env_steps, eval return, train/wall_s)`` of every evaluation, with
    ``(env_steps, nan, wall_s)`` appended when the summary reports a NaN/inf (``diverged``
    then names it). ``train_sps`` is the median ``train/sps`` of the log points after the
    first (the run logs after every chunk, and its first executed chunk pays one-time
    costs); nan with fewer than two. ``first_chunk_s`` is the chunk's compile time plus that
    first execution; ``init_s`` the seconds ``init`` took to return (from the summary, so None
    while the run trains). ``last_metrics`` are the trainer's metrics of the last chunk logged.
    """
    summary = summary or {}
    first = records[0] if records else {}
    curve = [(int(r["env_steps"]), float(r["eval/return_mean"]), float(r["train/wall_s"]))
             for r in records if _number(r.get("eval/return_mean"))]
    wall_s = summary.get("wall_s", records[-1].get("train/wall_s") if records else 0.0)
    diverged = None
    nan = summary.get("nan") if summary.get("status") == "nan" else None
    if nan:
        diverged = f"non-finite {nan.get('where', 'metric')} {nan.get('metric')!r} ({nan.get('value')}) " \
                   f"at env step {nan.get('env_steps')}"
        curve.append((int(nan.get("env_steps", 0)), float("nan"), float(wall_s)))
    chunks = [r for r in records if _number(r.get("train/sps"))]
    rates = [float(r["train/sps"]) for r in chunks]
    compile_s = summary.get("compile_s", first.get("train/compile_s"))
    first_chunk_s = compile_s
    if compile_s is not None and rates and rates[0] > 0:
        first_chunk_s = compile_s + env_steps_per_chunk / rates[0]
    last = chunks[-1] if chunks else {}
    status = summary.get("status")
    return {
        "algo": algo,
        "task": task,
        "seed": seed,
        "num_envs": num_envs,
        "config": config,
        "init_s": summary.get("init_s"),
        "first_chunk_s": first_chunk_s,
        "train_sps": float(np.median(rates[1:])) if len(rates) >= 2 else float("nan"),
        "curve": curve,
        "wall_s": wall_s,
        "stopped_early": terminated or status in ("time_limit", "interrupted"),
        "terminated": terminated,
        "diverged": diverged,
        "last_metrics": {k: float("nan") if v is None else float(v) for k, v in last.items()
                         if k not in _LOOP_RECORD_KEYS and not k.startswith("eval/") and (v is None or _number(v))},
    }


class _RunLines:
    """What :func:`run_ours` prints of its run (a :class:`mpo_jax.runs.progress.Progress`): the
    loop's messages and one line per evaluation; after every evaluation ``on_eval()``."""

    def __init__(self, label: str, on_eval: Callable[[], None]):
        self.label, self.on_eval = label, on_eval

    def start(self, total, completed, last_eval=None) -> None:
        pass

    def update(self, env_steps, sps=None, eval_return=None) -> None:
        pass

    def log_point(self, record) -> None:
        if not _number(record.get("eval/return_mean")):
            return
        print(f"[{self.label}] step={record['env_steps']} return={record['eval/return_mean']:.1f} "
              f"wall={record['train/wall_s']:.0f}s", flush=True)
        self.on_eval()

    def message(self, text: str) -> None:
        print(f"[{self.label}] {text}", flush=True)

    def close(self) -> None:
        pass


def run_ours(algo: str, task: str, num_envs: int, total_env_steps: int, seed: int = 0,
             overrides: dict | None = None, eval_every: int | None = None,
             eval_num_envs: int = 16, config=None, max_wall_s: float | None = None,
             on_update: Callable[[dict], None] | None = None, run_dir: str | None = None,
             devices: int = 1) -> dict:
    """Trains one of our algorithms as ``mpo-jax train`` does, through the run loop
    (:func:`mpo_jax.runs.loop.train`), and returns its eval curve, compile time and
    steady-state env steps/sec (evaluation excluded): :func:`ours_result`.

    The run is an ``mpo-jax train`` run of the same config and seed (same init and
    evaluation keys, so the same curve), with ``eval_at_start`` (an evaluation before the
    first chunk), a log point after every chunk, ``eval_every`` as its evaluation interval
    (default: a tenth of the budget, at least one chunk), one checkpoint at the end and
    ``metrics.jsonl`` as its only logger. It is written to ``run_dir`` (new or empty), or
    to a temporary directory removed afterwards.

    ``config`` (a built Config) takes the place of ``overrides`` (Config field values).
    ``max_wall_s`` stops training (after a last evaluation) at the first chunk end past that
    many seconds since ``init`` once at least two chunks have run (the first one and one
    timed one, so ``train_sps`` is defined); the result then says ``stopped_early: True``,
    so one slow run cannot eat a whole device call. ``on_update`` is called with the result
    so far after every evaluation. On SIGTERM while :func:`stop_on_sigterm`'s handler is
    installed the run stops after its chunk in progress (with a checkpoint, as the loop
    does) and the result so far is returned with ``terminated: True``. A NaN/inf in the
    training metrics, the evaluation or the state ends the run with a NaN evaluation
    appended to the curve and ``diverged`` saying where.

    Raises:
      ValueError: a config or run the loop refuses (before anything compiles).
      KeyboardInterrupt: Ctrl-C.
      RuntimeError: a file of the run could not be written.
    """
    import contextlib
    import signal
    import threading
    from pathlib import Path

    from mpo_jax.agents.registry import get_algorithm
    from mpo_jax.configs import config_to_dict
    from mpo_jax.runs import errors, loop, prepare, stop_signals
    from mpo_jax.runs.errors import UsageError
    from mpo_jax.runs.metrics import read_metrics

    global _sigterm_pending
    alg = get_algorithm(algo)
    if config is None:
        config = alg.config_cls(**(overrides or {}))
    label = f"{algo} {task}"
    if _sigterm_pending and signal.getsignal(signal.SIGTERM) is _on_sigterm:  # came between two runs
        print(f"[{label}] terminated (SIGTERM) before it started", flush=True)
        return ours_result(algo, task, seed, num_envs, config_to_dict(config), [], {}, 0, terminated=True)
    run = _run_config(alg, task, num_envs, total_env_steps, seed, eval_num_envs, devices, eval_at_start=True,
                      log_every_env_steps=1, checkpoint_every_env_steps=total_env_steps)
    temporary = tempfile.TemporaryDirectory(prefix=f"{algo}-run-") if run_dir is None else None
    try:
        root = Path(temporary.name) / "run" if temporary is not None else Path(run_dir)
        try:
            prepared = prepare.prepare_configured_run(alg, run, config, root, loggers=("jsonl",))
        except UsageError as e:
            raise ValueError(f"{label}: {e}") from None
        per_chunk = int(prepared.trainer.env_steps_per_chunk)
        every = eval_every or max(total_env_steps // 10, per_chunk)
        prepared.run_config = dataclasses.replace(prepared.run_config, eval_every_env_steps=every)
        trained = config_to_dict(prepared.algo_config)
        paths = prepared.paths

        def so_far() -> dict:
            return ours_result(algo, task, seed, num_envs, trained, read_metrics(paths.metrics), None, per_chunk)

        lines = _RunLines(label, (lambda: on_update(so_far())) if on_update is not None else (lambda: None))
        # The benchmark scripts' SIGTERM handler becomes the loop's stop request for this run.
        catch = (threading.current_thread() is threading.main_thread()
                 and signal.getsignal(signal.SIGTERM) is _on_sigterm)
        with stop_signals.catch_stop_signals(signals=(signal.SIGTERM,)) if catch else contextlib.nullcontext():
            result = loop.train(prepared, lines, max_wall_s=max_wall_s)
        terminated = result.status == "interrupted" and result.exit_code == errors.EXIT_TERMINATED
        if result.status == "interrupted" and not terminated:
            raise KeyboardInterrupt
        if result.status == "error":
            raise RuntimeError(f"{label}: {result.message}")
        if terminated:
            _sigterm_pending = True  # the script stops at its next check_sigterm / finish_run
            print(f"[{label}] terminated (SIGTERM) at step {result.env_steps}", flush=True)
        elif result.status == "time_limit":
            print(f"[{label}] stopping at step={result.env_steps}: past max_wall_s={max_wall_s:.0f}", flush=True)
        elif result.status == "nan":
            print(f"[{label}] diverged: {result.message}", flush=True)
        return ours_result(algo, task, seed, num_envs, trained, read_metrics(paths.metrics), result.summary,
                           per_chunk, terminated=terminated)
    finally:
        if temporary is not None:
            temporary.cleanup()


def add_out_argument(p, default: str) -> None:
    """``--out`` (a JSON file, refused if it exists) and ``--overwrite``."""
    p.add_argument("--out", default=default, help=f"results JSON (default {default}; refused if it exists, "
                                                  "unless --overwrite)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out")


def claim_out(p, path: str, overwrite: bool = False, inputs=(), resume: bool | None = None) -> None:
    """Checks ``--out`` before any work, with ``p.error`` (exit 2) on a problem: it must
    not be one of ``inputs``, must not exist unless ``overwrite`` (or ``resume``: the
    script adds to it; None where the script has no ``--resume``), and its folder must
    be writable (created if missing)."""
    if any(os.path.abspath(path) == os.path.abspath(i) for i in inputs):
        p.error(f"--out {path} is also an input; choose another --out")
    if os.path.isdir(path):
        p.error(f"--out {path} is a directory; give a file name")
    if os.path.exists(path) and not (overwrite or resume):
        hint = " (or --resume to add to it)" if resume is not None else ""
        p.error(f"--out {path} exists; pass --overwrite to replace it{hint}, or choose another --out")
    folder = os.path.dirname(path) or "."
    try:
        os.makedirs(folder, exist_ok=True)
        tempfile.TemporaryFile(dir=folder).close()
    except OSError as e:
        p.error(f"--out {path}: cannot write there ({e.strerror or e})")


def write_json(path: str, obj: Any) -> None:
    """Writes ``obj`` to ``path`` atomically (:func:`mpo_jax.runs.run_dir.atomic_write_text`),
    so a kill during the write never leaves a torn file in place of the earlier rows."""
    from mpo_jax.runs.run_dir import atomic_write_text

    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    atomic_write_text(path, json.dumps(obj, indent=1, default=str))


def partial_writer(path: str, results: list, device: str) -> Callable[[dict], None]:
    """An ``on_update`` for :func:`run_ours` / :func:`run_brax_peer`: rewrites ``path``
    with the finished results plus the run in progress (marked ``partial: True``)."""
    def write(run: dict) -> None:
        write_json(path, results + [{**run, "device": device, "partial": True}])

    return write


def finish_run(path: str, results: list, run: dict, device: str) -> None:
    """Appends a finished (or terminated) run and writes ``path``; a run cut short by
    SIGTERM ends the script's loop (:class:`Terminated` is raised again)."""
    results.append({**run, "device": device})
    write_json(path, results)
    if run.get("terminated"):
        raise Terminated


def return_at(curve, steps):
    """Return of the last evaluation at or before ``steps`` env steps."""
    best = [r for s, r, _ in curve if s <= steps]
    return best[-1] if best else float("nan")


def print_comparison(results: list[dict], algo: str, peer: str) -> None:
    """Prints each run's rate and curve, then ours against ``peer`` at equal env steps."""
    print()
    for r in results:
        final = r["curve"][-1] if r["curve"] else (0, float("nan"), 0)
        first = f" first_chunk={r['first_chunk_s']:.1f}s" if r.get("first_chunk_s") else ""
        print(f"{r['task']:<20}{r['algo']:<10} sps={r['train_sps']:,.0f}{first} "
              f"return@end={final[1]:.1f} wall={r['wall_s']:.0f}s device={r.get('device', '?')}")
        print("   curve:", " ".join(f"{s / 1e3:.0f}k:{v:.0f}" for s, v, _ in r["curve"]))
    by_task: dict[str, dict[str, dict]] = {}
    for r in results:
        by_task.setdefault(r["task"], {})[r["algo"]] = r
    for task, d in by_task.items():
        if peer in d and algo in d and d[algo]["curve"] and d[peer]["curve"]:
            s_end = min(d[algo]["curve"][-1][0], d[peer]["curve"][-1][0])
            print(f"{task}: at {s_end} steps {algo}={return_at(d[algo]['curve'], s_end):.1f} "
                  f"{peer}={return_at(d[peer]['curve'], s_end):.1f}; sps ratio "
                  f"{d[algo]['train_sps'] / d[peer]['train_sps']:.2f}")


def split_sets(sets: list[str], algos: list[str]) -> dict[str, list[str]]:
    """``--set [algo:]key=value`` entries per algorithm.

    A prefixed entry goes to that algorithm only; a plain ``key=value`` goes to every
    algorithm in ``algos`` whose config has ``key`` (the top-level field).

    Raises:
      ValueError: a prefix names an algorithm not in ``algos``, or a plain key is a
        field of none of them (the message lists their fields).
    """
    from mpo_jax.agents.registry import get_algorithm
    from mpo_jax.configs import field_names

    fields = {a: field_names(get_algorithm(a).config_cls) for a in algos}
    out: dict[str, list[str]] = {a: [] for a in algos}
    for entry in sets:
        head, eq, _ = entry.partition("=")
        if not eq:
            raise ValueError(f"--set {entry!r}: expected [algo:]key=value")
        if ":" in head:
            algo, key = head.split(":", 1)
            if algo not in out:
                raise ValueError(f"--set {entry!r}: algorithm {algo!r} is not one of --algos ({', '.join(algos)})")
            out[algo].append(entry.split(":", 1)[1])
            continue
        targets = [a for a in algos if head.split(".")[0] in fields[a]]
        if not targets:
            allowed = sorted(set().union(*fields.values()))
            raise ValueError(f"--set {entry!r}: {head!r} is a config key of none of {', '.join(algos)}; "
                             f"allowed: {', '.join(allowed)}")
        for a in targets:
            out[a].append(entry)
    return out


def make_config(algo: str, sets: list[str] = (), preset: str | None = None):
    """The algorithm's config as a new run would get it (:func:`mpo_jax.configs.resolve`):
    a preset's algo overrides, then ``key=value`` sets of algorithm config fields.

    Raises:
      ValueError: an unknown preset (the message lists the algorithm's presets) or a
        bad override.
    """
    from mpo_jax.agents.registry import get_algorithm
    from mpo_jax.configs import resolve

    _, config = resolve(get_algorithm(algo), preset, overrides=[f"algo.{s}" for s in sets])
    return config


def check_steps_and_envs(p, steps: int, num_envs: int | None) -> None:
    """``p.error`` (exit 2) unless ``--steps`` and ``--num-envs`` (when given) are >= 1."""
    if steps < 1:
        p.error(f"--steps {steps}: must be >= 1")
    if num_envs is not None and num_envs < 1:
        p.error(f"--num-envs {num_envs}: must be >= 1")


def usage_error(p, e: Exception):
    """``p.error`` with the message of a ``ValueError`` / ``KeyError`` from the up-front checks."""
    p.error(str(e.args[0]) if isinstance(e, KeyError) and e.args else str(e))


def check_config_for_env(algo: str, config, num_envs: int) -> None:
    """The algorithm's checks of ``config`` that depend on the env batch (its ``validate_for_env``)."""
    from mpo_jax.agents.registry import get_algorithm

    check = get_algorithm(algo).validate_for_env
    if check is not None:
        check(config, num_envs)


def hidden_size_fields(config) -> tuple[str, ...]:
    """Names of the config's MLP width fields (``*_hidden_sizes``)."""
    return tuple(f.name for f in dataclasses.fields(config) if f.name.endswith("_hidden_sizes"))


def peak_device_memory() -> int | None:
    """``peak_bytes_in_use`` of the first local device since the process began, or None
    where the backend keeps no such statistic (the CPU backend)."""
    try:
        stats = jax.local_devices()[0].memory_stats()
    except Exception:  # noqa: BLE001 - backends without allocator statistics raise or return None
        return None
    if not stats or "peak_bytes_in_use" not in stats:
        return None
    return int(stats["peak_bytes_in_use"])


def program_memory(compiled) -> dict | None:
    """XLA's static memory estimate of a compiled program (bytes), or None if unavailable."""
    try:
        m = compiled.memory_analysis()
    except Exception:  # noqa: BLE001
        return None
    if m is None:
        return None
    keys = ("argument_size_in_bytes", "output_size_in_bytes", "alias_size_in_bytes", "temp_size_in_bytes",
            "generated_code_size_in_bytes")
    return {k: int(getattr(m, k)) for k in keys if hasattr(m, k)}


def updates_per_iteration(algo: str, config) -> int | None:
    """Gradient steps one iteration takes (the algorithm's ``updates_per_iteration``: MPO's
    ``sgd_steps_per_iteration``, V-MPO's epochs x minibatches); None for algorithms without
    a fixed count (TRPO's CG)."""
    from mpo_jax.agents.registry import get_algorithm

    count = get_algorithm(algo).updates_per_iteration
    return None if count is None else int(count(config))


def measure_train_rate(algo: str, task: str, num_envs: int, chunks: int, config, seed: int = 0,
                       eval_num_envs: int = 4, devices: int | None = None, profile_dir: str | None = None) -> dict:
    """Our steady-state training rate: a timing harness, not a run (no evaluation, no run
    directory, so not :func:`mpo_jax.runs.loop.train`). The trainer is built as a run's is
    (:func:`mpo_jax.runs.prepare.build_trainer`); its ``train_chunk`` is compiled ahead of
    time, run once to warm up, then ``chunks`` chunks are timed back to back.

    Returns:
      ``train_sps`` (env steps/sec), ``updates_per_s`` (gradient steps/sec or None),
      ``compile_s`` (lower + compile of one chunk), ``init_prefill_s`` (init, replay
      prefill and their compilation), ``env_steps_per_chunk``, ``timed_s`` and the
      chunk program's static memory (:func:`program_memory`).

    ``devices`` (MPO, V-MPO) shards the run over that many local devices; ``None`` is
    one device. ``profile_dir``: after the timing, ``chunks`` more chunks run under a profiler
    trace written there; ``profile`` holds its summary (:func:`benchmarks.profile.summarise`) and
    ``profiled_updates`` the gradient steps it covers.

    Raises:
      ValueError: a config or device count the run would refuse; ``chunks`` < 1.
      FloatingPointError: a non-finite metric in the last timed chunk.
    """
    from mpo_jax.agents.registry import get_algorithm
    from mpo_jax.runs.errors import UsageError
    from mpo_jax.runs.metrics import first_non_finite
    from mpo_jax.runs.prepare import build_trainer

    if chunks < 1:
        raise ValueError(f"chunks must be >= 1, got {chunks}")
    alg = get_algorithm(algo)
    run = _run_config(alg, task, num_envs, 1, seed, eval_num_envs, devices or 1)
    try:
        trainer = build_trainer(alg, config, run)
    except UsageError as e:
        raise ValueError(f"{algo} {task}: {e}") from None
    state, init_s = timed(lambda: trainer.init(jax.random.PRNGKey(seed)))
    t0 = time.perf_counter()
    compiled = trainer.train_chunk.lower(state).compile()
    compile_s = time.perf_counter() - t0
    state, _ = jax.block_until_ready(compiled(state))  # warm-up chunk
    t0 = time.perf_counter()
    for _ in range(chunks):
        state, metrics = compiled(state)
    jax.block_until_ready((state, metrics))
    dt = time.perf_counter() - t0
    extra: dict[str, Any] = {}
    if profile_dir is not None:  # after the timing, so the rate is the tracer's-free one
        try:  # a profiler that fails (no CUPTI, a full disk) costs the profile, not the rate
            with profile.capture(profile_dir):
                for _ in range(chunks):
                    state, _ = compiled(state)
                jax.block_until_ready(state)
            extra["profile"] = profile.summarise(profile_dir)
        except Exception as e:
            extra["profile_error"] = f"{type(e).__name__}: {e}"
    bad = first_non_finite(jax.device_get(metrics))
    if bad is not None:
        raise FloatingPointError(f"{algo} on {task}: non-finite metric {bad[0]!r} ({bad[1]})")
    upi = updates_per_iteration(algo, config)
    iters = getattr(config, "iterations_per_chunk", None)
    if "profile" in extra:
        extra["profiled_updates"] = None if upi is None or iters is None else chunks * iters * upi
    return {
        **extra,
        "train_sps": chunks * trainer.env_steps_per_chunk / dt,
        "updates_per_s": None if upi is None or iters is None else chunks * iters * upi / dt,
        "compile_s": compile_s,
        "init_prefill_s": init_s,
        "env_steps_per_chunk": trainer.env_steps_per_chunk,
        "timed_chunks": chunks,
        "timed_s": dt,
        "program_memory": program_memory(compiled),
    }


def parse_peer_sets(entries: list[str], peers: list[str]) -> dict[str, dict]:
    """``--peer-set peer:key=value`` -> ``{peer: {key: value}}``; values parsed as Python literals
    (``16``, ``0.5``, ``True``), anything else kept as a string."""
    import ast

    out: dict[str, dict] = {q: {} for q in peers}
    for entry in entries:
        head, eq, val = entry.partition("=")
        q, colon, key = head.partition(":")
        if not (eq and colon and key):
            raise ValueError(f"--peer-set {entry!r}: expected peer:key=value (peer one of {', '.join(PEERS)})")
        if q not in out:
            raise ValueError(f"--peer-set {entry!r}: peer {q!r} is not one of --peers ({', '.join(peers) or 'none'})")
        try:
            out[q][key] = ast.literal_eval(val)
        except (ValueError, SyntaxError):
            out[q][key] = val
    return out


def off_policy(algo: str) -> bool:
    """Whether ``algo`` learns off-policy (its Brax peer is then SAC, else PPO)."""
    from mpo_jax.agents.registry import get_algorithm

    return get_algorithm(algo).off_policy


def matched_setup(algo: str, task: str, sets: list[str], num_envs: int | None = None) -> tuple[int, list[str]]:
    """Batch shape of ours matching its Brax peer's tuned config on ``task``.

    Off-policy algorithms (MPO) take Brax SAC's ``num_envs``; on-policy ones take
    Brax PPO's ``num_envs`` and, unless ``sets`` sets it, its ``unroll_length``.
    Tasks without a Playground DMC config get 128 (off-policy) or 2048 (on-policy)
    envs and no extra sets. An explicit ``num_envs`` wins.

    Returns:
      ``(num_envs, sets)`` with the matched ``unroll_length=`` appended where used.
    """
    from mpo_jax.agents.registry import get_algorithm
    from mpo_jax.configs import field_names

    peer = "sac" if off_policy(algo) else "ppo"
    sets = list(sets)
    if task.startswith("dmc:"):
        params, _ = peer_params(peer, task)
        if peer == "ppo" and "unroll_length" in field_names(get_algorithm(algo).config_cls) \
                and not any(s.split("=", 1)[0] == "unroll_length" for s in sets):
            sets.append(f"unroll_length={params['unroll_length']}")
        default_envs = int(params["num_envs"])
    else:
        default_envs = 128 if peer == "sac" else 2048
    return (num_envs or default_envs), sets


def ppo_epoch_overrides(task: str, num_timesteps: int, num_evals: int, overrides: dict | None = None) -> dict:
    """Keeps Brax PPO near its budget: lowers ``num_resets_per_eval`` where needed.

    Brax PPO trains ``num_evals - 1`` epochs of at least ``max(num_resets_per_eval, 1)``
    training steps of ``batch_size x unroll_length x num_minibatches x action_repeat``
    env steps each, whatever ``num_timesteps`` says (983,040 x 10 per epoch with the
    DMC config, so 20M steps with 9 evals would train 79M). With ``R`` resets per
    evaluation it trains ``(num_evals - 1) R ceil(N / ((num_evals - 1) per_step R))``
    training steps. This picks the largest ``R`` (at most the tuned one) whose total
    is within 10% of the smallest total any ``R`` gives (20M, 9 evals: R = 3, 23.6M;
    R = 2 would train 31.5M).

    Returns:
      ``overrides`` with ``num_evals`` and, where lowered, ``num_resets_per_eval``.
    """
    params, _ = peer_params("ppo", task)
    params.update(overrides or {})
    per_step = params["batch_size"] * params["unroll_length"] * params["num_minibatches"] * params["action_repeat"]
    epochs = max(num_evals - 1, 1)
    tuned = max(int(params.get("num_resets_per_eval", 0)), 1)
    out = {**(overrides or {}), "num_evals": num_evals}
    if "num_resets_per_eval" in (overrides or {}):
        return out

    def trained(r: int) -> int:  # env steps Brax PPO trains with num_resets_per_eval = r
        return epochs * r * -(-num_timesteps // (epochs * per_step * r)) * per_step

    # The most resets (closest to the tuned value) among the choices that train at most
    # 10% more than the fewest possible.
    fewest = min(trained(r) for r in range(1, tuned + 1))
    best = max(r for r in range(1, tuned + 1) if trained(r) <= 1.1 * fewest)
    if best != tuned:
        out["num_resets_per_eval"] = int(best)
    return out


def check_peer_run(algo: str, task: str, num_timesteps: int, overrides: dict | None = None) -> None:
    """Raises ``ValueError`` (before anything compiles) for a peer run Brax would reject
    with a bare assertion: PPO's ``batch_size x num_minibatches`` not a multiple of
    ``num_envs``, SAC's budget below its replay prefill."""
    params, _ = peer_params(algo, task)
    params.update(overrides or {})
    n = int(params["num_envs"])
    if algo == "ppo" and (params["batch_size"] * params["num_minibatches"]) % n:
        raise ValueError(f"Brax PPO on {task}: batch_size x num_minibatches = "
                         f"{params['batch_size'] * params['num_minibatches']} is not a multiple of num_envs={n}; "
                         "use a num_envs dividing it (sps.py: or --peer-num-envs tuned, --peer-set ppo:batch_size=...)")
    if algo == "sac":
        prefill = -(-int(params["min_replay_size"]) // n) * n * int(params.get("action_repeat", 1))
        if num_timesteps < prefill:
            raise ValueError(f"Brax SAC on {task}: budget {num_timesteps} env steps is below its replay "
                             f"prefill ({prefill}); raise the budget or --peer-set sac:min_replay_size=...")
