"""Traced training programs kept on disk, so that a second run of the same shapes skips tracing.

JAX's persistent compilation cache (:mod:`mpo_jax.compile_cache`) stores XLA executables, but it
finds them by the program's text: every run still traces its Python functions first to produce that
text. For an MJX task tracing is most of a warm start (on a 2-core CPU, V-MPO on
``dmc:CheetahRun``: about 4 s for ``init``, 2 s for the training chunk and 7 s for the evaluation,
measured when its program held the physics twice, once per episode loop). This module stores each
traced program as a ``jax.export`` artifact (StableHLO, :func:`jax.export.export`) under a key that
names everything the program depends on; a later run with the same key deserialises it and lets jit
compile it, which the compilation cache then answers from disk.

The key (:meth:`ProgramCache.key`) is a SHA-256 over

* the run's description that the caller passes (algorithm, its config, task, batch sizes, env
  options, evaluation wrapper): everything the trainer's closures are built from;
* the source text of every ``.py`` file of the ``mpo_jax`` package, and of the modules the
  caller names (a user-registered algorithm or env factory), so an edit invalidates the entry;
* the versions of JAX, jaxlib, MuJoCo, Brax, Playground, flax, optax and numpy, the backend and
  the device kinds;
* the program's name and its arguments' tree structure, shapes, dtypes and weak types.

A cached program is used only with arguments of exactly that signature; any other signature is
built (and stored) on its own. Anything that fails while exporting, writing or loading (no
``flatbuffers``, a full disk, a truncated file) falls back to the plain jitted function and is
reported once through ``note``; a file that cannot be loaded is removed. Entries are written
atomically (temporary file + rename), touched on use, and the oldest are deleted past
:data:`MAX_BYTES`. Single-device runs only: a data-parallel program's shardings are not part of
the key.

``MPO_JAX_NO_PROGRAM_CACHE=1`` turns this cache off alone; ``--no-compile-cache`` turns off both.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import inspect
import json
import os
import pickle
import re
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

import jax

__all__ = ["ProgramCache", "CachedProgram", "DISABLE_ENV", "MAX_BYTES", "FORMAT", "directory_for"]

DISABLE_ENV = "MPO_JAX_NO_PROGRAM_CACHE"
MAX_BYTES = 1 * 2**30  # the cap of a program cache directory (1 GiB; an MJX task's program is ~0.5 MB)
FORMAT = 1  # bumped when the file layout changes; part of every key
_SUFFIX = ".program"
_VERSIONED = ("jax", "jaxlib", "mujoco", "mujoco-mjx", "brax", "playground", "flax", "optax", "chex", "numpy")


def disabled_by_env() -> bool:
    return os.environ.get(DISABLE_ENV, "").strip().lower() not in ("", "0", "false", "no", "off")


def directory_for(compile_cache_dir: Path) -> Path:
    """The program cache beside a compilation cache directory: ``<dir>_programs``."""
    compile_cache_dir = Path(compile_cache_dir)
    return compile_cache_dir.with_name(compile_cache_dir.name + "_programs")


def _package_versions() -> dict[str, str | None]:
    out = {}
    for name in _VERSIONED:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    return out


_SOURCE_HASHES: dict[str, str] = {}
_SOURCE_LOCK = threading.Lock()


def _tree_source_hash(root: Path) -> str:
    """SHA-256 of every ``.py`` file under ``root`` (relative path and bytes), memoised per process."""
    key = str(root)
    with _SOURCE_LOCK:
        if key not in _SOURCE_HASHES:
            h = hashlib.sha256()
            for path in sorted(root.rglob("*.py")):
                h.update(str(path.relative_to(root)).encode())
                h.update(b"\0")
                h.update(path.read_bytes())
                h.update(b"\0")
            _SOURCE_HASHES[key] = h.hexdigest()
        return _SOURCE_HASHES[key]


def _file_hash(path: str) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


_ADDRESS = re.compile(r" at 0x[0-9a-fA-F]+")


def _aval(x: Any) -> jax.ShapeDtypeStruct:
    """Shape, dtype and weak type of an array, tracer or ``ShapeDtypeStruct``."""
    if isinstance(x, jax.ShapeDtypeStruct):
        return x
    t = jax.typeof(x)
    return jax.ShapeDtypeStruct(t.shape, t.dtype, weak_type=bool(getattr(t, "weak_type", False)))


def _signature(args: tuple) -> str:
    """Tree structure, shapes, dtypes and weak types of ``args`` (arrays or tracers). Static
    node data whose text holds a memory address (MJX keeps numpy arrays there) is written
    without it: what it holds follows from the run description."""
    leaves, tree = jax.tree.flatten(args)
    parts = [_ADDRESS.sub("", str(tree))]
    for x in leaves:
        aval = _aval(x)
        parts.append(f"{tuple(aval.shape)}:{aval.dtype}:{int(bool(aval.weak_type))}")
    return "|".join(parts)


class ProgramCache:
    """A directory of exported programs for one run description (see the module docstring).

    Args:
      directory: where the ``*.program`` files live (created when the first one is written).
      description: JSON-serialisable mapping of everything the run's trainer is built from.
      modules: extra Python objects (functions, classes, modules) whose source files join the key,
        e.g. a user-registered algorithm's ``make_trainer``; those inside ``mpo_jax`` are covered.
      note: ``str -> None`` for the one-line reports (a fallback, a removed file).
      max_bytes: the directory's cap.

    Raises:
      ValueError: ``description`` is not JSON-serialisable, or a module's source file is unknown
        (the cache cannot tell when such code changes).
    """

    def __init__(self, directory: Path, description: Mapping[str, Any], modules: Iterable[Any] = (),
                 note: Callable[[str], None] | None = None, max_bytes: int = MAX_BYTES):
        self.directory = Path(directory)
        self.max_bytes = int(max_bytes)
        self._note = note or (lambda message: None)
        self._noted: set[str] = set()
        package_root = Path(__file__).resolve().parent
        extra = {}
        for obj in modules:
            source = inspect.getsourcefile(obj) if not isinstance(obj, str) else obj
            if source is None:
                raise ValueError(f"program cache: no source file for {obj!r}")
            resolved = Path(source).resolve()
            if package_root not in resolved.parents:
                extra[str(resolved)] = _file_hash(str(resolved))
        devices = jax.local_devices()
        self._base = json.dumps({
            "format": FORMAT,
            "description": description,
            "mpo_jax_sources": _tree_source_hash(package_root),
            "other_sources": extra,
            "versions": _package_versions(),
            "python": sys.version.split()[0],
            "backend": jax.default_backend(),
            "devices": [d.device_kind for d in devices],
        }, sort_keys=True, default=_refuse)

    def key(self, name: str, args: tuple) -> str:
        """The file key of program ``name`` called with ``args``."""
        h = hashlib.sha256(self._base.encode())
        h.update(b"\0" + name.encode() + b"\0" + _signature(args).encode())
        return h.hexdigest()

    def path(self, name: str, args: tuple) -> Path:
        return self.directory / f"{name}-{self.key(name, args)[:40]}{_SUFFIX}"

    def note_once(self, what: str, message: str) -> None:
        if what not in self._noted:
            self._noted.add(what)
            self._note(message)

    def load(self, path: Path) -> tuple[Any, Any] | None:
        """``(exported, out_tree)`` from ``path``, None if absent; an unreadable file is removed."""
        try:
            blob = path.read_bytes()
        except FileNotFoundError:
            return None
        except OSError as e:
            self.note_once("read", f"program cache: cannot read {path} ({e}); tracing instead")
            return None
        try:
            from jax import export

            payload = pickle.loads(blob)
            if not (isinstance(payload, dict) and payload.get("format") == FORMAT):
                raise ValueError("not a program file of this version")
            exported = export.deserialize(bytearray(payload["exported"]))
            out_tree = payload["out_tree"]
        except Exception as e:  # a truncated or foreign file: drop it and trace
            self.note_once("corrupt", f"program cache: {path.name} could not be loaded "
                                      f"({type(e).__name__}: {e}); removed, tracing instead")
            try:
                path.unlink()
            except OSError:
                pass
            return None
        try:
            os.utime(path)  # least recently used goes first when the directory is full
        except OSError:
            pass
        return exported, out_tree

    def store(self, path: Path, exported: Any, out_tree: Any) -> None:
        """Writes ``path`` atomically; a failure is reported and leaves no partial file."""
        try:
            blob = pickle.dumps({"format": FORMAT, "exported": bytes(exported.serialize()), "out_tree": out_tree})
            self.directory.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=self.directory, prefix=f".{path.name}.", suffix=".tmp")
            try:
                with os.fdopen(fd, "wb") as f:
                    f.write(blob)
                os.replace(tmp, path)
            except BaseException:
                try:
                    os.unlink(tmp)
                except OSError:
                    pass
                raise
        except Exception as e:
            self.note_once("write", f"program cache: cannot store {path.name} ({type(e).__name__}: {e}); "
                                    "the next run traces again")
            return
        self.prune()

    def prune(self) -> None:
        """Deletes the least recently used programs while the directory holds more than ``max_bytes``."""
        try:
            entries = [(p.stat().st_mtime, p.stat().st_size, p) for p in self.directory.glob(f"*{_SUFFIX}")]
        except OSError:
            return
        total = sum(size for _, size, _ in entries)
        for _, size, p in sorted(entries):
            if total <= self.max_bytes:
                break
            try:
                p.unlink()
                total -= size
            except OSError:
                pass

    def wrap(self, name: str, fn: Callable, donate_first: bool = False) -> "CachedProgram":
        return CachedProgram(self, name, fn, donate_first)


def _refuse(obj: Any) -> Any:
    raise ValueError(f"program cache: the run description holds {type(obj).__name__} {obj!r}, "
                     "which is not JSON-serialisable")


def _matches(in_avals: Any, avals: list) -> bool:
    """Whether an exported program's input avals have the shapes and dtypes of ``avals``."""
    return len(in_avals) == len(avals) and all(
        tuple(a.shape) == tuple(b.shape) and a.dtype == b.dtype for a, b in zip(in_avals, avals))


