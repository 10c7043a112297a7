"""The report's figures (matplotlib, Agg canvas; no pyplot global state)."""

from __future__ import annotations

import io
from typing import Any, Mapping, Sequence

import numpy as np

from mpo_jax.report import stats
from mpo_jax.report.runs import ReportRun

WALL_LABEL = "wall clock (s, compilation included)"


def _figure(width: float, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def png_bytes(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


def group_colors(groups: Sequence[str]) -> dict[str, str]:
    """A colour per group, in first-seen order (matplotlib's cycle; hex, for the page too)."""
    from matplotlib import colormaps, colors

    palette = colormaps["tab10"].colors if len(groups) <= 10 else colormaps["tab20"].colors
    return {g: colors.to_hex(palette[i % len(palette)]) for i, g in enumerate(dict.fromkeys(groups))}


def _as_stats_run(r: ReportRun) -> dict[str, Any]:
    return {"algo": r.group, "task": r.task, "seed": r.seed, "curve": r.curve}


def learning_curves(runs: Sequence[ReportRun], colors: Mapping[str, str], num_points: int = 100):
    """Per task a row: eval return against env steps (left) and wall clock (right).

    Every run is a thin line in its group's colour; a group with several runs on a task
    also gets their mean (bold) on the stretch all of them cover.
    """
    evaluated = [r for r in runs if r.evaluated]
    tasks = list(dict.fromkeys(r.task for r in evaluated))
    fig = _figure(11.0, 3.6 * max(len(tasks), 1))
    for ti, task in enumerate(tasks):
        on_task = [r for r in evaluated if r.task == task]
        for ci, (axis, xlabel) in enumerate(((0, "environment steps"), (2, WALL_LABEL))):
            ax = fig.add_subplot(len(tasks), 2, 2 * ti + ci + 1)
            for group in dict.fromkeys(r.group for r in on_task):
                members = [r for r in on_task if r.group == group]
                color = colors[group]
                drawn = []
                for r in members:
                    cols = stats.curve_arrays(_as_stats_run(r))
                    ok = np.isfinite(cols[axis])
                    if ok.any():
                        drawn.append(r)
                        single = len(members) == 1
                        ax.plot(cols[axis][ok], cols[1][ok], color=color, linewidth=1.6 if single else 0.9,
                                alpha=1.0 if single else 0.45, marker="o" if single else None, markersize=3,
                                label=f"{group} (1 run)" if single else None)
                if len(drawn) > 1:
                    as_stats = [_as_stats_run(r) for r in drawn]
                    grid = stats.common_grid(as_stats, num_points, axis)
                    if grid.size:
                        ys = np.stack([stats.on_grid(s, grid, axis) for s in as_stats])
                        ax.plot(grid, ys.mean(0), color=color, linewidth=2.4,
                                label=f"{group} (mean of {len(drawn)} runs)")
            ax.set_xlabel(xlabel)
            ax.set_ylabel("eval return")
            ax.set_title(task, fontsize="small")
            ax.grid(True, alpha=0.3)
            if ax.get_legend_handles_labels()[0]:
                ax.legend(loc="best", fontsize="x-small")
    fig.tight_layout()
    return fig


def iqm_figure(agg: Mapping[str, Any], colors: Mapping[str, str]):
    """IQM of normalised scores against env steps with its CI band (left) and the final
    scores' IQM with its CI per group (right)."""
    groups = list(agg["algos"])
    fig = _figure(11.0, max(3.8, 0.45 * len(groups) + 1.8))
    ax = fig.add_subplot(1, 2, 1)
    level = f"{100 * (1 - agg['alpha']):.0f}%"
    for group, e in agg["algos"].items():
        if e["steps"]:
            ax.plot(e["steps"], e["iqm"], color=colors[group], linewidth=1.8, label=group)
            ax.fill_between(e["steps"], e["ci_low"], e["ci_high"], color=colors[group], alpha=0.2, linewidth=0)
    ax.set_xlabel("environment steps")
    ax.set_ylabel(f"IQM of normalised score ({level} CI)")
    ax.grid(True, alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="best", fontsize="x-small")
    ax = fig.add_subplot(1, 2, 2)
    for i, (group, e) in enumerate(agg["algos"].items()):
        f = e["final"]
        y = len(groups) - 1 - i
        ax.errorbar([f["iqm"]], [y], xerr=[[f["iqm"] - f["ci_low"]], [f["ci_high"] - f["iqm"]]], fmt="o",
                    color=colors[group], capsize=4)
    ax.set_yticks(range(len(groups)))
    ax.set_yticklabels([_short(g) for g in reversed(groups)], fontsize="x-small")
    ax.set_xlabel(f"IQM of the final normalised score ({level} CI)")
    ax.grid(True, axis="x", alpha=0.3)
    fig.tight_layout()
    return fig


def _short(text: str, n: int = 40) -> str:
    return text if len(text) <= n else text[: n - 1] + "\u2026"

