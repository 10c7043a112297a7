"""The sweep's summary table (CSV, Markdown) and figures, built from the run directories."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any, Mapping, Sequence

from mpo_jax.runs.metrics import eval_points, read_metrics
from mpo_jax.runs.run_dir import RunPaths
from mpo_jax.sweep.spec import RunSpec

__all__ = ["collect_rows", "variant_table", "write_report"]

_COLUMNS = ("run", "task", "variant", "seed", "status", "final_return", "best_return", "env_steps", "wall_s",
            "batch_size")


def _summary(run_dir: Path) -> dict[str, Any]:
    try:
        doc = json.loads(RunPaths(run_dir).summary.read_text())
        return doc if isinstance(doc, dict) else {}
    except (OSError, json.JSONDecodeError):
        return {}


def collect_rows(out: Path, runs: Sequence[RunSpec]) -> list[dict[str, Any]]:
    """One row per run: its axes, status and final numbers (``missing`` if never started)."""
    rows = []
    for spec in runs:
        run_dir = out / "runs" / spec.name
        s = _summary(run_dir)
        final = (s.get("final_eval") or {}).get("eval/return_mean")
        row = {
            "run": spec.name, "task": spec.task, "variant": spec.variant, "seed": spec.seed,
            "status": s.get("status", "missing"),
            "final_return": final, "best_return": s.get("best_eval_return"),
            "env_steps": s.get("env_steps"), "wall_s": s.get("wall_s"), "batch_size": s.get("batch_size", 1),
        }
        row.update({f"hp:{k}": v for k, v in spec.hparams.items()})
        row["message"] = s.get("message", "")
        rows.append(row)
    return rows


def _fmt(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, (list, tuple)):
        return ",".join(_fmt(v) for v in value)
    return str(value)


def variant_table(rows: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Per variant: mean and std (over seeds, population std) of the final return of its
    completed runs, and how many of its runs completed / failed (``nan``, ``error``, ``invalid``)."""
    groups: dict[str, list[Mapping[str, Any]]] = {}
    for row in rows:
        groups.setdefault(row["variant"], []).append(row)
    out = []
    for variant, members in groups.items():
        finals = [r["final_return"] for r in members if r["status"] == "completed" and r["final_return"] is not None]
        mean = sum(finals) / len(finals) if finals else None
        std = math.sqrt(sum((f - mean) ** 2 for f in finals) / len(finals)) if finals else None
        # interrupted (stopped, or its Ray trial died) continues at the next start: not failed
        failed = sum(1 for r in members if r["status"] not in ("completed", "missing", "interrupted"))
        out.append({"variant": variant, "task": members[0]["task"], "runs": len(members),
                    "completed": len(finals), "failed": failed, "final_return_mean": mean, "final_return_std": std})
    return out


def _markdown(rows: Sequence[Mapping[str, Any]], title: str) -> str:
    hp_keys = sorted({k for r in rows for k in r if k.startswith("hp:")})
    lines = [f"# Sweep {title}", "", "## Variants (final eval return over seeds)", "",
             "| task | variant | completed / runs | failed | final return mean | std |", "|---|---|---|---|---|---|"]
    for v in variant_table(rows):
        lines.append(f"| {v['task']} | {v['variant']} | {v['completed']} / {v['runs']} | {v['failed']} | "
                     f"{_fmt(v['final_return_mean'])} | {_fmt(v['final_return_std'])} |")
    cols = list(_COLUMNS) + hp_keys + ["message"]
    lines += ["", "## Runs", "", "| " + " | ".join(c.removeprefix("hp:") for c in cols) + " |",
              "|" + "---|" * len(cols)]
    for r in rows:
        cells = [_fmt(r.get(c)).replace("|", "/") for c in cols]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _plot_final(rows: Sequence[Mapping[str, Any]], path: Path, title: str) -> bool:
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    if not any(r["final_return"] is not None for r in rows):
        return False
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(max(6.0, 1.2 * max(len({r["variant"] for r in rows if r["task"] == t}) for t in tasks)),
                          3.2 * len(tasks)), dpi=100)
    FigureCanvasAgg(fig)
    for ti, task in enumerate(tasks):
        ax = fig.add_subplot(len(tasks), 1, ti + 1)
        variants = list(dict.fromkeys(r["variant"] for r in rows if r["task"] == task))
        for vi, variant in enumerate(variants):
            members = [r for r in rows if r["variant"] == variant]
            ok = [r["final_return"] for r in members if r["status"] == "completed" and r["final_return"] is not None]
            if ok:
                ax.bar(vi, sum(ok) / len(ok), color="C0", alpha=0.35, width=0.6)
                ax.scatter([vi] * len(ok), ok, color="C0", s=14, zorder=3)
            bad = sum(1 for r in members if r["status"] not in ("completed", "missing"))
            if bad:
                ax.annotate(f"{bad} failed", (vi, 0), ha="center", fontsize="x-small", color="C3")
        ax.set_xticks(range(len(variants)))
        ax.set_xticklabels([v.split("__", 1)[-1] for v in variants], rotation=20, ha="right", fontsize="x-small")
        ax.set_ylabel("final eval return")
        ax.set_title(task, fontsize="small")
        ax.grid(True, axis="y", alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, format="png")
    return True


