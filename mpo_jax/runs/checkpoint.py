"""Orbax checkpoints of a run: the whole TrainState pytree plus a small JSON of host state.

A checkpoint is ``checkpoints/<env_steps>/`` with two items: ``state`` (every array
leaf of the TrainState: params, target params, optimiser and dual states, replay,
normaliser, env state, RNG keys, counters) and ``host`` (JSON: eval RNG counter, last
logged env step, accumulated wall time, ...).

Restoring needs an abstract target of the same structure, which
:func:`abstract_state` builds with ``jax.eval_shape(trainer.init, key)`` (tracing
only, no compilation). Before orbax reads any array, :meth:`CheckpointStore.restore`
compares the target with the checkpoint's metadata, so a checkpoint from another
config gives a message naming the first differing leaves instead of an orbax trace.

Keys must be raw ``uint32`` arrays (``jax.random.PRNGKey``), not typed key arrays,
so that they are stored as plain arrays.

Every checkpoint also gets ``checkpoints/<env_steps>/mpo_jax_checksums.json``: the size
and sha256 of each of its files, written (atomically) once orbax has committed the save,
in a background thread while training goes on. :meth:`CheckpointStore.restore` checks
it before reading anything, so a checkpoint damaged after it was written (zeroed bytes,
a bad copy) is refused as :class:`CorruptCheckpointError` instead of being loaded.
Checkpoints without one (written before this existed, or by a process killed between
the commit and the manifest) load unchecked.

A save that fails on a write (a full disk, a file-size limit, a read-only directory)
raises :class:`~mpo_jax.runs.errors.RunWriteError` naming the checkpoint; orbax commits
a checkpoint only once all its files are written and deletes old ones only after a
newer one committed, so the checkpoints already on disk stay as they were.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import shutil
import sys
import threading
import time
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from mpo_jax.runs.errors import RunWriteError, UsageError

HOST_FORMAT_VERSION = 1
MANIFEST_NAME = "mpo_jax_checksums.json"
MANIFEST_FORMAT_VERSION = 1


def _quiet_orbax() -> None:
    # orbax logs INFO/WARNING lines through absl for routine operations.
    try:
        from absl import logging as absl_logging

        absl_logging.set_verbosity(absl_logging.ERROR)
    except ImportError:  # pragma: no cover
        pass
    # CRITICAL: orbax's background threads log each failed write as ERROR with a traceback;
    # the failure itself reaches the caller (as RunWriteError), once.
    logging.getLogger("absl").setLevel(logging.CRITICAL)


def _path_str(path: tuple) -> str:
    return jax.tree_util.keystr(path, simple=True, separator="/") if path else "<root>"


def abstract_state(init: Callable[[jax.Array], Any], key: jax.Array, device: jax.Device | None = None,
                   shardings: Callable[[Any], Any] | None = None) -> Any:
    """``jax.eval_shape(init, key)`` with every leaf placed on ``device`` (default: the
    first device), as orbax needs a sharding to restore into.

    ``shardings`` (a data-parallel trainer's ``Trainer.state_sharding``) maps the
    abstract state to a tree of shardings instead, so that every device reads only
    its own share (and, multi-host, only addressable devices are used).

    Raises:
      UsageError: a leaf is a typed PRNG key array (use ``jax.random.PRNGKey``).
    """
    shapes = jax.eval_shape(init, key)
    sharding = jax.sharding.SingleDeviceSharding(device or jax.devices()[0])
    typed = [
        _path_str(p)
        for p, leaf in jax.tree_util.tree_flatten_with_path(shapes)[0]
        if jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key)
    ]
    if typed:
        raise UsageError(
            f"TrainState leaf {typed[0]!r} is a typed PRNG key array; the trainer must use raw "
            "uint32 keys (jax.random.PRNGKey) so that keys checkpoint as plain arrays"
        )
    if shardings is not None:
        return jax.tree.map(lambda s, sh: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=sh),
                            shapes, shardings(shapes))
    return jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, sharding=sharding), shapes)


# Leaves renamed since checkpoints were first written: new packed key -> (old key, how to
# compute the new leaf from the old checkpoint's packed leaves). A checkpoint that has the
# old key and lacks the new one is read through the old key and converted.
RENAMED_LEAVES: dict[str, tuple[str, Callable[[dict[str, Any]], Any]]] = {
    # V-MPO's PopArt statistics: the second moment in checkpoints written before 2026-12-17, the variance since.
    "popart.variance": ("popart.second_moment",
                        lambda old: old["popart.second_moment"] - jnp.square(old["popart.mean"])),
}


def pack_state(tree: Any) -> dict[str, Any]:
    """The state as a flat ``{"a.b.c": leaf}`` dict without zero-size leaves.

    Orbax refuses to save arrays with no elements, and simulator states hold some
    (MJX ``Data`` keeps empty contact and actuator arrays for a model without them).
    Their shapes are known from the target at restore time, so nothing is lost.
    """
    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    return {_path_str(p).replace("/", "."): leaf for p, leaf in flat if int(np.prod(leaf.shape)) != 0}


def unpack_state(packed: dict[str, Any], target: Any) -> Any:
    """Inverse of :func:`pack_state`: rebuilds ``target``'s tree, zeros for empty leaves."""
    flat, treedef = jax.tree_util.tree_flatten_with_path(target)
    leaves = []
    for p, leaf in flat:
        if int(np.prod(leaf.shape)) == 0:
            leaves.append(jnp.zeros(leaf.shape, leaf.dtype))
        else:
            leaves.append(packed[_path_str(p).replace("/", ".")])
    return jax.tree_util.tree_unflatten(treedef, leaves)


def _flat(tree: Any) -> dict[tuple[str, ...], Any]:
    import orbax.checkpoint as ocp

    return ocp.tree.to_flat_dict(tree)


def describe_mismatch(target: Any, metadata_tree: Any, limit: int = 3) -> str | None:
    """A one-line description of how ``target`` (ShapeDtypeStructs) differs from the
    checkpoint's array metadata, or None when structure, shapes and dtypes agree."""
    want = _flat(target)
    have = _flat(metadata_tree)
    problems: list[str] = []
    missing = [k for k in want if k not in have]
    extra = [k for k in have if k not in want]
    for k in missing[:limit]:
        problems.append(f"'{'/'.join(k)}' is missing from the checkpoint")
    for k in extra[: max(0, limit - len(problems))]:
        problems.append(f"checkpoint has '{'/'.join(k)}' which this config does not")
    for k, w in want.items():
        if len(problems) >= limit:
            break
        h = have.get(k)
        if h is None:
            continue
        h_shape = tuple(getattr(h, "shape", ()) or ())
        h_dtype = getattr(h, "dtype", None)
        if h_shape != tuple(w.shape):
            problems.append(f"'{'/'.join(k)}' has shape {h_shape} in the checkpoint, {tuple(w.shape)} expected")
        elif h_dtype is not None and np.dtype(h_dtype) != np.dtype(w.dtype):
            problems.append(f"'{'/'.join(k)}' has dtype {np.dtype(h_dtype)} in the checkpoint, {np.dtype(w.dtype)} expected")
    if not problems:
        return None
    total = len(missing) + len(extra)
    more = f" (and {total - limit} more structural differences)" if total > limit else ""
    return "; ".join(problems) + more


_TORN_SAVE_MARK = ".orbax-checkpoint-tmp"  # orbax names a save in progress "<step>.orbax-checkpoint-tmp-<time>"


def _remove_torn_saves(directory: Path) -> None:
    """Deletes the temporary directories of saves that never finished. Only the primary
    process does it (as orbax's own cleanup): every process of a multi-host run opens the
    same directory."""
    if jax.process_index() != 0 or not directory.is_dir():
        return
    for p in directory.iterdir():
        if _TORN_SAVE_MARK in p.name and p.is_dir():
            shutil.rmtree(p, ignore_errors=True)


class CorruptCheckpointError(UsageError):
    """A checkpoint's files differ from its checksum manifest (``reason`` says which)."""

    def __init__(self, where: Path, reason: str):
        self.where, self.reason = where, reason
        super().__init__(f"checkpoint {where} is corrupt ({reason})")


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)  # releases the GIL for each block: training goes on meanwhile
    return digest.hexdigest()


