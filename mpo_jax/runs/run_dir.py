"""Layout of a run directory, its ``config.json``, and the rule that existing work is never overwritten.

::

    RUN_DIR/
      config.json         run config + algorithm config + versions
      metrics.jsonl       one JSON object per log point
      tb/                 TensorBoard event files
      checkpoints/<env_steps>/   orbax checkpoints (TrainState + host state)
      learning_curve.png  eval return vs env steps (written at the end)
      summary.json        status, final numbers, last checkpoint (written at the end)
      videos/             train-<env_steps>.gif (--video-every-env-steps), eval-<env_steps>.gif (eval --video)
      wandb/              W&B's own files (--logger wandb)
      corrupt_checkpoints/<env_steps>/   checkpoints a resume found damaged (moved, not deleted)
      .mpo-jax.lock       held (flock) by the process writing the run (mpo_jax.runs.run_lock)
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import platform
import re
from pathlib import Path
from typing import Any

from mpo_jax.runs import run_lock
from mpo_jax.runs.errors import RunWriteError, UsageError
from mpo_jax.configs import ConfigError, RunConfig, config_from_saved_dict, config_to_dict

CONFIG_FORMAT_VERSION = 1


@dataclasses.dataclass(frozen=True)
class RunPaths:
    """Paths inside one run directory."""

    root: Path

    @property
    def config(self) -> Path:
        return self.root / "config.json"

    @property
    def metrics(self) -> Path:
        return self.root / "metrics.jsonl"

    @property
    def tensorboard(self) -> Path:
        return self.root / "tb"

    @property
    def checkpoints(self) -> Path:
        return self.root / "checkpoints"

    @property
    def plot(self) -> Path:
        return self.root / "learning_curve.png"

    @property
    def summary(self) -> Path:
        return self.root / "summary.json"

    @property
    def videos(self) -> Path:
        return self.root / "videos"

    @property
    def corrupt_checkpoints(self) -> Path:
        """Where a resume moves checkpoints that failed their checksums (nothing is deleted)."""
        return self.root / "corrupt_checkpoints"

    @property
    def lock(self) -> Path:
        return self.root / run_lock.LOCK_NAME

    def has_checkpoint(self) -> bool:
        """Whether ``checkpoints/`` holds at least one step directory."""
        return self.checkpoints.is_dir() and any(c.name.isdigit() for c in self.checkpoints.iterdir())


def entries(path: Path) -> list[Path]:
    """What a directory holds besides its lock file (left behind by every run: only a live
    process's lock means the directory is in use, see :func:`run_lock.check_unlocked`)."""
    return [p for p in path.iterdir() if p.name != run_lock.LOCK_NAME]


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("_") or "run"


def default_run_dir(algo: str, env: str, now: datetime.datetime | None = None, base: str | os.PathLike = "runs",
                    seed: int | None = None) -> Path:
    """``runs/<algo>-<env>[-s<seed>]-<YYYYmmdd-HHMMSS>`` (``:`` and other odd characters become ``_``).

    Two runs started in the same second (seeds launched in parallel) are kept apart
    by the seed in the name and, failing that, by :func:`claim_run_dir`'s suffix.
    """
    now = now or datetime.datetime.now()
    seed_part = "" if seed is None else f"-s{seed}"
    return Path(base) / f"{_slug(algo)}-{_slug(env)}{seed_part}-{now.strftime('%Y%m%d-%H%M%S')}"


def claim_run_dir(path: Path, unique: bool = False) -> Path:
    """Creates the run directory and returns it.

    With ``unique`` (a default name) the directory is created atomically and, if
    another process has just taken the name, ``<name>-2``, ``<name>-3``, ... is used
    instead, so parallel launches never share one. An explicit ``--out`` is created
    if missing (an empty existing directory is fine). A path that cannot be created
    (under a file, no permission) is a usage error.
    """
    try:
        if not unique:
            path.mkdir(parents=True, exist_ok=True)
            return path
        path.parent.mkdir(parents=True, exist_ok=True)
        for n in range(1, 1000):
            candidate = path if n == 1 else path.with_name(f"{path.name}-{n}")
            try:
                candidate.mkdir()
                return candidate
            except FileExistsError:
                continue
        raise UsageError(f"could not find a free run directory next to {path}; give --out")
    except OSError as e:
        raise UsageError(f"run directory {path}: cannot create it ({e.strerror or e}); choose another --out") from None


def check_new_run_dir(path: Path, *, resumable: bool = True) -> None:
    """Refuses a path that is a file or a non-empty directory (so nothing is overwritten).

    ``resumable=False`` (``mpo-jax control``, which has no ``--resume``) leaves the resume hint
    out of the message about an existing training run.
    """
    if path.exists() and not path.is_dir():
        raise UsageError(f"--out {path} exists and is not a directory; choose another --out")
    if path.is_dir():
        run_lock.check_unlocked(path)
    if path.is_dir() and entries(path):
        paths = RunPaths(path)
        if paths.config.exists():
            try:
                kind = json.loads(paths.config.read_text()).get("kind")
            except (OSError, ValueError, AttributeError):
                kind = None
            if kind == "control":
                raise UsageError(f"{path} already holds a control run; choose another --out")
            if not paths.has_checkpoint():
                if not paths.summary.exists():
                    raise UsageError(f"{path} already holds a run with no checkpoint and no summary.json yet: it may "
                                     "still be training, or it was killed before its first checkpoint (then delete "
                                     "that directory to use it again); or choose another --out")
                raise UsageError(f"{path} already holds a run that saved no checkpoint (see its summary.json); "
                                 "delete that directory to use it again, or choose another --out")
            if not resumable:
                raise UsageError(f"{path} already holds a training run; choose another --out")
            raise UsageError(
                f"{path} already holds a run; continue it with --resume {path} or choose another --out"
            )
        raise UsageError(f"--out {path} is a non-empty directory; choose an empty or new directory")


def versions() -> dict[str, str]:
    """Versions worth recording with a run."""
    import importlib.metadata

    import jax

    import mpo_jax

    out = {"mpo_jax": mpo_jax.__version__, "jax": jax.__version__, "python": platform.python_version()}
    for dist in ("jaxlib", "flax", "optax", "orbax-checkpoint", "brax", "mujoco", "mujoco-mjx", "playground"):
        try:
            out[dist] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            pass
    return out


def atomic_write_text(path: Path, text: str) -> None:
    """Replaces ``path`` by ``text`` atomically (a temporary file beside it, then a
    rename): a kill mid-write leaves the old file, and no temporary file, behind.

    Raises:
      RunWriteError: the file cannot be written (naming ``path``; the old file is intact).
    """
    _atomic_write(path, lambda tmp: tmp.write_text(text))


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """:func:`atomic_write_text` for bytes."""
    _atomic_write(path, lambda tmp: tmp.write_bytes(data))


def _atomic_write(path: Path, write: Any) -> None:
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException as e:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:  # a read-only directory: there is no temporary file either
            pass
        if isinstance(e, OSError):
            raise RunWriteError(path, e) from None
        raise


def write_json(path: Path, obj: Any) -> None:
    """Writes ``obj`` as indented JSON, atomically (write to a temp file, then rename)."""
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=False, default=str) + "\n")


