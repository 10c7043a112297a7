"""Where an accelerator's time goes: a JAX profiler trace summarised per compiled program.

:func:`capture` records a trace (``jax.profiler``, Perfetto JSON) around a block of work;
:func:`summarise` reads it back and, for every device, groups the executed kernels by the
compiled program they belong to (the ``hlo_module`` XLA names them with): kernel count, busy
time (the union of the kernels' intervals), the span from the first kernel's start to the last
one's end, and the kernels that took most of the time. Busy time far below the span says the
program waits between kernels (launch- or host-bound); busy time close to it says the kernels
themselves are the cost. Each program's kernel time is also split by the source scope of the
JAX operation each kernel runs (the ``tf_op`` name XLA keeps, e.g.
``jit(train_chunk)/while/body/transpose(jvp(critic))/dot_general`` -> ``critic (grad)``): the
``jax.named_scope`` labels of the training step say which part of an update costs what.

``python -m benchmarks.sps ... --profile DIR`` traces our timed chunks and one epoch of each
Brax peer (after its first, which compiles) and stores the summaries in the JSON.
"""

from __future__ import annotations

import contextlib
import glob
import gzip
import json
import os
import re
from pathlib import Path
from typing import Any, Iterator

__all__ = ["capture", "start", "stop", "summarise", "newest_trace", "scope_of", "print_summary"]


def start(directory: str | os.PathLike) -> None:
    """Starts a trace into ``directory`` (a Perfetto JSON beside XLA's own files)."""
    import jax

    Path(directory).mkdir(parents=True, exist_ok=True)
    jax.profiler.start_trace(str(directory), create_perfetto_trace=True)


def stop() -> None:
    import jax

    jax.profiler.stop_trace()


@contextlib.contextmanager
def capture(directory: str | os.PathLike) -> Iterator[None]:
    """Traces the block into ``directory``."""
    start(directory)
    try:
        yield
    finally:
        stop()


def newest_trace(directory: str | os.PathLike) -> Path:
    """The newest ``perfetto_trace.json.gz`` under ``directory``.

    Raises:
      FileNotFoundError: there is none.
    """
    found = glob.glob(os.path.join(str(directory), "**", "perfetto_trace.json.gz"), recursive=True)
    if not found:
        raise FileNotFoundError(f"no perfetto_trace.json.gz under {directory}")
    return Path(max(found, key=os.path.getmtime))


def _union_length(intervals: list[tuple[float, float]]) -> float:
    total, end = 0.0, float("-inf")
    for s, e in sorted(intervals):
        if e <= end:
            continue
        total += e - max(s, end)
        end = e
    return total


_LOOP_PARTS = {"while", "body", "cond", "closed_call", "checkpoint", "remat", "core_call", "custom_jvp_call",
               "custom_vjp_call", "custom_vjp_call_jaxpr"}
_WRAPPER = re.compile(r"^([A-Za-z_]+)\((.*)\)$")


def scope_of(op_name: str | None, depth: int = 2) -> str:
    """The source scope of a JAX operation's name, ``depth`` labels deep.

    ``op_name`` is the name path XLA keeps for an operation (``jit(program)/while/body/jvp(critic)/
    dot_general``): the program (first part) and the primitive (last part) are dropped, loop and call
    parts left out, ``jit(f)`` read as ``f``, and ``jvp(...)`` / ``vmap(...)`` / ``transpose(...)``
    unwrapped; a name under ``transpose`` (the backward pass of a gradient) gets `` (grad)``.
    No name: ``"(no op name)"``; no scope left: ``"(top)"``.
    """
    if not op_name:
        return "(no op name)"
    parts = str(op_name).split("/")[1:-1]
    labels, grad = [], False
    for part in parts:
        while (m := _WRAPPER.match(part)) is not None:
            grad = grad or m.group(1) == "transpose"
            part = m.group(2)
        if part and part not in _LOOP_PARTS and not part.startswith("branch_"):
            labels.append(part)
    label = "/".join(labels[:depth]) or "(top)"
    return label + (" (grad)" if grad else "")


