"""Errors the command line reports as one line, without a traceback."""

from __future__ import annotations


class UsageError(Exception):
    """Bad input detected before training starts: unknown name, bad value, impossible
    config, a run directory that would be overwritten, a missing or corrupt checkpoint.
    The CLI prints the message and exits with :data:`EXIT_USAGE`."""


EXIT_OK = 0
EXIT_USAGE = 2
EXIT_NAN = 3
EXIT_SWEEP_FAILED = 4  # mpo-jax sweep: every run ended, some failed (see summary.md)
EXIT_INTERRUPTED = 130
