"""Sweeps end to end on the tiny fake algorithm: failure isolation, resume, summary, CLI."""

import csv
import dataclasses
import json

import pytest

from mpo_jax.cli import driver, errors
from mpo_jax.cli.main import main
from mpo_jax.cli.metrics import read_metrics
from mpo_jax.cli.progress import PlainProgress
from mpo_jax.sweep import parse_sweep, run_sweep
from mpo_jax.sweep import batched, runner


def _rows(out):
    with open(out / "summary.csv") as f:
        return {r["run"]: r for r in csv.DictReader(f)}


def _sweep(**kw):
    doc = {"algo": "sweepfake", "preset": "none", "tasks": ["builtin:point_mass"], "steps": 48, "seeds": 2}
    doc.update(kw)
    return parse_sweep(doc, name="t")


def test_failures_are_isolated_and_reported(tmp_path):
    # A vmapped batch with a NaN member, an impossible config (num_envs above the
    # algorithm's max_envs: invalid before compiling) and a run that raises.
    sweep = _sweep(grid={"run.num_envs": [4, 100], "raise_in_train": [False, True], "poison": [0.0, 1.0]}, seeds=1)
    result = run_sweep(sweep, tmp_path, log=lambda _: None)
    rows = _rows(tmp_path)
    assert len(rows) == 8
    by = {(r["hp:run.num_envs"], r["hp:raise_in_train"], r["hp:poison"]): r for r in rows.values()}
    assert by[("4", "False", "0.0")]["status"] == "completed"
    assert float(by[("4", "False", "0.0")]["final_return"]) == pytest.approx(
        json.loads((tmp_path / "runs" / by[("4", "False", "0.0")]["run"] / "summary.json").read_text())
        ["final_eval"]["eval/return_mean"])
    assert by[("4", "False", "1.0")]["status"] == "nan"
    assert "NaN detected in metric 'loss/critic'" in by[("4", "False", "1.0")]["message"]
    for poison in ("0.0", "1.0"):
        assert by[("4", "True", poison)]["status"] == "error"
        assert "injected failure" in by[("4", "True", poison)]["message"]
        for raise_ in ("False", "True"):
            assert by[("100", raise_, poison)]["status"] == "invalid"
            assert "max_envs" in by[("100", raise_, poison)]["message"]
    assert result.counts == {"completed": 1, "nan": 1, "error": 2, "invalid": 4}
    md = (tmp_path / "summary.md").read_text()
    assert "| invalid |" in md and "| nan |" in md
    assert (tmp_path / "final_returns.png").stat().st_size > 0
    assert (tmp_path / "learning_curves.png").stat().st_size > 0


class _InterruptAt:
    """A progress factory whose sinks raise KeyboardInterrupt at the ``n``-th log point overall."""

    def __init__(self, n):
        self.n, self.count = n, 0

    def __call__(self):
        outer = self

        class P(PlainProgress):
            def log_point(self, record):
                outer.count += 1
                if outer.count == outer.n:
                    raise KeyboardInterrupt

        return P()


