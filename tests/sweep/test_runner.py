"""Sweeps end to end on the tiny fake algorithm: failure isolation, resume, summary, CLI."""

import csv
import dataclasses
import json
import re
import signal

import pytest

from mpo_jax.runs import errors, loop, prepare, stop_signals
from mpo_jax.runs.errors import UsageError
from mpo_jax.cli.main import main
from mpo_jax.runs.metrics import read_metrics
from mpo_jax.runs.progress import PlainProgress
from mpo_jax.sweep import parse_sweep, run_sweep
from mpo_jax.sweep import batched, runner


def _rows(out):
    with open(out / "summary.csv") as f:
        return {r["run"]: r for r in csv.DictReader(f)}


def _sweep_doc(**kw):
    doc = {"algo": "sweepfake", "preset": "none", "tasks": ["builtin:point_mass"], "steps": 48, "seeds": 2}
    doc.update(kw)
    return doc


def _sweep(**kw):
    return parse_sweep(_sweep_doc(**kw), name="t")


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
    real_train, real = loop.train, batched.train_batch
    monkeypatch.setattr(runner, "_run_progress", PlainProgress)
    monkeypatch.setattr(loop, "train", lambda p, progress=None: calls.append(p.paths.root.name) or real_train(p, progress))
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
    assert main(["sweep", str(f), "--out", str(tmp_path / "q")]) == errors.EXIT_USAGE  # refused as the file is read
    err = capsys.readouterr().err
    assert "s.toml.grid.lerning_rate: unknown config key" in err and "did you mean 'learning_rate'" in err
    assert not (tmp_path / "q").exists()
    assert main(["sweep", str(tmp_path / "missing.toml")]) == errors.EXIT_USAGE
    # A dry run applies the launcher's checks too: preset "auto" (the default) with Ray.
    f.write_text('algo = "sweepfake"\ntasks = ["builtin:point_mass"]\nsteps = 32\n')
    assert main(["sweep", str(f), "--out", str(tmp_path / "r"), "--dry-run", "--launcher", "ray"]) == errors.EXIT_USAGE
    assert 'preset "auto" is not allowed with --launcher ray' in capsys.readouterr().err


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

    # An unreadable newest checkpoint without a checksum manifest (one that verifies would be
    # passed over for the one before): kept and reported, not restarted from scratch.
    newest = max((run_dir / "checkpoints").iterdir(), key=lambda p: int(p.name) if p.name.isdigit() else -1)
    (newest / "mpo_jax_checksums.json").unlink()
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