class CachedProgram:
    """``fn`` (a jitted function) with its traced program loaded from, or stored into, a
    :class:`ProgramCache`. Call it as ``fn``; :meth:`precompile` loads or builds and compiles the
    program for given arguments ahead of the first call and returns its seconds.

    ``donate_first``: the first argument's buffers are donated, as the trainers' ``train_chunk`` does.
    A call flattens its arguments once and finds its program by the tree structure and the leaves'
    avals (as jit's own dispatch does); the text key of the file is computed only when a program
    is first built.
    """

    def __init__(self, cache: ProgramCache, name: str, fn: Callable, donate_first: bool = False):
        self.cache, self.name, self.fn, self.donate_first = cache, name, fn, donate_first
        self._programs: dict[tuple, Callable | None] = {}
        self._lock = threading.Lock()
        self.hits = 0  # programs loaded from disk (tests, reports)
        self.__wrapped__ = fn

    def _build(self, args: tuple, in_tree: Any, avals: list) -> Callable | None:
        """The jitted call (of flat leaves) of the exported program for ``args``, or None (use ``fn``)."""
        from jax import export

        path = self.cache.path(self.name, args)
        loaded = self.cache.load(path)
        if loaded is not None and not _matches(loaded[0].in_avals, avals):
            self.cache.note_once("mismatch", f"program cache: {path.name} was stored for other argument "
                                             "shapes; removed, tracing instead")
            try:
                path.unlink()
            except OSError:
                pass
            loaded = None
        if loaded is not None:
            exported, out_tree = loaded
            self.hits += 1
        else:
            fn = self.fn
            out_trees: list[Any] = []

            def flat(*flat_args):
                out = fn(*jax.tree.unflatten(in_tree, flat_args))
                out_leaves, tree = jax.tree.flatten(out)
                out_trees.append(tree)
                return out_leaves

            try:
                exported = export.export(jax.jit(flat))(*avals)
            except Exception as e:  # e.g. a program jax.export cannot represent: trace as before
                self.cache.note_once("export", f"program cache: {self.name} cannot be exported "
                                               f"({type(e).__name__}: {e}); not cached")
                return None
            out_tree = out_trees[-1]
            self.cache.store(path, exported, out_tree)
        num_first = len(jax.tree.leaves(args[0])) if self.donate_first and args else 0
        call = jax.jit(exported.call, donate_argnums=tuple(range(num_first)))

        def run(leaves):
            return jax.tree.unflatten(out_tree, call(*leaves))

        run.lower = lambda leaves: call.lower(*leaves)  # type: ignore[attr-defined]
        return run

    def _program(self, args: tuple) -> tuple[Callable | None, list]:
        """The program for ``args`` (built on first use) and ``args``' leaves."""
        leaves, tree = jax.tree.flatten(args)
        avals = [_aval(x) for x in leaves]
        memo = (tree, tuple((tuple(a.shape), a.dtype, bool(a.weak_type)) for a in avals))
        with self._lock:
            if memo not in self._programs:
                self._programs[memo] = self._build(args, tree, avals)
            return self._programs[memo], leaves

    def __call__(self, *args):
        program, leaves = self._program(args)
        return self.fn(*args) if program is None else program(leaves)

    def abstract_call(self, *args) -> Any:
        """What a call with ``args`` returns, as ``jax.ShapeDtypeStruct`` leaves placed on the
        device as the call places them: the exported program's jitted call commits its outputs
        to the device (a plain jitted function's are uncommitted), and a program lowered for
        these descriptions of its inputs compiles to the executable the later call uses."""
        default = jax.config.jax_default_device
        device = jax.sharding.SingleDeviceSharding(default if isinstance(default, jax.Device) else jax.devices()[0])
        return jax.tree.map(lambda s: jax.ShapeDtypeStruct(s.shape, s.dtype, weak_type=s.weak_type, sharding=device),
                            jax.eval_shape(self, *args))

    def precompile(self, *args) -> float:
        """Loads or builds the program for ``args`` and compiles it (the executable lands in jit's
        cache, so the call that follows does not compile again); returns the seconds taken."""
        t0 = time.perf_counter()
        program, leaves = self._program(args)
        (self.fn.lower(*args) if program is None else program.lower(leaves)).compile()
        return time.perf_counter() - t0


