"""The host-side train / evaluate loop around an algorithm's :class:`~mpo_jax.agents.base.Trainer`.

Two phases, so that every user mistake is reported before anything compiles:

1. ``prepare_new_run`` / ``prepare_resume`` resolve the algorithm, build and
   validate the configs, check the run directory, build the envs, call
   ``make_trainer`` (which must not compile) and, on resume, restore the checkpoint
   into ``jax.eval_shape(trainer.init, key)``. Every problem raises
   :class:`~mpo_jax.cli.errors.UsageError`.
2. ``train`` loops ``state, metrics = trainer.train_chunk(state)`` until
   ``run_config.total_env_steps``; between chunks it checks the metrics for NaN/inf,
   logs, evaluates and checkpoints at their intervals (and always at the end).

``evaluate_run`` restores a run's latest checkpoint and evaluates the deterministic
policy.
"""

from __future__ import annotations

import dataclasses
import datetime
import inspect
import json
import math
import os
import shutil
import threading
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mpo_jax.agents import registry
from mpo_jax.cli import errors
from mpo_jax.cli import run_lock, stop_signals
from mpo_jax.cli.checkpoint import CheckpointStore, CorruptCheckpointError, abstract_state
from mpo_jax.cli.errors import RunWriteError, UsageError
from mpo_jax.cli.metrics import (
    MetricsFileError,
    MetricsWriter,
    check_metrics,
    eval_points,
    first_non_finite,
    read_metrics,
    to_float,
    truncate_metrics,
)
from mpo_jax.cli.plots import plot_learning_curve
from mpo_jax.cli.progress import PlainProgress, Progress
from mpo_jax.cli import tracking
from mpo_jax.cli.run_dir import (
    RunPaths,
    check_new_run_dir,
    claim_run_dir,
    default_run_dir,
    read_config,
    versions,
    write_config,
    write_json,
)
from mpo_jax.configs import (
    ConfigError,
    RunConfig,
    apply_overrides,
    config_diff,
    config_from_dict,
    config_from_saved_dict,
    config_to_dict,
    field_names,
    parse_override,
    resolve_key,
    saved_defaults,
)

__all__ = [
    "PreparedRun",
    "TrainResult",
    "env_factory",
    "eval_key",
    "evaluate_run",
    "prepare_new_run",
    "prepare_resume",
    "split_overrides",
    "train",
    # building blocks of ``train`` that the sweep runner (mpo_jax.sweep.batched) reuses
    "aot_compile",
    "close_sinks",
    "crossed",
    "env_kwargs",
    "finish_run",
    "float_dict",
    "move_corrupt",
    "nan_report",
    "newest_checkpoint",
    "one_line",
    "read_counter",
    "skipped_note",
    "write_config_doc",
    "write_error_message",
    "write_outputs",
]

# fold_in constant separating the evaluation RNG stream from the trainer's keys.
_EVAL_STREAM = 0x45564C  # "EVL"
# Counter value of the stream used by ``mpo-jax eval`` (train-time evals count up from 0).
_CLI_EVAL_COUNTER = 2**31 - 1
# Counter value of the stream of training-time videos (folded with the env step of each).
_VIDEO_COUNTER = 2**31 - 2


def env_factory(task: str, num_envs: int, **kwargs: Any) -> Any:
    """Builds a ``VecEnv`` with ``mpo_jax.envs.make_env`` (a module attribute so tests can
    substitute a fake env layer)."""
    from mpo_jax.envs import make_env

    return make_env(task, num_envs, **kwargs)


def eval_key(seed: int, counter: int) -> jax.Array:
    """Key of the ``counter``-th evaluation of a run with ``seed`` (raw uint32 key)."""
    return jax.random.fold_in(jax.random.fold_in(jax.random.PRNGKey(seed), _EVAL_STREAM), counter)


def env_kwargs(run: RunConfig) -> dict[str, Any]:
    return {
        "action_repeat": run.action_repeat,
        "episode_length": run.episode_length if run.episode_length > 0 else None,
        "normalize_observations": run.normalize_observations,
        "impl": run.impl,
    }


def one_line(e: BaseException) -> str:
    text = " ".join(str(e).split())
    return text or type(e).__name__


@dataclasses.dataclass
class PreparedRun:
    """A validated run, ready for :func:`train`; nothing has been compiled yet."""

    paths: RunPaths
    run_config: RunConfig
    algorithm: registry.Algorithm
    algo_config: Any
    trainer: Any
    resumed: bool = False
    state: Any = None  # restored TrainState on resume, else None (train() calls init)
    host: dict[str, Any] | None = None
    resume_checkpoint: Path | None = None
    config_doc: dict[str, Any] | None = None
    default_dir: bool = False  # paths.root is a generated name: train() claims a unique one
    notes: tuple[str, ...] = ()  # what preparing changed in the config, shown when training starts
    corrupt_checkpoints: tuple[Path, ...] = ()  # skipped on resume; train() moves them out of checkpoints/
    loggers: tuple[str, ...] = tracking.DEFAULT_LOGGERS  # --logger (metrics.jsonl always)
    wandb: dict[str, Any] | None = None  # {"id", "project"} of the run's W&B run (kept in config.json)
    video: Any = None  # VideoRecorder of --video-every-env-steps (settings kept in config.json), or None


@dataclasses.dataclass
class TrainResult:
    """What :func:`train` returns; ``exit_code`` is the CLI's exit status."""

    status: str  # "completed" | "nan" | "interrupted"
    exit_code: int
    run_dir: Path
    env_steps: int
    iteration: int | None
    summary: dict[str, Any]
    message: str = ""


def get_algorithm(name: str) -> registry.Algorithm:
    """:func:`mpo_jax.agents.registry.get_algorithm`, with errors as :class:`UsageError`."""
    try:
        return registry.get_algorithm(name)
    except ValueError as e:
        raise UsageError(one_line(e)) from None
    except ImportError as e:
        raise UsageError(f"algorithm {name!r} could not be imported: {one_line(e)}") from None


def split_overrides(overrides: Sequence[str], algo_cls: type, algo_name: str = "algorithm") -> tuple[list[str], list[str]]:
    """Sorts ``--set key=value`` strings into (run config, algorithm config) overrides.

    A key is looked up in both configs; ``run.<key>`` / ``algo.<key>`` pick one
    explicitly. Raises :class:`UsageError` for a malformed, unknown or ambiguous key.
    """
    run_keys = set(field_names(RunConfig)) - {"algo"}  # chosen by --algo, so not listed as settable
    algo_keys = set(field_names(algo_cls))
    to_run: list[str] = []
    to_algo: list[str] = []
    for text in overrides:
        try:
            key, value = parse_override(text)
            if key in ("algo", "run.algo"):
                raise UsageError("--set algo=... is not allowed; choose the algorithm with --algo")
            target, key = resolve_key(key, run_keys, algo_keys, algo_name)
        except ConfigError as e:
            raise UsageError(f"--set: {e}") from None
        (to_run if target == "run" else to_algo).append(f"{key}={value}")
    return to_run, to_algo


def resolve_devices(algorithm: registry.Algorithm, run: RunConfig) -> int:
    """How many devices the run trains on (``run.devices``, 0 = all); checked here so that
    a bad count is reported before anything compiles.

    ``devices=0`` on an algorithm whose ``make_trainer`` has no ``devices`` argument
    (no data-parallel version) resolves to 1; an explicit ``devices > 1`` is an error.
    """
    from mpo_jax import parallel

    try:
        n = parallel.resolve_devices(run.devices)
    except ValueError as e:
        raise UsageError(one_line(e)) from None
    supported = "devices" in inspect.signature(algorithm.make_trainer).parameters
    if n > 1 and not supported:
        if run.devices == 0:
            return 1
        raise UsageError(
            f"devices={run.devices}: {algorithm.name} has no data-parallel trainer (mpo and vmpo do); "
            "allowed: devices=1 or 0"
        )
    if run.num_envs % n:
        auto = f" (devices=0 means all {n})" if run.devices == 0 else ""
        raise UsageError(
            f"num_envs={run.num_envs} does not split over {n} devices{auto}; allowed: num_envs a "
            f"multiple of {n}, or set devices to a divisor of {run.num_envs}"
        )
    return n


