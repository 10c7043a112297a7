"""The report as one self-contained HTML page (figures inlined as PNG data, no network)."""

from __future__ import annotations

import base64
import datetime
import html
import json
import math
from typing import Any, Mapping, Sequence

from mpo_jax.report.runs import MISSING, ReportRun, value_text

_STYLE = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; margin: 1.5rem auto; max-width: 1200px;
       padding: 0 1rem; color: #1d1d1f; background: #fff; }
h1 { font-size: 1.5rem; } h2 { font-size: 1.2rem; margin-top: 2rem; border-bottom: 1px solid #ddd; }
table { border-collapse: collapse; font-size: 0.85rem; margin: 0.5rem 0; }
th, td { border: 1px solid #ddd; padding: 0.25rem 0.5rem; text-align: left; vertical-align: top; }
th { background: #f3f3f5; cursor: pointer; user-select: none; }
th[aria-sort="ascending"]::after { content: " \\25B2"; } th[aria-sort="descending"]::after { content: " \\25BC"; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
.swatch { display: inline-block; width: 0.8em; height: 0.8em; border-radius: 2px; margin-right: 0.3em; }
.warn { background: #fff4e5; border-left: 4px solid #f0a030; padding: 0.5rem 0.8rem; margin: 0.5rem 0; }
.muted { color: #666; } img { max-width: 100%; height: auto; } .scroll { overflow-x: auto; }
code { font-size: 0.85em; }
"""

# Click a column header to sort its table (numbers numerically, empty cells last).
_SCRIPT = """
(function () {
  function key(cell) {
    var t = cell.getAttribute("data-sort");
    if (t === null) t = cell.textContent.trim();
    var n = parseFloat(t);
    return (t !== "" && !isNaN(n) && isFinite(t)) ? n : t;
  }
  document.querySelectorAll("table.sortable").forEach(function (table) {
    var heads = table.querySelectorAll("thead th");
    heads.forEach(function (th, col) {
      th.addEventListener("click", function () {
        var asc = th.getAttribute("aria-sort") !== "ascending";
        heads.forEach(function (h) { h.removeAttribute("aria-sort"); });
        th.setAttribute("aria-sort", asc ? "ascending" : "descending");
        var body = table.tBodies[0];
        var rows = Array.prototype.slice.call(body.rows);
        rows.sort(function (a, b) {
          var x = key(a.cells[col]), y = key(b.cells[col]);
          if (x === "" || x === "-") return 1;
          if (y === "" || y === "-") return -1;
          var c = (typeof x === typeof y) ? (x < y ? -1 : x > y ? 1 : 0) : (typeof x === "number" ? -1 : 1);
          return asc ? c : -c;
        });
        rows.forEach(function (r) { body.appendChild(r); });
      });
    });
  });
  var data = JSON.parse(document.getElementById("report-data").textContent);
  document.getElementById("run-count").textContent = String(data.runs.length);
})();
"""


def _e(text: Any) -> str:
    return html.escape(str(text), quote=True)


def _num(value: float | int | None, digits: int = 4) -> str:
    if value is None:
        return ""
    if isinstance(value, float) and not math.isfinite(value):
        return "NaN" if math.isnan(value) else ("inf" if value > 0 else "-inf")
    if isinstance(value, int):
        return str(value)
    return f"{value:.{digits}g}"


def _steps(value: int | None) -> str:
    return "" if value is None else f"{value:,}"


def _img(png: bytes, alt: str) -> str:
    data = base64.b64encode(png).decode("ascii")
    return f'<img src="data:image/png;base64,{data}" alt="{_e(alt)}">'


def _table(headers: Sequence[str], rows: Sequence[Sequence[str]], cls: str = "sortable", row_attrs=None) -> str:
    """``rows`` hold ready HTML cells (``<td>...</td>``)."""
    head = "".join(f"<th>{_e(h)}</th>" for h in headers)
    body = []
    for i, cells in enumerate(rows):
        attrs = row_attrs[i] if row_attrs else ""
        body.append(f"<tr{attrs}>{''.join(cells)}</tr>")
    return (f'<div class="scroll"><table class="{cls}"><thead><tr>{head}</tr></thead>'
            f"<tbody>{''.join(body)}</tbody></table></div>")


def _td(text: str, num: bool = False, sort: Any = None) -> str:
    attrs = ' class="num"' if num else ""
    if sort is not None:
        attrs += f' data-sort="{_e(sort)}"'
    return f"<td{attrs}>{_e(text)}</td>"


def _swatch(color: str) -> str:
    return f'<span class="swatch" style="background:{_e(color)}"></span>'


def render(runs: Sequence[ReportRun], agg: Mapping[str, Any] | None, ranges: Mapping[str, Mapping[str, Any]],
           figures: Mapping[str, bytes], colors: Mapping[str, str], differing: Sequence[str],
           shared: Mapping[str, Any], warnings: Sequence[str], inputs: Sequence[str], title: str,
           data: Mapping[str, Any]) -> str:
    """The page's HTML."""
    now = datetime.datetime.now().isoformat(timespec="seconds")
    tasks = list(dict.fromkeys(r.task for r in runs))
    groups = list(dict.fromkeys(r.group for r in runs))
    parts = [
        "<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
        '<meta name="viewport" content="width=device-width, initial-scale=1">',
        # Everything is inline: no request leaves the page (a file:// page, or offline).
        "<meta http-equiv=\"Content-Security-Policy\" content=\"default-src 'none'; img-src data:; "
        "style-src 'unsafe-inline'; script-src 'unsafe-inline'\">",
        f"<title>{_e(title)}</title><style>{_STYLE}</style></head><body>",
        f"<h1>{_e(title)}</h1>",
        f'<p class="muted"><span id="run-count">{len(runs)}</span> runs, {len(groups)} groups, {len(tasks)} '
        f"task{'s' * (len(tasks) != 1)}; written {_e(now)} by <code>mpo-jax report</code> from "
        + ", ".join(f"<code>{_e(p)}</code>" for p in inputs) + "</p>",
    ]
    for w in warnings:
        parts.append(f'<div class="warn">{_e(w)}</div>')

    parts.append('<h2 id="curves">Learning curves</h2>')
    if "learning_curves" in figures:
        parts.append("<p>Eval return (the deterministic policy's mean over its evaluation episodes) against "
                     "environment steps and against wall-clock time; thin lines are runs, bold lines the mean "
                     "of a group's runs on a task.</p>")
        parts.append(_img(figures["learning_curves"], "learning curves per task against env steps and wall clock"))
    else:
        parts.append("<p>No run has an evaluation yet.</p>")

    parts.append('<h2 id="iqm">Interquartile mean across seeds and tasks</h2>')
    if agg is not None and agg.get("algos"):
        level = f"{100 * (1 - agg['alpha']):.0f}%"
        parts.append(f"<p>Per group: the interquartile mean (IQM) of the runs' normalised scores, pooled over seeds "
                     f"and tasks, with a {level} percentile bootstrap interval stratified by task "
                     f"({agg['reps']} replicates; Agarwal et al., 2021). A score is "
                     "(return - min) / (max - min) with the task's range below.</p>")
        if "iqm" in figures:
            parts.append(_img(figures["iqm"], "IQM of normalised scores with confidence intervals"))
        rows = []
        for group, e in agg["algos"].items():
            f = e["final"]
            rows.append([f"<td>{_swatch(colors[group])}{_e(group)}</td>",
                         _td(", ".join(f"{t} x{n}" for t, n in e["runs_per_task"].items())),
                         _td(str(sum(e["runs_per_task"].values())), num=True),
                         _td(_num(f["iqm"], 3), num=True, sort=f["iqm"]),
                         _td(f"[{_num(f['ci_low'], 3)}, {_num(f['ci_high'], 3)}]", sort=f["ci_low"]),
                         _td(f"{_steps(int(f['steps_min']))} - {_steps(int(f['steps_max']))}", sort=f["steps_min"])])
        parts.append(_table(["group", "tasks x runs", "runs", "final IQM", f"{level} CI", "final at env steps"], rows))
        range_rows = [[_td(task), _td(_num(r["min"]), num=True), _td(_num(r["max"]), num=True), _td(r["source"])]
                      for task, r in ranges.items()]
        parts.append("<p>Score ranges:</p>" + _table(["task", "min", "max", "from"], range_rows))
    else:
        parts.append("<p>No run has an evaluation yet.</p>")

    parts.append('<h2 id="runs">Runs: final and best returns</h2>')
    rows, attrs = [], []
    for r in runs:
        best = r.best
        rows.append([
            _td(r.name), f"<td>{_swatch(colors[r.group])}{_e(r.group)}</td>", _td(r.task),
            _td("" if r.seed is None else str(r.seed), num=True), _td(r.status),
            _td(_steps(r.env_steps), num=True, sort=r.env_steps if r.env_steps is not None else ""),
            _td(_num(r.wall_s, 3), num=True, sort=r.wall_s if r.wall_s is not None else ""),
            _td(str(len(r.curve)), num=True),
            _td(_num(r.final_return), num=True, sort=r.final_return if r.final_return is not None else ""),
            _td("" if best is None else _num(best[1]), num=True, sort="" if best is None else best[1]),
            _td("" if best is None else _steps(best[0]), num=True, sort="" if best is None else best[0]),
            _td(str(r.path)), _td(r.message),
        ])
        attrs.append(f' class="run" data-run="{_e(r.name)}"')
    parts.append(_table(["run", "group", "task", "seed", "status", "env steps", "wall s", "evals", "final return",
                         "best return", "best at env step", "directory", "note"], rows, row_attrs=attrs))

    parts.append('<h2 id="config">Config differences</h2>')
    if differing:
        rows = [[_td(r.name)] + [_td(value_text(r.config.get(k, MISSING)) if r.config else MISSING)
                                 for k in differing] for r in runs]
        parts.append(f"<p>The {len(differing)} config keys whose values differ between runs (<code>run.*</code>: "
                     "run config, <code>algo.*</code>: algorithm config; - : the run has no such key).</p>")
        parts.append(_table(["run", *differing], rows))
    else:
        parts.append("<p>All runs share one config.</p>")
    if shared:
        rows = [[_td(k), _td(value_text(v))] for k, v in shared.items()]
        parts.append(f"<details><summary>{len(shared)} keys every run shares</summary>"
                     + _table(["key", "value"], rows) + "</details>")

    payload = json.dumps(data, allow_nan=False, default=str).replace("</", "<\\/")
    parts.append(f'<script type="application/json" id="report-data">{payload}</script>')
    parts.append(f"<script>{_SCRIPT}</script>")
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"