def test_a_restart_checks_finished_and_invalid_runs_against_the_sweep_file(tmp_path):
    quiet = lambda _: None
    # (a) An impossible value marks the run invalid; once the file is fixed the next start
    # trains it (it used to count as "already finished" and keep the old message). A typo
    # in a key is refused when the file is read, naming the table.
    with pytest.raises(UsageError, match=r"sweep.config.lerning_rate: unknown sweepfake config key.*did you mean"):
        _sweep(seeds=1, steps=32, config={"lerning_rate": 0.1})
    # A sweep none of whose runs is valid is refused before anything is written.
    out = tmp_path / "a"
    with pytest.raises(UsageError, match=r"none of its 1 runs is valid; the first, .*learning_rate=-0.1 is invalid"):
        run_sweep(_sweep(seeds=1, steps=32, config={"learning_rate": -0.1}), out, log=quiet)
    assert not out.exists()
    # One invalid run among valid ones is recorded, and validated again on the next start.
    grid = {"run.num_envs": [4, 8]}
    first = run_sweep(_sweep(seeds=1, steps=32, grid=grid, config={"max_envs": 4}), out, log=quiet)
    assert first.counts == {"completed": 1, "invalid": 1}
    wide = next(r["run"] for r in first.rows if r["hp:run.num_envs"] == 8)
    assert "exceeds max_envs=4" in _rows(out)[wide]["message"]
    fixed = run_sweep(_sweep(seeds=1, steps=32, grid=grid, config={"max_envs": 8}), out, log=quiet)
    rows = _rows(out)
    assert fixed.trained == [wide] and rows[wide]["status"] == "completed" and rows[wide]["message"] == ""
    narrow = next(name for name in rows if name != wide)  # finished under max_envs=4: kept, not passed off
    assert rows[narrow]["status"] == "invalid" and "max_envs: 4 -> 8" in rows[narrow]["message"]

    # (b) A completed run and a sweep file edited in [config] / [run] (same steps): the
    # run is reported invalid naming the keys, its files stay byte for byte, and putting
    # the file back skips it again.
    out = tmp_path / "b"
    sweep = _sweep(seeds=1, steps=32, config={"learning_rate": 0.05})
    assert run_sweep(sweep, out, log=quiet).counts == {"completed": 1}
    (name,) = _rows(out)
    before = _tree_bytes(out / "runs" / name)
    edited = _sweep(seeds=1, steps=32, config={"learning_rate": 0.5, "iterations_per_chunk": 1}, run={"num_envs": 8})
    seen = []
    result = run_sweep(edited, out, log=seen.append)
    assert result.counts == {"invalid": 1} and result.skipped == [] and result.trained == []
    message = _rows(out)[name]["message"]
    for part in ("run.num_envs: 4 -> 8", "iterations_per_chunk: 2 -> 1", "learning_rate: 0.05 -> 0.5", "files are kept"):
        assert part in message
    assert any("learning_rate: 0.05 -> 0.5" in line for line in seen)
    assert _tree_bytes(out / "runs" / name) == before
    # A sweep file that became invalid for a finished run: reported, files kept.
    assert "learning_rate=-0.5 is invalid" in run_sweep(_sweep(seeds=1, steps=32, config={"learning_rate": -0.5}), out,
                                                        log=quiet).rows[0]["message"]
    assert _tree_bytes(out / "runs" / name) == before
    again = run_sweep(sweep, out, log=quiet)
    assert again.counts == {"completed": 1} and again.skipped == [name]

    # (c) A NaN run whose config was changed is not passed off as the new config's result.
    out = tmp_path / "c"
    assert run_sweep(_sweep(seeds=1, steps=32, config={"poison": 1.0}), out, log=quiet).counts == {"nan": 1}
    result = run_sweep(_sweep(seeds=1, steps=32, config={"poison": 1.0, "learning_rate": 0.2}), out, log=quiet)
    assert result.counts == {"invalid": 1} and "learning_rate: 0.05 -> 0.2" in result.rows[0]["message"]


def test_an_out_directory_that_cannot_take_the_sweep_is_refused_before_writing(tmp_path, capsys):
    quiet = lambda _: None
    sweep = _sweep(seeds=1, steps=32)
    afile = tmp_path / "afile"
    afile.write_text("x")
    with pytest.raises(UsageError, match="exists and is not a directory"):
        run_sweep(sweep, afile, log=quiet)
    assert afile.read_text() == "x"
    other = tmp_path / "other"  # a finished sweep of another name
    assert run_sweep(parse_sweep({**_sweep_doc(seeds=1, steps=32)}, name="u"), other, log=quiet).counts == {
        "completed": 1}
    before = _tree_bytes(other)
    with pytest.raises(UsageError, match="holds the sweep 'u', not 't'"):
        run_sweep(sweep, other, log=quiet)
    run = other / "runs" / next(iter(_rows(other)))  # a training run's directory
    with pytest.raises(UsageError, match="is a training run's directory"):
        run_sweep(sweep, run, log=quiet)
    (other / "sweep.json").write_text("{not json")
    with pytest.raises(UsageError, match="sweep.json cannot be read") as e:
        run_sweep(parse_sweep(_sweep_doc(seeds=1, steps=32), name="u"), other, log=quiet)
    assert '{"sweep": {"name": "u"}}' in str(e.value)
    clutter = tmp_path / "clutter"
    clutter.mkdir()
    (clutter / "notes.txt").write_text("mine")
    with pytest.raises(UsageError, match="non-empty directory that holds no sweep"):
        run_sweep(sweep, clutter, log=quiet)
    assert sorted(p.name for p in clutter.iterdir()) == ["notes.txt"]
    assert {k: v for k, v in _tree_bytes(other).items() if k != "sweep.json"} == {
        k: v for k, v in before.items() if k != "sweep.json"}
    (other / "sweep.json").write_text('{"sweep": {"name": "u"}}')  # as the message says: the sweep continues
    again = run_sweep(parse_sweep(_sweep_doc(seeds=1, steps=32), name="u"), other, log=quiet)
    assert again.counts == {"completed": 1} and len(again.skipped) == 1
    # The CLI turns these into exit code 2 with the message, no traceback.
    spec_file = tmp_path / "t.toml"
    spec_file.write_text('name = "t"\nalgo = "sweepfake"\npreset = "none"\ntasks = ["builtin:point_mass"]\n'
                         'steps = 32\nseeds = 1\n')
    assert main(["sweep", str(spec_file), "--out", str(afile)]) == errors.EXIT_USAGE
    err = capsys.readouterr().err
    assert "exists and is not a directory" in err and "Traceback" not in err


