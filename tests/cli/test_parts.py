"""Unit tests of the run engine's parts: registry, metrics sinks, progress display, checkpoints, plots."""

from __future__ import annotations

import dataclasses
import io
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpo_jax.agents import registry
from mpo_jax.runs.checkpoint import CheckpointStore, abstract_state, describe_mismatch
from mpo_jax.runs.errors import UsageError
from mpo_jax.runs.metrics import MetricsFileError, MetricsWriter, first_non_finite, read_metrics, truncate_metrics
from mpo_jax.runs.plots import plot_learning_curve, return_band
from mpo_jax.runs.progress import PlainProgress, RichProgress, format_log_line, make_progress


def test_unknown_algorithm_lists_available():
    with pytest.raises(ValueError) as e:
        registry.get_algorithm("mpoo")
    msg = str(e.value)
    assert "unknown algorithm 'mpoo'" in msg and "fake" in msg


def test_register_and_get():
    @dataclasses.dataclass(frozen=True)
    class C:
        x: int = 1

    algo = registry.register_algorithm("tmp_algo", C, lambda c, e, ee: None, {"num_envs": 2})
    try:
        assert registry.get_algorithm("tmp_algo") is algo
        assert algo.default_run_overrides["num_envs"] == 2
        assert "tmp_algo" in registry.available_algorithms()
    finally:
        registry.unregister_algorithm("tmp_algo")
    with pytest.raises(TypeError):
        registry.register_algorithm("bad", dict, lambda: None)


def test_mpo_module_contract():
    mpo = registry.get_algorithm("mpo")
    assert dataclasses.is_dataclass(mpo.config_cls) and callable(mpo.make_trainer)
    assert mpo.config_cls() == mpo.config_cls()


def test_metrics_writer_and_truncate(tmp_path):
    path = tmp_path / "metrics.jsonl"
    with MetricsWriter(path, tmp_path / "tb") as w:
        for step in (10, 20, 30):
            w.write({"env_steps": step, "loss/x": np.float32(step / 10), "eval/return_std": float("nan"),
                     "train/iteration": np.int32(step)})
    recs = read_metrics(path)
    assert [r["env_steps"] for r in recs] == [10, 20, 30]
    assert recs[0]["eval/return_std"] is None and recs[0]["train/iteration"] == 10
    assert any(p.name.startswith("events.out.tfevents") for p in (tmp_path / "tb").iterdir())
    with open(path, "a") as f:
        f.write('{"env_steps": 40, "loss')  # torn line
    assert len(read_metrics(path)) == 3
    assert truncate_metrics(path, 20) == 2
    assert [r["env_steps"] for r in read_metrics(path)] == [10, 20]
    assert truncate_metrics(path, 20) == 0
    # A damaged line before the last is not a crash's torn write: refused, file untouched.
    lines = path.read_text().splitlines()
    path.write_text("\n".join([lines[0][:-5], lines[1], '{"env_steps": 30}']) + "\n")
    before = path.read_text()
    assert [r["env_steps"] for r in read_metrics(path)] == [20, 30]  # readers still skip it
    with pytest.raises(MetricsFileError, match=r"line\(s\) 1 are not JSON objects"):
        truncate_metrics(path, 20)
    assert path.read_text() == before
    with pytest.raises(KeyError):
        MetricsWriter(tmp_path / "m2.jsonl").write({"loss": 1.0})


def test_first_non_finite():
    assert first_non_finite({"a": np.float32(1.0), "b": np.int32(3)}) is None
    key, value = first_non_finite({"z": np.float32(np.inf), "loss/critic": np.array([1.0, np.nan])})
    assert key == "loss/critic" and np.isnan(value)


def test_progress_selection_and_lines():
    stream = io.StringIO()
    progress = make_progress(enabled=True, stream=stream)  # StringIO is not a terminal
    assert isinstance(progress, PlainProgress)
    progress.start(1000, 0)
    progress.log_point({"env_steps": 500, "train/iteration": 5, "train/sps": 12345.0, "eval/return_mean": 1.5,
                        "eval/return_std": 0.5, "loss/critic": 0.25})
    line = stream.getvalue()
    assert "500/1e+03" not in line and "env_steps 500/1k (50%)" in line
    assert "sps 12.3k" in line and "eval 1.5 +- 0.5" in line and "loss/critic 0.25" in line
    assert "compile" in format_log_line({"env_steps": 1, "train/compile_s": 2.0}, 10)