def _build_trainer(algorithm: registry.Algorithm, algo_config: Any, run: RunConfig,
                   wrap_eval_env: Any = None) -> Any:
    """Envs (train and eval) and ``make_trainer``; errors become :class:`UsageError`.
    ``wrap_eval_env`` (``env -> env``) replaces the evaluation env (a video's recording env)."""
    num_devices = resolve_devices(algorithm, run)
    kwargs = env_kwargs(run)
    try:
        env = env_factory(run.env, run.num_envs, **kwargs)
        eval_env = env_factory(run.env, run.eval_num_envs, **kwargs)
    except ImportError as e:
        raise UsageError(f"the environment layer (mpo_jax.envs) could not be imported: {one_line(e)}") from None
    except (ValueError, KeyError) as e:
        text = str(e.args[0]) if isinstance(e, KeyError) and e.args else one_line(e)
        raise UsageError(f"env {run.env!r}: {text}") from None
    if getattr(env, "num_tasks", 1) > 1 and not getattr(algorithm.config_cls, "MULTI_TASK", False):
        raise UsageError(f"env {run.env!r} is several tasks (a multi-task env); {algorithm.name} trains on one task, "
                         "allowed: one task string, or --algo vmpo")
    if wrap_eval_env is not None:
        eval_env = wrap_eval_env(eval_env)
    try:
        extra = {"devices": num_devices} if num_devices > 1 else {}
        trainer = algorithm.make_trainer(algo_config, env, eval_env, **extra)
    except (ValueError, ConfigError) as e:
        raise UsageError(f"{algorithm.name} config does not work with this run: {one_line(e)}") from None
    for attr in ("init", "train_chunk", "evaluate", "env_steps_per_chunk"):
        if not hasattr(trainer, attr):
            raise TypeError(f"make_trainer of {algorithm.name!r} returned {type(trainer).__name__} without {attr!r}")
    if int(trainer.env_steps_per_chunk) < 1:
        raise UsageError(f"{algorithm.name}: env_steps_per_chunk={trainer.env_steps_per_chunk} must be >= 1")
    check_counter_range(algorithm.name, trainer, run.total_env_steps)
    return trainer


def check_counter_range(name: str, trainer: Any, total_env_steps: int) -> None:
    """Refuses a step budget that the trainer's on-device ``env_steps`` counter cannot hold.

    The last chunk may overshoot ``total_env_steps`` by up to a chunk; past the
    counter's range (int32: 2**31 - 1) it would wrap negative and the run never end.
    Only a budget near the int32 limit pays for the abstract trace of ``init``.
    """
    per_chunk = int(trainer.env_steps_per_chunk)
    last = total_env_steps + per_chunk - 1
    if last <= np.iinfo(np.int32).max:
        return
    counter = getattr(jax.eval_shape(trainer.init, jax.random.PRNGKey(0)), "env_steps", None)
    if counter is None or not jnp.issubdtype(counter.dtype, jnp.integer):
        return
    limit = int(jnp.iinfo(counter.dtype).max) - per_chunk + 1
    if total_env_steps > limit:
        raise UsageError(f"total_env_steps={total_env_steps} is more than {name}'s {counter.dtype} env-step counter "
                         f"can count in chunks of {per_chunk}; allowed: <= {limit}")


def resolve_preset(algorithm: registry.Algorithm, preset: str | None) -> tuple[str | None, dict[str, Any]]:
    """The preset to apply and its ``{"run": ..., "algo": ...}`` overrides.

    ``"auto"`` chooses by the JAX backend, so a bare ``mpo-jax train`` on a laptop
    gets networks sized for a CPU while the same command on a GPU machine gets the
    paper-sized defaults.
    """
    if preset is None or preset == "none":
        return None, {}
    if preset == "auto":
        import jax

        preset = "cpu" if jax.default_backend() == "cpu" else "gpu"
        if preset not in algorithm.presets:
            return None, {}
    if preset not in algorithm.presets:
        allowed = ", ".join(["auto", "none", *sorted(algorithm.presets)])
        raise UsageError(f"unknown preset {preset!r} for {algorithm.name}; allowed: {allowed}")
    return preset, dict(algorithm.presets[preset])