def test_a_retried_nan_run_starts_afresh_and_its_old_directory_is_kept(tmp_path):
    quiet = lambda _: None
    sweep = _sweep(seeds=1, steps=48, run={"checkpoint_every_env_steps": 16}, grid={"poison": [0.0, 1.0]})
    assert run_sweep(sweep, tmp_path, log=quiet).counts == {"completed": 1, "nan": 1}
    name = next(r for r, row in _rows(tmp_path).items() if row["status"] == "nan")
    before = _tree_bytes(tmp_path / "runs" / name)
    result = run_sweep(sweep, tmp_path, retry_failed=True, log=quiet)
    assert result.trained == [name] and result.counts == {"completed": 1, "nan": 1}
    assert _tree_bytes(tmp_path / "retried" / f"{name}.1") == before
    assert "resumes" not in json.loads((tmp_path / "runs" / name / "config.json").read_text())


def test_runs_on_several_devices_are_not_vmapped(tmp_path, monkeypatch):
    # A vmapped program builds its trainers without `devices`: on a host where a run's
    # devices resolve to 2 (stand-in: resolve_devices patched after validation), the
    # runs must train one by one (they used to share one single-device program).
    from mpo_jax.sweep.spec import expand

    sweep = _sweep(seeds=2, steps=32, run={"devices": 0})
    specs = expand(sweep)
    prepared = [(s, runner.prepare_spec(s, tmp_path / "runs" / s.name)) for s in specs]
    one = [(s, runner.prepare_spec(s, tmp_path / "one" / s.name)) for s in expand(_sweep(seeds=2, steps=32, run={"devices": 1}))]
    assert [len(u) for u in runner.plan_units(prepared, vmap=True)] == [2]
    monkeypatch.setattr(prepare, "resolve_devices", lambda algorithm, run: 2 if run.devices == 0 else 1)
    assert [len(u) for u in runner.plan_units(prepared, vmap=True)] == [1, 1]
    assert [len(u) for u in runner.plan_units(one, vmap=True)] == [2]  # devices=1: still one program
    # A unit planned elsewhere (a Ray worker sees its own devices) is checked again.
    monkeypatch.setattr(batched, "train_batch", lambda *a, **k: pytest.fail("vmapped a multi-device unit"))
    seen = []
    statuses = runner.execute_unit([s for s, _ in prepared], tmp_path, vmap=True,
                                   prepared=[p for _, p in prepared], log=seen.append)
    assert statuses == {s.name: "completed" for s in specs}
    assert any("several devices" in line for line in seen)


def test_preset_auto_is_refused_with_the_ray_launcher(tmp_path):
    with pytest.raises(errors.UsageError, match=r'preset "auto" is not allowed with --launcher ray.*preset = "gpu"'):
        run_sweep(_sweep(preset="auto"), tmp_path / "o", launcher="ray", log=lambda _: None)
    assert not (tmp_path / "o").exists()


