"""``--logger``: metrics.jsonl always, TensorBoard and W&B (offline) mirroring the same metric
names with the config; bad lists and a missing or refusing W&B reported before anything trains."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

from mpo_jax.cli.main import main
from mpo_jax.runs.metrics import MetricsWriter, read_metrics

def _import_logfiles():
    """tests/cli/logfiles.py (the test folder is not a package)."""
    spec = importlib.util.spec_from_file_location("mpo_jax_test_logfiles", Path(__file__).with_name("logfiles.py"))
    module = sys.modules.setdefault(spec.name, importlib.util.module_from_spec(spec))
    if not hasattr(module, "wandb_run"):
        spec.loader.exec_module(module)
    return module


logfiles = _import_logfiles()

INTERVALS = ["log_every_env_steps=48", "eval_every_env_steps=48"]


def train(out: Path, steps: int, *extra: str) -> int:
    return main(["train", "--algo", "fake", "--steps", str(steps), "--out", str(out), "--no-progress",
                 *extra, "--set", *INTERVALS])


@pytest.fixture
def wandb_offline(monkeypatch, tmp_path):
    pytest.importorskip("wandb", reason="wandb is in the test extra: pip install -e '.[test]'")
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_SILENT", "true")
    monkeypatch.setenv("WANDB_PROJECT", "mpo_jax_tests")
    monkeypatch.setenv("WANDB_CONFIG_DIR", str(tmp_path / "wandb_config"))
    monkeypatch.setenv("WANDB_CACHE_DIR", str(tmp_path / "wandb_cache"))
    monkeypatch.setenv("WANDB_DATA_DIR", str(tmp_path / "wandb_data"))
    yield
    _wandb_teardown()


def _wandb_teardown() -> None:
    """Ends this process's W&B service: its settings (the mode) are read once per service."""
    import wandb

    wandb.teardown()


def _numbers(record: dict) -> dict:
    return {k: v for k, v in record.items() if v is not None and k != "env_steps"}


def test_wandb_and_tensorboard_mirror_metrics_jsonl_with_the_config(tmp_path, wandb_offline, capsys):
    run = tmp_path / "run"
    assert train(run, 96, "--logger", "tensorboard,wandb") == 0
    out = capsys.readouterr().out
    doc = json.loads((run / "config.json").read_text())
    assert doc["loggers"] == ["jsonl", "tensorboard", "wandb"]
    run_id = doc["wandb"]["id"]
    assert doc["wandb"]["project"] == "mpo_jax_tests"
    assert f"logging to W&B run {run_id} offline in {run}/wandb/offline-run-" in out

    records = read_metrics(run / "metrics.jsonl")
    assert [r["env_steps"] for r in records] == [48, 96]
    wb = logfiles.wandb_run(run)
    assert wb["ids"] == [run_id] and wb["project"] == "mpo_jax_tests"
    assert wb["config"]["algo"] == "fake" and wb["config"]["run"]["total_env_steps"] == 96
    assert wb["config"]["algo_config"]["learning_rate"] == doc["algo_config"]["learning_rate"]
    logged = [h for h in wb["history"] if "env_steps" in h]
    assert [h["env_steps"] for h in logged] == [48, 96]
    for record, h in zip(records, logged):  # the same names and values (W&B adds _step, _runtime, _timestamp)
        assert {k: v for k, v in h.items() if not k.startswith("_") and k != "env_steps"} == \
            pytest.approx(_numbers(record))
    assert wb["summary"]["status"] == "completed" and wb["summary"]["eval/return_mean"] == \
        pytest.approx(records[-1]["eval/return_mean"])

    tb = logfiles.tensorboard_values(run / "tb")
    for record in records:
        for key, value in _numbers(record).items():
            if not isinstance(value, bool):
                assert (record["env_steps"], pytest.approx(value, rel=1e-6)) in tb[key], key
    assert '"total_env_steps": 96' in tb["config/text_summary"][0][1]

    # A resume without --logger keeps the run's loggers and continues the same W&B run.
    assert main(["train", "--resume", str(run), "--steps", "144", "--no-progress"]) == 0
    assert json.loads((run / "config.json").read_text())["wandb"]["id"] == run_id
    wb = logfiles.wandb_run(run)
    assert wb["ids"] == [run_id, run_id]
    assert [h["env_steps"] for h in wb["history"] if "env_steps" in h] == [48, 96, 144]