def prepare_new_run(
    algo: str | None = None,
    env: str | None = None,
    steps: int | None = None,
    seed: int | None = None,
    num_envs: int | None = None,
    out: str | Path | None = None,
    overrides: Sequence[str] = (),
    preset: str | None = None,
    devices: int | None = None,
    loggers: str | Sequence[str] | None = None,
    video: Mapping[str, Any] | None = None,
) -> PreparedRun:
    """Validates everything about a new run and builds its trainer (nothing compiles).

    Args:
      algo: algorithm name (default ``RunConfig.algo``, "mpo").
      env, steps, seed, num_envs, devices: shorthands for the run config fields ``env``,
        ``total_env_steps``, ``seed``, ``num_envs``, ``devices``; None keeps the default (the
        algorithm's ``default_run_overrides()`` over ``RunConfig``'s).
      out: run directory; default ``runs/<algo>-<env>-s<seed>-<timestamp>``. Must be new or empty.
      overrides: ``key=value`` strings for the run or the algorithm config.
      preset: name of one of the algorithm's ``PRESETS`` applied under ``overrides``;
        ``"auto"`` picks ``"cpu"`` when JAX has no accelerator and ``"gpu"`` otherwise;
        None or ``"none"`` applies no preset.
      loggers: ``--logger``: a comma-separated string or names from
        :data:`~mpo_jax.cli.tracking.LOGGERS` (default jsonl and tensorboard).
      video: videos during training: ``{"every_env_steps", "episodes", "width", "height"}``
        (see :class:`~mpo_jax.cli.video.VideoSettings`; None values are defaults).

    Raises:
      UsageError: with a one-line message, for any problem.
    """
    chosen_loggers = _loggers(loggers, tracking.DEFAULT_LOGGERS)
    video_settings = _video_settings(None, video)
    algo_name = algo or RunConfig.algo
    algorithm = get_algorithm(algo_name)
    run_sets, algo_sets = split_overrides(overrides, algorithm.config_cls, algorithm.name)
    base: dict[str, Any] = dict(algorithm.default_run_overrides)
    preset_name, preset_values = resolve_preset(algorithm, preset)
    base.update(preset_values.get("run", {}))
    base["algo"] = algorithm.name
    flags = (("env", env, "--env"), ("total_env_steps", steps, "--steps"), ("seed", seed, "--seed"),
             ("num_envs", num_envs, "--num-envs"), ("devices", devices, "--devices"))
    for name, value, _ in flags:
        if value is not None:
            base[name] = value
    try:
        run = apply_overrides(config_from_dict(RunConfig, base), run_sets)
    except (ConfigError, ValueError) as e:
        raise UsageError(one_line(e)) from None
    for name, value, flag in flags:
        if value is not None and getattr(run, name) != value:  # a --set of the same field would silently win
            raise UsageError(f"{flag} {value} and --set {name}={getattr(run, name)} disagree; give only one of them")
    try:
        algo_config = apply_overrides(algorithm.config_cls(**preset_values.get("algo", {})), algo_sets)
        # Checks for new runs only (a saved run that predates one still resumes and evaluates).
        getattr(algo_config, "check_new_run", lambda: None)()
    except (ConfigError, ValueError) as e:
        raise UsageError(f"{algorithm.name} config: {one_line(e)}") from None
    root = Path(out) if out is not None else default_run_dir(algorithm.name, run.env, seed=run.seed)
    if out is not None:  # a generated name that is taken gets a suffix in train() instead
        check_new_run_dir(root)
    trainer = _build_trainer(algorithm, algo_config, run)
    before = int(getattr(trainer, "init_env_steps", 0))
    if run.total_env_steps <= before:
        why = ""
        if hasattr(algo_config, "min_replay_size"):
            per_env = -(-algo_config.min_replay_size // run.num_envs)
            seq = getattr(algo_config, "sequence_length", 0)
            why = (f" (min_replay_size={algo_config.min_replay_size} rounded up to whole unrolls of {run.num_envs} envs)"
                   if per_env >= seq else
                   f" (one sequence_length={seq} per env, rounded up to whole unrolls, for {run.num_envs} envs)")
        raise UsageError(f"total_env_steps={run.total_env_steps} leaves nothing to train: {algorithm.name} collects "
                         f"{before} env steps{why} before its first update; allowed: total_env_steps > {before}")
    notes: list[str] = []
    budget = run.total_env_steps - before
    explicit = any(parse_override(text)[0] == "iterations_per_chunk" for text in algo_sets)  # prefix-free keys
    iterations, fitted = iterations_fitting_budget(algo_config, trainer, budget)
    if iterations is not None and 1 <= fitted < iterations and not explicit:
        # iterations_per_chunk only cuts the run into compiled chunks (log, eval and checkpoint
        # points); learning is the same, so a preset's or default value is lowered to fit.
        notes.append(f"iterations_per_chunk lowered from {algo_config.iterations_per_chunk} to {fitted} so that "
                     f"one chunk fits the {budget} training env steps")
        algo_config = dataclasses.replace(algo_config, iterations_per_chunk=fitted)
        trainer = _build_trainer(algorithm, algo_config, run)
    check_chunk_fits_budget(algorithm, algo_config, trainer, budget)
    recorder = _training_videos(algorithm, algo_config, run, video_settings, resolve_devices(algorithm, run))
    return PreparedRun(paths=RunPaths(root), run_config=run, algorithm=algorithm, algo_config=algo_config,
                       trainer=trainer, default_dir=out is None, notes=tuple(notes), loggers=chosen_loggers,
                       wandb={"id": tracking.new_wandb_id(), "project": None} if "wandb" in chosen_loggers else None,
                       video=recorder)


@dataclasses.dataclass
class VideoRecorder:
    """A trainer whose evaluation env records (:class:`mpo_jax.cli.video.RecordingEnv`),
    built beside the run's own; ``record`` gives the frames of its first episodes."""

    settings: Any
    trainer: Any
    env: Any
    renderer: Any

    def record(self, state: Any, key: jax.Array) -> tuple[dict[str, float], list[Any], list[float]]:
        from mpo_jax.cli import video

        metrics, frames, returns = video.record(self.trainer.evaluate, state, key, self.env, self.renderer)
        return float_dict(metrics), frames, returns

    def close(self) -> None:
        self.renderer.close()


def video_recorder(algorithm: registry.Algorithm, algo_config: Any, run: RunConfig, settings: Any,
                   flag: str = "--video-episodes") -> VideoRecorder:
    """Builds the recording trainer and its renderer (a MuJoCo task checks here that it
    can render headless); nothing compiles.

    Raises:
      UsageError: more episodes than evaluation envs, a task without a renderer, no OpenGL.
    """
    from mpo_jax.cli import video

    if settings.episodes > run.eval_num_envs:
        raise UsageError(f"{flag} {settings.episodes} is more than the run's {run.eval_num_envs} evaluation envs "
                         "(eval_num_envs); allowed: at most that many")
    built: dict[str, Any] = {}

    def wrap(eval_env: Any) -> Any:
        built["renderer"] = video.make_renderer(eval_env, settings.width, settings.height)
        built["env"] = video.RecordingEnv(eval_env, built["renderer"], settings.episodes)
        return built["env"]

    trainer = _build_trainer(algorithm, algo_config, dataclasses.replace(run, devices=1), wrap_eval_env=wrap)
    return VideoRecorder(settings, trainer, built["env"], built["renderer"])


def _training_videos(algorithm: registry.Algorithm, algo_config: Any, run: RunConfig, settings: Any,
                     num_devices: int) -> VideoRecorder | None:
    if settings is None or settings.every_env_steps is None:
        return None
    if num_devices > 1:
        raise UsageError(f"--video-every-env-steps records on one device, but this run trains on {num_devices}; "
                         "allowed: devices=1 (or record afterwards with mpo-jax eval RUN --video)")
    return video_recorder(algorithm, algo_config, run, settings)


def _video_settings(saved: Any, given: Mapping[str, Any] | None) -> Any:
    """The run's video settings: ``config.json``'s (``saved``) with the flags ``given``
    (``every_env_steps``, ``episodes``, ``width``, ``height``; None values not given) over them."""
    from mpo_jax.cli.video import VideoSettings

    given = {k: v for k, v in (given or {}).items() if v is not None}
    if given.get("every_env_steps") == 0:  # --video-every-env-steps 0: no videos (also on a resume)
        return None
    base = VideoSettings.from_dict(saved)
    if base is None and not given:
        return None
    if base is None and "every_env_steps" not in given:
        flags = ", ".join("--video-size" if k in ("width", "height") else f"--video-{k.replace('_', '-')}"
                          for k in given)
        raise UsageError(f"{flags} without --video-every-env-steps: training records no videos (for a video of a "
                         "checkpoint: mpo-jax eval RUN --video)")
    return VideoSettings(**{**(base.to_dict() if base is not None else {}), **given})


def _loggers(given: str | Sequence[str] | None, default: Sequence[str]) -> tuple[str, ...]:
    """``--logger`` (or ``default``) parsed and checked: a missing package is refused here."""
    chosen = tracking.parse_loggers(given if given is not None else default)
    tracking.check_loggers(chosen)
    return chosen


def iterations_fitting_budget(algo_config: Any, trainer: Any, budget: int) -> tuple[int | None, int]:
    """``(iterations_per_chunk, the most iterations whose chunk is at most twice budget)``;
    ``(None, 0)`` for a config without ``iterations_per_chunk``."""
    iterations = getattr(algo_config, "iterations_per_chunk", None)
    if not iterations:
        return None, 0
    per_iteration = int(trainer.env_steps_per_chunk) // int(iterations)
    return int(iterations), (2 * budget) // per_iteration


def check_chunk_fits_budget(algorithm: registry.Algorithm, algo_config: Any, trainer: Any, budget: int) -> None:
    """Refuses a run whose one compiled chunk is more than twice its training budget:
    runs end on whole chunks, so it would train (and compile for) far more than asked."""
    per_chunk = int(trainer.env_steps_per_chunk)
    if per_chunk <= 2 * budget:
        return
    iterations, fitted = iterations_fitting_budget(algo_config, trainer, budget)
    if iterations is not None:
        shape = f"iterations_per_chunk={iterations} x {per_chunk // iterations} env steps per iteration"
        fix = (f"lower iterations_per_chunk (>= 1; {fitted} fits) or the env steps per iteration "
               "(num_envs, unroll_length)" if fitted >= 1 else
               "lower the env steps per iteration (num_envs, unroll_length)")
    else:
        shape, fix = "one chunk", "lower the chunk size"
    raise UsageError(f"{algorithm.name}: one chunk is {per_chunk} env steps ({shape}), more than twice the {budget} "
                     f"training env steps asked for (runs end on whole chunks); {fix}, or raise --steps")


def _load_run(run_dir: str | Path) -> tuple[RunPaths, RunConfig, registry.Algorithm, Any, dict[str, Any]]:
    paths = RunPaths(Path(run_dir))
    run, algo_dict, doc = read_config(paths)
    algorithm = get_algorithm(run.algo)
    try:
        algo_config = config_from_saved_dict(algorithm.config_cls, algo_dict)
    except (ConfigError, ValueError) as e:
        other = _algorithms_of(algo_dict, besides=algorithm.name)
        if other:
            raise UsageError(f"{paths.config}: 'algo' is {run.algo!r} but its algo_config is a {other} config (was "
                             f"'algo' edited?); a run continues and evaluates only with the algorithm it was "
                             f"trained with") from None
        raise UsageError(f"{paths.config}: {algorithm.name} config: {one_line(e)}") from None
    return paths, run, algorithm, algo_config, doc


def _algorithms_of(algo_dict: dict[str, Any], besides: str) -> str:
    """The algorithms (other than ``besides``) whose config reads ``algo_dict``, as "a / b"."""
    names = []
    for name in registry.available_algorithms():
        if name == besides:
            continue
        try:
            config_from_saved_dict(get_algorithm(name).config_cls, algo_dict)
        except Exception:  # another algorithm's config class refuses it in its own way
            continue
        names.append(name)
    return " / ".join(names)


def _restore_latest(paths: RunPaths, trainer: Any, run: RunConfig, read_only: bool, step: int | None = None,
                    check_host: Any = None):
    """``(step, state, host, path, skipped)``: the newest checkpoint (or ``step``) restored.

    Without ``step``, a checkpoint whose files fail its checksum manifest is skipped for
    the next older one; ``skipped`` lists ``(path, reason)`` of those. An explicit
    ``step`` that fails is an error, and so is a run none of whose checkpoints passes.
    """
    if not paths.checkpoints.is_dir():
        raise UsageError(f"{paths.root} has no checkpoints/ directory; nothing to restore")
    store = CheckpointStore(paths.checkpoints, keep=run.keep_checkpoints, read_only=read_only)
    skipped: list[tuple[Path, str]] = []
    try:
        steps = store.steps()
        if not steps:
            raise UsageError(f"no checkpoint found in {paths.checkpoints}: the run stopped (or is still compiling) "
                             f"before its first checkpoint, so there is nothing to continue; start it afresh with "
                             f"another --out, or delete {paths.root} and reuse the name")
        if step is not None and step not in steps:
            raise UsageError(f"no checkpoint at step {step} in {paths.checkpoints}; available: {', '.join(map(str, steps))}")
        target = abstract_state(trainer.init, jax.random.PRNGKey(run.seed),
                                shardings=getattr(trainer, "state_sharding", None))
        for candidate in ([step] if step is not None else steps[::-1]):
            try:
                state, host = store.restore(candidate, target, check_host=check_host)
            except CorruptCheckpointError as e:
                if step is not None:
                    others = [s for s in steps if s != step]
                    raise UsageError(f"{e}; other checkpoints: {', '.join(map(str, others)) or 'none'} "
                                     "(--step picks one; without --step the newest that passes is used)") from None
                skipped.append((e.where, e.reason))
                continue
            step = candidate
            break
        else:
            listed = "; ".join(f"{where.name}: {reason}" for where, reason in skipped)
            raise UsageError(f"no checkpoint of {paths.root} passes its checksums ({listed}): their files changed "
                             "after they were written (disk or copy damage); restore them from a copy, or start "
                             "the run afresh")
    finally:
        store.close()
    return step, state, host, store.path(step), skipped


def skipped_note(skipped: Sequence[tuple[Path, str]], used: Path, moved: str = "") -> str:
    """One line naming the corrupt checkpoints passed over for ``used``."""
    names = ", ".join(f"{where} ({reason})" for where, reason in skipped)
    return f"skipped corrupt checkpoint{'s' * (len(skipped) > 1)} {names}{moved}; using {used}"


def prepare_resume(run_dir: str | Path, steps: int | None = None, devices: int | None = None,
                   loggers: str | Sequence[str] | None = None, video: Mapping[str, Any] | None = None) -> PreparedRun:
    """Validates a run directory, rebuilds its trainer and restores its latest checkpoint.

    Args:
      run_dir: a directory written by :func:`train`.
      steps: new ``total_env_steps`` (None keeps the saved one).
      devices: new ``devices`` (None keeps the saved one); the state is global, so a
        run may continue on another number of devices.
      loggers: ``--logger`` (None: those the run logged to, recorded in ``config.json``).
        A run that logged to W&B before continues the same W&B run.
      video: video settings given again (None values: those in ``config.json``).

    Raises:
      UsageError: not a run, unreadable config, missing/corrupt/mismatched checkpoint,
        or ``steps`` not beyond the checkpoint.
    """
    paths, run, algorithm, algo_config, doc = _load_run(run_dir)
    saved = doc.get("loggers")
    chosen_loggers = _loggers(loggers, saved if isinstance(saved, list) and saved else tracking.DEFAULT_LOGGERS)
    wandb = doc.get("wandb") if isinstance(doc.get("wandb"), dict) and doc["wandb"].get("id") else None
    if "wandb" in chosen_loggers and wandb is None:
        wandb = {"id": tracking.new_wandb_id(), "project": None}
    video_settings = _video_settings(doc.get("video"), video)
    if jax.process_index() == 0:  # before anything is read for writing (train() takes the lock)
        run_lock.check_unlocked(paths.root)
    try:
        check_metrics(paths.metrics)  # before anything is rewritten or compiled
    except MetricsFileError as e:
        raise UsageError(str(e)) from None
    for name, value in (("total_env_steps", steps), ("devices", devices)):
        if value is not None:
            try:
                run = dataclasses.replace(run, **{name: value})
            except ValueError as e:
                raise UsageError(one_line(e)) from None
    trainer = _build_trainer(algorithm, algo_config, run)
    recorder = _training_videos(algorithm, algo_config, run, video_settings, resolve_devices(algorithm, run))
    step, state, host, where, skipped = _restore_latest(
        paths, trainer, run, read_only=False,
        check_host=lambda h, where: check_trained_config(h, run, algo_config, paths, where),
    )
    if steps is not None and steps <= step:
        raise UsageError(
            f"--steps {steps} is not beyond the {step} env steps of the latest checkpoint ({where}); "
            "give a larger total"
        )
    notes = ()
    if skipped:  # train() moves them out of checkpoints/: the resumed run saves those steps again
        notes = (skipped_note(skipped, where, f", to be moved to {paths.corrupt_checkpoints}/"),)
    return PreparedRun(
        paths=paths, run_config=run, algorithm=algorithm, algo_config=algo_config, trainer=trainer,
        resumed=True, state=state, host=host, resume_checkpoint=where, config_doc=doc, notes=notes,
        corrupt_checkpoints=tuple(where for where, _ in skipped), loggers=chosen_loggers, wandb=wandb,
        video=recorder,
    )


# Run fields a resume may change (``--steps``, ``--devices``); every other field of the
# config a checkpoint was trained with must still be in config.json.
RESUMABLE_FIELDS = ("total_env_steps", "devices")


def trained_config(run: RunConfig, algo_config: Any) -> dict[str, Any]:
    """The config a checkpoint records (in its host state), less :data:`RESUMABLE_FIELDS`."""
    return {"run": {k: v for k, v in config_to_dict(run).items() if k not in RESUMABLE_FIELDS},
            "algo_config": config_to_dict(algo_config)}


def check_trained_config(host: Mapping[str, Any], run: RunConfig, algo_config: Any, paths: RunPaths,
                         where: Path) -> None:
    """Raises UsageError when ``config.json`` no longer holds the config the checkpoint
    ``where`` was trained with (a hand edit). Checkpoints that predate the record pass."""
    saved = host.get("config")
    if not isinstance(saved, Mapping):
        return
    trained_algo = saved.get("run", {}).get("algo")
    if trained_algo is not None and trained_algo != run.algo:  # say that first, not every key of two configs
        raise UsageError(f"checkpoint {where} was trained with algo {trained_algo!r}, but {paths.config} is a "
                         f"{run.algo!r} run; a run continues and evaluates only with the algorithm it was trained "
                         f"with (move the checkpoint back to its own run directory)")
    now = json.loads(json.dumps(trained_config(run, algo_config)))  # tuples -> lists, as saved
    # A field added to a config after the checkpoint was written is absent from its record:
    # at its saved default (the legacy value where the config declares one) it is the
    # behaviour the checkpoint was trained with.
    defaults = json.loads(json.dumps({"run": saved_defaults(RunConfig),
                                      "algo_config": saved_defaults(type(algo_config))}))
    diff = []
    for section in ("run", "algo_config"):
        old = saved.get(section, {})
        new = {k: v for k, v in now[section].items()
               if k in old or defaults[section].get(k, _MISSING) != v}
        diff += config_diff(old, new, f"{section}.")
    if diff:
        raise UsageError(f"{paths.config} differs from the config checkpoint {where} was trained with "
                         f"({'; '.join(diff)}); restore config.json, or start a new run for another config "
                         f"(a resume may change only {', '.join(RESUMABLE_FIELDS)}, through --steps/--devices)")


_MISSING = object()


def read_counter(state: Any, name: str) -> int | None:
    value = getattr(state, name, None)
    if value is None and isinstance(state, Mapping):
        value = state.get(name)
    if value is None:
        return None
    return int(np.asarray(jax.device_get(value)).reshape(-1)[0])


def crossed(before: int, after: int, every: int) -> bool:
    return after // every > before // every


@jax.jit
def _leaves_finite(leaves: list[Any]) -> Any:
    return jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves])