def _plot_curves(out: Path, rows: Sequence[Mapping[str, Any]], path: Path, title: str) -> bool:
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    curves: dict[str, list[list[tuple[int, float, Any]]]] = {}
    for r in rows:
        if r["status"] != "completed":
            continue
        points = eval_points(read_metrics(out / "runs" / r["run"] / "metrics.jsonl"))
        if points:
            curves.setdefault(r["variant"], []).append(points)
    if not curves:
        return False
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7.0, 3.4 * len(tasks)), dpi=100)
    FigureCanvasAgg(fig)
    for ti, task in enumerate(tasks):
        ax = fig.add_subplot(len(tasks), 1, ti + 1)
        variants = list(dict.fromkeys(r["variant"] for r in rows if r["task"] == task and r["variant"] in curves))
        for vi, variant in enumerate(variants):
            seeds = curves[variant]
            by_step: dict[int, list[float]] = {}
            for points in seeds:
                for step, value, _ in points:
                    by_step.setdefault(step, []).append(value)
            steps = sorted(s for s, vals in by_step.items() if len(vals) == len(seeds))
            if not steps:
                continue
            means = [sum(by_step[s]) / len(by_step[s]) for s in steps]
            label = f"{variant.split('__', 1)[-1]} ({len(seeds)} seeds)"
            ax.plot(steps, means, color=f"C{vi % 10}", linewidth=1.5, label=label)
            if len(seeds) > 1:
                ax.fill_between(steps, [min(by_step[s]) for s in steps], [max(by_step[s]) for s in steps],
                                color=f"C{vi % 10}", alpha=0.2, linewidth=0)
        ax.set_title(task, fontsize="small")
        ax.set_xlabel("environment steps")
        ax.set_ylabel("eval return (mean, min-max over seeds)")
        ax.grid(True, alpha=0.3)
        if variants:
            ax.legend(loc="best", fontsize="x-small")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, format="png")
    return True


def write_report(out: Path, rows: Sequence[Mapping[str, Any]], title: str = "") -> dict[str, str]:
    """Writes ``summary.csv``, ``summary.md`` and the figures; returns their paths."""
    hp_keys = sorted({k for r in rows for k in r if k.startswith("hp:")})
    cols = list(_COLUMNS) + hp_keys + ["message"]
    files = {"csv": str(out / "summary.csv"), "markdown": str(out / "summary.md")}
    with open(out / "summary.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for r in rows:
            w.writerow(["" if r.get(c) is None else (_fmt(r[c]) if isinstance(r[c], (list, tuple)) else r[c])
                        for c in cols])
    (out / "summary.md").write_text(_markdown(rows, title))
    for name, fn in (("final_returns", lambda p: _plot_final(rows, p, title)),
                     ("learning_curves", lambda p: _plot_curves(out, rows, p, title))):
        try:
            if fn(out / f"{name}.png"):
                files[name] = str(out / f"{name}.png")
        except Exception as e:  # a figure must never lose the table
            files[f"{name}_error"] = f"{type(e).__name__}: {e}"
    return files