def _checkpoint_files(step_dir: Path) -> list[Path]:
    return sorted(p for p in step_dir.rglob("*")
                  if p.is_file() and p.name not in (MANIFEST_NAME, f".{MANIFEST_NAME}.tmp"))


def write_manifest(step_dir: Path) -> Path:
    """Writes ``step_dir/mpo_jax_checksums.json`` (size and sha256 of every file of the
    committed checkpoint ``step_dir``), atomically. Returns its path."""
    from mpo_jax.runs.run_dir import atomic_write_text

    files = {p.relative_to(step_dir).as_posix(): {"size": p.stat().st_size, "sha256": _sha256(p)}
             for p in _checkpoint_files(step_dir)}
    path = step_dir / MANIFEST_NAME
    atomic_write_text(path, json.dumps({"format_version": MANIFEST_FORMAT_VERSION, "algorithm": "sha256",
                                        "files": files}, indent=1) + "\n")
    return path


def verify_manifest(step_dir: Path) -> str | None:
    """Checks checkpoint ``step_dir`` against its manifest: None when every listed file has
    its recorded size and sha256, or when there is no manifest (an older checkpoint);
    otherwise why not, in a few words naming the first bad file."""
    path = step_dir / MANIFEST_NAME
    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text())
        files = doc["files"]
        if not isinstance(files, dict) or doc.get("algorithm") != "sha256":
            raise ValueError("not a sha256 manifest")
    except (OSError, ValueError, KeyError, TypeError) as e:
        return f"its checksum manifest {MANIFEST_NAME} is unreadable: {type(e).__name__}"
    for name, want in sorted(files.items()):
        file = step_dir / name
        try:
            size = file.stat().st_size
        except FileNotFoundError:
            return f"{name} is missing"
        except OSError as e:
            return f"{name} cannot be read ({e.strerror or e})"
        if not isinstance(want, dict) or size != want.get("size"):
            return f"{name} has {size} bytes, its manifest {want.get('size') if isinstance(want, dict) else '?'}"
        try:
            digest = _sha256(file)
        except OSError as e:
            return f"{name} cannot be read ({e.strerror or e})"
        if digest != want.get("sha256"):
            return f"{name} differs from its sha256 in {MANIFEST_NAME}"
    return None