def test_jsonl_only_and_bad_logger_lists(tmp_path, capsys, trace_count):
    run = tmp_path / "plain"
    assert train(run, 48, "--logger", "jsonl") == 0
    assert not (run / "tb").exists() and not (run / "wandb").exists()
    assert json.loads((run / "config.json").read_text())["loggers"] == ["jsonl"]
    assert main(["train", "--resume", str(run), "--steps", "96", "--no-progress"]) == 0
    assert not (run / "tb").exists() and [r["env_steps"] for r in read_metrics(run / "metrics.jsonl")] == [48, 96]
    capsys.readouterr()
    n = trace_count["n"]
    for given, message in (("tensorbord", "unknown logger 'tensorbord'; allowed: a comma-separated list of jsonl, "
                                          "tensorboard, wandb"),
                           ("", "expected a comma-separated list; allowed: jsonl, tensorboard, wandb"),
                           ("jsonl,,wandb", "expected a comma-separated list")):
        assert train(tmp_path / "bad", 48, "--logger", given) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, err
        assert not (tmp_path / "bad").exists()
    assert trace_count["n"] == n  # refused before anything compiled


def test_a_missing_wandb_package_is_refused_before_anything_runs(tmp_path, capsys, monkeypatch, trace_count):
    monkeypatch.setitem(sys.modules, "wandb", None)  # import wandb -> ImportError
    n = trace_count["n"]
    assert train(tmp_path / "r", 48, "--logger", "wandb") == 2
    err = capsys.readouterr().err
    assert "--logger wandb needs the wandb package: pip install 'mpo_jax[wandb]'" in err and err.count("\n") == 1
    assert not (tmp_path / "r").exists() and trace_count["n"] == n


def test_wandb_refusing_the_run_leaves_the_directory_reusable(tmp_path, capsys, monkeypatch, trace_count):
    pytest.importorskip("wandb", reason="wandb is in the test extra: pip install -e '.[test]'")
    _wandb_teardown()
    home = tmp_path / "home"
    home.mkdir()
    for name in ("WANDB_API_KEY", "WANDB_MODE", "WANDB_BASE_URL", "NETRC"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("HOME", str(home))  # no ~/.netrc, no W&B settings: no API key
    monkeypatch.setenv("XDG_CONFIG_HOME", str(home / ".config"))
    monkeypatch.setenv("WANDB_CONFIG_DIR", str(home / ".config" / "wandb"))
    monkeypatch.setenv("WANDB_MODE", "online")
    monkeypatch.setenv("WANDB_SILENT", "true")
    run = tmp_path / "r"
    n = trace_count["n"]
    assert train(run, 48, "--logger", "wandb") == 2
    err = capsys.readouterr().err
    assert err.startswith("mpo-jax: W&B could not start the run (") and "nothing was trained" in err
    assert "WANDB_MODE=offline" in err and err.count("\n") == 1, err
    assert trace_count["n"] == n
    assert sorted(p.name for p in run.iterdir() if not p.name.startswith(".")) == []
    assert train(run, 48, "--logger", "jsonl") == 0  # the same --out works once W&B is left out
    _wandb_teardown()


class _BrokenWandb:
    def __init__(self):
        self.logged, self.finished = [], []

    def log(self, step, values):
        self.logged.append(step)
        if len(self.logged) == 2:
            raise ConnectionError("the W&B service went away")

    def finish(self, failed=False):
        self.finished.append(failed)


def test_a_failing_wandb_is_dropped_with_one_note_and_the_run_goes_on(tmp_path):
    notes, wandb = [], _BrokenWandb()
    with MetricsWriter(tmp_path / "metrics.jsonl", wandb=wandb, note=notes.append) as writer:
        for step in (1, 2, 3):
            writer.write({"env_steps": step, "loss/x": float(step)})
    assert [r["env_steps"] for r in read_metrics(tmp_path / "metrics.jsonl")] == [1, 2, 3]
    assert wandb.logged == [1, 2] and wandb.finished == [True]
    assert len(notes) == 1 and "W&B log failed (ConnectionError: the W&B service went away); the run goes on" in notes[0]
