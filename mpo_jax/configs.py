"""Functions for frozen-dataclass configs, and the run-level :class:`RunConfig`.

Every algorithm config (and :class:`RunConfig`) is a frozen dataclass that checks
itself in ``__post_init__``. The functions here turn configs into JSON-friendly dicts
and back, and apply ``key=value`` strings from the command line, parsing each value
by the field's type annotation. They never catch the ``ValueError`` a config raises
in ``__post_init__``: that message already names the field and the allowed range.

Supported annotations: ``int``, ``float``, ``bool``, ``str``, ``tuple[T, ...]`` and
fixed-length ``tuple[T1, T2]`` of those, ``Optional[T]`` / ``T | None``,
``typing.Literal[...]``, ``enum.Enum`` subclasses and nested frozen dataclasses
(addressed with dotted keys, ``network.hidden_sizes=256,256``).
"""

from __future__ import annotations

import dataclasses
import difflib
import enum
import math
import types
import typing
from typing import Any, Iterable, Mapping, Sequence

__all__ = [
    "ACTION_SQUASHES",
    "ConfigError",
    "RunConfig",
    "resolve",
    "resolve_preset",
    "split_overrides",
    "apply_overrides",
    "config_from_dict",
    "config_from_saved_dict",
    "saved_defaults",
    "check_minibatch_split",
    "config_to_dict",
    "field_names",
    "parse_override",
    "parse_value",
    "require",
    "unknown_key_message",
]


class ConfigError(ValueError):
    """A config key or value given by the user could not be understood."""


_TRUE = ("true", "1", "yes", "on")
_FALSE = ("false", "0", "no", "off")
_NONE = ("none", "null")


def _require_dataclass_type(cls: Any) -> None:
    if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
        raise TypeError(f"expected a dataclass type, got {cls!r}")


def _type_hints(cls: type) -> dict[str, Any]:
    # Resolves string annotations (``from __future__ import annotations``).
    return typing.get_type_hints(cls)


def field_names(cls_or_cfg: Any) -> tuple[str, ...]:
    """Names of the init fields of a dataclass type or instance, in definition order."""
    return tuple(f.name for f in dataclasses.fields(cls_or_cfg) if f.init)


def unknown_key_message(key: str, allowed: Iterable[str], what: str = "config key") -> str:
    """``unknown config key 'lerning_rate' (did you mean 'learning_rate'?); allowed: a, b, c``."""
    allowed = sorted(allowed)
    leaf = key.rsplit(".", 1)[-1]
    close = difflib.get_close_matches(key, allowed, n=3, cutoff=0.6)
    if not close and leaf != key:
        close = difflib.get_close_matches(leaf, allowed, n=3, cutoff=0.6)
    # Also match a prefix-less form ("lr" -> "critic_learning_rate" will not, but
    # "learning_rate" -> "critic_learning_rate" should).
    if not close:
        close = [a for a in allowed if leaf and (a.endswith("_" + leaf) or a.startswith(leaf + "_"))][:3]
    hint = f" (did you mean {' or '.join(repr(c) for c in close)}?)" if close else ""
    return f"unknown {what} {key!r}{hint}; allowed: {', '.join(allowed)}"


def resolve_key(key: str, run_keys: Iterable[str], algo_keys: Iterable[str] | None,
                algo_name: str = "algorithm") -> tuple[str, str]:
    """Which config a ``--set`` / sweep key belongs to: ``("run" | "algo", key without prefix)``.

    The one rule both ``mpo-jax train --set`` and sweep files use: an explicit
    ``run.`` / ``algo.`` prefix picks the config; a bare key goes to the config
    whose fields contain its first part. ``algo_keys=None`` (the algorithm's
    fields are not at hand) sends every bare non-run key to the algorithm config,
    whose own checks then name an unknown key. Raises :class:`ConfigError` for a
    key neither config has, or a bare key both have.
    """
    run_keys = set(run_keys)
    head, _, rest = key.partition(".")
    if head in ("run", "algo") and rest:  # explicit prefix (RunConfig.algo is a str, never a group)
        keys = run_keys if head == "run" else algo_keys
        if keys is not None and rest.partition(".")[0] not in set(keys):
            what = "run config key" if head == "run" else f"{algo_name} config key"
            raise ConfigError(unknown_key_message(rest, keys, what))
        return head, rest
    in_run = head in run_keys
    if algo_keys is None:
        return ("run" if in_run else "algo"), key
    algo_keys = set(algo_keys)
    in_algo = head in algo_keys
    if in_run and in_algo:
        raise ConfigError(f"{key}: ambiguous, both the run config and the {algo_name} config have "
                          f"{head!r}; write run.{key}=... or algo.{key}=...")
    if not (in_run or in_algo):
        raise ConfigError(unknown_key_message(key, run_keys | algo_keys, "config key"))
    return ("run" if in_run else "algo"), key