@pytest.mark.parametrize("vmap", [False, True])
def test_interrupted_sweep_resumes_and_skips_finished_runs(tmp_path, monkeypatch, vmap):
    # Checkpoints every chunk, so an interrupted run continues from its latest one.
    sweep = _sweep(grid={"learning_rate": [0.05, 0.1]}, seeds=2, run={"checkpoint_every_env_steps": 16})
    reference = run_sweep(sweep, tmp_path / "ref", vmap=vmap, log=lambda _: None)
    assert reference.counts == {"completed": 4}

    out = tmp_path / "sweep"
    if vmap:
        # Two batches (max_batch 2); interrupt the second one at its first log point.
        sweep = dataclasses.replace(sweep, max_batch=2)
        seen = []

        def log(text):
            seen.append(text)
            if sum("env steps" in t and "x2" in t for t in seen) == 4:  # 2nd batch, 1st log point
                raise KeyboardInterrupt
    else:
        log = lambda _: None
        # 3 chunks and log points per run: the 8th log point is run 3's second.
        monkeypatch.setattr(runner, "_run_progress", _InterruptAt(2 * 3 + 2))
    with pytest.raises(KeyboardInterrupt):
        run_sweep(sweep, out, vmap=vmap, log=log)
    statuses = {r: s["status"] for r, s in _rows(out).items()}
    assert sorted(statuses.values()).count("completed") == 2
    unfinished = {r for r, s in statuses.items() if s != "completed"}
    assert {statuses[r] for r in unfinished} <= {"interrupted", "missing"}
    interrupted = {r for r in unfinished if statuses[r] == "interrupted"}
    assert len(interrupted) == (2 if vmap else 1)

    calls = []
    real_train, real = driver.train, batched.train_batch
    monkeypatch.setattr(runner, "_run_progress", PlainProgress)
    monkeypatch.setattr(driver, "train", lambda p, progress=None: calls.append(p.paths.root.name) or real_train(p, progress))
    monkeypatch.setattr(batched, "train_batch", lambda ms, log=None: calls.extend(m.paths.root.name for m in ms) or real(ms, log))
    resumed = run_sweep(sweep, out, vmap=vmap, log=lambda _: None)
    assert sorted(calls) == sorted(unfinished)
    assert sorted(resumed.skipped) == sorted(set(statuses) - unfinished)
    assert resumed.counts == {"completed": 4}
    # The restarted runs are the runs an uninterrupted sweep trains, record for record.
    for name in statuses:
        got = [{k: v for k, v in r.items() if not any(w in k for w in ("wall", "sps", "compile", "batch"))}
               for r in read_metrics(out / "runs" / name / "metrics.jsonl")]
        want = [{k: v for k, v in r.items() if not any(w in k for w in ("wall", "sps", "compile", "batch"))}
                for r in read_metrics(tmp_path / "ref" / "runs" / name / "metrics.jsonl")]
        assert got == want, name
    # The interrupted runs continued from their checkpoint at env step 16.
    for name in interrupted:
        doc = json.loads((out / "runs" / name / "config.json").read_text())
        assert [r["from_checkpoint"].rsplit("/", 1)[-1] for r in doc["resumes"]] == ["16"], name
    for name in unfinished - interrupted:
        assert "resumes" not in json.loads((out / "runs" / name / "config.json").read_text())
    # A third start trains nothing.
    calls.clear()
    assert run_sweep(sweep, out, vmap=vmap, log=lambda _: None).skipped == list(statuses)
    assert calls == []


def test_cli_sweep_dry_run_and_exit_codes(tmp_path, capsys):
    f = tmp_path / "s.toml"
    f.write_text('algo = "sweepfake"\npreset = "none"\ntasks = ["builtin:point_mass"]\nsteps = 32\nseeds = 2\n'
                 '[grid]\nlearning_rate = [0.05, 0.1]\n"run.num_envs" = [4, 8]\n')
    assert main(["sweep", str(f), "--out", str(tmp_path / "o"), "--dry-run"]) == errors.EXIT_OK
    text = capsys.readouterr().out
    assert "8 runs in 2 programs" in text  # num_envs changes shapes: one program per value
    assert not (tmp_path / "o").exists()
    assert main(["sweep", str(f), "--out", str(tmp_path / "o")]) == errors.EXIT_OK
    assert {r["status"] for r in _rows(tmp_path / "o").values()} == {"completed"}
    f.write_text('algo = "sweepfake"\ntasks = ["builtin:point_mass"]\nsteps = 32\n[grid]\n"run.num_envs" = [4, 100]\n')
    assert main(["sweep", str(f), "--out", str(tmp_path / "p")]) == errors.EXIT_SWEEP_FAILED
    assert "invalid" in capsys.readouterr().err
    f.write_text('algo = "sweepfake"\ntasks = ["builtin:point_mass"]\n[grid]\nlerning_rate = [1]\n')
    assert main(["sweep", str(f), "--out", str(tmp_path / "q")]) == errors.EXIT_SWEEP_FAILED
    assert "did you mean 'learning_rate'" in capsys.readouterr().err
    assert main(["sweep", str(tmp_path / "missing.toml")]) == errors.EXIT_USAGE


def _records(run_dir):
    return [{k: v for k, v in r.items() if not any(w in k for w in ("wall", "sps", "compile", "batch"))}
            for r in read_metrics(run_dir / "metrics.jsonl")]


