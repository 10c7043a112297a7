"""Sweep files: what they may hold, and their expansion into a list of runs.

A sweep file (TOML, or YAML when PyYAML is installed) names a base config and axes::

    name = "mpo-lr"                  # optional; default: the file's stem
    algo = "mpo"
    preset = "cpu"                   # auto | none | cpu | gpu (default: auto)
    tasks = ["builtin:pendulum", "builtin:point_mass"]   # or: env = "builtin:pendulum"
    steps = 100_000                  # total_env_steps of every run
    seeds = 3                        # 3 -> seeds 0, 1, 2 (from seed_start); or a list [0, 7]
    sweep_seed = 0                   # seeds the random draws below
    vmap = true                      # train vmappable runs together (default true)
    max_batch = 16                   # at most this many agents per vmapped program

    [run]                            # RunConfig overrides of every run
    num_envs = 16
    [config]                         # algorithm config overrides of every run
    policy_hidden_sizes = [64, 64]

    [variants.linear]                # named bundles of overrides, one per variant
    tanh_mean = false
    [variants.squashed]
    action_squash = "tanh"
    tanh_mean = false

    [grid]                           # every combination of these values
    critic_learning_rate = [1e-4, 3e-4]
    [random]                         # `samples` independent draws of these
    samples = 4
    [random.params]
    policy_learning_rate = { log_uniform = [1e-5, 1e-3] }
    discount = { uniform = [0.95, 0.995] }
    activation = { choice = ["elu", "relu"] }
    num_samples = { int_uniform = [8, 32] }   # inclusive bounds

Keys of ``[grid]`` and ``[random.params]`` are ``--set`` keys (``run.`` / ``algo.``
prefixes disambiguate); one field may be an axis only once, however it is spelled
(``learning_rate`` and ``algo.learning_rate`` are the same axis). The fields the sweep
itself sets (``seed``, ``env``, ``total_env_steps``, ``algo``) are not allowed as axes
or in ``[run]`` / ``[config]``: give them as ``seeds``, ``tasks``, ``steps`` and
``algo``. ``[variants.<name>]`` tables bundle settings that belong together (keys
that only make sense with each other, or that a grid would cross into invalid
combinations); a field set by a variant may not also be a grid or random axis. The
runs are tasks x variants x grid x random samples x seeds, in that order; each
random sample is drawn once (from ``sweep_seed``) and paired with every grid point.
Every value becomes the ``key=value`` string ``mpo-jax train --set`` would take, so
the same parsing and validation apply.

Run names are ``<task>__<axis values>__s<seed>``, the values printed short (4
significant digits), after the variant's name when the file has ``[variants]``. When
two grid / random points print alike, the first keeps that name and each later one
gets a suffix, a hash of its exact values (no position index), so appending grid
values or raising ``samples`` never renames a run that is already there.

YAML files are read with one change to YAML 1.1: a number with an exponent and no
dot (``1e-3``) is a float, as in TOML and YAML 1.2 (PyYAML would read a string).
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import math
import re
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from mpo_jax.runs.errors import UsageError
from mpo_jax.configs import unknown_key_message

__all__ = ["RunSpec", "Sweep", "expand", "load_sweep", "parse_sweep", "value_to_text"]

_TOP_KEYS = ("name", "algo", "preset", "tasks", "env", "steps", "seeds", "seed_start", "sweep_seed", "vmap",
             "max_batch", "run", "config", "variants", "grid", "random", "description")
_DISTRIBUTIONS = ("uniform", "log_uniform", "int_uniform", "choice")
# RunConfig fields the sweep sets for every run, and the sweep key that sets each.
_SWEEP_CONTROLLED = {
    "seed": "give the seeds as `seeds = N` (with `seed_start`) or `seeds = [..]`",
    "env": "give the tasks as `tasks = [..]` (or `env = \"..\"`)",
    "total_env_steps": "give the run length as `steps = N`",
    "algo": "give the algorithm as the top-level `algo = \"..\"`; a sweep file trains one algorithm",
}


@dataclasses.dataclass(frozen=True)
class Sweep:
    """A parsed sweep file (see the module docstring for the meaning of each field)."""

    name: str
    algo: str = "mpo"
    preset: str = "auto"
    tasks: tuple[str, ...] = ()
    steps: int | None = None
    seeds: tuple[int, ...] = (0,)
    sweep_seed: int = 0
    vmap: bool = True
    max_batch: int = 0  # 0 = no limit
    run: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    algo_overrides: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    variants: Mapping[str, Mapping[str, Any]] = dataclasses.field(default_factory=dict)
    grid: Mapping[str, Sequence[Any]] = dataclasses.field(default_factory=dict)
    random_samples: int = 0
    random_params: Mapping[str, Mapping[str, Any]] = dataclasses.field(default_factory=dict)
    description: str = ""

    def to_dict(self) -> dict[str, Any]:
        return json.loads(json.dumps(dataclasses.asdict(self), default=list))


@dataclasses.dataclass(frozen=True)
class RunSpec:
    """One run of a sweep.

    Attributes:
      name: directory name of the run (unique within the sweep).
      variant: the run's name without its seed: runs of one variant differ only in seed.
      task, seed: the run's env and seed.
      hparams: the axis values of this run (its variant's settings, grid and random keys -> values).
      overrides: ``key=value`` strings for ``prepare_new_run`` (base ``[run]`` and
        ``[config]`` tables first, then the variant's settings, then the axis values).
    """

    name: str
    variant: str
    task: str
    seed: int
    hparams: Mapping[str, Any]
    overrides: tuple[str, ...]
    algo: str
    preset: str
    steps: int | None

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["hparams"] = dict(self.hparams)
        d["overrides"] = list(self.overrides)
        return d


def value_to_text(value: Any) -> str:
    """The ``--set`` form of a value from a sweep file: lists become ``a,b``."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (list, tuple)):
        return ",".join(value_to_text(v) for v in value)
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, (int, str)):
        return str(value)
    if isinstance(value, np.generic):
        return value_to_text(value.item())
    raise UsageError(f"sweep value {value!r} of type {type(value).__name__} is not a number, string, bool or list")


def _short(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, (list, tuple)):
        return "x".join(_short(v) for v in value)
    return value_to_text(value)


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._=+-]+", "_", text).strip("_") or "run"


