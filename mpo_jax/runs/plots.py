"""The learning-curve figure of a run (matplotlib, Agg canvas; no pyplot global state)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from mpo_jax.runs.metrics import STEP_KEY, eval_points


def return_band(records: Sequence[Mapping[str, Any]]) -> tuple[list[int], list[float], list[float]] | None:
    """``(steps, lows, highs)``: the lowest and highest episode return of every evaluation
    (``eval/return_min``, ``eval/return_max``), or None unless every evaluation recorded both.

    Mean +- std is not drawn as a band: with skewed returns it reaches beyond every
    return seen (above a task's maximum, when most episodes reach it), values no
    episode had.
    """
    steps, lows, highs = [], [], []
    for r in records:
        if not isinstance(r.get("eval/return_mean"), (int, float)):
            continue
        lo, hi = r.get("eval/return_min"), r.get("eval/return_max")
        if not (isinstance(lo, (int, float)) and isinstance(hi, (int, float))):
            return None
        steps.append(int(r[STEP_KEY]))
        lows.append(float(lo))
        highs.append(float(hi))
    return (steps, lows, highs) if steps else None


def plot_learning_curve(records: Iterable[Mapping[str, Any]], path: Path, title: str = "") -> bool:
    """Writes eval return (mean over episodes, shaded between the lowest and the highest
    episode return when the records hold them) against env steps to ``path`` (PNG).

    Returns False, writing nothing, when no record holds ``eval/return_mean``.
    """
    records = list(records)
    points = eval_points(records)
    if not points:
        return False
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    steps = [p[0] for p in points]
    means = [p[1] for p in points]
    fig = Figure(figsize=(6.0, 4.0), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    ax.plot(steps, means, marker="o", markersize=3, linewidth=1.5, label="eval return (deterministic policy)")
    band = return_band(records)
    if band is not None:
        ax.fill_between(band[0], band[1], band[2], alpha=0.25, linewidth=0, label="min-max over episodes")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("episode return")
    if title:
        ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize="small")
    fig.tight_layout()
    tmp = path.with_name(f".{path.stem}.tmp.png")
    try:
        fig.savefig(tmp, format="png")
        tmp.replace(path)
    except BaseException:
        try:
            tmp.unlink(missing_ok=True)  # a full disk: no half-written figure left beside the run
        except OSError:
            pass
        raise
    return True