def test_a_crashed_ray_trial_leaves_its_runs_to_continue_and_is_not_hidden(tmp_path, monkeypatch):
    import mpo_jax.sweep.ray_launcher as launcher

    quiet = lambda _: None
    sweep = _sweep(seeds=2, steps=32, run={"checkpoint_every_env_steps": 16})
    out = tmp_path / "s"
    assert run_sweep(sweep, out, vmap=False, log=quiet).counts == {"completed": 2}
    longer = dataclasses.replace(sweep, steps=64, seeds=(0, 1, 2))
    run_sweep(longer, tmp_path / "ref", vmap=False, log=quiet)
    names = [r.name for r in runner.expand(longer)]
    kept = {n: _tree_bytes(out / "runs" / n) for n in names[:2]}

    def crashing(units, out_, vmap, on_crash=None, **kw):  # every worker dies before writing anything
        if on_crash is None:  # the launcher's own default
            return {s.name: "error" for u in units for s in u}
        return {k: v for u in units for k, v in on_crash(u, "ActorDiedError: the worker died").items()}

    monkeypatch.setattr(launcher, "run_units_on_ray", crashing)
    result = run_sweep(longer, out, launcher="ray", vmap=False, log=quiet)
    # The stale "completed" summaries of the first two runs no longer hide the crash.
    assert result.counts == {"interrupted": 3}
    rows = _rows(out)
    assert "the worker died" in rows[names[0]]["message"] and "continues from its latest checkpoint" in rows[names[0]]["message"]
    assert "starts afresh" in rows[names[2]]["message"]
    for n in names[:2]:
        now = _tree_bytes(out / "runs" / n)
        assert {k: v for k, v in now.items() if k != "summary.json"} == {k: v for k, v in kept[n].items()
                                                                         if k != "summary.json"}
        doc = json.loads(now["summary.json"])
        assert doc["previous_summary"] == json.loads(kept[n]["summary.json"])
    # A run marked "error" by a crash (as the launcher did before) with checkpoints:
    # --retry-failed continues it instead of deleting its checkpoints.
    legacy = out / "runs" / names[1] / "summary.json"
    legacy.write_text(json.dumps({"status": "error", "message": "the Ray trial failed"}))
    monkeypatch.undo()
    resumed = run_sweep(longer, out, vmap=False, retry_failed=True, log=quiet)
    assert resumed.counts == {"completed": 3} and sorted(resumed.trained) == sorted(names)
    for n in names:
        doc = json.loads((out / "runs" / n / "config.json").read_text())
        froms = [r["from_checkpoint"].rsplit("/", 1)[-1] for r in doc.get("resumes", [])]
        assert froms == (["32"] if n in names[:2] else []), n
        assert _records(out / "runs" / n) == _records(tmp_path / "ref" / "runs" / n), n


def test_a_finished_run_saved_before_a_field_existed_compares_at_its_legacy_value(tmp_path, monkeypatch):
    # As V-MPO's dual_parametrization: a field added later whose old behaviour is declared in
    # LEGACY_DEFAULTS. A finished run without the key was trained with the legacy value.
    config_cls = prepare.get_algorithm("sweepfake").config_cls
    quiet = lambda _: None
    out = tmp_path / "legacy"
    assert run_sweep(_sweep(seeds=1, steps=32), out, log=quiet).counts == {"completed": 1}
    (name,) = _rows(out)
    run_dir = out / "runs" / name
    for path in [run_dir / "config.json", *run_dir.glob("checkpoints/*/host/metadata")]:
        doc = json.loads(path.read_text())
        algo = doc["algo_config"] if "algo_config" in doc else doc["config"]["algo_config"]
        del algo["max_envs"]
        path.write_text(json.dumps(doc))
    monkeypatch.setattr(config_cls, "LEGACY_DEFAULTS", {"max_envs": 32}, raising=False)
    before = _tree_bytes(run_dir)
    same = run_sweep(_sweep(seeds=1, steps=32, config={"max_envs": 32}), out, log=quiet)
    assert same.counts == {"completed": 1} and same.skipped == [name]
    other = run_sweep(_sweep(seeds=1, steps=32), out, log=quiet)  # the field's new default, 64
    assert other.counts == {"invalid": 1} and "max_envs: 32 -> 64" in _rows(out)[name]["message"]
    assert _tree_bytes(run_dir) == before