def _need(cond: bool, where: str, message: str) -> None:
    if not cond:
        raise UsageError(f"{where}: {message}")


def _as_int(value: Any, where: str, minimum: int = 0) -> int:
    if isinstance(value, float) and value.is_integer():
        value = int(value)
    _need(isinstance(value, int) and not isinstance(value, bool) and value >= minimum, where,
          f"{value!r} is invalid; allowed: an integer >= {minimum}")
    return value


def canonical_key(key: str, where: str = "key", algo_keys: Any = None, algo_name: str = "algorithm") -> str:
    """The ``run.<field>`` / ``algo.<field>`` form of a ``--set`` key, so that two
    spellings of one field compare equal. The rule is ``--set``'s
    (:func:`mpo_jax.configs.resolve_key`): an unknown or ambiguous key is refused
    here (:class:`UsageError` naming ``where``); with ``algo_keys=None`` only an
    unknown ``run.`` key, the rest when each run's config is validated."""
    from mpo_jax.configs import ConfigError, RunConfig, field_names, resolve_key

    try:
        target, leaf = resolve_key(key, field_names(RunConfig), algo_keys, algo_name)
    except ConfigError as e:
        raise UsageError(f"{where}: {e}") from None
    return f"{target}.{leaf}"


def _algo_keys(algo: str, where: str) -> list[str]:
    """Field names of ``algo``'s config, so that a sweep file's keys are checked
    where they are written (an unknown algorithm is refused here too)."""
    from mpo_jax.runs.prepare import get_algorithm
    from mpo_jax.configs import field_names

    try:
        return list(field_names(get_algorithm(algo).config_cls))
    except UsageError as e:
        raise UsageError(f"{where}: {e}") from None