def _is_dataclass_type(tp: Any) -> bool:
    return isinstance(tp, type) and dataclasses.is_dataclass(tp)


def _optional_inner(tp: Any) -> Any | None:
    """``T`` if ``tp`` is ``Optional[T]`` / ``T | None`` (one non-None member), else None."""
    origin = typing.get_origin(tp)
    if origin is typing.Union or origin is types.UnionType:
        members = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(members) == 1 and len(typing.get_args(tp)) == 2:
            return members[0]
    return None


def _type_name(tp: Any) -> str:
    if isinstance(tp, type) and not typing.get_args(tp):
        return tp.__name__
    return str(tp).replace("typing.", "")


def _finite(value: float, shown: Any, key: str) -> float:
    """``value``, unless it is inf or NaN (no setting means anything there)."""
    if not math.isfinite(value):
        raise ConfigError(f"{key}: {shown!r} is not a finite number; allowed: finite floats")
    return value


def _parse_scalar(text: str, tp: Any, key: str) -> Any:
    s = text.strip()
    if tp is bool:
        low = s.lower()
        if low in _TRUE:
            return True
        if low in _FALSE:
            return False
        raise ConfigError(f"{key}: could not parse {text!r} as bool (use true/false or 1/0)")
    if tp is int:
        try:
            return int(s, 10)
        except ValueError:
            pass
        # Accept "1e6" and "2.0" when they are whole numbers.
        try:
            as_float = float(s)
        except ValueError:
            as_float = math.nan
        if math.isfinite(as_float) and as_float.is_integer():
            return int(as_float)
        raise ConfigError(f"{key}: could not parse {text!r} as int")
    if tp is float:
        try:
            value = float(s)
        except ValueError:
            raise ConfigError(f"{key}: could not parse {text!r} as float") from None
        return _finite(value, text, key)
    if tp is str:
        return text
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        for member in tp:
            if s == member.name or s == str(member.value):
                return member
        raise ConfigError(
            f"{key}: could not parse {text!r} as {tp.__name__}; allowed: {', '.join(m.name for m in tp)}"
        )
    raise ConfigError(f"{key}: fields of type {_type_name(tp)} cannot be set from a string")


def parse_value(text: str, tp: Any, key: str = "value") -> Any:
    """Parses ``text`` as a value of annotation ``tp``.

    Args:
      text: the right-hand side of ``key=value``.
      tp: a resolved type annotation (see the module docstring for what is supported).
      key: the field name, used in error messages.

    Returns:
      The parsed value. Raises :class:`ConfigError` naming ``key`` when it fails.
    """
    inner = _optional_inner(tp)
    if inner is not None:
        if text.strip().lower() in _NONE:
            return None
        return parse_value(text, inner, key)
    if tp is Any:
        return text
    origin = typing.get_origin(tp)
    if origin is typing.Literal:
        choices = typing.get_args(tp)
        for choice in choices:
            if text.strip() == str(choice):
                return choice
        raise ConfigError(
            f"{key}: {text!r} is not one of the allowed values: {', '.join(str(c) for c in choices)}"
        )
    if origin in (tuple, list):
        args = typing.get_args(tp)
        body = text.strip()
        if len(body) >= 2 and body[0] + body[-1] in ("()", "[]"):
            body = body[1:-1]
        items = [p.strip() for p in body.split(",")] if body.strip() else []
        if items and items[-1] == "":  # allow a trailing comma: "256,"
            items = items[:-1]
        if not args:
            elem_types = [str] * len(items)
        elif origin is list or (len(args) == 2 and args[1] is Ellipsis):
            elem_types = [args[0]] * len(items)
        else:
            if len(items) != len(args):
                raise ConfigError(
                    f"{key}: expected {len(args)} comma-separated values, got {len(items)} in {text!r}"
                )
            elem_types = list(args)
        try:
            values = [parse_value(item, et, key) for item, et in zip(items, elem_types)]
        except ConfigError:
            raise ConfigError(
                f"{key}: could not parse {text!r} as {_type_name(tp)} (comma-separated, e.g. 256,256)"
            ) from None
        return tuple(values) if origin is tuple else values
    if _is_dataclass_type(tp):
        raise ConfigError(f"{key}: is a group of settings; set its fields as {key}.<field>=value")
    return _parse_scalar(text, tp, key)