def first_non_finite_leaf(tree: Any) -> tuple[str, float] | None:
    """``(path, value)`` of the first floating-point leaf of ``tree`` holding a NaN or inf.

    One jitted reduction per leaf on the device, so a state with a large replay
    buffer is not copied to the host; only a failing leaf is fetched, to name the
    offending value. Integer and boolean leaves cannot hold a NaN and are skipped.
    """
    flat = [(path, x) for path, x in jax.tree_util.tree_flatten_with_path(tree)[0]
            if jnp.issubdtype(jnp.result_type(x), jnp.inexact)]
    if not flat:
        return None
    ok = np.asarray(jax.device_get(_leaves_finite([x for _, x in flat])))
    if ok.all():
        return None
    path, x = flat[int(np.argmin(ok))]
    arr = np.asarray(jax.device_get(x))
    return jax.tree_util.keystr(path), float(arr[~np.isfinite(arr)].reshape(-1)[0])


def aot_compile(fn: Any, *args: Any) -> float | None:
    """Seconds to lower and compile jitted ``fn`` for ``args`` (the executable lands in
    jit's cache, so the next call does not compile again); None if ``fn`` is not jitted."""
    lower = getattr(fn, "lower", None)
    if lower is None:
        return None
    t0 = time.perf_counter()
    lower(*args).compile()
    return time.perf_counter() - t0