def write_config(paths: RunPaths, run_config: RunConfig, algo_config: Any, extra: dict[str, Any] | None = None) -> None:
    """Writes ``config.json``: run config, algorithm config and versions."""
    doc = {
        "format_version": CONFIG_FORMAT_VERSION,
        "algo": run_config.algo,
        "run": config_to_dict(run_config),
        "algo_config": config_to_dict(algo_config),
        "versions": versions(),
        "created_at": datetime.datetime.now().isoformat(timespec="seconds"),
    }
    if extra:
        doc.update(extra)
    write_json(paths.config, doc)


def read_config(paths: RunPaths) -> tuple[RunConfig, dict[str, Any], dict[str, Any]]:
    """Reads ``config.json``.

    Returns:
      ``(run_config, algo_config_dict, whole_document)``; the algorithm config stays a
      dict because only the algorithm knows its class.

    Raises:
      UsageError: the directory is not a run, or ``config.json`` is unreadable.
    """
    if paths.root.exists() and not paths.root.is_dir():
        raise UsageError(f"{paths.root} is a file, not a run directory; give the directory of a run "
                         "(runs/<algo>-<env>-s<seed>-<time>, or a train --out)")
    if not paths.root.is_dir():
        raise UsageError(f"run directory {paths.root} does not exist")
    if not paths.config.is_file():
        raise UsageError(f"{paths.root} is not a run directory (no config.json)")
    try:
        doc = json.loads(paths.config.read_text())
    except (OSError, ValueError) as e:  # ValueError: bad JSON, or bytes that are not UTF-8
        raise UsageError(f"{paths.config} is not valid JSON ({e})") from None
    if isinstance(doc, dict) and doc.get("kind") == "control":
        raise UsageError(f"{paths.root} is a run of mpo-jax control (trajectory optimisation), which has no "
                         "checkpoint to evaluate or continue; eval and --resume take training runs")
    if not isinstance(doc, dict) or "run" not in doc or "algo_config" not in doc:
        raise UsageError(f"{paths.config} lacks the 'run' and 'algo_config' sections of an mpo_jax run")
    version = doc.get("format_version", CONFIG_FORMAT_VERSION)
    if not (isinstance(version, int) and not isinstance(version, bool) and 1 <= version <= CONFIG_FORMAT_VERSION):
        raise UsageError(f"{paths.config} has format_version {version!r}; this mpo_jax reads "
                         f"format_version 1 to {CONFIG_FORMAT_VERSION}")
    try:
        run_config = config_from_saved_dict(RunConfig, doc["run"])
    except (ConfigError, ValueError, TypeError) as e:
        raise UsageError(f"{paths.config}: run config: {e}") from None
    if not isinstance(doc["algo_config"], dict):
        raise UsageError(f"{paths.config}: 'algo_config' is not a mapping")
    if "algo" in doc and doc["algo"] != run_config.algo:  # a copy for readers; run.algo is the one used
        raise UsageError(f"{paths.config}: 'algo' is {doc['algo']!r} but run.algo is {run_config.algo!r}; "
                         "the two must agree (a run's algorithm cannot change)")
    return run_config, doc["algo_config"], doc
