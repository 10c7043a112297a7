"""SIGTERM and SIGINT as a request to stop at the next safe point.

Slurm, Kubernetes and Ray send SIGTERM before they kill a job; Ctrl-C sends SIGINT.
Python runs a signal handler between two bytecodes of the main thread, which may be
inside JAX's dispatch or compilation code: raising there (``KeyboardInterrupt``, or an
exception of our own) crashed a process once. So while :func:`catch_stop_signals` is
active the handlers only record the signal, and the host loop (:func:`mpo_jax.runs.loop.train_members`,
under ``mpo-jax train`` and the sweep runner) asks :func:`requested` between chunks, saves a
checkpoint and stops with exit code ``128 + signal number`` (130 for SIGINT, 143 for
SIGTERM, as shells report them).

A second signal exits at once (``os._exit``, the same exit code), even while the main
thread is inside a long XLA call that would delay any Python handler: the C-level
handler writes each signal's number to a wakeup pipe (:func:`signal.set_wakeup_fd`)
as it arrives, and a watcher thread reads it. Nothing is raised in either place (the
rule ``benchmarks/common.py``'s ``stop_on_sigterm`` follows for the benchmark scripts).
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
from typing import Iterator

__all__ = ["STOP_SIGNALS", "catch_stop_signals", "exit_code", "request", "requested", "signal_name"]

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)

_lock = threading.RLock()  # re-entrant: a handler may run inside another on the main thread
_state: dict = {"signal": None, "handler_calls": 0, "active": False, "announce": True,
                "signals": STOP_SIGNALS, "what": "the current chunk"}


def signal_name(signum: int) -> str:
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


def exit_code(signum: int) -> int:
    """``128 + signum``: what a shell reports for a process ended by that signal."""
    return 128 + int(signum)


def requested() -> int | None:
    """The first stop signal received while :func:`catch_stop_signals` was active, or None."""
    return _state["signal"]


def _say(text: str) -> None:
    try:
        os.write(2, f"mpo-jax: {text}\n".encode())  # no buffered stream: safe in any thread or handler
    except OSError:
        pass


def request(signum: int) -> None:
    """Records a stop request as the first signal does (tests call it to simulate one)."""
    with _lock:
        if _state["signal"] is not None:
            return
        _state["signal"] = int(signum)
    if _state["announce"]:
        _say(f"{signal_name(signum)} received: stopping after {_state['what']}, with a checkpoint "
             f"(send it again to exit at once, without one)")


def _exit_now(signum: int) -> None:
    _say(f"second {signal_name(signum)}: exiting at once (exit code {exit_code(signum)}); the run keeps its "
         f"last finished checkpoint")
    os._exit(exit_code(signum))


def _on_signal(signum: int, frame: object) -> None:
    # The Python-level handler (main thread, between bytecodes). Also what
    # _thread.interrupt_main() calls: Ray cancels a running task that way.
    with _lock:
        _state["handler_calls"] += 1
        second = _state["handler_calls"] > 1
    if second:
        _exit_now(signum)
    request(signum)


def _watch(read_fd: int) -> None:
    count = 0
    while True:
        try:
            data = os.read(read_fd, 64)
        except OSError:
            return
        if not data:  # the write end was closed: catch_stop_signals has ended
            return
        for signum in data:
            if signum not in _state["signals"]:
                continue
            count += 1
            if count > 1:
                _exit_now(signum)
            request(signum)


@contextlib.contextmanager
def catch_stop_signals(signals: tuple[int, ...] = STOP_SIGNALS, announce: bool = True,
                       what: str = "the current chunk") -> Iterator[None]:
    """Turns ``signals`` into stop requests (see the module docstring) inside the block.

    Only the main thread can install handlers: elsewhere (and when already active) the
    block runs unchanged. On leaving it, the previous handlers are restored and the
    request is forgotten.
    """
    if threading.current_thread() is not threading.main_thread() or _state["active"]:
        yield
        return
    previous = {s: signal.getsignal(s) for s in signals}
    read_fd = write_fd = None
    watcher = None
    with _lock:
        _state.update(signal=None, handler_calls=0, active=True, announce=announce, signals=tuple(signals),
                      what=what)
    try:
        for s in signals:
            signal.signal(s, _on_signal)
        read_fd, write_fd = os.pipe()
        os.set_blocking(write_fd, False)
        old_wakeup = signal.set_wakeup_fd(write_fd, warn_on_full_buffer=False)
        if old_wakeup != -1:  # someone else's (an event loop): leave it; the handlers still work
            signal.set_wakeup_fd(old_wakeup)
        else:
            watcher = threading.Thread(target=_watch, args=(read_fd,), name="mpo-jax-stop-signals", daemon=True)
            watcher.start()
        yield
    finally:
        if watcher is not None:
            signal.set_wakeup_fd(-1)
        for s, handler in previous.items():
            signal.signal(s, handler if handler is not None else signal.SIG_DFL)
        if write_fd is not None:
            os.close(write_fd)  # the watcher reads EOF and ends
        if watcher is not None:
            watcher.join(timeout=5)
        if read_fd is not None:
            os.close(read_fd)
        with _lock:
            _state.update(signal=None, handler_calls=0, active=False)