class _CompileAhead:
    """:func:`aot_compile` of ``fn(*args)`` in a daemon thread; :meth:`result` waits for it and
    returns its seconds (None for a function that is not jitted) or raises what it raised."""

    def __init__(self, fn: Any, *args: Any):
        self._out: list[Any] = []
        self._thread = threading.Thread(target=self._run, args=(fn, args), name="mpo-jax-compile", daemon=True)
        self._thread.start()

    def _run(self, fn: Any, args: tuple) -> None:
        try:
            self._out.append((aot_compile(fn, *args), None))
        except BaseException as e:  # handed to the caller by result()
            self._out.append((None, e))

    def result(self) -> float | None:
        self._thread.join()
        seconds, error = self._out[0]
        if error is not None:
            raise error
        return seconds


def write_config_doc(prepared: PreparedRun) -> None:
    run = prepared.run_config
    tracked: dict[str, Any] = {"loggers": list(prepared.loggers)}
    if prepared.wandb is not None:
        tracked["wandb"] = dict(prepared.wandb)
    tracked["video"] = prepared.video.settings.to_dict() if prepared.video is not None else None
    if not (prepared.resumed and prepared.config_doc is not None):
        write_config(prepared.paths, run, prepared.algo_config, extra={
            "devices": [str(d.device_kind) for d in jax.devices()],
            "env_steps_per_chunk": int(prepared.trainer.env_steps_per_chunk),
            **tracked,
        })
        return
    # A resumed run keeps its original document and records the resume.
    doc = dict(prepared.config_doc)
    doc.update(tracked)
    doc["run"] = config_to_dict(run)
    doc.setdefault("resumes", []).append({
        "at": datetime.datetime.now().isoformat(timespec="seconds"),
        "from_checkpoint": str(prepared.resume_checkpoint),
        "total_env_steps": run.total_env_steps,
        "versions": versions(),
    })
    write_json(prepared.paths.config, doc)


def float_dict(metrics: Mapping[str, Any]) -> dict[str, float]:
    return {k: to_float(v) for k, v in metrics.items()}


def train(prepared: PreparedRun, progress: Progress | None = None) -> TrainResult:
    """Trains a prepared run to ``run_config.total_env_steps``.

    Writes ``config.json``, ``metrics.jsonl``, ``tb/``, ``checkpoints/``,
    ``learning_curve.png`` and ``summary.json`` under ``prepared.paths.root``, holding
    the directory's lock (:mod:`mpo_jax.cli.run_lock`) all the while.

    Returns:
      A :class:`TrainResult`: status "completed" (exit 0), "nan" (exit 3: a metric was
      non-finite; that state is not checkpointed), "interrupted" (a stop signal, see
      :mod:`mpo_jax.cli.stop_signals`: a checkpoint at the step it stopped, exit 128 +
      the signal's number; or a bare ``KeyboardInterrupt``, exit 130, no checkpoint) or
      "error" with exit 74 when a file of the run could not be written.

    Raises:
      RunLockedError: another process is writing the run directory (nothing was written).
    """
    paths, run = prepared.paths, prepared.run_config
    progress = progress or PlainProgress()
    if prepared.resumed:
        done_steps = int((prepared.host or {}).get("env_steps", read_counter(prepared.state, "env_steps") or 0))
        if done_steps >= run.total_env_steps:
            # Nothing to train: leave the run directory exactly as it is.
            message = (f"run already at {done_steps} env steps >= total_env_steps {run.total_env_steps}; "
                       "nothing to do (give a larger --steps to continue)")
            progress.message(message)
            try:
                summary = json.loads(paths.summary.read_text()) if paths.summary.exists() else {}
            except (OSError, ValueError):  # a torn summary.json does not change that the run is done
                summary = {}
            return TrainResult("completed", errors.EXIT_OK, paths.root, done_steps,
                               (prepared.host or {}).get("iteration"), summary, message)
    sig = stop_signals.requested()
    if sig is not None:  # asked to stop while the run was being prepared: write nothing
        start = int((prepared.host or {}).get("env_steps", 0)) if prepared.resumed else 0
        message = (f"stopped by {stop_signals.signal_name(sig)} before training began; "
                   f"{'the run is as it was' if prepared.resumed else 'nothing was written'}")
        return TrainResult("interrupted", stop_signals.exit_code(sig), paths.root, start, None, {}, message)
    root = claim_run_dir(paths.root, unique=prepared.default_dir and not prepared.resumed)
    if root != paths.root:
        prepared.paths = paths = RunPaths(root)
    try:
        # Multi-host runs share one directory: process 0 holds its lock for all of them.
        lock = run_lock.acquire(root, "train") if jax.process_index() == 0 else None
    except RunWriteError as e:
        return _not_started(prepared, e)
    try:
        return _train_locked(prepared, progress)
    finally:
        if lock is not None:
            lock.release()


def _not_started(prepared: PreparedRun, e: RunWriteError) -> TrainResult:
    """The result of a run refused by a failed write before its first chunk (nothing of
    an earlier run changed: config.json and metrics.jsonl are replaced atomically)."""
    again = (f"run the same command again" if prepared.resumed or not prepared.default_dir
             else "start it again")
    message = f"{e}; the run did not start: {e.hint()}, then {again}"
    start = int((prepared.host or {}).get("env_steps", 0)) if prepared.resumed else 0
    return TrainResult("error", errors.EXIT_IO, prepared.paths.root, start, None, {}, message)


def write_error_message(e: RunWriteError, env_steps: int, last_checkpoint: Path | None, root: Path) -> str:
    """One line for a run stopped by a failed write: what failed, where the run stopped,
    the last checkpoint on disk and how to continue."""
    if last_checkpoint is not None:
        nxt = f"last good checkpoint: {last_checkpoint}; {e.hint()}, then continue with: mpo-jax train --resume {root}"
    else:
        nxt = f"no checkpoint was saved; {e.hint()}, then start the run again"
    return f"{e} at env step {env_steps}: the run stopped; {nxt}"


def newest_checkpoint(paths: RunPaths) -> Path | None:
    """The newest checkpoint orbax committed (``checkpoints/<step>/``), or None."""
    if not paths.checkpoints.is_dir():
        return None
    steps = sorted(int(p.name) for p in paths.checkpoints.iterdir() if p.name.isdigit() and p.is_dir())
    return paths.checkpoints / str(steps[-1]) if steps else None


