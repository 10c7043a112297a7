"""``mpo-jax report``: the page's numbers against the runs' files, bad input, and the page in a
real headless browser (chromium, through Playwright).

Three fake runs (conftest.py) train once for the module: group ``learning_rate=0.05`` has
seeds 0 and 1 on ``builtin:point_mass`` and seed 0 on ``builtin:pendulum``; group
``learning_rate=0.2`` one run on ``builtin:point_mass``.
"""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from mpo_jax.cli.main import main
from mpo_jax.report import stats

RUNS = {  # name: (seed, env, learning rate)
    "a_pm_s0": (0, "builtin:point_mass", "0.05"),
    "a_pm_s1": (1, "builtin:point_mass", "0.05"),
    "a_pe_s0": (0, "builtin:pendulum", "0.05"),
    "b_pm_s0": (0, "builtin:point_mass", "0.2"),
}


@pytest.fixture(scope="module")
def runs(tmp_path_factory, fake_algorithm):
    root = tmp_path_factory.mktemp("report_runs")
    for name, (seed, env, lr) in RUNS.items():
        assert main(["train", "--algo", "fake", "--steps", "144", "--seed", str(seed), "--env", env,
                     "--out", str(root / name), "--no-progress", "--set", "log_every_env_steps=48",
                     "eval_every_env_steps=48", f"learning_rate={lr}"]) == 0
    return root


def _evals(run: Path) -> list[tuple[int, float]]:
    out = []
    for line in (run / "metrics.jsonl").read_text().splitlines():
        r = json.loads(line)
        if "eval/return_mean" in r:
            out.append((r["env_steps"], r["eval/return_mean"]))
    return out


@pytest.fixture(scope="module")
def report(runs, tmp_path_factory):
    out = tmp_path_factory.mktemp("report") / "page"
    assert main(["report", *(str(runs / n) for n in RUNS), "--out", str(out), "--reps", "400"]) == 0
    return out


