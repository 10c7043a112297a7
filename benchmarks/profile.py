"""Where an accelerator's time goes: a JAX profiler trace summarised per compiled program.

:func:`capture` records a trace (``jax.profiler``, Perfetto JSON) around a block of work;
:func:`summarise` reads it back and, for every device, groups the executed kernels by the
compiled program they belong to (the ``hlo_module`` XLA names them with): kernel count, busy
time (the union of the kernels' intervals), the span from the first kernel's start to the last
one's end, and the kernels that took most of the time. Busy time far below the span says the
program waits between kernels (launch- or host-bound); busy time close to it says the kernels
themselves are the cost.

``python -m benchmarks.sps ... --profile DIR`` traces our timed chunks and one epoch of each
Brax peer (after its first, which compiles) and stores the summaries in the JSON.
"""

from __future__ import annotations

import contextlib
import glob
import gzip
import json
import os
from pathlib import Path
from typing import Any, Iterator

__all__ = ["capture", "start", "stop", "summarise", "newest_trace"]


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


def summarise(directory_or_file: str | os.PathLike, top: int = 12) -> dict[str, Any]:
    """Per device and per compiled program: kernels, busy and span microseconds, top kernels.

    Returns ``{device name: {program: {"kernels", "busy_us", "span_us", "top": [[name, count,
    total_us], ...]}}}`` with the devices' processes as the trace names them (``/device:GPU:0``;
    a CPU-only trace has none, so the result is empty), the busiest program first after
    ``"(all)"``, every kernel of the device (with ``arg_keys``, the argument names its events
    carry). Kernels without a program name are grouped under ``"?"``.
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
        g = groups.setdefault(devices[e["pid"]], {}).setdefault(program, {"intervals": [], "by_name": {}})
        t0, dur = float(e["ts"]), float(e["dur"])
        g["intervals"].append((t0, t0 + dur))
        count, total = g["by_name"].get(e["name"], (0, 0.0))
        g["by_name"][e["name"]] = (count + 1, total + dur)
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
            out[device][program] = {
                "kernels": len(iv),
                "busy_us": round(_union_length(iv), 3),
                "span_us": round(max(e for _, e in iv) - min(s for s, _ in iv), 3),
                "top": [[name, count, round(total, 3)] for name, (count, total) in ranked],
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
