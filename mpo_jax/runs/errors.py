"""Errors the command line reports as one line, without a traceback, and its exit codes."""

from __future__ import annotations

import os


def one_line(e: BaseException) -> str:
    """The message of ``e`` on one line (its type name when it has none)."""
    text = " ".join(str(e).split())
    return text or type(e).__name__


class UsageError(Exception):
    """Bad input detected before training starts: unknown name, bad value, impossible
    config, a run directory that would be overwritten, a missing or corrupt checkpoint.
    The CLI prints the message and exits with :data:`EXIT_USAGE`."""


class RunWriteError(OSError):
    """Writing a file of a run or sweep failed (a read-only directory, a full disk, a
    file-size limit). ``path`` is the file, ``reason`` the operating system's words
    (``OSError.strerror``), ``errno`` its error number when known. The CLI reports it as
    one line and exits with :data:`EXIT_IO`."""

    def __init__(self, path: str | os.PathLike, cause: OSError | str, errno: int | None = None):
        if isinstance(cause, OSError):
            errno = cause.errno if errno is None else errno
            reason = cause.strerror or (os.strerror(cause.errno) if cause.errno else str(cause)) or type(cause).__name__
        else:
            reason = cause
        super().__init__(errno, reason, str(path))
        self.path = str(path)
        self.reason = reason

    def __str__(self) -> str:
        return f"cannot write {self.path} ({self.reason})"

    def hint(self) -> str:
        """What to do about it, by cause."""
        import errno as codes

        if self.errno in (codes.ENOSPC, codes.EDQUOT):
            return "free disk space (or raise the quota)"
        if self.errno == codes.EFBIG:
            return "raise the file-size limit (ulimit -f)"
        if self.errno in (codes.EROFS, codes.EACCES, codes.EPERM):
            return "make the directory writable"
        return "fix the cause"


EXIT_OK = 0
EXIT_USAGE = 2
EXIT_NAN = 3
EXIT_SWEEP_FAILED = 4  # mpo-jax sweep: every run ended, some failed (see summary.md)
EXIT_IO = 74  # EX_IOERR (sysexits.h): a file of the run could not be written
EXIT_INTERRUPTED = 130  # 128 + SIGINT, as shells report it
EXIT_TERMINATED = 143  # 128 + SIGTERM