def parse_override(text: str) -> tuple[str, str]:
    """Splits ``"key=value"`` into ``(key, value)``; raises :class:`ConfigError` when malformed."""
    key, sep, value = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(f"override {text!r} is not of the form key=value")
    return key, value


def _resolve_field(cls: type, dotted: str) -> tuple[list[str], Any]:
    """Field path and annotation of ``dotted`` inside dataclass ``cls``."""
    parts = dotted.split(".")
    current = cls
    prefix = ""
    for i, part in enumerate(parts):
        hints = _type_hints(current)
        names = field_names(current)
        if part not in names:
            allowed = [prefix + n for n in names]
            raise ConfigError(unknown_key_message(prefix + part, allowed))
        tp = hints[part]
        if i < len(parts) - 1:
            inner = _optional_inner(tp)
            tp = inner if inner is not None else tp
            if not _is_dataclass_type(tp):
                raise ConfigError(f"{prefix + part}: is a single value, not a group; "
                                  f"use {prefix + part}=value")
            current = tp
            prefix = f"{prefix}{part}."
    return parts, tp


def apply_overrides(cfg: Any, overrides: Sequence[str] | Mapping[str, str]) -> Any:
    """Returns a copy of frozen dataclass ``cfg`` with ``key=value`` overrides applied.

    Args:
      cfg: a dataclass instance.
      overrides: ``["learning_rate=3e-4", "hidden_sizes=256,256", ...]`` or a mapping
        from key to value string. Keys may be dotted to reach nested dataclass fields.
        A key given twice takes its last value.

    Returns:
      A new instance built with :func:`dataclasses.replace`, so ``__post_init__``
      validates the combination once, after all overrides are in place; its
      ``ValueError`` propagates unchanged.

    Raises:
      ConfigError: an unknown key (with close matches and the allowed keys) or a value
        that does not parse as the field's type.
    """
    if not dataclasses.is_dataclass(cfg) or isinstance(cfg, type):
        raise TypeError(f"expected a dataclass instance, got {cfg!r}")
    pairs = list(overrides.items()) if isinstance(overrides, Mapping) else [parse_override(o) for o in overrides]
    # Group by path so nested dataclasses are rebuilt once with all their changes.
    nested: dict[str, Any] = {}
    for key, text in pairs:
        parts, tp = _resolve_field(type(cfg), key)
        value = parse_value(text, tp, key)
        node = nested
        for part in parts[:-1]:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):  # a whole group was set before; unreachable via parse
                child = node[part] = {}
            node = child
        node[parts[-1]] = value
    return _replace_nested(cfg, nested)


def _replace_nested(cfg: Any, changes: dict[str, Any]) -> Any:
    updates = {}
    for name, change in changes.items():
        if isinstance(change, dict):
            updates[name] = _replace_nested(getattr(cfg, name), change)
        else:
            updates[name] = change
    return dataclasses.replace(cfg, **updates) if updates else cfg


def _to_jsonable(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _to_jsonable(getattr(value, f.name)) for f in dataclasses.fields(value) if f.init}
    if isinstance(value, enum.Enum):
        return value.name
    if isinstance(value, (tuple, list)):
        return [_to_jsonable(v) for v in value]
    if isinstance(value, Mapping):
        return {str(k): _to_jsonable(v) for k, v in value.items()}
    if hasattr(value, "item") and callable(value.item) and getattr(value, "ndim", None) == 0:
        return value.item()  # numpy / jax scalars
    return value


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """A JSON-serialisable dict of a dataclass config (nested dataclasses become dicts,
    tuples become lists, enums their names)."""
    if not dataclasses.is_dataclass(cfg) or isinstance(cfg, type):
        raise TypeError(f"expected a dataclass instance, got {cfg!r}")
    return _to_jsonable(cfg)


