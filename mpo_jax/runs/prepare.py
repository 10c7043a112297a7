"""A run, checked and built before anything compiles: a new run or a resumed one.

``prepare_new_run`` and ``prepare_resume`` resolve the algorithm, build and validate
the configs, check the run directory, build the envs, call ``make_trainer`` (which
must not compile) and, on resume, restore the checkpoint into
``jax.eval_shape(trainer.init, key)``. Every problem raises
:class:`~mpo_jax.runs.errors.UsageError` with a one-line message, so a user's mistake
is reported before the first compile. The result, a :class:`PreparedRun`, is what
:mod:`mpo_jax.runs.loop` trains.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mpo_jax.agents import registry
from mpo_jax.configs import (
    ConfigError,
    RunConfig,
    config_diff,
    config_from_saved_dict,
    config_to_dict,
    parse_override,
    resolve,
    saved_defaults,
    split_overrides,
)
from mpo_jax.runs import run_lock, tracking
from mpo_jax.runs.checkpoint import CheckpointStore, CorruptCheckpointError, abstract_state
from mpo_jax.runs.errors import UsageError, one_line
from mpo_jax.runs.metrics import MetricsFileError, check_metrics, float_dict
from mpo_jax.runs.run_dir import RunPaths, check_new_run_dir, default_run_dir, read_config

__all__ = [
    "PreparedRun",
    "RESUMABLE_FIELDS",
    "VideoRecorder",
    "build_trainer",
    "check_trained_config",
    "env_factory",
    "env_kwargs",
    "get_algorithm",
    "load_run",
    "prepare_configured_run",
    "prepare_new_run",
    "prepare_resume",
    "resolve_devices",
    "restore_latest",
    "skipped_note",
    "trained_config",
    "video_recorder",
]


def env_factory(task: str, num_envs: int, **kwargs: Any) -> Any:
    """Builds a ``VecEnv`` with ``mpo_jax.envs.make_env`` (a module attribute so tests can
    substitute a fake env layer)."""
    from mpo_jax.envs import make_env

    return make_env(task, num_envs, **kwargs)


def env_kwargs(run: RunConfig) -> dict[str, Any]:
    return {
        "action_repeat": run.action_repeat,
        "episode_length": run.episode_length if run.episode_length > 0 else None,
        "normalize_observations": run.normalize_observations,
        "impl": run.impl,
    }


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


def get_algorithm(name: str) -> registry.Algorithm:
    """:func:`mpo_jax.agents.registry.get_algorithm`, with errors as :class:`UsageError`."""
    try:
        return registry.get_algorithm(name)
    except ValueError as e:
        raise UsageError(one_line(e)) from None
    except ImportError as e:
        raise UsageError(f"algorithm {name!r} could not be imported: {one_line(e)}") from None


def _known_with(has: Any, sep: str) -> str:
    """The names of the package's own algorithms whose description ``has`` something, joined by ``sep``."""
    return sep.join(n for n in registry.KNOWN_ALGORITHMS if has(get_algorithm(n)))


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
    if n > 1 and not algorithm.data_parallel:
        if run.devices == 0:
            return 1
        raise UsageError(
            f"devices={run.devices}: {algorithm.name} has no data-parallel trainer "
            f"({_known_with(lambda a: a.data_parallel, ' and ')} do); allowed: devices=1 or 0"
        )
    if run.num_envs % n:
        auto = f" (devices=0 means all {n})" if run.devices == 0 else ""
        raise UsageError(
            f"num_envs={run.num_envs} does not split over {n} devices{auto}; allowed: num_envs a "
            f"multiple of {n}, or set devices to a divisor of {run.num_envs}"
        )
    return n