def _check_not_controlled(key: str, where: str) -> None:
    """Refuses a key that names one of the fields the sweep sets itself (see _SWEEP_CONTROLLED)."""
    head, _, rest = key.partition(".")
    leaf = rest if head in ("run", "algo") and rest else key
    if leaf in _SWEEP_CONTROLLED:
        raise UsageError(f"{where}: {leaf!r} is set by the sweep for every run and cannot be given here; "
                         f"{_SWEEP_CONTROLLED[leaf]}")


def _value_identity(value: Any) -> Any:
    """What makes two values of a sweep file the same setting: numbers by value (1 and
    1.0 alike), lists element-wise, anything else by type and value."""
    if isinstance(value, bool):
        return ("bool", value)
    if isinstance(value, (int, float)):
        return ("number", float(value))
    if isinstance(value, (list, tuple)):
        return ("list", tuple(_value_identity(v) for v in value))
    return (type(value).__name__, repr(value))


def _check_distribution(key: str, dist: Any, where: str) -> None:
    _need(isinstance(dist, Mapping) and len(dist) == 1, f"{where}.{key}",
          f"expected one of {{{' | '.join(d + ' = ...' for d in _DISTRIBUTIONS)}}}, got {dist!r}")
    (kind, args), = dist.items()
    _need(kind in _DISTRIBUTIONS, f"{where}.{key}", f"unknown distribution {kind!r}; allowed: {', '.join(_DISTRIBUTIONS)}")
    if kind == "choice":
        _need(isinstance(args, (list, tuple)) and len(args) >= 1, f"{where}.{key}", "choice needs a non-empty list")
        return
    _need(isinstance(args, (list, tuple)) and len(args) == 2
          and all(isinstance(a, (int, float)) and not isinstance(a, bool) for a in args),
          f"{where}.{key}", f"{kind} needs [low, high], got {args!r}")
    lo, hi = args
    _need(lo <= hi, f"{where}.{key}", f"{kind} needs low <= high, got {args!r}")
    if kind == "log_uniform":
        _need(lo > 0, f"{where}.{key}", f"log_uniform needs low > 0, got {args!r}")
    if kind == "int_uniform":
        _need(float(lo).is_integer() and float(hi).is_integer(), f"{where}.{key}", "int_uniform needs integer bounds")


def _refuse_nested_table(key: str, value: Any, where: str, expected: str, example: str) -> None:
    """TOML reads an unquoted ``a.b = ...`` as a nested table: say to quote the key."""
    if isinstance(value, Mapping):
        first = next(iter(value), "key")
        raise UsageError(f"{where}: is a table, not {expected}; a dotted key must be quoted in TOML: "
                         f"\"{key}.{first}\" = {example}")


_VARIANT_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._+-]*$")


def _parse_variants(raw: Any, where: str,
                    canon_of: Any) -> tuple[dict[str, dict[str, Any]], dict[str, tuple[str, str]]]:
    """``[variants.<name>]`` tables: name -> {key: value}, in file order, and the canonical key
    of every field a variant sets -> (the first variant setting it, its key there). Each name is
    a plain word (it becomes part of run names); each key a ``--set`` key given once per variant."""
    _need(isinstance(raw, Mapping), f"{where}.variants",
          "expected tables of settings, one per variant: [variants.<name>] key = value")
    out: dict[str, dict[str, Any]] = {}
    fields: dict[str, tuple[str, str]] = {}
    for vname, settings in raw.items():
        at = f"{where}.variants.{vname}"
        _need(isinstance(vname, str) and bool(_VARIANT_NAME.match(vname)), at,
              "a variant name is letters, digits and . _ + - (it becomes part of the run names)")
        _need(isinstance(settings, Mapping), at, f"expected a table of key = value, got {settings!r}")
        seen: dict[str, str] = {}
        for key, value in settings.items():
            _refuse_nested_table(key, value, f"{at}.{key}", "a value", "...")
            _check_not_controlled(key, f"{at}.{key}")
            canon = canon_of(key, f"{at}.{key}")
            _need(canon not in seen, f"{at}.{key}", f"names the same field as {seen.get(canon)!r} ({canon}); give it once")
            seen[canon] = key
            fields.setdefault(canon, (vname, key))
            try:
                value_to_text(value)
            except UsageError as e:
                raise UsageError(f"{at}.{key}: {e}") from None
        out[vname] = dict(settings)
    return out, fields


