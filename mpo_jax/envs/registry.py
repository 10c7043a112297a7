"""Task strings -> :class:`VecEnv`: ``builtin:<name>``, ``brax:<name>``, ``dmc:<Name>``.

Several task strings joined by commas (``builtin:pendulum,builtin:cartpole_swingup``)
give one :class:`~mpo_jax.envs.multitask.MultiTaskVecEnv` over all of them.

All arguments are validated here, in Python, before anything is traced or
compiled. Brax and MuJoCo Playground are imported only when one of their tasks
(or the full task list) is requested.
"""

from __future__ import annotations

import difflib
import functools
import inspect

from mpo_jax.envs.builtin import BUILTIN_TASKS
from mpo_jax.envs.multitask import SEPARATOR, MultiTaskVecEnv, split_tasks
from mpo_jax.envs.playground_adapter import IMPLS
from mpo_jax.envs.wrappers import RESET_MODES, VecEnv

PREFIXES = ("builtin", "brax", "dmc")


def _names(prefix: str) -> list[str]:
    if prefix == "builtin":
        return sorted(BUILTIN_TASKS)
    if prefix == "brax":
        from mpo_jax.envs.brax_adapter import brax_env_names

        return brax_env_names()
    from mpo_jax.envs.playground_adapter import dmc_env_names

    return dmc_env_names()


@functools.lru_cache(maxsize=None)
def _cached_names(prefix: str) -> tuple[str, ...]:
    return tuple(_names(prefix))


def list_envs() -> dict[str, list[str]]:
    """All task names, keyed by prefix.

    Returns:
      ``{"builtin": [...], "brax": [...], "dmc": [...]}``. A simulator package that
      fails to import contributes an empty list. Importing Brax and Playground
      takes several seconds the first time.
    """
    out = {}
    for prefix in PREFIXES:
        try:
            out[prefix] = list(_cached_names(prefix))
        except ImportError:
            out[prefix] = []
    return out


def print_env_list() -> None:
    """Prints every task string, grouped by prefix (the ``mpo-jax list-envs`` command)."""
    for prefix, names in list_envs().items():
        print(f"{prefix} ({len(names)} tasks)")
        if not names:
            print("  (package not importable)")
        for name in names:
            print(f"  {prefix}:{name}")


def _check_int(name: str, value, allow_none: bool = False) -> None:
    if allow_none and value is None:
        return
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        allowed = "an integer >= 1" + (" or None" if allow_none else "")
        raise ValueError(f"make_env: {name} must be {allowed}, got {value!r}")


def _parse_task(task: str) -> tuple[str, str]:
    if not isinstance(task, str) or ":" not in task:
        raise ValueError(
            f"make_env: task must be a string '<prefix>:<name>' with prefix in {PREFIXES}, "
            f"e.g. 'builtin:pendulum', got {task!r}"
        )
    prefix, name = task.split(":", 1)
    if prefix not in PREFIXES:
        hint = difflib.get_close_matches(prefix, PREFIXES, n=1)
        did_you_mean = f"; did you mean '{hint[0]}:{name}'?" if hint else ""
        raise ValueError(
            f"make_env: unknown task prefix {prefix!r} in {task!r}; allowed prefixes are "
            f"{list(PREFIXES)}{did_you_mean}"
        )
    names = _cached_names(prefix)
    if name not in names:
        close = difflib.get_close_matches(name, names, n=3, cutoff=0.5)
        # Also catch case slips such as 'dmc:cartpolebalance'.
        close += [n for n in names if n.lower() == name.lower() and n not in close]
        did_you_mean = f" Did you mean {', '.join(f'{prefix}:{c}' for c in close)}?" if close else ""
        raise ValueError(
            f"make_env: unknown {prefix} task {name!r}.{did_you_mean} "
            f"Available {prefix} tasks: {', '.join(names)}"
        )
    return prefix, name


def check_task(task: str) -> None:
    """Raises ValueError (naming the allowed tasks and close matches) unless ``task`` is
    a task string :func:`make_env` knows (or comma-separated distinct ones); builds nothing."""
    if isinstance(task, str) and SEPARATOR in task:
        _check_multi_task(split_tasks(task))
        return
    _parse_task(task)


def _check_multi_task(tasks: list[str]) -> None:
    for t in tasks:
        if not t:
            raise ValueError(f"make_env: empty task in the multi-task list {SEPARATOR.join(tasks)!r}; "
                             "allowed: task strings joined by ',' such as 'builtin:pendulum,builtin:cartpole_swingup'")
        _parse_task(t)
    if len(set(tasks)) != len(tasks):
        raise ValueError(f"make_env: the multi-task list {SEPARATOR.join(tasks)!r} names a task twice; "
                         "allowed: distinct tasks")


