"""The learn_seeds fixture's verdict and early stops, on a scripted stand-in for a trainer."""

import jax
import numpy as np
import pytest

from mpo_jax.agents.base import Trainer


def _scripted(curves):
    """A trainer whose run from ``PRNGKey(s)`` evaluates to ``curves[s][c]`` after ``c`` chunks."""
    trained = []

    def init(key):
        return {"seed": int(key[-1]), "chunk": 0}  # PRNGKey(s) is [0, s]

    def train_chunk(state):
        trained.append(state["seed"])
        return {**state, "chunk": state["chunk"] + 1}, {}

    def evaluate(state, key):
        return {"eval/return_mean": curves[state["seed"]][state["chunk"]]}

    trainer = Trainer(init=init, train_chunk=train_chunk, evaluate=evaluate, env_steps_per_chunk=1, spec=None)
    return trainer, trained


def test_a_run_stops_once_it_passes_and_the_median_run_decides(learn_seeds):
    # Seed 0 never passes 10; seeds 1 and 2 pass after 3 and 1 chunks.
    trainer, trained = _scripted([[0, 1, 2, 3, 4, 5], [0, 5, 8, 11, 2, 2], [0, 12, 0, 0, 0, 0]])
    curves = learn_seeds(trainer, 10.0, max_chunks=5)
    assert trained == [0] * 5 + [1] * 3 + [2]
    np.testing.assert_array_equal(curves.before, [0, 0, 0])
    np.testing.assert_array_equal(curves.returns[1], [5, 8, 11, np.nan, np.nan])
    assert curves.median_best == 11.0


def test_no_run_starts_once_the_median_is_decided(learn_seeds):
    passing, failing = [1, 20, 0, 0], [1, 2, 3, 4]
    trainer, trained = _scripted([passing, passing, failing])
    curves = learn_seeds(trainer, 10.0, max_chunks=3)
    assert trained == [0, 1] and curves.median_best == 20.0
    assert np.isnan(curves.returns[2]).all() and curves.before[2] == 1  # every run's start is evaluated

    trainer, trained = _scripted([failing, failing, passing])
    curves = learn_seeds(trainer, 10.0, max_chunks=3)
    assert trained == [0] * 3 + [1] * 3 and curves.median_best == 4.0 < 10.0


def test_a_median_needs_an_odd_number_of_runs(learn_seeds):
    trainer, _ = _scripted([[0, 0]] * 2)
    with pytest.raises(AssertionError, match="odd number"):
        learn_seeds(trainer, 10.0, max_chunks=1, seeds=2)
