"""JAX's persistent compilation cache, on by default for the CLI's commands.

A run's start-up is mostly XLA compilation of the training chunk and the evaluation (tens of
seconds on a GPU for an MJX task). With the persistent cache a second run of the same shapes
(same algorithm config, task, batch sizes, JAX version and device) loads the executables from
disk instead of compiling them again.

Where the cache lives, first match wins:

1. ``JAX_COMPILATION_CACHE_DIR`` (JAX's own variable) or a cache directory already set through
   ``jax.config``: left as it is;
2. ``MPO_JAX_COMPILE_CACHE_DIR``;
3. ``$XDG_CACHE_HOME/mpo_jax/jax_compilation_cache`` (``~/.cache/...`` without ``XDG_CACHE_HOME``).

``--no-compile-cache`` on ``train`` / ``eval`` / ``sweep`` / ``control``, or
``MPO_JAX_NO_COMPILE_CACHE=1``, turns it off. A directory chosen here is capped at
:data:`MAX_BYTES` (JAX evicts the least recently used entries beyond it) unless
``JAX_COMPILATION_CACHE_MAX_SIZE`` sets a size. JAX only stores programs whose compilation took
at least ``jax_persistent_cache_min_compile_time_secs`` (1 s by default; JAX's variable
``JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS`` sets it), so small programs are not written.

The compilation cache still needs each program traced to find its entry; beside it, in
``<dir>_programs``, :mod:`mpo_jax.program_cache` keeps the traced programs of ``mpo-jax train`` and
``mpo-jax eval`` so that a second run of the same shapes skips tracing as well (off with the
compilation cache, or alone with ``MPO_JAX_NO_PROGRAM_CACHE=1``).
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["default_dir", "enable", "active_dir", "add_missing_access_times", "DISABLE_ENV", "DIR_ENV", "MAX_BYTES"]

DISABLE_ENV = "MPO_JAX_NO_COMPILE_CACHE"
DIR_ENV = "MPO_JAX_COMPILE_CACHE_DIR"
MAX_BYTES = 4 * 2**30  # the cap of a cache directory chosen here (4 GiB)
_active: Path | None = None  # the directory enable() turned on in this process


def default_dir() -> Path:
    """The cache directory used when neither JAX's nor mpo_jax's variable names one."""
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "mpo_jax" / "jax_compilation_cache"


def _disabled_by_env() -> bool:
    return os.environ.get(DISABLE_ENV, "").strip().lower() not in ("", "0", "false", "no", "off")


def enable(disabled: bool = False) -> tuple[Path | None, str]:
    """Turns the persistent compilation cache on (see the module docstring).

    Args:
      disabled: True for ``--no-compile-cache``.

    Returns:
      ``(directory or None, why)``: the cache directory in use, or None with the reason it is off
      (``"--no-compile-cache"``, the variable, or a directory that could not be created).
    """
    global _active
    _active = None
    if disabled:
        return None, "--no-compile-cache"
    if _disabled_by_env():
        return None, f"{DISABLE_ENV} is set"
    import jax  # here: the CLI's --help and argument errors do not wait for JAX's import

    current = jax.config.jax_compilation_cache_dir
    if current:  # JAX_COMPILATION_CACHE_DIR or an earlier jax.config.update: the user's choice
        _active = Path(current)
        return _active, "set by JAX's configuration"
    path = Path(os.environ.get(DIR_ENV) or default_dir()).expanduser()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        return None, f"cannot create {path} ({e.strerror or e})"
    jax.config.update("jax_compilation_cache_dir", str(path))
    if "JAX_COMPILATION_CACHE_MAX_SIZE" not in os.environ and jax.config.jax_compilation_cache_max_size == -1:
        jax.config.update("jax_compilation_cache_max_size", MAX_BYTES)
    if jax.config.jax_compilation_cache_max_size != -1:
        add_missing_access_times(path)
    _active = path
    return path, "on"


# JAX's size-capped cache (jax._src.lru_cache) keeps beside each ``<key>-cache`` entry a ``<key>-atime``
# file, 8 bytes little-endian of nanoseconds since the epoch, and reads every one of them before each write.
_CACHE_SUFFIX, _ATIME_SUFFIX = "-cache", "-atime"


def add_missing_access_times(path: Path) -> int:
    """Gives each entry of the cache directory ``path`` that has no access-time file one (the entry's
    modification time) and returns how many it wrote.

    An entry written without a size cap (an older mpo_jax, or another JAX program with the same
    directory and no ``jax_compilation_cache_max_size``) has none, and a capped writer then fails on
    it at every write: JAX warns "Error writing persistent compilation cache entry" and the cache stops
    growing. Entries that vanish meanwhile, or files that cannot be written, are skipped."""
    written = 0
    try:
        entries = list(Path(path).glob(f"*{_CACHE_SUFFIX}"))
    except OSError:
        return 0
    for entry in entries:
        atime = entry.with_name(entry.name[: -len(_CACHE_SUFFIX)] + _ATIME_SUFFIX)
        try:
            if atime.exists():
                continue
            atime.write_bytes(entry.stat().st_mtime_ns.to_bytes(8, "little"))
            written += 1
        except OSError:
            continue
    return written


def active_dir() -> Path | None:
    """The directory :func:`enable` turned on in this process, None if it did not (or was not called)."""
    return _active