def _from_json_value(value: Any, tp: Any, key: str) -> Any:
    inner = _optional_inner(tp)
    if inner is not None:
        return None if value is None else _from_json_value(value, inner, key)
    if tp is Any:
        return value
    origin = typing.get_origin(tp)
    if _is_dataclass_type(tp):
        if not isinstance(value, Mapping):
            raise ConfigError(f"{key}: expected a mapping of {tp.__name__} fields, got {value!r}")
        return _config_from_dict(tp, value, prefix=f"{key}.")
    if origin is typing.Literal:
        if value not in typing.get_args(tp):
            raise ConfigError(f"{key}: {value!r} is not one of {', '.join(map(str, typing.get_args(tp)))}")
        return value
    if origin in (tuple, list):
        if isinstance(value, str):
            return parse_value(value, tp, key)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key}: expected a list for {_type_name(tp)}, got {value!r}")
        args = typing.get_args(tp)
        if not args:
            elems = list(value)
        elif origin is list or (len(args) == 2 and args[1] is Ellipsis):
            elems = [_from_json_value(v, args[0], key) for v in value]
        else:
            if len(value) != len(args):
                raise ConfigError(f"{key}: expected {len(args)} values, got {len(value)}")
            elems = [_from_json_value(v, t, key) for v, t in zip(value, args)]
        return tuple(elems) if origin is tuple else elems
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        if isinstance(value, tp):
            return value
        return _parse_scalar(str(value), tp, key)
    if tp is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str):
            return _parse_scalar(value, bool, key)
        raise ConfigError(f"{key}: expected a bool, got {value!r}")
    if tp is int:
        if isinstance(value, bool):
            raise ConfigError(f"{key}: expected an int, got {value!r}")
        if isinstance(value, int):
            return value
        if isinstance(value, float) and value.is_integer():
            return int(value)
        if isinstance(value, str):
            return _parse_scalar(value, int, key)
        raise ConfigError(f"{key}: expected an int, got {value!r}")
    if tp is float:
        if isinstance(value, bool):
            raise ConfigError(f"{key}: expected a float, got {value!r}")
        if isinstance(value, (int, float)):
            return _finite(float(value), value, key)
        if isinstance(value, str):
            return _parse_scalar(value, float, key)
        raise ConfigError(f"{key}: expected a float, got {value!r}")
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    return value


def _config_from_dict(cls: type, d: Mapping[str, Any], prefix: str) -> Any:
    names = field_names(cls)
    unknown = [k for k in d if k not in names]
    if unknown:
        raise ConfigError(unknown_key_message(prefix + unknown[0], [prefix + n for n in names]))
    hints = _type_hints(cls)
    kwargs = {k: _from_json_value(v, hints[k], prefix + k) for k, v in d.items()}
    return cls(**kwargs)


def config_from_dict(cls: type, d: Mapping[str, Any]) -> Any:
    """Builds dataclass ``cls`` from a dict such as :func:`config_to_dict` returns.

    Missing keys take their defaults (so configs saved before a field was added still
    load). Lists become tuples where the annotation asks for a tuple, ints become
    floats for float fields, nested dicts become nested dataclasses.

    Raises:
      ConfigError: an unknown key (listing the allowed keys and close matches) or a
        value of the wrong type. ``__post_init__``'s ``ValueError`` propagates unchanged.
    """
    _require_dataclass_type(cls)
    if not isinstance(d, Mapping):
        raise ConfigError(f"expected a mapping of {cls.__name__} fields, got {type(d).__name__}")
    return _config_from_dict(cls, d, prefix="")


def saved_defaults(cls: type) -> dict[str, Any]:
    """What a key missing from a *saved* config of ``cls`` (config.json, a checkpoint's
    record) stands for, as JSON values: the field's default, except for the fields that
    ``cls.LEGACY_DEFAULTS`` (an optional class attribute) maps to the value that runs
    saved before the field existed were trained with. A field added with a new
    behaviour as its default declares the old behaviour there, so older runs resume,
    evaluate and compare as they were trained.
    """
    _require_dataclass_type(cls)
    return {**config_to_dict(cls()), **_legacy_defaults(cls)}


def _legacy_defaults(cls: type) -> dict[str, Any]:
    return _to_jsonable(dict(getattr(cls, "LEGACY_DEFAULTS", {})))


def config_from_saved_dict(cls: type, d: Mapping[str, Any]) -> Any:
    """:func:`config_from_dict` for a config read back from a run: a missing key takes
    its :func:`saved_defaults` value (its legacy value where ``cls`` declares one)."""
    if not isinstance(d, Mapping):
        return config_from_dict(cls, d)  # the error message
    return config_from_dict(cls, {**_legacy_defaults(cls), **d})