def move_corrupt(paths: RunPaths, checkpoints: Sequence[Path]) -> None:
    """Moves checkpoints that failed their checksums to ``corrupt_checkpoints/`` (the
    resumed run saves those steps again; orbax would refuse an existing step)."""
    for where in checkpoints:
        if not where.is_dir():
            continue
        dest = paths.corrupt_checkpoints / where.name
        n = 2
        while dest.exists():
            dest, n = paths.corrupt_checkpoints / f"{where.name}-{n}", n + 1
        try:
            dest.parent.mkdir(exist_ok=True)
            os.rename(where, dest)
        except OSError as e:
            raise RunWriteError(dest, e) from None


def _start_wandb(prepared: PreparedRun) -> tuple[tracking.WandbRun | None, TrainResult | None]:
    """``(the run's W&B run, None)``, or ``(None, the result of a run that did not start)``
    when W&B refuses it (then nothing of this attempt is left in the run directory)."""
    if prepared.wandb is None or "wandb" not in prepared.loggers or jax.process_index() != 0:
        return None, None
    root, run = prepared.paths.root, prepared.run_config
    existed = (root / "wandb").exists()
    config = {"algo": run.algo, "run": config_to_dict(run), "algo_config": config_to_dict(prepared.algo_config)}
    try:
        wandb_run = tracking.WandbRun(root, prepared.wandb["id"], root.name, prepared.wandb.get("project"), config,
                                      prepared.resumed)
    except tracking.WandbStartError as e:
        if not existed:  # what this attempt wrote (a resumed run keeps its earlier W&B files)
            shutil.rmtree(root / "wandb", ignore_errors=True)
        start = int((prepared.host or {}).get("env_steps", 0)) if prepared.resumed else 0
        message = (f"W&B could not start the run ({e}); nothing was trained: run `wandb login` or set "
                   "WANDB_API_KEY, or log offline with WANDB_MODE=offline (upload later with wandb sync), or leave "
                   "wandb out of --logger")
        return None, TrainResult("error", errors.EXIT_USAGE, root, start, None, {}, message)
    prepared.wandb = {**prepared.wandb, "project": wandb_run.project}
    return wandb_run, None