def summarise(directory_or_file: str | os.PathLike, top: int = 12, scope_depth: int = 2) -> dict[str, Any]:
    """Per device and per compiled program: kernels, busy and span microseconds, top kernels.

    Returns ``{device name: {program: {"kernels", "busy_us", "span_us", "top": [[name, count,
    total_us], ...]}}}`` with the devices' processes as the trace names them (``/device:GPU:0``;
    a CPU-only trace has none, so the result is empty), the busiest program first after
    ``"(all)"``, every kernel of the device (with ``arg_keys``, the argument names its events
    carry). Kernels without a program name are grouped under ``"?"``. Each program also has
    ``"scopes": [[scope, count, total_us], ...]``, its kernel time by :func:`scope_of` of the
    kernels' ``tf_op`` (``scope_depth`` labels deep), the largest first, at most ``2 * top``.
    """
    path = Path(directory_or_file)
    if not path.is_file():
        path = newest_trace(path)
    with gzip.open(path, "rt") as f:
        data = json.load(f)
    events = data["traceEvents"] if isinstance(data, dict) else data
    processes = {e["pid"]: e.get("args", {}).get("name", "") for e in events
                 if e.get("ph") == "M" and e.get("name") == "process_name"}
    devices = {pid: name for pid, name in processes.items() if name.startswith("/device:")}
    groups: dict[str, dict[str, dict]] = {}
    arg_keys: dict[str, set] = {}
    for e in events:
        if e.get("ph") != "X" or e.get("pid") not in devices or "dur" not in e:
            continue
        args = e.get("args") or {}
        arg_keys.setdefault(devices[e["pid"]], set()).update(args)
        program = str(args.get("hlo_module") or "?")
        g = groups.setdefault(devices[e["pid"]], {}).setdefault(program, {"intervals": [], "by_name": {},
                                                                          "by_scope": {}})
        t0, dur = float(e["ts"]), float(e["dur"])
        g["intervals"].append((t0, t0 + dur))
        for table, key in ((g["by_name"], e["name"]), (g["by_scope"], scope_of(args.get("tf_op"), scope_depth))):
            count, total = table.get(key, (0, 0.0))
            table[key] = (count + 1, total + dur)
    out: dict[str, Any] = {}
    for device, programs in groups.items():
        out[device] = {}
        everything = [iv for g in programs.values() for iv in g["intervals"]]
        out[device]["(all)"] = {"kernels": len(everything), "busy_us": round(_union_length(everything), 3),
                                "span_us": round(max(e for _, e in everything) - min(s for s, _ in everything), 3),
                                "arg_keys": sorted(arg_keys.get(device, ()))}
        for program, g in sorted(programs.items(), key=lambda kv: -_union_length(kv[1]["intervals"])):
            iv = g["intervals"]
            ranked = sorted(g["by_name"].items(), key=lambda kv: -kv[1][1])[:top]
            scopes = sorted(g["by_scope"].items(), key=lambda kv: -kv[1][1])[:2 * top]
            out[device][program] = {
                "kernels": len(iv),
                "busy_us": round(_union_length(iv), 3),
                "span_us": round(max(e for _, e in iv) - min(s for s, _ in iv), 3),
                "top": [[name, count, round(total, 3)] for name, (count, total) in ranked],
                "scopes": [[scope, count, round(total, 3)] for scope, (count, total) in scopes],
            }
    return out


def print_summary(label: str, summary: dict[str, Any], per: int | None = None, programs: int = 3) -> None:
    """A few lines per device: the busiest programs, and per ``per`` units (e.g. SGD steps)."""
    if not summary:
        print(f"[{label}] profile: no device kernels in the trace (a CPU-only run?)")
        return
    for device, progs in summary.items():
        for program, s in list(progs.items())[:programs + 1]:
            unit = "" if not per else (f"; per update: {s['kernels'] / per:.0f} kernels, "
                                       f"{s['busy_us'] / per:.1f} us busy, {s['span_us'] / per:.1f} us span")
            print(f"[{label}] {device} {program}: {s['kernels']} kernels, busy {s['busy_us'] / 1e3:.1f} ms of "
                  f"{s['span_us'] / 1e3:.1f} ms{unit}")
            for name, count, total in s.get("top", [])[:6]:
                print(f"[{label}]     {total / 1e3:8.2f} ms  x{count:<6d} {name[:90]}")
            for scope, count, total in s.get("scopes", [])[:12]:
                per_update = "" if not per else f"  ({count / per:.0f} kernels, {total / per:.1f} us per update)"
                print(f"[{label}]   scope {scope[:60]:<60s} {total / 1e3:8.2f} ms{per_update}")
