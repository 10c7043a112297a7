"""One writer per run (or sweep) directory: an exclusive ``fcntl.flock`` on ``DIR/.mpo-jax.lock``.

``mpo-jax train`` (new runs and ``--resume``) and ``mpo-jax sweep`` hold the lock of the
directory they write for as long as they write it; a second process that would write the
same directory is refused (:class:`RunLockedError`, exit 2) before it writes or compiles
anything, with the holder's pid and host. The lock file records them (JSON) for that
message only: the lock itself is the ``flock``, which the operating system releases when
its process ends, however it ends, so the lock of a killed process never blocks a later
run (the stale file is simply locked again and rewritten). ``mpo-jax eval`` reads a run
without taking the lock.
"""

from __future__ import annotations

import datetime
import errno
import fcntl
import json
import os
import socket
from pathlib import Path
from typing import Any

from mpo_jax.runs.errors import RunWriteError, UsageError

LOCK_NAME = ".mpo-jax.lock"

__all__ = ["LOCK_NAME", "RunLock", "RunLockedError", "acquire", "check_unlocked", "holder"]


class RunLockedError(UsageError):
    """The directory is locked by another live process."""


def _lock_path(directory: Path) -> Path:
    return Path(directory) / LOCK_NAME


def _describe_holder(info: dict[str, Any] | None) -> str:
    if not info or not isinstance(info.get("pid"), int):
        return "another mpo-jax process"
    pid, host = info["pid"], info.get("host")
    what = f"mpo-jax {info['command']}" if isinstance(info.get("command"), str) else "mpo-jax"
    here = host in (None, socket.gethostname())
    since = f", since {info['since']}" if isinstance(info.get("since"), str) else ""
    return f"{what} (pid {pid} on {'this host' if here else host}{since})"


def _refusal(directory: Path, info: dict[str, Any] | None) -> RunLockedError:
    stop = ""
    if info and isinstance(info.get("pid"), int):
        stop = f" or stop it (kill -TERM {info['pid']} saves a checkpoint and exits)"
    return RunLockedError(f"{directory} is in use: {_describe_holder(info)} is writing it; wait for it to "
                          f"end{stop}, or use another directory")


def _read_info(fd: int) -> dict[str, Any] | None:
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        data = os.read(fd, 4096)
        info = json.loads(data.decode())
    except (OSError, ValueError):  # empty (the holder is writing it) or not ours
        return None
    return info if isinstance(info, dict) else None


def holder(directory: str | os.PathLike) -> dict[str, Any] | None:
    """What the lock file of ``directory`` says about the process holding it, or None when
    no live process holds it (no lock file, or a stale one). Writes nothing."""
    try:
        fd = os.open(_lock_path(Path(directory)), os.O_RDONLY)
    except OSError:
        return None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except OSError as e:
            if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                return _read_info(fd) or {}
            return None  # flock unsupported here: acquire() says so
        fcntl.flock(fd, fcntl.LOCK_UN)
        return None
    finally:
        os.close(fd)


def check_unlocked(directory: str | os.PathLike) -> None:
    """Raises :class:`RunLockedError` when another live process holds ``directory``'s lock.
    A check only (it writes nothing); :func:`acquire` takes the lock for real."""
    info = holder(directory)
    if info is not None:
        raise _refusal(Path(directory), info)


class RunLock:
    """A held lock; :meth:`release` (or leaving a ``with`` block) gives it back."""

    def __init__(self, directory: Path, fd: int):
        self.directory = directory
        self._fd: int | None = fd

    @property
    def held(self) -> bool:
        return self._fd is not None

    def release(self) -> None:
        """Unlocks and closes the lock file (which stays: a later run locks it again)."""
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        try:
            fcntl.flock(fd, fcntl.LOCK_UN)
        finally:
            os.close(fd)

    def __enter__(self) -> "RunLock":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.release()


def acquire(directory: str | os.PathLike, command: str = "train") -> RunLock:
    """Takes the exclusive lock of the existing ``directory``.

    Raises:
      RunLockedError: another live process holds it (its pid and host in the message).
      RunWriteError: the lock file cannot be created (a read-only directory, a full disk).
    """
    directory = Path(directory)
    path = _lock_path(directory)
    try:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as e:
        raise RunWriteError(path, e) from None
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as e:
        info = _read_info(fd)
        os.close(fd)
        if e.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            raise _refusal(directory, info) from None
        raise UsageError(f"cannot lock {path} ({e.strerror or e}): the filesystem does not support "
                         "flock; use a run directory on a local or NFS filesystem") from None
    info = {"pid": os.getpid(), "host": socket.gethostname(), "command": command,
            "since": datetime.datetime.now().isoformat(timespec="seconds")}
    try:
        os.ftruncate(fd, 0)
        os.lseek(fd, 0, os.SEEK_SET)
        os.write(fd, (json.dumps(info) + "\n").encode())
    except OSError as e:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)
        raise RunWriteError(path, e) from None
    return RunLock(directory, fd)