def parse_sweep(doc: Mapping[str, Any], name: str = "sweep", where: str = "sweep") -> Sweep:
    """Builds a :class:`Sweep` from a parsed TOML / YAML document.

    Raises:
      UsageError: an unknown key, a malformed axis or distribution, naming the key.
    """
    _need(isinstance(doc, Mapping), where, "a sweep file must hold a table (mapping) at the top")
    doc = dict(doc)
    for key in doc:
        if key not in _TOP_KEYS:
            raise UsageError(f"{where}: {unknown_key_message(key, _TOP_KEYS, 'sweep key')}")
    tasks = doc.get("tasks", None)
    if tasks is None:
        tasks = [doc["env"]] if "env" in doc else []
    elif "env" in doc:
        raise UsageError(f"{where}: give either 'tasks' (a list) or 'env' (one task), not both")
    if isinstance(tasks, str):
        tasks = [tasks]
    _need(isinstance(tasks, (list, tuple)) and all(isinstance(t, str) and t for t in tasks), f"{where}.tasks",
          "expected a list of task names such as \"builtin:pendulum\"")
    _need(len(set(tasks)) == len(tasks), f"{where}.tasks", f"a task is listed twice: {tasks}")
    seeds_raw = doc.get("seeds", 1)
    if isinstance(seeds_raw, (list, tuple)):
        seeds = tuple(_as_int(s, f"{where}.seeds") for s in seeds_raw)
        _need(len(seeds) >= 1 and len(set(seeds)) == len(seeds), f"{where}.seeds", "a non-empty list of distinct seeds")
    else:
        n = _as_int(seeds_raw, f"{where}.seeds", minimum=1)
        start = _as_int(doc.get("seed_start", 0), f"{where}.seed_start")
        seeds = tuple(range(start, start + n))
    steps = doc.get("steps")
    if steps is not None:
        steps = _as_int(steps, f"{where}.steps", minimum=1)
    algo = doc.get("algo", "mpo")
    _need(isinstance(algo, str) and algo, f"{where}.algo", "an algorithm name such as \"mpo\"")
    preset = doc.get("preset", "auto")
    _need(isinstance(preset, str), f"{where}.preset", "a preset name (auto, none, cpu, gpu)")
    for table in ("run", "config", "grid"):
        _need(isinstance(doc.get(table, {}), Mapping), f"{where}.{table}", "expected a table of key = value")
    algo_keys = _algo_keys(algo, f"{where}.algo")
    canon_of = lambda key, at: canonical_key(key, at, algo_keys, algo)  # noqa: E731
    for table, prefix in (("run", "run."), ("config", "algo.")):
        for key in doc.get(table, {}):
            _check_not_controlled(f"{prefix}{key}", f"{where}.{table}.{key}")
            canon_of(f"{prefix}{key}", f"{where}.{table}.{key}")
    grid = dict(doc.get("grid", {}))
    axes: dict[str, str] = {}  # canonical key -> where it was given
    for key, values in grid.items():
        _refuse_nested_table(key, values, f"{where}.grid.{key}", "a list of values", "[...]")
        _check_not_controlled(key, f"{where}.grid.{key}")
        _need(isinstance(values, (list, tuple)) and len(values) >= 1, f"{where}.grid.{key}",
              f"expected a non-empty list of values, got {values!r}")
        seen: dict[Any, Any] = {}
        for value in values:
            ident = _value_identity(value)
            if ident in seen:
                twice = (f"{value!r} is listed twice" if repr(seen[ident]) == repr(value)
                         else f"{seen[ident]!r} and {value!r} are the same value")
                raise UsageError(f"{where}.grid.{key}: {twice}; allowed: distinct values "
                                 "(more seeds repeat a setting)")
            seen[ident] = value
        canon = canon_of(key, f"{where}.grid.{key}")
        _need(canon not in axes, f"{where}.grid.{key}",
              f"names the same field as {axes.get(canon)} ({canon}); give each axis once")
        axes[canon] = f"grid key {key!r}"
    variants, variant_fields = _parse_variants(doc.get("variants", {}), where, canon_of)
    for canon, (vname, key) in variant_fields.items():
        _need(canon not in axes, f"{where}.variants.{vname}.{key}",
              f"names the same field as {axes.get(canon)} ({canon}); a variant's field cannot also be an axis")
    random = doc.get("random", {})
    _need(isinstance(random, Mapping), f"{where}.random", "expected a table with 'samples' and 'params'")
    for key in random:
        if key not in ("samples", "params"):
            raise UsageError(f"{where}.random: {unknown_key_message(key, ['samples', 'params'], 'key')}")
    params = dict(random.get("params", {}))
    samples = _as_int(random.get("samples", 1 if params else 0), f"{where}.random.samples")
    _need(not params or samples >= 1, f"{where}.random.samples", "must be >= 1 when random.params is given")
    for key, dist in params.items():
        _check_not_controlled(key, f"{where}.random.params.{key}")
        _check_distribution(key, dist, f"{where}.random.params")
        _need(key not in grid, f"{where}.random.params.{key}", "is also a grid axis; give it in one place")
        canon = canon_of(key, f"{where}.random.params.{key}")
        _need(canon not in axes, f"{where}.random.params.{key}",
              f"names the same field as {axes.get(canon)} ({canon}); give each axis in one place, once")
        if canon in variant_fields:
            raise UsageError(f"{where}.random.params.{key}: names a field that variant {variant_fields[canon][0]!r} "
                             f"sets ({canon}); a variant's field cannot also be an axis")
        axes[canon] = f"random key {key!r}"
    vmap = doc.get("vmap", True)
    _need(isinstance(vmap, bool), f"{where}.vmap", "true or false")
    return Sweep(
        name=str(doc.get("name", name)), algo=algo, preset=preset, tasks=tuple(tasks), steps=steps, seeds=seeds,
        sweep_seed=_as_int(doc.get("sweep_seed", 0), f"{where}.sweep_seed"), vmap=vmap,
        max_batch=_as_int(doc.get("max_batch", 0), f"{where}.max_batch"),
        run=dict(doc.get("run", {})), algo_overrides=dict(doc.get("config", {})), variants=variants, grid=grid,
        random_samples=samples if params else 0, random_params=params,
        description=str(doc.get("description", "")),
    )