def _build_builtin(name: str, task_kwargs: dict):
    constructor = BUILTIN_TASKS[name]
    allowed = [
        p.name
        for p in inspect.signature(constructor).parameters.values()
        if p.kind is inspect.Parameter.KEYWORD_ONLY
    ]
    unknown = sorted(set(task_kwargs) - set(allowed))
    if unknown:
        raise ValueError(
            f"make_env: builtin:{name} does not accept {unknown}; its keyword arguments "
            f"are {allowed}"
        )
    return constructor(**task_kwargs)


def make_env(
    task: str,
    num_envs: int,
    *,
    action_repeat: int = 1,
    episode_length: int | None = None,
    normalize_observations: bool = True,
    impl: str = "jax",
    reset_mode: str | None = None,
    **task_kwargs,
) -> VecEnv:
    """Builds a batched, auto-resetting environment from a task string.

    Args:
      task: ``"builtin:<name>"``, ``"brax:<name>"`` (Brax env, MJX backend) or
        ``"dmc:<Name>"`` (MuJoCo Playground DM Control Suite). See :func:`list_envs`.
        Distinct task strings joined by ``,`` build a
        :class:`~mpo_jax.envs.multitask.MultiTaskVecEnv` (``num_envs`` split evenly
        between the tasks; the other options apply to each; no ``task_kwargs``).
      num_envs: number of parallel envs ``E`` >= 1 (all tasks together).
      action_repeat: simulator steps per agent step, >= 1; rewards are summed.
      episode_length: time limit in agent steps; ``None`` uses the task's default
        (200 for ``builtin:pendulum``, 100 for ``builtin:point_mass``, 1000
        simulator steps for Brax / DM Control), divided by ``action_repeat``.
      normalize_observations: whether ``VecEnv.step`` updates running
        observation statistics (``state.obs_stats``). Observations stay raw.
      impl: Playground implementation for ``dmc:`` tasks, ``"jax"`` (pure MJX,
        default) or ``"warp"`` (MuJoCo Warp, NVIDIA GPU only). Ignored otherwise.
      reset_mode: ``"fresh"`` (new random initial state at every reset; default
        for built-in tasks) or ``"cached"`` (each env restarts from its first
        state; default for Brax / DM Control). See :class:`VecEnv`.
      **task_kwargs: passed to the task: keyword arguments of the built-in task
        class, of the Brax env constructor, or Playground config overrides.

    Returns:
      A :class:`VecEnv` (a :class:`~mpo_jax.envs.multitask.MultiTaskVecEnv` for several tasks).

    Raises:
      ValueError: on an unknown prefix or name (with the allowed names and close
        matches), a bad count, impl or reset mode, or a keyword the task rejects.
    """
    _check_int("num_envs", num_envs)
    _check_int("action_repeat", action_repeat)
    _check_int("episode_length", episode_length, allow_none=True)
    if impl not in IMPLS:
        raise ValueError(f"make_env: impl must be one of {list(IMPLS)}, got {impl!r}")
    if reset_mode is not None and reset_mode not in RESET_MODES:
        raise ValueError(
            f"make_env: reset_mode must be one of {list(RESET_MODES)} or None, got {reset_mode!r}"
        )
    if isinstance(task, str) and SEPARATOR in task:
        tasks = split_tasks(task)
        _check_multi_task(tasks)
        if task_kwargs:
            raise ValueError(f"make_env: a multi-task env takes no task keyword arguments, got {sorted(task_kwargs)}")
        if num_envs % len(tasks):
            raise ValueError(f"make_env: num_envs={num_envs} does not split over the {len(tasks)} tasks of {task!r}; "
                             f"allowed: a multiple of {len(tasks)}")
        return MultiTaskVecEnv([
            make_env(t, num_envs // len(tasks), action_repeat=action_repeat, episode_length=episode_length,
                     normalize_observations=normalize_observations, impl=impl, reset_mode=reset_mode)
            for t in tasks
        ])
    prefix, name = _parse_task(task)
    if prefix == "builtin":
        inner = _build_builtin(name, task_kwargs)
    elif prefix == "brax":
        from mpo_jax.envs.brax_adapter import BraxTask

        inner = BraxTask(name, **task_kwargs)
    else:
        from mpo_jax.envs.playground_adapter import PlaygroundTask

        inner = PlaygroundTask(name, impl=impl, **task_kwargs)
    return VecEnv(
        inner,
        num_envs,
        action_repeat=action_repeat,
        episode_length=episode_length,
        normalize_observations=normalize_observations,
        reset_mode=reset_mode,
    )