def config_diff(old: Mapping[str, Any], new: Mapping[str, Any], prefix: str = "") -> list[str]:
    """``"<prefix>key: old -> new"`` for every key whose value differs between two
    config dicts (as :func:`config_to_dict` gives them), in key order."""
    return [f"{prefix}{k}: {old.get(k)!r} -> {new.get(k)!r}"
            for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)]


def require(cfg: Any, cond: bool, name: str, allowed: str) -> None:
    """Raises ``ValueError("name=value is invalid; allowed: ...")`` unless ``cond``.

    The one message format every config's ``__post_init__`` uses, so the CLI can
    print it unchanged.
    """
    if not cond:
        raise ValueError(f"{name}={getattr(cfg, name)!r} is invalid; allowed: {allowed}")


# How a continuous agent's Gaussian sample reaches the action box (the agents' action_squash field;
# mpo_jax.agents.policy_ops.make_policy_ops(spec, squash)): clipped to [-1, 1], or through tanh.
ACTION_SQUASHES = ("clip", "tanh")


def check_minibatch_split(num_envs: int, unroll_length: int, num_minibatches: int, name: str) -> None:
    """Raises unless the ``num_envs x unroll_length`` samples split into equal minibatches."""
    batch = num_envs * unroll_length
    if batch % num_minibatches:
        raise ValueError(
            f"num_envs x unroll_length = {num_envs} x {unroll_length} = {batch} samples do not split "
            f"into {name}={num_minibatches} equal minibatches; choose a divisor of {batch}"
        )


_IMPLS = ("jax", "warp")


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """Everything about one training run that is not the algorithm's own config.

    Intervals are in environment steps (agent steps summed over envs). The run loop acts
    at chunk boundaries: an interval is due at the first chunk end that crosses a
    multiple of it, and logging, evaluation and checkpointing always happen at the
    end. An algorithm may change the defaults via ``default_run_overrides()``.
    """

    algo: str = "mpo"  # algorithm name (mpo-jax list-algos)
    env: str = "dmc:CartpoleBalance"  # task name, e.g. builtin:pendulum, brax:ant, dmc:CheetahRun (mpo-jax list-envs)
    total_env_steps: int = 1_000_000  # run length in agent steps summed over envs, prefill included
    seed: int = 0  # random seed of the run
    num_envs: int = 256  # parallel training envs
    eval_num_envs: int = 16  # envs of the separate evaluation batch (one full episode each, policy mean)
    action_repeat: int = 1  # simulator steps per agent step
    episode_length: int = 0  # time limit in agent steps; 0 = the task's default
    # Running observation normaliser (statistics of the observations acted on); off: observations stay raw.
    normalize_observations: bool = True
    impl: str = "jax"  # MuJoCo Playground implementation: jax (MJX) or warp (MuJoCo Warp)
    devices: int = 0  # data-parallel devices; 0 = all that JAX sees (1 for algorithms without data parallelism)
    log_every_env_steps: int = 10_000  # interval of metrics.jsonl / TensorBoard log points
    eval_every_env_steps: int = 50_000  # interval of evaluations
    eval_at_start: bool = False  # also evaluate the initial policy, before the first chunk of a new run
    checkpoint_every_env_steps: int = 100_000  # interval of checkpoints
    keep_checkpoints: int = 3  # newest checkpoints kept

    def __post_init__(self):
        def need(cond: bool, name: str, allowed: str) -> None:
            require(self, cond, name, allowed)

        need(isinstance(self.algo, str) and bool(self.algo.strip()), "algo", "a non-empty algorithm name")
        need(isinstance(self.env, str) and bool(self.env.strip()), "env",
             "a task name such as dmc:CartpoleBalance, brax:ant or builtin:pendulum")
        need(self.total_env_steps >= 1, "total_env_steps", ">= 1")
        need(0 <= self.seed < 2**32, "seed", "0 <= seed < 2**32")
        need(self.num_envs >= 1, "num_envs", ">= 1")
        need(self.eval_num_envs >= 1, "eval_num_envs", ">= 1")
        need(self.action_repeat >= 1, "action_repeat", ">= 1")
        need(self.episode_length >= 0, "episode_length", ">= 0 (0 = the task's default)")
        need(self.impl in _IMPLS, "impl", ", ".join(_IMPLS))
        need(self.devices >= 0, "devices", ">= 0 (0 = all devices)")
        for name in ("log_every_env_steps", "eval_every_env_steps", "checkpoint_every_env_steps"):
            need(getattr(self, name) >= 1, name, ">= 1")
        need(self.keep_checkpoints >= 1, "keep_checkpoints", ">= 1")