# Floats YAML 1.1 misses: an exponent without a dot ("1e-3", "5E+2", ".5e-3"); YAML 1.2
# and TOML read them as numbers.
_YAML_EXP_FLOAT = re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$")


def _yaml_loader(yaml: Any) -> type:
    """PyYAML's safe loader, also reading ``1e-3``-style plain scalars as floats (quoted
    ones stay strings)."""

    class Loader(yaml.SafeLoader):
        pass

    Loader.add_implicit_resolver("tag:yaml.org,2002:float", _YAML_EXP_FLOAT, list("-+.0123456789"))
    return Loader


def load_sweep(path: str | Path) -> Sweep:
    """Reads a sweep file (``.toml``, or ``.yaml`` / ``.yml`` with PyYAML)."""
    path = Path(path)
    if not path.is_file():
        raise UsageError(f"sweep file {path} does not exist")
    text = path.read_text()
    if path.suffix == ".toml":
        import tomllib

        try:
            doc = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise UsageError(f"{path}: not valid TOML ({e})") from None
    elif path.suffix in (".yaml", ".yml"):
        try:
            import yaml
        except ImportError:
            raise UsageError(f"{path}: reading YAML needs PyYAML (pip install pyyaml), or write the sweep as TOML") from None
        try:
            doc = yaml.load(text, Loader=_yaml_loader(yaml))
        except yaml.YAMLError as e:
            raise UsageError(f"{path}: not valid YAML ({' '.join(str(e).split())})") from None
    else:
        raise UsageError(f"sweep file {path}: unknown format {path.suffix!r}; allowed: .toml, .yaml, .yml")
    return parse_sweep(doc or {}, name=path.stem, where=str(path))