def test_rich_progress_runs_on_any_stream():
    stream = io.StringIO()
    progress = RichProgress(stream)
    progress.start(100, 10)
    progress.update(50, sps=1000.0, eval_return=3.0)
    progress.log_point({"env_steps": 50, "eval/return_mean": 3.0})
    progress.message("hello")
    progress.close()
    assert "hello" in stream.getvalue()


def test_plot(tmp_path):
    assert not plot_learning_curve([{"env_steps": 1, "loss": 1.0}], tmp_path / "a.png")
    recs = [{"env_steps": s, "eval/return_mean": float(s), "eval/return_std": 1.0} for s in (10, 20, 30)]
    assert plot_learning_curve(recs, tmp_path / "b.png", title="t")
    assert (tmp_path / "b.png").read_bytes()[:4] == b"\x89PNG"


def test_the_plot_band_spans_the_returns_seen_not_mean_plus_std():
    # 7 episodes at the task's maximum 1000 and one at 0: mean 875, std 331; mean + std
    # (1206) is a return no episode had. The band is the episodes' min-max.
    returns = np.array([1000.0] * 7 + [0.0])
    rec = {"env_steps": 10, "eval/return_mean": float(returns.mean()), "eval/return_std": float(returns.std()),
           "eval/return_min": float(returns.min()), "eval/return_max": float(returns.max())}
    assert rec["eval/return_mean"] + rec["eval/return_std"] > 1000
    assert return_band([rec, {"env_steps": 15, "loss/x": 1.0}, dict(rec, env_steps=20)]) == ([10, 20], [0.0, 0.0],
                                                                                             [1000.0, 1000.0])
    without = {k: v for k, v in rec.items() if k not in ("eval/return_min", "eval/return_max")}
    assert return_band([rec, dict(without, env_steps=20)]) is None  # no band rather than an invented one


def _init(key):
    return {"w": jax.random.normal(key, (3, 2)), "key": key, "n": jnp.zeros((), jnp.int32),
            "nested": (jnp.ones(4), {"b": jnp.zeros((2,), jnp.float32)})}


def test_checkpoint_round_trip_and_mismatch(tmp_path):
    key = jax.random.PRNGKey(0)
    state = _init(key)
    store = CheckpointStore(tmp_path / "ck", keep=2)
    for step in (1, 2, 3):
        store.save(step, jax.tree.map(lambda x: x + step if x.dtype != jnp.uint32 else x, state), {"eval_counter": step})
    store.wait()
    assert store.steps() == [2, 3]
    target = abstract_state(_init, key)
    restored, host = store.restore(3, target)
    store.close()
    assert host["eval_counter"] == 3
    np.testing.assert_array_equal(restored["w"], state["w"] + 3)
    assert restored["key"].dtype == jnp.uint32

    assert describe_mismatch(target, target) is None
    bad = dict(target, w=jax.ShapeDtypeStruct((3, 5), jnp.float32))
    assert "'w' has shape (3, 2) in the checkpoint, (3, 5) expected" in describe_mismatch(bad, target)
    extra = dict(target, more=jax.ShapeDtypeStruct((1,), jnp.float32))
    assert "'more' is missing from the checkpoint" in describe_mismatch(extra, target)
    store = CheckpointStore(tmp_path / "ck", keep=2, read_only=True)
    with pytest.raises(UsageError, match="does not match"):
        store.restore(3, abstract_state(lambda k: dict(_init(k), more=jnp.zeros(1)), key))
    with pytest.raises(UsageError, match="does not exist"):
        store.restore(7, target)