def split_overrides(overrides: Sequence[str], algo_cls: type, algo_name: str = "algorithm") -> tuple[list[str], list[str]]:
    """Sorts ``key=value`` strings (``--set``, a sweep's overrides) into (run config,
    algorithm config) overrides by :func:`resolve_key`.

    Raises :class:`ConfigError` for a malformed, unknown or ambiguous key, or one that
    sets ``algo`` (the algorithm is chosen on its own, never by an override).
    """
    run_keys = set(field_names(RunConfig)) - {"algo"}  # chosen by --algo, so not listed as settable
    algo_keys = set(field_names(algo_cls))
    to_run: list[str] = []
    to_algo: list[str] = []
    for text in overrides:
        try:
            key, value = parse_override(text)
        except ConfigError as e:
            raise ConfigError(f"--set: {e}") from None
        if key in ("algo", "run.algo"):
            raise ConfigError("--set algo=... is not allowed; choose the algorithm with --algo")
        try:
            target, key = resolve_key(key, run_keys, algo_keys, algo_name)
        except ConfigError as e:
            raise ConfigError(f"--set: {e}") from None
        (to_run if target == "run" else to_algo).append(f"{key}={value}")
    return to_run, to_algo


def resolve_preset(algorithm: Any, preset: str | None) -> tuple[str | None, dict[str, Any]]:
    """The preset of ``algorithm`` (an :class:`mpo_jax.agents.base.Algorithm`) to apply and its
    ``{"run": ..., "algo": ...}`` overrides; ``(None, {})`` for None or ``"none"``.

    ``"auto"`` chooses by the JAX backend, so a bare ``mpo-jax train`` on a laptop gets
    networks sized for a CPU while the same command on a GPU machine gets the
    paper-sized defaults. Raises :class:`ConfigError` for a preset it does not have.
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
        raise ConfigError(f"unknown preset {preset!r} for {algorithm.name}; allowed: {allowed}")
    return preset, dict(algorithm.presets[preset])


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split()) or type(e).__name__


def resolve(algorithm: Any, preset: str | None = None, flags: Mapping[str, Any] | None = None,
            overrides: Sequence[str] = (), flag_names: Mapping[str, str] | None = None) -> tuple[RunConfig, Any]:
    """The run config and the algorithm config of a new run of ``algorithm``.

    The one order of precedence of ``mpo-jax train``, the sweeps and the benchmarks,
    lowest first: ``RunConfig``'s and the algorithm config's defaults, the algorithm's
    ``default_run_overrides``, the preset (``"run"`` and ``"algo"`` parts, see
    :func:`resolve_preset`), then ``flags`` (run config fields given on their own, e.g.
    ``--env``, ``--steps``; None values are not given) and ``overrides``
    (``key=value``, sorted by :func:`split_overrides`). A flag and an override of the same
    field must agree. ``flag_names`` names the flags in messages (``{"total_env_steps":
    "--steps"}``). The algorithm's ``check_new_run`` is applied to the algorithm config.

    Raises:
      ConfigError: with a one-line message, for any problem.
    """
    run_sets, algo_sets = split_overrides(overrides, algorithm.config_cls, algorithm.name)
    _, preset_values = resolve_preset(algorithm, preset)
    base: dict[str, Any] = dict(algorithm.default_run_overrides)
    base.update(preset_values.get("run", {}))
    base["algo"] = algorithm.name
    given = {name: value for name, value in (flags or {}).items() if value is not None}
    base.update(given)
    try:
        run = apply_overrides(config_from_dict(RunConfig, base), run_sets)
    except ValueError as e:
        raise ConfigError(_one_line(e)) from None
    for name, value in given.items():
        if getattr(run, name) != value:  # a --set of the same field would silently win
            flag = (flag_names or {}).get(name, name)
            raise ConfigError(f"{flag} {value} and --set {name}={getattr(run, name)} disagree; give only one of them")
    try:
        algo_config = apply_overrides(algorithm.config_cls(**preset_values.get("algo", {})), algo_sets)
        # Checks for new runs only (a saved run that predates one still resumes and evaluates).
        if algorithm.check_new_run is not None:
            algorithm.check_new_run(algo_config)
    except ValueError as e:
        raise ConfigError(f"{algorithm.name} config: {_one_line(e)}") from None
    return run, algo_config