def draw_random(sweep: Sweep) -> list[dict[str, Any]]:
    """The ``random_samples`` draws of ``random_params``, deterministic in ``sweep_seed``.

    Each key gets its own stream (seeded by the sweep seed and the key's name), so
    adding a key leaves the draws of the others unchanged.
    """
    draws: list[dict[str, Any]] = [{} for _ in range(sweep.random_samples)]
    for key, dist in sweep.random_params.items():
        digest = int.from_bytes(hashlib.sha256(key.encode()).digest()[:8], "little")
        rng = np.random.default_rng([sweep.sweep_seed, digest])
        (kind, args), = dist.items()
        for draw in draws:
            if kind == "uniform":
                value: Any = float(rng.uniform(args[0], args[1]))
            elif kind == "log_uniform":
                value = float(math.exp(rng.uniform(math.log(args[0]), math.log(args[1]))))
            elif kind == "int_uniform":
                value = int(rng.integers(int(args[0]), int(args[1]), endpoint=True))
            else:
                value = args[int(rng.integers(len(args)))]
                value = list(value) if isinstance(value, tuple) else value
            draw[key] = value
    return draws


def _exact(hp: Mapping[str, Any]) -> str:
    return ",".join(f"{k}={value_to_text(v)}" for k, v in hp.items())


def _variant_labels(variants: Sequence[Mapping[str, Any]], draw_index: Sequence[int | None]) -> list[str]:
    """One label per variant: its values printed short. Where several variants print
    alike, the first of them (in sweep order) keeps that label and each later one gets
    ``-<hash>`` of its exact values (and of its random draw's index, as two draws may
    be equal). Appending grid values or raising ``samples`` adds variants after the
    existing ones of their grid point, so it renames no existing run."""
    labels = [",".join(f"{k}={_short(v)}" for k, v in hp.items()) or "base" for hp in variants]
    first: dict[str, int] = {}
    for i, label in enumerate(list(labels)):
        if label not in first:
            first[label] = i
            continue
        ident = _exact(variants[i]) + ("" if draw_index[i] is None else f"#draw{draw_index[i]}")
        labels[i] = f"{label}-{hashlib.sha256(ident.encode()).hexdigest()[:8]}"
    if len(set(labels)) < len(labels):  # a string value that looks like a hashed label
        twice = sorted({x for x in labels if labels.count(x) > 1})
        raise UsageError(f"two variants of the sweep get the same name {twice[0]!r}; change one of their values")
    return labels


def expand(sweep: Sweep) -> list[RunSpec]:
    """All runs of ``sweep``: tasks x variants x grid x random draws x seeds, in that order."""
    if not sweep.tasks:
        raise UsageError(f"sweep {sweep.name!r} names no task; give tasks = [...] or env = \"...\"")
    base = [f"run.{k}={value_to_text(v)}" for k, v in sweep.run.items()]
    base += [f"algo.{k}={value_to_text(v)}" for k, v in sweep.algo_overrides.items()]
    grid_keys = list(sweep.grid)
    grid_points = [dict(zip(grid_keys, combo)) for combo in itertools.product(*(sweep.grid[k] for k in grid_keys))]
    random_points = draw_random(sweep) or [{}]
    points = [{**g, **r} for g in grid_points for r in random_points]
    draw_index = [j if sweep.random_samples else None for _ in grid_points for j in range(len(random_points))]
    point_labels = _variant_labels(points, draw_index)
    variants, labels = [], []
    for vname, settings in (sweep.variants or {None: {}}).items():
        for hp, label in zip(points, point_labels):
            variants.append({**settings, **hp})
            labels.append(label if vname is None else vname if label == "base" else f"{vname},{label}")
    runs = []
    for task in sweep.tasks:
        for hp, label in zip(variants, labels):
            variant = _slug(f"{task}__{label}")
            if len(variant) > 120:
                variant = variant[:100] + "-" + hashlib.sha256(variant.encode()).hexdigest()[:10]
            overrides = tuple(base + [f"{k}={value_to_text(v)}" for k, v in hp.items()])
            for seed in sweep.seeds:
                runs.append(RunSpec(name=f"{variant}__s{seed}", variant=variant, task=task, seed=seed, hparams=hp,
                                    overrides=overrides, algo=sweep.algo, preset=sweep.preset, steps=sweep.steps))
    return runs