def cached_trainer(trainer: Any, directory: Path | None, description: Mapping[str, Any],
                   modules: Iterable[Any] = (), note: Callable[[str], None] | None = None) -> Any:
    """``trainer`` (a :class:`mpo_jax.agents.base.Trainer`) with ``init``, ``train_chunk`` (donating
    its state, as the trainers' own does) and ``evaluate`` served by a :class:`ProgramCache` beside
    the compilation cache ``directory`` (:func:`directory_for`); ``trainer`` itself when ``directory``
    is None, when ``MPO_JAX_NO_PROGRAM_CACHE`` is set, for a data-parallel trainer or one that is not a
    ``Trainer`` tuple, or when ``jax.export`` cannot serialise here."""
    if (directory is None or disabled_by_env() or not hasattr(trainer, "_replace")
            or getattr(trainer, "state_sharding", None) is not None):
        return trainer
    import importlib.util

    if importlib.util.find_spec("flatbuffers") is None:
        if note is not None:
            note("program cache: off (jax.export's serialisation needs the flatbuffers package)")
        return trainer
    try:
        cache = ProgramCache(directory_for(directory), description, modules, note=note)
    except ValueError as e:  # e.g. a user module without a source file
        if note is not None:
            note(f"program cache: off ({e})")
        return trainer
    return trainer._replace(
        init=cache.wrap("init", trainer.init),
        train_chunk=cache.wrap("train_chunk", trainer.train_chunk, donate_first=True),
        evaluate=cache.wrap("evaluate", trainer.evaluate),
    )