def build_trainer(algorithm: registry.Algorithm, algo_config: Any, run: RunConfig,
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
    if getattr(env, "num_tasks", 1) > 1 and not algorithm.multi_task:
        others = _known_with(lambda a: a.multi_task, " or --algo ")
        raise UsageError(f"env {run.env!r} is several tasks (a multi-task env); {algorithm.name} trains on one task, "
                         f"allowed: one task string, or --algo {others}")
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
    if wrap_eval_env is None:  # a recording evaluation env (a video) is not part of the cache key
        trainer = with_program_cache(algorithm, algo_config, run, num_devices, trainer)
    return trainer


def with_program_cache(algorithm: registry.Algorithm, algo_config: Any, run: RunConfig, num_devices: int,
                       trainer: Any) -> Any:
    """``trainer`` with its programs served by :mod:`mpo_jax.program_cache` when the compilation
    cache is on in this process (``mpo-jax train`` / ``eval`` without ``--no-compile-cache``); the
    key's description is everything ``make_trainer`` and the env factory were given."""
    import sys

    from mpo_jax import compile_cache, program_cache

    description = {
        "algo": algorithm.name,
        "algo_config": config_to_dict(algo_config),
        "env": run.env,
        "num_envs": run.num_envs,
        "eval_num_envs": run.eval_num_envs,
        "env_kwargs": env_kwargs(run),
        "devices": num_devices,
    }
    note = lambda message: print(f"mpo-jax: {message}", file=sys.stderr, flush=True)
    return program_cache.cached_trainer(
        trainer, compile_cache.active_dir(), description,
        modules=(algorithm.make_trainer, type(algo_config), env_factory), note=note)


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


# The command line's flags for run config fields, named in messages.
_FLAG_NAMES = {"env": "--env", "total_env_steps": "--steps", "seed": "--seed", "num_envs": "--num-envs",
               "devices": "--devices"}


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
        :data:`~mpo_jax.runs.tracking.LOGGERS` (default jsonl and tensorboard).
      video: videos during training: ``{"every_env_steps", "episodes", "width", "height"}``
        (see :class:`~mpo_jax.runs.video.VideoSettings`; None values are defaults).

    Raises:
      UsageError: with a one-line message, for any problem.
    """
    chosen_loggers = resolve_loggers(loggers, tracking.DEFAULT_LOGGERS)
    video_settings = resolve_video_settings(None, video)
    algo_name = algo or RunConfig.algo
    algorithm = get_algorithm(algo_name)
    flags = {"env": env, "total_env_steps": steps, "seed": seed, "num_envs": num_envs, "devices": devices}
    try:
        run, algo_config = resolve(algorithm, preset, flags, overrides, flag_names=_FLAG_NAMES)
    except ConfigError as e:
        raise UsageError(str(e)) from None
    _, algo_sets = split_overrides(overrides, algorithm.config_cls, algorithm.name)
    explicit = any(parse_override(text)[0] == "iterations_per_chunk" for text in algo_sets)  # prefix-free keys
    return prepare_configured_run(algorithm, run, algo_config, out, loggers=chosen_loggers,
                                  video_settings=video_settings, fixed_iterations=explicit)


def prepare_configured_run(algorithm: registry.Algorithm, run: RunConfig, algo_config: Any,
                           out: str | Path | None = None, *, loggers: Sequence[str] = tracking.DEFAULT_LOGGERS,
                           video_settings: Any = None, fixed_iterations: bool = False) -> PreparedRun:
    """A new run of configs already resolved (:func:`mpo_jax.configs.resolve`): checks the run
    directory and the step budget and builds the trainer (nothing compiles).

    Args:
      algorithm, run, algo_config: what the run trains.
      out: run directory (must be new or empty); default ``runs/<algo>-<env>-s<seed>-<timestamp>``.
      loggers: parsed logger names (:func:`resolve_loggers`).
      video_settings: videos during training (:func:`resolve_video_settings`), or None.
      fixed_iterations: ``iterations_per_chunk`` was chosen by the user, so a chunk larger than
        the budget is refused instead of ``iterations_per_chunk`` being lowered to fit.

    Raises:
      UsageError: with a one-line message, for any problem.
    """
    root = Path(out) if out is not None else default_run_dir(algorithm.name, run.env, seed=run.seed)
    if out is not None:  # a generated name that is taken gets a suffix in train() instead
        check_new_run_dir(root)
    trainer = build_trainer(algorithm, algo_config, run)
    before = int(getattr(trainer, "init_env_steps", 0))
    if run.total_env_steps <= before:
        why = f" ({algorithm.prefill_note(algo_config, run.num_envs)})" if algorithm.prefill_note else ""
        raise UsageError(f"total_env_steps={run.total_env_steps} leaves nothing to train: {algorithm.name} collects "
                         f"{before} env steps{why} before its first update; allowed: total_env_steps > {before}")
    notes: list[str] = []
    budget = run.total_env_steps - before
    iterations, fitted = iterations_fitting_budget(algo_config, trainer, budget)
    if iterations is not None and 1 <= fitted < iterations and not fixed_iterations:
        # iterations_per_chunk only cuts the run into compiled chunks (log, eval and checkpoint
        # points); learning is the same, so a preset's or default value is lowered to fit.
        notes.append(f"iterations_per_chunk lowered from {algo_config.iterations_per_chunk} to {fitted} so that "
                     f"one chunk fits the {budget} training env steps")
        algo_config = dataclasses.replace(algo_config, iterations_per_chunk=fitted)
        trainer = build_trainer(algorithm, algo_config, run)
    check_chunk_fits_budget(algorithm, algo_config, trainer, budget)
    recorder = training_videos(algorithm, algo_config, run, video_settings, resolve_devices(algorithm, run))
    loggers = tuple(loggers)
    return PreparedRun(paths=RunPaths(root), run_config=run, algorithm=algorithm, algo_config=algo_config,
                       trainer=trainer, default_dir=out is None, notes=tuple(notes), loggers=loggers,
                       wandb={"id": tracking.new_wandb_id(), "project": None} if "wandb" in loggers else None,
                       video=recorder)


@dataclasses.dataclass
class VideoRecorder:
    """A trainer whose evaluation env records (:class:`mpo_jax.runs.video.RecordingEnv`),
    built beside the run's own; ``record`` gives the frames of its first episodes."""

    settings: Any
    trainer: Any
    env: Any
    renderer: Any

    def record(self, state: Any, key: jax.Array) -> tuple[dict[str, float], list[Any], list[float]]:
        from mpo_jax.runs import video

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
    from mpo_jax.runs import video

    if settings.episodes > run.eval_num_envs:
        raise UsageError(f"{flag} {settings.episodes} is more than the run's {run.eval_num_envs} evaluation envs "
                         "(eval_num_envs); allowed: at most that many")
    built: dict[str, Any] = {}

    def wrap(eval_env: Any) -> Any:
        built["renderer"] = video.make_renderer(eval_env, settings.width, settings.height)
        built["env"] = video.RecordingEnv(eval_env, built["renderer"], settings.episodes)
        return built["env"]

    trainer = build_trainer(algorithm, algo_config, dataclasses.replace(run, devices=1), wrap_eval_env=wrap)
    return VideoRecorder(settings, trainer, built["env"], built["renderer"])


def training_videos(algorithm: registry.Algorithm, algo_config: Any, run: RunConfig, settings: Any,
                     num_devices: int) -> VideoRecorder | None:
    if settings is None or settings.every_env_steps is None:
        return None
    if num_devices > 1:
        raise UsageError(f"--video-every-env-steps records on one device, but this run trains on {num_devices}; "
                         "allowed: devices=1 (or record afterwards with mpo-jax eval RUN --video)")
    return video_recorder(algorithm, algo_config, run, settings)


def resolve_video_settings(saved: Any, given: Mapping[str, Any] | None) -> Any:
    """The run's video settings: ``config.json``'s (``saved``) with the flags ``given``
    (``every_env_steps``, ``episodes``, ``width``, ``height``; None values not given) over them."""
    from mpo_jax.runs.video import VideoSettings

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


def resolve_loggers(given: str | Sequence[str] | None, default: Sequence[str]) -> tuple[str, ...]:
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


def load_run(run_dir: str | Path) -> tuple[RunPaths, RunConfig, registry.Algorithm, Any, dict[str, Any]]:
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


def restore_latest(paths: RunPaths, trainer: Any, run: RunConfig, read_only: bool, step: int | None = None,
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
    paths, run, algorithm, algo_config, doc = load_run(run_dir)
    saved = doc.get("loggers")
    chosen_loggers = resolve_loggers(loggers, saved if isinstance(saved, list) and saved else tracking.DEFAULT_LOGGERS)
    wandb = doc.get("wandb") if isinstance(doc.get("wandb"), dict) and doc["wandb"].get("id") else None
    if "wandb" in chosen_loggers and wandb is None:
        wandb = {"id": tracking.new_wandb_id(), "project": None}
    video_settings = resolve_video_settings(doc.get("video"), video)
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
    trainer = build_trainer(algorithm, algo_config, run)
    recorder = training_videos(algorithm, algo_config, run, video_settings, resolve_devices(algorithm, run))
    step, state, host, where, skipped = restore_latest(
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
