"""The Ray launcher on a local 2-CPU Ray instance: two trials, same layout as local runs."""

import json

import pytest

from mpo_jax.runs.metrics import read_metrics
from mpo_jax.sweep import parse_sweep, run_sweep

ray = pytest.importorskip("ray")


@pytest.mark.filterwarnings("ignore:os.fork")
def test_ray_launcher_runs_one_trial_per_batch_and_collects_results(tmp_path, monkeypatch):
    import os

    # Ray workers import mpo_jax the way this process does.
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(p for p in [os.path.dirname(os.path.dirname(
        os.path.dirname(os.path.abspath(__file__)))), os.environ.get("PYTHONPATH", "")] if p))
    # What runs in the trials is beside the point here: the workers compile without XLA's
    # backend optimisation (faster to compile), and the value update is one pass of one minibatch.
    # This process's backend starts first, so it keeps its own flags.
    import jax

    jax.devices()
    monkeypatch.setenv("XLA_FLAGS", " ".join(
        [os.environ.get("XLA_FLAGS", ""), "--xla_backend_optimization_level=0"]).strip())
    sweep = parse_sweep({
        "algo": "trpo", "preset": "none", "tasks": ["builtin:point_mass"], "steps": 64, "seeds": 1,
        "run": {"num_envs": 4, "eval_num_envs": 2, "log_every_env_steps": 32, "eval_every_env_steps": 64,
                "checkpoint_every_env_steps": 1000},
        "config": {"value_hidden_sizes": [8], "unroll_length": 8, "iterations_per_chunk": 1, "value_epochs": 1,
                   "value_minibatches": 1},
        # Hidden sizes change shapes: two batches, hence two Ray trials.
        "grid": {"policy_hidden_sizes": [[8], [4, 4]]},
    }, name="ray")
    import mpo_jax.sweep.ray_launcher as launcher

    real = launcher.run_units_on_ray
    seen = {}

    def spy(units, out, vmap, **kw):
        seen["units"] = [[s.name for s in u] for u in units]
        return real(units, out, vmap, num_cpus=2, **kw)

    monkeypatch.setattr(launcher, "run_units_on_ray", spy)
    result = run_sweep(sweep, tmp_path, launcher="ray", log=lambda _: None)
    assert len(seen["units"]) == 2 and all(len(u) == 1 for u in seen["units"])
    assert result.counts == {"completed": 2}
    for spec in result.runs:
        run_dir = tmp_path / "runs" / spec.name
        summary = json.loads((run_dir / "summary.json").read_text())
        assert summary["status"] == "completed" and summary["env_steps"] == 64
        assert (run_dir / "config.json").exists()
        records = read_metrics(run_dir / "metrics.jsonl")
        assert [r["env_steps"] for r in records] == [32, 64] and "eval/return_mean" in records[-1]
    assert (tmp_path / "summary.csv").read_text().count("completed") == 2


def test_a_stop_request_cancels_the_trials_not_done_and_waits_for_the_running_ones():
    """The head's wait loop (with a stand-in for ray): after SIGTERM's stop request, every
    trial not done is cancelled once (Ray interrupts a running one, whose own handler turns
    that into a stop with a checkpoint), and the loop waits until all have returned."""
    import signal

    from mpo_jax.runs import stop_signals
    from mpo_jax.sweep.ray_launcher import _wait_or_cancel

    class FakeRay:
        def __init__(self):
            self.polls, self.cancelled, self.done = 0, [], set()

        def wait(self, pending, num_returns, timeout):
            self.polls += 1
            if self.polls == 2:
                stop_signals.request(signal.SIGTERM)
            if self.cancelled and self.polls >= 5:  # the interrupted trials return a little later
                self.done |= set(self.cancelled)
            return [r for r in pending if r in self.done], [r for r in pending if r not in self.done]

        def cancel(self, ref):
            self.cancelled.append(ref)

    fake = FakeRay()
    fake.done.add("a")
    lines = []
    with stop_signals.catch_stop_signals(announce=False):
        _wait_or_cancel(fake, ["a", "b", "c"], lines.append, poll_s=0)
    assert fake.cancelled == ["b", "c"] and fake.done == {"a", "b", "c"}
    assert lines == ["ray: stopping 2 trial(s): each running one saves a checkpoint first"]
