"""Shared fixtures for the agent tests."""

from typing import NamedTuple

import numpy as np
import pytest


class LearningCurves(NamedTuple):
    """Evaluation returns of runs of one trainer from different seeds.

    ``before``: ``[S]`` each run's return before training (all ``S`` runs); ``returns``:
    ``[S, C]`` its return after each chunk, NaN after the run stopped (or for a run not needed).
    """

    before: np.ndarray
    returns: np.ndarray

    @property
    def median_best(self) -> float:
        """The median over runs of each run's best return (a run not needed counts as -inf)."""
        best = [np.nanmax(r) if np.isfinite(r).any() else -np.inf for r in self.returns]
        return float(np.median(best))


@pytest.fixture
def learn_seeds():
    """``learn_seeds(trainer, threshold, max_chunks, seeds=3) -> LearningCurves``.

    Whether the median of ``seeds`` runs (an odd number), initialised from ``PRNGKey(0)``
    ... ``PRNGKey(seeds - 1)``, exceeds ``threshold`` within ``max_chunks`` chunks:
    every run's deterministic policy is evaluated (``PRNGKey(1)``) after each chunk, a run
    stops once it exceeds the threshold, and no further run starts once the median is
    decided, either way. One run's curve is luck as much as learning (a dependency
    release that changes float rounding gives another curve); the median of several is
    what the algorithm does.

    The runs go one after another through the trainer's own compiled programs. One
    vmapped program of 3 seeds costs more on 2 CPU cores (measured: a chunk takes 2.1-3.3x
    one seed's for TRPO, 3.1x for MPO, 3.8x for V-MPO, and the program compiles in
    1.3-1.5x the time), so what saves time here is the early stops.
    """
    import jax

    def run(trainer, threshold, max_chunks, seeds=3):
        assert seeds % 2 == 1, "an odd number of runs has a median run"
        need = seeds // 2 + 1
        eval_key = jax.random.PRNGKey(1)
        returns_of = lambda state: float(trainer.evaluate(state, eval_key)["eval/return_mean"])  # noqa: E731
        states = [trainer.init(jax.random.PRNGKey(s)) for s in range(seeds)]
        before = np.array([returns_of(state) for state in states])
        returns = np.full((seeds, max_chunks), np.nan)
        passed = 0
        for s, state in enumerate(states):
            if passed >= need or (s - passed) > seeds - need:
                break  # the median is decided
            for c in range(max_chunks):
                state, _ = trainer.train_chunk(state)
                returns[s, c] = returns_of(state)
                if returns[s, c] > threshold:
                    passed += 1
                    break
            print(f"seed {s}: before {before[s]:.3g}, eval returns",
                  [round(float(r), 2) for r in returns[s] if np.isfinite(r)])
        return LearningCurves(before, returns)

    return run