_OS_ERROR_CODE = re.compile(r"os_error_code='?(\d+)")


def _chain(e: BaseException):
    seen = set()
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        yield e
        e = e.__cause__ or e.__context__


def write_failure(e: BaseException, where: Path) -> RunWriteError | None:
    """The :class:`RunWriteError` (naming ``where``) that exception ``e`` of a save stands
    for, or None when it is not a failed write. Orbax reports tensorstore's failed writes
    as ``ValueError``s whose text holds ``os_error_code='27'``; others are ``OSError``s.

    After a failed save, orbax's pending writes die for a while in tensorstore's threads
    ("Event loop is closed", "Future exception was never retrieved"): once the failure
    is known, those messages are dropped (:func:`_drop_closed_loop_noise`)."""
    _drop_closed_loop_noise()
    logging.getLogger("asyncio").setLevel(logging.CRITICAL)
    for exc in _chain(e):
        if isinstance(exc, RunWriteError):
            return exc
        if isinstance(exc, OSError) and exc.errno:
            return RunWriteError(where, exc)
        match = _OS_ERROR_CODE.search(str(exc))
        if match:
            code = int(match.group(1))
            return RunWriteError(where, os.strerror(code), errno=code)
    return None


class CheckpointStore:
    """Saves and restores checkpoints of one run with an orbax ``CheckpointManager``.

    Args:
      directory: ``RUN_DIR/checkpoints``.
      keep: how many of the newest checkpoints to keep. The run loop never saves a state
        that holds a NaN/inf or whose metrics did, so the newest checkpoint is a good one
        and ``keep >= 1`` never deletes the last good checkpoint.
      read_only: open for restoring only (``mpo-jax eval``).
    """

    def __init__(self, directory: Path, keep: int = 3, read_only: bool = False):
        import orbax.checkpoint as ocp

        _quiet_orbax()
        if keep < 1:
            raise ValueError(f"keep={keep} is invalid; allowed: >= 1")
        self.directory = Path(directory).absolute()
        self._ocp = ocp
        self._read_only = read_only
        self._keep = None if read_only else keep
        self._unhashed: list[int] = []  # saved, not yet given a checksum manifest
        self._hasher: threading.Thread | None = None
        self._hash_error: RunWriteError | None = None
        if read_only:
            options = ocp.CheckpointManagerOptions(read_only=True)
        else:
            # A save cut short (a crash, a kill) leaves a "<step>.orbax-checkpoint-tmp-*"
            # directory behind: it is never a checkpoint, so it is removed when the run
            # is opened for writing again. Removed here, synchronously: orbax's own
            # cleanup_tmp_directories runs in a thread that close() does not wait for,
            # and a process that exits soon after (a refused resume) printed its traceback.
            _remove_torn_saves(self.directory)
            options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True)
            # A failed background write makes tensorstore's threads print "Event loop is
            # closed" tracebacks from then on, before the failure reaches this thread.
            _drop_closed_loop_noise()
        try:
            self._manager = self._open_manager(options, read_only)
        except Exception as e:  # create=True makes the directory
            failure = None if read_only else write_failure(e, self.directory)
            if failure is not None:
                raise failure from None
            raise

    def _open_manager(self, options, read_only: bool, attempts: int = 5):
        """orbax's manager over the directory. Opening it lists the steps and then reads each
        one's metadata; read-only (``mpo-jax eval`` beside a training process) a step can be
        deleted in between by the trainer's ``keep`` rotation, so a vanished step directory
        means: list again."""
        for attempt in range(attempts):
            try:
                return self._ocp.CheckpointManager(
                    self.directory,
                    options=options,
                    item_handlers={"state": self._ocp.StandardCheckpointHandler(),
                                   "host": self._ocp.JsonCheckpointHandler()},
                )
            except FileNotFoundError:
                if not read_only or attempt == attempts - 1 or not self.directory.is_dir():
                    raise
                time.sleep(0.05 * (attempt + 1))

    def steps(self) -> list[int]:
        """Env steps of the checkpoints on disk, oldest first."""
        return sorted(self._manager.all_steps(read=True))

    def latest_step(self) -> int | None:
        steps = self.steps()
        return steps[-1] if steps else None

    def path(self, step: int) -> Path:
        return self.directory / str(step)

    def save(self, step: int, state: Any, host: dict[str, Any]) -> Path:
        """Saves ``state`` and ``host`` as checkpoint ``step`` (asynchronously: arrays are
        copied off the device before this returns; files are written in the background).

        Raises:
          RunWriteError: the previous save, or this one, could not be written.
        """
        ocp = self._ocp
        self._settle(starting=step)
        host = dict(host, format_version=HOST_FORMAT_VERSION)
        try:
            self._manager.save(
                int(step),
                args=ocp.args.Composite(state=ocp.args.StandardSave(pack_state(state)), host=ocp.args.JsonSave(host)),
                force=True,
            )
        except Exception as e:
            failure = write_failure(e, self.path(step))
            if failure is not None:
                raise failure from None
            raise
        self._unhashed.append(int(step))
        return self.path(step)

    def _wait_for_orbax(self) -> None:
        """Waits for the pending save; a failed one is a :class:`RunWriteError` naming it."""
        try:
            self._manager.wait_until_finished()
        except Exception as e:
            failed = self._unhashed[-1] if self._unhashed else None
            self._unhashed = self._unhashed[:-1]
            failure = write_failure(e, self.path(failed) if failed is not None else self.directory)
            if failure is not None:
                raise failure from None
            raise

    def _join_hasher(self) -> None:
        if self._hasher is not None:
            self._hasher.join()
            self._hasher = None
        if self._hash_error is not None:
            error, self._hash_error = self._hash_error, None
            raise error

    def _settle(self, starting: int | None = None) -> None:
        """Before a save: the previous one has committed (orbax waits for it anyway) and its
        manifest is started in a background thread, unless this save is about to delete it
        (``keep=1``). The thread hashing the one before has finished first, so that no save
        deletes a checkpoint while it is being hashed."""
        self._wait_for_orbax()
        self._join_hasher()
        steps, self._unhashed = self._unhashed, []
        if starting is not None and self._keep is not None and self._keep <= 1:
            steps = []  # the next commit deletes it: nothing to protect
        if not steps:
            return

        def run() -> None:
            try:
                self._write_manifests(steps)
            except RunWriteError as e:
                self._hash_error = e

        self._hasher = threading.Thread(target=run, name="mpo-jax-checksums", daemon=True)
        self._hasher.start()

    def _write_manifests(self, steps: list[int]) -> None:
        if jax.process_index() != 0:
            return
        for step in steps:
            where = self.path(step)
            if not where.is_dir():
                continue  # deleted by the keep policy already
            try:
                write_manifest(where)
            except FileNotFoundError:
                continue
            except RunWriteError:
                raise
            except OSError as e:
                raise RunWriteError(where / MANIFEST_NAME, e) from None

    def wait(self) -> None:
        """Blocks until pending saves are on disk, with their checksum manifests."""
        self._wait_for_orbax()
        self._join_hasher()
        steps, self._unhashed = self._unhashed, []
        self._write_manifests(steps)

    def close(self) -> None:
        """:meth:`wait`, then closes the manager (also when waiting failed); raises the
        first failure."""
        error: BaseException | None = None
        try:
            if self._read_only:
                self._manager.wait_until_finished()
            else:
                self.wait()
        except BaseException as e:
            error = e
        try:
            self._manager.close()
        except Exception as e:
            if error is None:
                error = write_failure(e, self.directory) or e
        if error is not None:
            raise error

    def verify(self, step: int) -> str | None:
        """None when checkpoint ``step`` matches its checksum manifest (or has none), else why not."""
        return verify_manifest(self.path(step))

    def _others(self, step: int) -> str:
        others = [s for s in self.steps() if s != step]
        if not others:
            return ""
        return (f"; other checkpoints on disk: {', '.join(map(str, others))} "
                f"(move {self.path(step).name}/ aside to use the newest of them)")

    def restore(self, step: int, target: Any,
                check_host: Callable[[dict[str, Any], Path], None] | None = None) -> tuple[Any, dict[str, Any]]:
        """Restores checkpoint ``step`` into ``target`` (from :func:`abstract_state`).

        Args:
          step: env step of the checkpoint.
          target: abstract state of this run.
          check_host: called with the checkpoint's host JSON and path before the state is
            compared with ``target`` or read, so that a config edited since the
            checkpoint is reported by its keys rather than as a leaf-shape mismatch.

        Returns:
          ``(state, host)``.

        Raises:
          CorruptCheckpointError: its files differ from its checksum manifest.
          UsageError: the checkpoint is missing, unreadable, or does not match ``target``
            (or whatever ``check_host`` raises).
        """
        ocp = self._ocp
        where = self.path(step)
        if not where.is_dir():
            raise UsageError(f"checkpoint {where} does not exist; available steps: {self.steps() or 'none'}")
        problem = self.verify(step)
        if problem is not None:
            raise CorruptCheckpointError(where, problem)
        # A failed read leaves orbax's pending reads to die, during and for a while
        # after the exception, with "Event loop is closed" through sys.unraisablehook.
        # That is noise once the error below has said what happened: a filter drops
        # exactly those messages while reading and, after a failure, stays on.
        previous_hook = sys.unraisablehook
        _drop_closed_loop_noise()
        try:
            metadata = self._manager.item_metadata(step)
            state_meta = metadata["state"]
            tree = getattr(state_meta, "tree", state_meta)
        except Exception as e:  # orbax raises many kinds for unreadable metadata
            raise UsageError(f"checkpoint {where} is corrupt or unreadable ({_short(e)}){self._others(step)}") from None
        if tree is None:
            raise UsageError(f"checkpoint {where} is corrupt or incomplete (no state metadata){self._others(step)}")
        host = None
        if check_host is not None:
            try:
                host = self._manager.restore(step, args=ocp.args.Composite(host=ocp.args.JsonRestore()))["host"]
            except Exception as e:
                raise UsageError(f"checkpoint {where} is corrupt or unreadable ({_short(e)}){self._others(step)}") from None
            if not isinstance(host, dict):
                raise UsageError(f"checkpoint {where} is corrupt: its host state is not a JSON object")
            sys.unraisablehook = previous_hook
            check_host(host, where)
            _drop_closed_loop_noise()
        full_target = target
        target = pack_state(target)
        have = {"/".join(k) for k in _flat(tree)}
        renamed = {new: old for new, old in RENAMED_LEAVES.items()
                   if new in target and new not in have and old[0] in have}
        for new, (old_key, _) in renamed.items():
            target[old_key] = target.pop(new)
        mismatch = describe_mismatch(target, tree)
        if mismatch:
            sys.unraisablehook = previous_hook
            raise UsageError(f"checkpoint {where} does not match this run's TrainState: {mismatch}")
        items = {"state": ocp.args.StandardRestore(target)}
        if host is None:  # else read above for check_host already
            items["host"] = ocp.args.JsonRestore()
        try:
            restored = self._manager.restore(step, args=ocp.args.Composite(**items))
        except Exception as e:
            raise UsageError(f"checkpoint {where} is corrupt or unreadable ({_short(e)}){self._others(step)}") from None
        sys.unraisablehook = previous_hook
        if host is None:
            host = restored["host"]
        if not isinstance(host, dict):
            raise UsageError(f"checkpoint {where} is corrupt: its host state is not a JSON object")
        packed = dict(restored["state"])
        for new, (old_key, convert) in renamed.items():
            packed[new] = convert(packed)
            del packed[old_key]
        return unpack_state(packed, full_target), host


def _drop_closed_loop_noise() -> None:
    previous = sys.unraisablehook
    if getattr(previous, "_mpo_jax_filter", False):
        return

    def hook(unraisable: Any) -> None:
        exc = unraisable.exc_value
        if isinstance(exc, RuntimeError) and "Event loop is closed" in str(exc):
            return
        if exc is not None and "Encountered error while reading array index" in str(exc):
            return
        previous(unraisable)

    hook._mpo_jax_filter = True  # type: ignore[attr-defined]
    sys.unraisablehook = hook


def _short(e: BaseException, limit: int = 300) -> str:
    text = " ".join(str(e).split())
    if len(text) > limit:
        text = text[: limit - 3] + "..."
    return f"{type(e).__name__}: {text}" if text else type(e).__name__