def _train_locked(prepared: PreparedRun, progress: Progress) -> TrainResult:
    paths, run, trainer = prepared.paths, prepared.run_config, prepared.trainer
    per_chunk = int(trainer.env_steps_per_chunk)
    wandb_run, refused = _start_wandb(prepared)
    if refused is not None:
        return refused
    if wandb_run is not None:
        progress.message(f"logging to {wandb_run.where}")

    def drop_wandb() -> None:  # the run did not get to its metrics writer, which finishes it
        if wandb_run is not None:
            try:
                wandb_run.finish(failed=True)
            except Exception:
                pass

    try:
        write_config_doc(prepared)
        move_corrupt(paths, prepared.corrupt_checkpoints)
        if prepared.resumed:
            truncate_metrics(paths.metrics, int((prepared.host or {}).get("env_steps", 0)))
    except RunWriteError as e:
        drop_wandb()
        return _not_started(prepared, e)

    t_process = time.perf_counter()
    if prepared.resumed:
        state, host = prepared.state, dict(prepared.host or {})
        prepared.state = None  # do not keep a second reference to (possibly donated) buffers
        env_steps = int(host.get("env_steps", read_counter(state, "env_steps") or 0))
        last_checkpoint: Path | None = prepared.resume_checkpoint
        saved_at: int | None = env_steps
    else:
        try:
            progress.message("initialising (env reset, parameters, replay prefill where the algorithm has one) ...")
            state = trainer.init(jax.random.PRNGKey(run.seed))
        except BaseException as e:  # e.g. the first env reset or replay prefill fails: say so in the run dir
            drop_wandb()
            stopped = isinstance(e, KeyboardInterrupt)
            write_json(paths.summary, {"run_dir": str(paths.root), "algo": run.algo, "env": run.env,
                                       "status": "interrupted" if stopped else "error", "env_steps": 0,
                                       "message": "interrupted in init" if stopped
                                       else f"init failed: {type(e).__name__}: {one_line(e)}"})
            raise
        host = {}
        env_steps = read_counter(state, "env_steps") or 0
        last_checkpoint = None
        saved_at = None
    host["config"] = trained_config(run, prepared.algo_config)
    host.setdefault("eval_counter", 0)
    host.setdefault("wall_s", 0.0)
    host.setdefault("last_logged_env_steps", None)
    host.setdefault("best_eval_return", None)
    host.setdefault("last_eval", None)
    iteration = read_counter(state, "iteration")
    wall_base = float(host["wall_s"])

    def wall_now() -> float:
        return wall_base + (time.perf_counter() - t_process)

    summary: dict[str, Any] = {"run_dir": str(paths.root), "algo": run.algo, "env": run.env,
                               "total_env_steps": run.total_env_steps, "env_steps_per_chunk": per_chunk}
    try:
        writer = MetricsWriter(paths.metrics, paths.tensorboard if "tensorboard" in prepared.loggers else None,
                               purge_after_step=env_steps if prepared.resumed else None, wandb=wandb_run,
                               note=progress.message)
    except RunWriteError as e:
        return _not_started(prepared, e)
    if not prepared.resumed:
        try:
            writer.write_config(env_steps, {"algo": run.algo, "run": config_to_dict(run),
                                            "algo_config": config_to_dict(prepared.algo_config)})
        except RunWriteError as e:
            writer.mark_failed()
            try:
                writer.close()
            except RunWriteError:
                pass
            return _not_started(prepared, e)
    try:
        store = CheckpointStore(paths.checkpoints, keep=run.keep_checkpoints)
    except RunWriteError as e:
        writer.mark_failed()
        writer.close()
        return _not_started(prepared, e)
    shown_eval = None
    if prepared.resumed:  # the last evaluation before this process, shown until the next one
        points = eval_points(read_metrics(paths.metrics))
        shown_eval = (points[-1][0], points[-1][1]) if points else None
    progress.start(run.total_env_steps, env_steps, last_eval=shown_eval)
    status, exit_code, message = "completed", errors.EXIT_OK, ""
    write_error: RunWriteError | None = None
    compile_s: float | None = None

    recorder = prepared.video

    def record_video(at: int) -> None:
        """A video of the policy at env step ``at`` into videos/, TensorBoard and W&B."""
        from mpo_jax.cli import video

        _, frames, returns = recorder.record(state, jax.random.fold_in(eval_key(run.seed, _VIDEO_COUNTER), at))
        path = video.free_path(paths.videos / f"train-{at}.gif")
        gif = video.write_video(path, frames, recorder.renderer.fps)
        writer.write_video(at, "video/eval", path, gif, frames[0].shape[:2])
        progress.message(f"video {path} ({len(frames)} frames, return " + ", ".join(f"{r:.1f}" for r in returns) + ")")

    def stop(sig: int) -> tuple[str, int, str]:
        """Status, exit code and message of a run stopped by ``sig``, with a checkpoint of
        the current state (unless this step has one, or the state is not finite)."""
        nonlocal last_checkpoint, saved_at, state
        if saved_at != env_steps:
            bad = first_non_finite_leaf(state)
            if bad is not None:
                state = None
                return nan_report(bad, (iteration, iteration), env_steps, last_checkpoint, summary,
                                  where="training state")
            host.update(env_steps=env_steps, iteration=iteration, wall_s=wall_now())
            last_checkpoint, saved_at = store.save(env_steps, state, host), env_steps
        return ("interrupted", stop_signals.exit_code(sig),
                f"stopped by {stop_signals.signal_name(sig)} at env step {env_steps}; checkpoint {last_checkpoint}; "
                f"continue with: mpo-jax train --resume {paths.root}")

    try:
        if env_steps >= run.total_env_steps:
            message = f"run already at {env_steps} env steps >= total_env_steps {run.total_env_steps}; nothing to do"
            progress.message(message)
        else:
            end = env_steps + -(-(run.total_env_steps - env_steps) // per_chunk) * per_chunk
            rounded = f"; whole chunks end at {end}" if end != run.total_env_steps else ""
            start = f"{env_steps}" if prepared.resumed or not env_steps else f"{env_steps} (collected before learning)"
            progress.message(
                f"{'resuming' if prepared.resumed else 'training'} {run.algo} on {run.env} -> {paths.root} "
                f"({per_chunk} env steps per chunk, from {start} to {run.total_env_steps}{rounded})"
            )
            for note in prepared.notes:
                progress.message(note)
            # The evaluation compiles in a second thread while this one compiles the chunk (XLA
            # releases the GIL: on a multi-core host the two take about as long as the longer one);
            # it finishes before the first chunk runs, which donates the state it was lowered with.
            progress.message("compiling train_chunk and the evaluation ...")
            eval_compile = _CompileAhead(trainer.evaluate, state, eval_key(run.seed, int(host["eval_counter"])))
            compile_s = aot_compile(trainer.train_chunk, state)
            eval_compile_s = eval_compile.result()
            if compile_s is not None:
                progress.message(f"compiled train_chunk in {compile_s:.1f}s"
                                 + (f", the evaluation in {eval_compile_s:.1f}s beside it" if eval_compile_s else ""))
            first_chunk_is_compile = compile_s is None
            summary["compile_s"] = compile_s
            pending_first_record = {"train/compile_s": compile_s} if compile_s is not None else {}
            eval_compiled = False
            sps_steps, sps_time = 0, 0.0
            warmup: tuple[int, float] | None = None
            sig = stop_signals.requested()
            if sig is not None:  # came during init or compilation
                status, exit_code, message = stop(sig)
            while sig is None and env_steps < run.total_env_steps:
                before = env_steps
                t0 = time.perf_counter()
                new_state, metrics = trainer.train_chunk(state)
                jax.block_until_ready((new_state, metrics))
                chunk_s = time.perf_counter() - t0
                metrics = jax.device_get(metrics)
                env_steps = read_counter(new_state, "env_steps")
                env_steps = before + per_chunk if env_steps is None else env_steps
                counted = read_counter(new_state, "iteration")
                iteration_before, iteration = iteration, (counted if counted is not None else iteration)
                bad = first_non_finite(metrics)
                if bad is not None:
                    state = None
                    status, exit_code, message = nan_report(bad, (iteration_before, iteration), env_steps,
                                                            last_checkpoint, summary)
                    break
                state = new_state
                del new_state
                if first_chunk_is_compile:
                    compile_s, first_chunk_is_compile = chunk_s, False
                    summary["compile_s"] = compile_s
                    pending_first_record = {"train/compile_s": compile_s}
                elif warmup is None:
                    # The first execution pays one-time costs (allocation, first
                    # transfers): it only counts when it is all a log window holds.
                    warmup = (env_steps - before, chunk_s)
                else:
                    sps_steps += env_steps - before
                    sps_time += chunk_s
                final = env_steps >= run.total_env_steps
                do_log = final or crossed(before, env_steps, run.log_every_env_steps)
                do_eval = final or crossed(before, env_steps, run.eval_every_env_steps)
                do_ckpt = final or crossed(before, env_steps, run.checkpoint_every_env_steps)
                if sps_time > 0:
                    sps = sps_steps / sps_time
                elif warmup is not None and warmup[1] > 0:
                    sps = warmup[0] / warmup[1]
                else:
                    sps = None
                eval_metrics: dict[str, float] = {}
                if do_eval:
                    key = eval_key(run.seed, int(host["eval_counter"]))
                    record_eval_compile = None
                    if not eval_compiled:
                        record_eval_compile = eval_compile_s
                        eval_compiled = True
                    t_eval = time.perf_counter()
                    eval_metrics = float_dict(jax.device_get(trainer.evaluate(state, key)))
                    eval_metrics["eval/wall_s"] = time.perf_counter() - t_eval
                    if record_eval_compile is not None:
                        eval_metrics["eval/compile_s"] = record_eval_compile
                    host["eval_counter"] = int(host["eval_counter"]) + 1
                    bad = first_non_finite({k: v for k, v in eval_metrics.items() if k.startswith("eval/")})
                    if bad is not None:
                        state = None
                        status, exit_code, message = nan_report(bad, (iteration_before, iteration), env_steps,
                                                                last_checkpoint, summary)
                        break
                    host["last_eval"] = {k: v for k, v in eval_metrics.items() if not k.endswith(("_s",))}
                    ret = eval_metrics.get("eval/return_mean")
                    if ret is not None and (host["best_eval_return"] is None or ret > host["best_eval_return"]):
                        host["best_eval_return"] = ret
                if do_log or do_eval:
                    record: dict[str, Any] = {"env_steps": env_steps}
                    if iteration is not None:
                        record["train/iteration"] = iteration
                    record["train/sps"] = sps
                    record["train/wall_s"] = wall_now()
                    record.update(pending_first_record)
                    pending_first_record = {}
                    record.update(float_dict(metrics))
                    record.update(eval_metrics)
                    writer.write(record)
                    progress.log_point(record)
                    host["last_logged_env_steps"] = env_steps
                    sps_steps, sps_time = 0, 0.0
                last_eval = host["last_eval"] or {}
                progress.update(env_steps, sps, last_eval.get("eval/return_mean"))
                if recorder is not None and (final or crossed(before, env_steps, recorder.settings.every_env_steps)):
                    record_video(env_steps)
                if do_ckpt:
                    # The metrics are computed before each update, so the chunk's last
                    # update can leave NaN parameters, duals or optimiser moments behind
                    # finite metrics: such a state is never saved as a checkpoint.
                    bad = first_non_finite_leaf(state)
                    if bad is not None:
                        state = None
                        status, exit_code, message = nan_report(bad, (iteration_before, iteration), env_steps,
                                                                last_checkpoint, summary, where="training state")
                        break
                    host.update(env_steps=env_steps, iteration=iteration, wall_s=wall_now())
                    last_checkpoint, saved_at = store.save(env_steps, state, host), env_steps
                sig = stop_signals.requested() if not final else None
                if sig is not None:
                    status, exit_code, message = stop(sig)
    except KeyboardInterrupt:  # no stop-signal handler installed (a library caller): no checkpoint here
        status, exit_code = "interrupted", errors.EXIT_INTERRUPTED
        message = f"interrupted at env step {env_steps}; last checkpoint: {last_checkpoint or 'none'}"
    except RunWriteError as e:
        write_error = e
    except BaseException as e:
        summary.update(status="error", message=f"{type(e).__name__}: {one_line(e)}", env_steps=env_steps)
        writer.mark_failed()
        finish_run(paths, run, writer, store, progress, summary, host)
        if recorder is not None:
            recorder.close()
        raise
    if status == "nan" or write_error is not None:
        writer.mark_failed()
    writer.summarize({"status": status if write_error is None else "error", "env_steps": env_steps,
                      "best_eval_return": host.get("best_eval_return")})
    closing_error = close_sinks(writer, store, progress)  # always: pending saves land (or fail) first
    if recorder is not None:
        recorder.close()
    write_error = write_error or closing_error
    if write_error is not None:
        last_checkpoint = newest_checkpoint(paths)
        status, exit_code = "error", errors.EXIT_IO
        message = write_error_message(write_error, env_steps, last_checkpoint, paths.root)
        summary["write_error"] = {"path": write_error.path, "reason": write_error.reason}
    summary.update(
        status=status,
        message=message,
        env_steps=env_steps,
        iteration=iteration,
        wall_s=wall_now(),
        final_eval=host.get("last_eval"),
        best_eval_return=host.get("best_eval_return"),
        last_checkpoint=str(last_checkpoint) if last_checkpoint else None,
    )
    summary_error = write_outputs(paths, run, summary)
    if summary_error is not None:
        if write_error is None:
            status, exit_code = "error", errors.EXIT_IO
            message = (f"{summary_error} after training to env step {env_steps}; the checkpoints are saved "
                       f"(last: {last_checkpoint or 'none'}); {summary_error.hint()}")
        else:
            message += f" ({paths.summary.name} could not be written either)"
    if status == "completed" and not message:
        ret = (host.get("last_eval") or {}).get("eval/return_mean")
        message = f"done: {env_steps} env steps" + (f", eval return {ret:.2f}" if ret is not None else "") + f"; run dir {paths.root}"
        progress.message(message)
    return TrainResult(status, exit_code, paths.root, env_steps, iteration, summary, message)


def nan_report(bad: tuple[str, float], iterations: tuple[int | None, int | None], env_steps: int,
               last_checkpoint: Path | None, summary: dict[str, Any], where: str = "metric") -> tuple[str, int, str]:
    """Status, exit code and message of a run stopped by a NaN/inf in ``where``.

    ``iterations`` is the learner-iteration counter before and after the chunk: the
    chunk's metrics are averaged over its iterations, so the first bad one lies in
    ``(before, after]``, and the message names that range.
    """
    key, value = bad
    kind = "NaN" if math.isnan(value) else "Inf"
    before, after = iterations
    if after is None:
        at = "in the last chunk"
    elif before is None or after - before <= 1:
        at = f"at iteration {after}"
    else:
        at = f"in the chunk of iterations {before + 1}-{after}"
    message = (f"{kind} detected in {where} '{key}' {at} (env step {env_steps}); "
               f"last good checkpoint: {last_checkpoint or 'none (no checkpoint was saved before)'}")
    summary["nan"] = {"where": where, "metric": key, "value": str(value), "iteration": after,
                      "first_iteration": None if before is None or after is None else before + 1,
                      "env_steps": env_steps,
                      "last_good_checkpoint": str(last_checkpoint) if last_checkpoint else None}
    return "nan", errors.EXIT_NAN, message


def close_sinks(writer: MetricsWriter, store: CheckpointStore, progress: Progress) -> RunWriteError | None:
    """Closes the checkpoint store (pending saves land, or fail, before the summary names
    them), the metrics writer and the progress display; returns the first failed write."""
    error: RunWriteError | None = None
    try:
        store.close()
    except RunWriteError as e:
        error = e
    finally:
        try:
            writer.close()
        except RunWriteError as e:
            error = error or e
        finally:
            progress.close()
    return error


def write_outputs(paths: RunPaths, run: RunConfig, summary: dict[str, Any]) -> RunWriteError | None:
    """Draws ``learning_curve.png`` and writes ``summary.json``; returns the failed write of
    ``summary.json`` (a failed plot is only noted in the summary)."""
    try:
        plotted = plot_learning_curve(read_metrics(paths.metrics), paths.plot, title=f"{run.algo} on {run.env}")
    except Exception as e:  # a plot must never lose a run's summary
        plotted = False
        summary["plot_error"] = f"{type(e).__name__}: {one_line(e)}"
    summary["learning_curve"] = str(paths.plot) if plotted else None
    try:
        write_json(paths.summary, summary)
    except RunWriteError as e:
        return e
    return None


def finish_run(paths: RunPaths, run: RunConfig, writer: MetricsWriter, store: CheckpointStore, progress: Progress,
               summary: dict[str, Any], host: dict[str, Any]) -> RunWriteError | None:
    """:func:`close_sinks` then :func:`write_outputs`; returns the first failed write
    (the summary then names it: status ``error``, ``write_error``, the newest checkpoint
    on disk)."""
    error = close_sinks(writer, store, progress)
    if error is not None:
        last = newest_checkpoint(paths)
        summary.update(status="error", write_error={"path": error.path, "reason": error.reason},
                       message=write_error_message(error, int(summary.get("env_steps") or 0), last, paths.root),
                       last_checkpoint=str(last) if last else None)
    summary_error = write_outputs(paths, run, summary)
    return error or summary_error


def evaluate_run(run_dir: str | Path, num_envs: int | None = None, step: int | None = None,
                 video: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Evaluates the deterministic policy of a run's latest (or ``step``) checkpoint.

    Args:
      run_dir: a run directory.
      num_envs: parallel eval envs (one episode each); default the run's ``eval_num_envs``.
      step: checkpoint env step; default the latest.
      video: ``{"path", "episodes", "width", "height"}`` (None values: defaults; path
        default ``RUN/videos/eval-<env_steps>.gif``) to also write a video of the first
        ``episodes`` of these evaluation episodes.

    Returns:
      ``{"checkpoint": path, "env_steps": step, "eval/return_mean": ..., ...}``; with
      ``skipped_checkpoints`` and a one-line ``note`` when newer checkpoints failed their
      checksums and were passed over.

    Raises:
      UsageError: not a run, missing or corrupt checkpoint (``step``, or all of them),
        bad ``num_envs``.
    """
    paths, run, algorithm, algo_config, _ = _load_run(run_dir)
    # A config.json edited since training would evaluate another policy or task.
    recorded = run  # before --episodes-envs changes eval_num_envs below

    def check(host: Mapping[str, Any], where: Path) -> None:
        check_trained_config(host, recorded, algo_config, paths, where)

    if num_envs is not None:
        try:
            run = dataclasses.replace(run, eval_num_envs=num_envs)
        except ValueError as e:
            raise UsageError(f"--episodes-envs: {one_line(e)}") from None
    run = dataclasses.replace(run, devices=1)  # evaluation is one program on one device
    recorder, video_path = None, None
    if video is not None:
        from mpo_jax.cli.video import VideoSettings, video_format

        video_path = Path(video["path"]) if video.get("path") else None
        if video_path is not None:
            video_format(video_path)
            if video_path.exists():
                raise UsageError(f"--video {video_path} exists; choose another path (nothing is overwritten)")
        settings = VideoSettings(**{k: video[k] for k in ("episodes", "width", "height") if video.get(k) is not None})
        recorder = video_recorder(algorithm, algo_config, run, settings)
        trainer = recorder.trainer  # the same evaluation, its first episodes recorded
    else:
        trainer = _build_trainer(algorithm, algo_config, run)
    step, state, _, where, skipped = _restore_latest(paths, trainer, run, read_only=True, step=step,
                                                     check_host=check)
    key = eval_key(run.seed, _CLI_EVAL_COUNTER)
    compile_s = aot_compile(trainer.evaluate, state, key)
    t0 = time.perf_counter()
    if recorder is None:
        metrics = float_dict(jax.device_get(trainer.evaluate(state, key)))
    else:
        metrics, frames, returns = recorder.record(state, key)
    metrics["eval/wall_s"] = time.perf_counter() - t0
    if compile_s is not None:
        metrics["eval/compile_s"] = compile_s
    result = {"checkpoint": str(where), "env_steps": step, "num_envs": run.eval_num_envs, **metrics}
    if recorder is not None:
        from mpo_jax.cli.video import free_path, write_video

        try:  # a failed write is a RunWriteError: the CLI reports it, exit 74
            path = video_path or free_path(paths.videos / f"eval-{step}.gif")
            write_video(path, frames, recorder.renderer.fps)
        finally:
            recorder.close()
        result["video"] = {"path": str(path), "frames": len(frames), "fps": round(recorder.renderer.fps, 3),
                           "size": [int(frames[0].shape[1]), int(frames[0].shape[0])], "returns": returns}
    if skipped:
        result["skipped_checkpoints"] = [{"checkpoint": str(w), "reason": reason} for w, reason in skipped]
        result["note"] = skipped_note(skipped, where)
    return result


def format_eval(result: Mapping[str, Any]) -> str:
    """Human-readable lines of :func:`evaluate_run`'s result."""
    lines = [f"checkpoint {result['checkpoint']} (env step {result['env_steps']}), {result['num_envs']} eval envs"]
    for key, value in result.items():
        if key.startswith("eval/"):
            lines.append(f"  {key:<24} {value:.4f}" if isinstance(value, float) else f"  {key:<24} {value}")
    if "video" in result:
        v = result["video"]
        lines.append(f"video {v['path']}: {v['frames']} frames of {v['size'][0]}x{v['size'][1]} at {v['fps']:g} fps, "
                     f"episode return{'s' * (len(v['returns']) != 1)} " + ", ".join(f"{r:.2f}" for r in v["returns"]))
    return "\n".join(lines)


def format_eval_json(result: Mapping[str, Any]) -> str:
    """One line of strict JSON; a NaN or inf metric is written as ``null``."""
    clean = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in result.items()}
    return json.dumps(clean, allow_nan=False)