def _tree_bytes(root):
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_existing_checkpoints_are_continued_or_kept_never_deleted(tmp_path):
    quiet = lambda _: None
    sweep = _sweep(seeds=1, steps=32, run={"checkpoint_every_env_steps": 16})
    out = tmp_path / "s"
    assert run_sweep(sweep, out, vmap=False, log=quiet).counts == {"completed": 1}
    (name,) = _rows(out)
    run_dir = out / "runs" / name

    # Raising the sweep's steps continues the completed run from its last checkpoint, and
    # gives the curve of a run trained to the new total in one go.
    longer = dataclasses.replace(sweep, steps=64)
    result = run_sweep(longer, out, vmap=False, log=quiet)
    assert result.counts == {"completed": 1} and result.trained == [name]
    doc = json.loads((run_dir / "config.json").read_text())
    assert [r["from_checkpoint"].rsplit("/", 1)[-1] for r in doc["resumes"]] == ["32"]
    assert doc["run"]["total_env_steps"] == 64
    run_sweep(longer, tmp_path / "ref", vmap=False, log=quiet)
    assert _records(run_dir) == _records(tmp_path / "ref" / "runs" / name)
    assert run_sweep(longer, out, vmap=False, log=quiet).skipped == [name]

    # Another base config under the same run name: reported invalid, naming the key; the
    # directory (summary included) is left byte for byte, and the sweep file put back
    # continues it.
    before = _tree_bytes(run_dir)
    changed = dataclasses.replace(longer, steps=96, algo_overrides={"iterations_per_chunk": 1})
    seen = []
    result = run_sweep(changed, out, vmap=False, log=seen.append)
    assert result.counts == {"invalid": 1} and result.trained == []
    message = _rows(out)[name]["message"]
    assert "iterations_per_chunk: 2 -> 1" in message and "files are kept" in message
    assert any("iterations_per_chunk" in line for line in seen)
    assert _tree_bytes(run_dir) == before
    assert run_sweep(changed, out, vmap=False, retry_failed=True, log=quiet).counts == {"invalid": 1}
    assert _tree_bytes(run_dir) == before

    # An unreadable newest checkpoint: kept and reported, not restarted from scratch.
    newest = max((run_dir / "checkpoints").iterdir(), key=lambda p: int(p.name) if p.name.isdigit() else -1)
    for f in newest.rglob("*"):
        if f.is_file():
            f.write_bytes(b"garbage")
    before = _tree_bytes(run_dir)
    longest = dataclasses.replace(longer, steps=96)
    result = run_sweep(longest, out, vmap=False, log=quiet)
    assert result.counts == {"invalid": 1}
    assert "cannot continue" in _rows(out)[name]["message"]
    assert _tree_bytes(run_dir) == before


def test_a_failed_batch_continues_its_members_from_their_checkpoints(tmp_path, monkeypatch):
    quiet = lambda _: None
    sweep = _sweep(seeds=2, steps=32, run={"checkpoint_every_env_steps": 16})
    out = tmp_path / "s"
    run_sweep(sweep, out, vmap=True, log=quiet)
    longer = dataclasses.replace(sweep, steps=64)
    run_sweep(longer, tmp_path / "ref", vmap=True, log=quiet)

    def failing_batch(members, log=None):  # as train_batch does when it raises: every member marked "error"
        for m in members:
            doc = json.loads(m.paths.summary.read_text())
            doc.update(status="error", message="RuntimeError: injected batch failure")
            m.paths.summary.write_text(json.dumps(doc))
        raise RuntimeError("injected batch failure")

    monkeypatch.setattr(batched, "train_batch", failing_batch)
    seen = []
    result = run_sweep(longer, out, vmap=True, log=seen.append)
    assert any("training them one by one" in line for line in seen)
    assert result.counts == {"completed": 2}
    for name in _rows(out):
        doc = json.loads((out / "runs" / name / "config.json").read_text())
        assert [r["from_checkpoint"].rsplit("/", 1)[-1] for r in doc["resumes"]] == ["32"], name
        # One by one against vmapped: the same numbers up to float32 reduction order.
        got, want = _records(out / "runs" / name), _records(tmp_path / "ref" / "runs" / name)
        assert [sorted(r) for r in got] == [sorted(r) for r in want], name
        assert [r["env_steps"] for r in got] == [16, 32, 48, 64]
        for g, w in zip(got, want):
            assert g == pytest.approx(w, rel=1e-5, abs=1e-6), name