class _StopAtLogPoint(PlainProgress):
    """Progress (and log) that asks for a stop, as SIGTERM does, at the ``N``-th log point
    overall: a run's own log points, or a batch's "env steps" lines."""

    N = 2
    seen = 0

    def _count(self):
        type(self).seen += 1
        if type(self).seen == self.N:
            stop_signals.request(signal.SIGTERM)

    def log_point(self, record):
        super().log_point(record)
        self._count()

    def message(self, text):
        super().message(text)
        if re.search(r" x\d+: \d+/\d+ env steps", text):
            self._count()


@pytest.mark.parametrize("vmap", [False, True])
def test_a_stop_signal_ends_the_sweep_with_checkpoints_and_the_next_start_finishes_it(tmp_path, monkeypatch, capsys,
                                                                                     vmap):
    doc = _sweep_doc(grid={"learning_rate": [0.05, 0.1]}, steps=48)
    reference = run_sweep(parse_sweep(doc, name="t"), tmp_path / "ref", vmap=vmap, log=lambda _: None)
    assert reference.counts == {"completed": 4}
    spec_file = tmp_path / "t.toml"
    spec_file.write_text('name = "t"\nalgo = "sweepfake"\npreset = "none"\ntasks = ["builtin:point_mass"]\n'
                         'steps = 48\nseeds = 2\n[grid]\nlearning_rate = [0.05, 0.1]\n')
    out = tmp_path / "sweep"
    monkeypatch.setattr(_StopAtLogPoint, "seen", 0)
    monkeypatch.setattr(runner, "PlainProgress", _StopAtLogPoint)
    monkeypatch.setattr(runner, "_run_progress", _StopAtLogPoint)
    capsys.readouterr()
    argv = ["sweep", str(spec_file), "--out", str(out)] + ([] if vmap else ["--no-vmap"])
    assert main(argv) == 143
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == (f"mpo-jax: sweep stopped by SIGTERM: 4 run(s) not finished (each continues from its latest "
                       f"checkpoint); continue with: mpo-jax sweep {spec_file} --out {out}")
    rows = _rows(out)
    stopped = {name for name, row in rows.items() if row["status"] == "interrupted"}
    assert len(stopped) == (4 if vmap else 1)  # one by one, the others never started
    assert {row["status"] for name, row in rows.items() if name not in stopped} <= {"missing"}
    for name in stopped:
        summary = json.loads((out / "runs" / name / "summary.json").read_text())
        assert summary["env_steps"] == 32 and summary["last_checkpoint"].endswith("/checkpoints/32")
        assert "stopped by SIGTERM at env step 32" in summary["message"]
    md = (out / "summary.md").read_text()
    assert md.count("| 0 / 2 | 0 |") == 2  # per variant: nothing completed, nothing failed (interrupted)
    monkeypatch.setattr(runner, "PlainProgress", PlainProgress)
    monkeypatch.setattr(runner, "_run_progress", PlainProgress)
    assert main(argv) == 0
    for name in rows:
        got = [{k: v for k, v in r.items() if not any(w in k for w in ("wall", "sps", "compile", "batch"))}
               for r in read_metrics(out / "runs" / name / "metrics.jsonl")]
        want = [{k: v for k, v in r.items() if not any(w in k for w in ("wall", "sps", "compile", "batch"))}
                for r in read_metrics(tmp_path / "ref" / "runs" / name / "metrics.jsonl")]
        assert got == want, name
    for name in stopped:
        doc = json.loads((out / "runs" / name / "config.json").read_text())
        assert [r["from_checkpoint"].rsplit("/", 1)[-1] for r in doc["resumes"]] == ["32"]