def test_a_read_only_store_lists_again_when_a_step_vanishes_while_it_opens(tmp_path, monkeypatch):
    """``mpo-jax eval`` beside a training process: orbax lists the steps, then stats each one,
    and the trainer's keep rotation can delete one in between (FileNotFoundError from orbax)."""
    import shutil

    import orbax.checkpoint as ocp

    key = jax.random.PRNGKey(0)
    store = CheckpointStore(tmp_path / "ck", keep=3)
    for step in (1, 2, 3):
        store.save(step, _init(key), {"eval_counter": step})
    store.wait()
    store.close()
    real = ocp.CheckpointManager
    calls = []

    def racing(directory, *args, **kwargs):
        calls.append(directory)
        if len(calls) == 1:  # the rotation deletes step 1 after orbax listed it
            shutil.rmtree(tmp_path / "ck" / "1")
            raise FileNotFoundError(f"[Errno 2] No such file or directory: '{tmp_path / 'ck' / '1'}'")
        return real(directory, *args, **kwargs)

    monkeypatch.setattr(ocp, "CheckpointManager", racing)
    reader = CheckpointStore(tmp_path / "ck", read_only=True)
    assert len(calls) == 2 and reader.steps() == [2, 3]
    reader.close()
    calls.clear()

    def always_missing(directory, *args, **kwargs):
        calls.append(directory)
        raise FileNotFoundError("gone")

    monkeypatch.setattr(ocp, "CheckpointManager", always_missing)
    with pytest.raises(FileNotFoundError):
        CheckpointStore(tmp_path / "ck", read_only=True)
    assert len(calls) == 5  # a bounded number of tries
    calls.clear()
    with pytest.raises(FileNotFoundError):
        CheckpointStore(tmp_path / "ck", keep=3)  # a writer does not retry
    assert len(calls) == 1


def test_opening_for_writing_removes_torn_saves_and_exits_quietly(tmp_path):
    """A torn save's temporary directory is gone when the store's constructor returns, and
    a process that opens and closes a store at once (a refused resume) exits without an
    orbax traceback (orbax's own tmp cleanup ran in a thread that outlived close())."""
    import subprocess
    import sys

    ck = tmp_path / "ck"
    (ck / "8.orbax-checkpoint-tmp-1765900000000000" / "state").mkdir(parents=True)
    (ck / "notes").mkdir()  # not orbax's: left alone
    CheckpointStore(ck).close()
    assert sorted(p.name for p in ck.iterdir()) == ["notes"]
    code = "import sys; from mpo_jax.runs.checkpoint import CheckpointStore; CheckpointStore(sys.argv[1]).close()"
    for _ in range(2):
        done = subprocess.run([sys.executable, "-c", code, str(tmp_path / "empty")], capture_output=True, text=True,
                              timeout=120)
        assert done.returncode == 0 and "Traceback" not in done.stderr, done.stderr


def test_typed_keys_are_refused():
    with pytest.raises(UsageError, match="typed PRNG key"):
        abstract_state(lambda k: {"key": jax.random.key(0)}, jax.random.PRNGKey(0))


def test_summary_is_json(tmp_path):
    # write_json is atomic and leaves no temp file behind.
    from mpo_jax.runs.run_dir import write_json

    write_json(tmp_path / "s.json", {"a": 1, "p": tmp_path})
    assert json.loads((tmp_path / "s.json").read_text())["a"] == 1
    assert [p.name for p in tmp_path.iterdir()] == ["s.json"]


def test_sweep_max_batch_must_not_be_negative(tmp_path, capsys):
    from mpo_jax.cli.main import main

    assert main(["sweep", str(tmp_path / "any.toml"), "--max-batch", "-1", "--dry-run"]) == 2
    assert "argument --max-batch: -1 is invalid; allowed: an integer >= 0 (0: no limit)" in capsys.readouterr().err


def test_a_checkpoint_with_a_renamed_leaf_is_read_and_converted(tmp_path):
    # V-MPO checkpoints written before PopArt held the variance store its second moment:
    # they restore into the new state with variance = second_moment - mean^2.
    from mpo_jax.agents.vmpo.popart import PopArtStats

    old = {"w": jnp.arange(3.0), "popart": {"mean": jnp.float32(2.0), "second_moment": jnp.float32(29.0),
                                            "count": jnp.int32(4)}}
    store = CheckpointStore(tmp_path / "ck")
    store.save(7, old, {})
    store.wait()

    def new_init(key):
        return {"w": jnp.zeros(3), "popart": PopArtStats(jnp.zeros(()), jnp.ones(()), jnp.zeros((), jnp.int32))}

    restored, _ = store.restore(7, abstract_state(new_init, jax.random.PRNGKey(0)))
    store.close()
    assert isinstance(restored["popart"], PopArtStats)
    np.testing.assert_allclose(restored["popart"].variance, 25.0)
    np.testing.assert_allclose(restored["popart"].std, 5.0)
    assert float(restored["popart"].mean) == 2.0 and int(restored["popart"].count) == 4
    np.testing.assert_array_equal(restored["w"], np.arange(3.0))