def test_the_report_holds_every_run_with_its_returns_groups_and_config_differences(runs, report):
    assert sorted(p.name for p in report.iterdir()) == ["iqm.png", "learning_curves.png", "report.html",
                                                        "report.json"]
    for png in ("iqm.png", "learning_curves.png"):
        assert (report / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    data = json.loads((report / "report.json").read_text())
    by_name = {r["name"]: r for r in data["runs"]}
    assert list(by_name) == list(RUNS)
    for name, r in by_name.items():
        evals = _evals(runs / name)
        assert [tuple(p[:2]) for p in r["curve"]] == [tuple(e) for e in evals]
        assert r["final_return"] == evals[-1][1]
        best = max(evals, key=lambda e: e[1])
        assert (r["best_env_steps"], r["best_return"]) == best
        assert r["status"] == "completed" and r["env_steps"] == 144 and r["wall_s"] > 0
    assert {n: r["group"] for n, r in by_name.items()} == {
        "a_pm_s0": "fake learning_rate=0.05", "a_pm_s1": "fake learning_rate=0.05",
        "a_pe_s0": "fake learning_rate=0.05", "b_pm_s0": "fake learning_rate=0.2"}
    assert data["config_differences"] == ["algo.learning_rate", "run.env", "run.seed"]
    assert data["shared_config"]["run.total_env_steps"] == 144

    # The final IQM of a group, by hand: each run's last return normalised with its task's range
    # (no known range for builtin tasks: the lowest and highest return of that task in the report).
    ranges = data["score_ranges"]
    for task in ("builtin:point_mass", "builtin:pendulum"):
        values = [v for r in data["runs"] if r["task"] == task for _, v, _ in r["curve"]]
        assert (ranges[task]["min"], ranges[task]["max"]) == (min(values), max(values))
    group = data["aggregate"]["algos"]["fake learning_rate=0.05"]
    scores = [(by_name[n]["final_return"] - ranges[RUNS[n][1]]["min"])
              / (ranges[RUNS[n][1]]["max"] - ranges[RUNS[n][1]]["min"]) for n in ("a_pm_s0", "a_pm_s1", "a_pe_s0")]
    assert group["final"]["iqm"] == pytest.approx(stats.iqm(np.array(scores)))
    assert group["runs_per_task"] == {"builtin:pendulum": 1, "builtin:point_mass": 2}
    assert group["final"]["ci_low"] <= group["final"]["iqm"] <= group["final"]["ci_high"]
    assert len(group["iqm"]) == len(group["steps"]) == 20

    page = (report / "report.html").read_text()
    for name in RUNS:
        assert f'data-run="{name}"' in page
    assert "http://" not in page and "https://" not in page  # self-contained: nothing to fetch
    assert page.count('src="data:image/png;base64,') == 2


def test_known_ranges_a_diverged_run_and_sweep_directories(runs, tmp_path):
    # A sweep directory (sweep.json, runs/<name>/) with one run that never started, and a run
    # whose last evaluation was non-finite (stored as null): its final score is the range minimum.
    sweep = tmp_path / "sweep"
    (sweep / "runs").mkdir(parents=True)
    shutil.copytree(runs / "a_pm_s0", sweep / "runs" / "x_s0")
    diverged = shutil.copytree(runs / "a_pm_s1", sweep / "runs" / "x_s1")
    lines = (diverged / "metrics.jsonl").read_text().splitlines()
    last = json.loads(lines[-1])
    last["eval/return_mean"] = None
    (diverged / "metrics.jsonl").write_text("\n".join(lines[:-1] + [json.dumps(last)]) + "\n")
    specs = [{"name": n, "algo": "fake", "task": "builtin:point_mass", "seed": s} for n, s in
             (("x_s0", 0), ("x_s1", 1), ("x_s2", 2))]
    (sweep / "sweep.json").write_text(json.dumps({"sweep": {"name": "s"}, "runs": specs}))
    out = tmp_path / "rep"
    assert main(["report", str(sweep), str(sweep / "runs" / "x_s0"), "--out", str(out), "--reps", "50",
                 "--score-range", "builtin:point_mass=0:10", "--title", "Sweep s"]) == 0
    data = json.loads((out / "report.json").read_text())
    assert [(r["name"], r["status"]) for r in data["runs"]] == [
        ("x_s0", "completed"), ("x_s1", "completed"), ("x_s2", "not started")]  # x_s0 once
    assert data["runs"][1]["final_return"] is None and data["runs"][1]["curve"][-1][1] is None
    assert data["score_ranges"]["builtin:point_mass"] == {"min": 0.0, "max": 10.0, "source": "--score-range"}
    group = data["aggregate"]["algos"]["fake"]
    finals = [_evals(sweep / "runs" / "x_s0")[-1][1] / 10, 0.0]
    assert group["final"]["iqm"] == pytest.approx(np.mean(finals))
    assert any("x_s2" in w and "without an evaluation" in w for w in data["warnings"])
    assert "<title>Sweep s</title>" in (out / "report.html").read_text()


def test_bad_input_is_one_line_and_writes_nothing(runs, tmp_path, capsys):
    run = str(runs / "a_pm_s0")
    cases = [
        ([str(tmp_path / "nope"), "--out", str(tmp_path / "o1")], "does not exist"),
        ([str(tmp_path), "--out", str(tmp_path / "o2")], "is not a run directory (it has no config.json)"),
        ([run, "--out", str(tmp_path / "o3"), "--score-range", "builtin:point_mass=5"], "expected TASK=MIN:MAX"),
        ([run, "--out", str(tmp_path / "o4"), "--reps", "0"], "allowed: an integer >= 1"),
        ([run, "--out", run], "holds files that are not an earlier report's"),
    ]
    for argv, message in cases:
        before = sorted(p.name for p in tmp_path.iterdir())
        assert main(["report", *argv]) == 2, argv
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1 and err.startswith("mpo-jax: error: "), err
        assert sorted(p.name for p in tmp_path.iterdir()) == before
    assert not (runs / "a_pm_s0" / "report.html").exists()
    # An earlier report's directory is replaced (a figure it no longer has is removed).
    out = tmp_path / "again"
    assert main(["report", run, "--out", str(out), "--reps", "20"]) == 0
    (out / "iqm.png").write_bytes(b"old")
    empty = tmp_path / "empty_run"
    shutil.copytree(runs / "a_pm_s0", empty)
    (empty / "metrics.jsonl").write_text("")
    (empty / "summary.json").unlink()
    assert main(["report", str(empty), "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["report.html", "report.json"]
    assert json.loads((out / "report.json").read_text())["runs"][0]["status"] == "running"


def _chromium() -> str | None:
    import os

    for name in (os.environ.get("MPO_JAX_CHROMIUM"), "chromium", "chromium-browser", "google-chrome"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def test_the_page_in_a_headless_browser(report, tmp_path):
    browser_path = _chromium()
    if browser_path is None:
        pytest.skip("no chromium found (apt-get install chromium, or set MPO_JAX_CHROMIUM): the report's "
                    "browser test needs a real browser")
    from PIL import Image
    from playwright.sync_api import sync_playwright

    problems: list[str] = []
    shot = tmp_path / "shot.png"
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=browser_path, args=["--no-sandbox"])
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 900})
            page.on("console", lambda m: problems.append(f"console {m.type}: {m.text}")
                    if m.type in ("error", "warning") else None)
            page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
            page.on("requestfailed", lambda r: problems.append(f"request failed: {r.url}"))
            page.goto((report / "report.html").as_uri(), wait_until="load")
            assert page.locator("#run-count").inner_text() == str(len(RUNS))  # set by the page's script
            rows = page.locator("tr.run")
            assert sorted(rows.nth(i).get_attribute("data-run") for i in range(rows.count())) == sorted(RUNS)
            sizes = page.eval_on_selector_all("img", "imgs => imgs.map(i => [i.complete, i.naturalWidth])")
            assert len(sizes) == 2 and all(done and width > 100 for done, width in sizes), sizes
            # Sorting by a column: click "final return" twice -> descending.
            header = page.locator("#runs + div table thead th", has_text="final return")
            header.click()
            header.click()
            cells = page.locator("#runs + div table tbody tr td:nth-child(9)")
            finals = [float(cells.nth(i).inner_text()) for i in range(cells.count())]
            assert finals == sorted(finals, reverse=True) and len(finals) == len(RUNS)
            page.screenshot(path=str(shot), full_page=True)
        finally:
            browser.close()
    assert not problems, problems
    image = np.asarray(Image.open(shot).convert("RGB"), dtype=np.int32)
    assert image.shape[0] > 900 and image.shape[1] == 1280
    not_white = np.any(image < 235, axis=-1).mean()
    assert not_white > 0.03, f"the screenshot is nearly blank ({not_white:.1%} of its pixels are not white)"
    assert len(np.unique(image.reshape(-1, 3), axis=0)) > 64  # figures, not a flat page
    assert not math.isnan(float(image.std()))
