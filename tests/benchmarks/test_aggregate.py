"""Aggregation math of the learning benchmark against references and known answers."""

import itertools
import json

import numpy as np
import pytest
from scipy import stats

from benchmarks import aggregate as agg


@pytest.mark.parametrize("n", list(range(1, 14)))
def test_iqm_matches_scipy_trim_mean(n):
    x = np.random.default_rng(n).normal(size=n)
    np.testing.assert_allclose(agg.iqm(x), stats.trim_mean(x, 0.25), rtol=1e-12)


def test_iqm_known_values_and_axis():
    assert agg.iqm([4, 1, 3, 2]) == 2.5  # drops 1 and 4
    assert agg.iqm(np.arange(1, 9)) == 4.5  # drops 1, 2, 7, 8
    assert agg.iqm([10, 0, 5, 1, 2]) == pytest.approx((1 + 2 + 5) / 3)
    assert agg.iqm([3.0]) == 3.0
    x = np.random.default_rng(0).normal(size=(3, 8, 2))
    ref = np.array([[stats.trim_mean(x[i, :, j], 0.25) for j in range(2)] for i in range(3)])
    np.testing.assert_allclose(agg.iqm(x, axis=1), ref, rtol=1e-12)
    with pytest.raises(ValueError, match="empty"):
        agg.iqm([])


def _exact_distribution(tasks):
    """Every stratified resample (each equally likely) -> IQM values."""
    per_task = [list(itertools.product(range(len(t)), repeat=len(t))) for t in tasks]
    vals = []
    for combo in itertools.product(*per_task):
        pooled = np.concatenate([np.asarray(t)[list(idx)] for t, idx in zip(tasks, combo)])
        vals.append(stats.trim_mean(pooled, 0.25))
    return np.asarray(vals)


def test_stratified_bootstrap_matches_brute_force_enumeration():
    tasks = [np.array([0.1, 0.9]), np.array([0.2, 0.5, 0.7])]
    exact = _exact_distribution(tasks)  # 2^2 * 3^3 = 108 equally likely resamples
    assert exact.size == 108
    boot = agg.stratified_bootstrap(tasks, agg.iqm, reps=100_000, seed=1)
    assert boot.shape == (100_000,)
    # Same support, same probabilities (within Monte Carlo error).
    support = np.unique(np.round(exact, 12))
    assert set(np.unique(np.round(boot, 12))) <= set(support)
    for v in support:
        assert np.mean(boot <= v + 1e-12) == pytest.approx(np.mean(exact <= v + 1e-12), abs=0.01)
    assert boot.mean() == pytest.approx(exact.mean(), abs=4 * exact.std() / np.sqrt(boot.size) + 1e-9)
    point, lo, hi = agg.iqm_with_ci(tasks, reps=100_000, alpha=0.1, seed=1)
    assert point == pytest.approx(stats.trim_mean(np.concatenate(tasks), 0.25))
    for q, got in ((0.05, lo), (0.95, hi)):
        assert np.quantile(exact, q - 0.01) - 1e-12 <= got <= np.quantile(exact, q + 0.01) + 1e-12


def test_stratification_keeps_each_task_count():
    # Task A scores all 0, task B all 1: every stratified resample is the original
    # pool, so the CI has zero width (an unstratified bootstrap would not).
    tasks = [np.zeros(3), np.ones(3)]
    boot = agg.stratified_bootstrap(tasks, agg.iqm, reps=500, seed=0)
    np.testing.assert_array_equal(boot, np.full(500, 0.5))
    point, lo, hi = agg.iqm_with_ci(tasks, reps=500)
    assert point == lo == hi == 0.5


def test_bootstrap_resamples_runs_as_units_across_curve_points():
    rng = np.random.default_rng(0)
    tasks = []
    for n in (3, 5):
        a = rng.normal(size=n)
        tasks.append(np.stack([a, a + 1.0], axis=1))  # [runs, points]; point 1 = point 0 + 1
    boot = agg.stratified_bootstrap(tasks, agg.iqm, reps=300, seed=2)
    assert boot.shape == (300, 2)
    np.testing.assert_allclose(boot[:, 1], boot[:, 0] + 1.0, atol=1e-12)


def test_bootstrap_single_task_is_ordinary_bootstrap():
    x = np.array([0.0, 1.0, 3.0])
    boot = agg.stratified_bootstrap([x], np.mean, reps=60_000, seed=3)
    exact = np.array([x[list(i)].mean() for i in itertools.product(range(3), repeat=3)])
    assert boot.mean() == pytest.approx(exact.mean(), abs=0.02)
    assert boot.var() == pytest.approx(exact.var(), rel=0.03)


def test_score_ranges_and_normalise():
    assert agg.score_range("dmc:CheetahRun") == (0.0, 1000.0)
    ranges = agg.parse_score_ranges(["builtin:pendulum=-10:190", "dmc:CheetahRun=0:500"])
    assert agg.score_range("builtin:pendulum", ranges) == (-10.0, 190.0)
    assert agg.score_range("dmc:CheetahRun", ranges) == (0.0, 500.0)  # task beats prefix
    assert agg.score_range("dmc:WalkerWalk", ranges) == (0.0, 1000.0)
    np.testing.assert_allclose(agg.normalise([-10, 90, 190], -10, 190), [0.0, 0.5, 1.0])
    with pytest.raises(ValueError, match="--score-range builtin:point_mass=MIN:MAX"):
        agg.score_range("builtin:point_mass")
    for bad in ("pendulum", "builtin:pendulum=1", "x=3:1", "x=a:b"):
        with pytest.raises(ValueError, match="--score-range"):
            agg.parse_score_ranges([bad])


def _run(algo, task, seed, curve):
    return {"algo": algo, "task": task, "seed": seed, "curve": [[s, r, 0.1 * s] for s, r in curve]}


def test_aggregate_against_hand_computation():
    # Two tasks x two seeds, curves linear in steps so interpolation is exact.
    runs = [
        _run("a", "dmc:T1", 0, [(0, 0), (100, 400)]),
        _run("a", "dmc:T1", 1, [(0, 100), (100, 500)]),
        _run("a", "dmc:T2", 0, [(0, 0), (50, 100), (100, 200)]),
        _run("a", "dmc:T2", 1, [(0, 200), (120, 1000)]),  # longer run: grid stops at 100
    ]
    out = agg.aggregate(runs, num_points=3, reps=200)
    e = out["algos"]["a"]
    assert e["tasks"] == ["dmc:T1", "dmc:T2"] and e["runs_per_task"] == {"dmc:T1": 2, "dmc:T2": 2}
    np.testing.assert_allclose(e["steps"], [0, 50, 100])
    at = {0: [0, 100, 0, 200], 50: [200, 300, 100, 200 + 800 * 50 / 120], 100: [400, 500, 200, 200 + 800 * 100 / 120]}
    for i, s in enumerate((0, 50, 100)):
        assert e["iqm"][i] == pytest.approx(stats.trim_mean(np.asarray(at[s]) / 1000, 0.25))
        assert e["ci_low"][i] <= e["iqm"][i] + 1e-12 and e["iqm"][i] <= e["ci_high"][i] + 1e-12
    finals = np.array([400, 500, 200, 1000]) / 1000
    assert e["final"]["iqm"] == pytest.approx(stats.trim_mean(finals, 0.25))
    assert (e["final"]["steps_min"], e["final"]["steps_max"]) == (100.0, 120.0)
    assert out["warning"] == "a: runs end between 100 and 120 env steps; 'final' mixes them"
    same_end = [r for r in runs[:3]] + [_run("a", "dmc:T2", 1, [(0, 200), (105, 1000)])]
    assert "warning" not in agg.aggregate(same_end, num_points=3, reps=20)  # within 10%: no warning


def test_final_score_is_the_last_evaluation_and_a_diverged_run_scores_zero():
    # Curves that dip at the end (last != best), and one whose last evaluation is NaN.
    runs = [_run("a", "dmc:T1", 0, [(0, 0), (50, 900), (100, 300)]),
            _run("a", "dmc:T1", 1, [(0, 0), (50, 800), (100, 700)]),
            _run("a", "dmc:T1", 2, [(0, 0), (50, 900), (100, float("nan"))]),
            _run("a", "dmc:T1", 3, [(0, 0), (50, 500), (100, 600)])]
    e = agg.aggregate(runs, num_points=3, reps=50)["algos"]["a"]
    assert e["final"]["iqm"] == pytest.approx(stats.trim_mean([0.3, 0.7, 0.0, 0.6], 0.25))  # (0.3 + 0.6) / 2
    np.testing.assert_allclose(e["steps"], [0, 50, 100])  # the NaN does not cut the grid short
    assert e["iqm"][2] == pytest.approx(stats.trim_mean([0.3, 0.7, 0.0, 0.6], 0.25))
    # A run that never had a finite evaluation scores 0 throughout instead of failing.
    all_nan = runs[:3] + [_run("a", "dmc:T1", 3, [(0, float("nan")), (100, float("nan"))])]
    assert agg.aggregate(all_nan, num_points=3, reps=20)["algos"]["a"]["final"]["iqm"] == pytest.approx(
        stats.trim_mean([0.3, 0.7, 0.0, 0.0], 0.25))


def test_unequal_and_single_runs_per_task_are_flagged():
    runs = [_run("a", "dmc:Easy", s, [(0, 0), (10, 900)]) for s in range(3)] + [_run("a", "dmc:Hard", 0, [(0, 0), (10, 100)])]
    runs += [_run("b", "dmc:Easy", 0, [(0, 0), (10, 900)]), _run("b", "dmc:Hard", 0, [(0, 0), (10, 100)])]
    warning = agg.aggregate(runs, reps=20)["warning"]
    assert "a: unequal runs per task (dmc:Easy x3, dmc:Hard x1)" in warning
    assert "b: one run per task" in warning and "b: unequal" not in warning
    assert "warning: " in agg.format_summary(agg.aggregate(runs, reps=20))


def test_partial_records_are_not_aggregated(tmp_path, capsys):
    finished = _run("a", "dmc:T1", 0, [(0, 0), (100, 500)])
    in_progress = {**_run("a", "dmc:T1", 1, [(0, 0), (5, 50)]), "partial": True}
    (tmp_path / "r.json").write_text(json.dumps([finished, in_progress]))
    runs = agg.load_runs([str(tmp_path / "r.json")])
    assert [r["seed"] for r in runs] == [0]
    assert "skips the unfinished a run on dmc:T1" in capsys.readouterr().out


def test_aggregate_warns_on_different_task_sets():
    runs = [_run("a", "dmc:T1", 0, [(0, 1), (10, 2)]), _run("b", "dmc:T2", 0, [(0, 1), (10, 2)])]
    assert "different task sets" in agg.aggregate(runs, reps=10)["warning"]


def test_load_runs_combines_files(tmp_path):
    first = [_run("mpo", "dmc:T1", 0, [(0, 1), (10, 2)]), {"algo": "mpo", "task": "dmc:T1", "raw_sps": 5.0},
             {"algo": "mpo", "task": "dmc:T2", "curve": [[0, 3, 0]]}]  # no seed
    second = [_run("mpo", "dmc:T1", 0, [(0, 7), (10, 8)])]  # rerun of seed 0 replaces it
    (tmp_path / "a.json").write_text(json.dumps(first))
    (tmp_path / "b.json").write_text(json.dumps(second))
    runs = agg.load_runs([str(tmp_path / "a.json"), str(tmp_path / "b.json")])
    assert len(runs) == 2
    by_task = {r["task"]: r for r in runs}
    assert by_task["dmc:T1"]["curve"][0][1] == 7
    assert by_task["dmc:T2"]["seed"] == "a.json#2"


def test_load_runs_reads_the_learn_vs_sac_format():
    runs = agg.load_runs(["benchmarks/learn_cheetah_mpo.json"])
    assert len(runs) == 1 and runs[0]["algo"] == "mpo" and runs[0]["task"] == "dmc:CheetahRun"
    steps, returns, wall = agg.curve_arrays(runs[0])
    assert steps[0] == 8192 and np.all(np.diff(steps) > 0) and np.all(np.diff(wall) > 0)


def test_iqm_at_env_steps_interpolates_between_evaluations():
    # Returns on dmc's 0:1000 range; at 50 steps each run sits halfway between its evaluations.
    runs = [_run("a", "dmc:T1", s, [(0, 0), (100, 200 * (s + 1)), (200, 1000)]) for s in range(4)]
    runs.append(_run("b", "dmc:T1", 0, [(0, 0), (60, 300)]))
    out = agg.aggregate(runs, reps=50, at=(50, 100, 150))
    halfway = [100 * (s + 1) / 1000 for s in range(4)]  # 0.1, 0.2, 0.3, 0.4 -> IQM of the middle two
    assert out["algos"]["a"]["at"]["50"]["iqm"] == pytest.approx(stats.trim_mean(halfway, 0.25))
    assert out["algos"]["a"]["at"]["100"]["iqm"] == pytest.approx((0.4 + 0.6) / 2)
    assert out["algos"]["a"]["at"]["150"]["iqm"] == pytest.approx(stats.trim_mean([0.6, 0.7, 0.8, 0.9], 0.25))
    assert out["algos"]["b"]["at"] == {"50": {"iqm": pytest.approx(0.25), "ci_low": pytest.approx(0.25),
                                              "ci_high": pytest.approx(0.25)}}
    assert "b: 1 of 1 runs do not reach 100 env steps" in out["warning"]
    assert "at 50: 0.250" in agg.format_summary(out)


def test_load_runs_reads_results_csv_with_labels(tmp_path):
    path = tmp_path / "r.csv"
    path.write_text("algo,task,seed,env_steps,wall_s,return,card,commit\n"
                    "mpo,dmc:T1,0,0,1.0,5.0,H200,abc\nmpo,dmc:T1,0,100,2.5,50.0,H200,abc\n"
                    "mpo,dmc:T1,1,0,1.0,7.0,H200,abc\nsac,dmc:T1,0,0,3.0,1.0,H100,def\n")
    runs = {(r["algo"], r["seed"]): r for r in agg.load_runs([str(path)])}
    assert set(runs) == {("mpo", "0"), ("mpo", "1"), ("sac", "0")}
    assert runs[("mpo", "0")]["curve"] == [(0, 5.0, 1.0), (100, 50.0, 2.5)]
    assert runs[("sac", "0")]["device"] == "H100"
    both = agg.load_runs([str(path), f"{path}=mpo_nstep"])  # one file twice: the label keeps them apart
    assert sorted((r["algo"], r["seed"]) for r in both if r["algo"] == "mpo_nstep") == [
        ("mpo_nstep", "0"), ("mpo_nstep", "1")]  # (sac seed 0 relabelled collides with mpo seed 0: later wins)
    assert len(both) == 5
    (tmp_path / "bad.csv").write_text("algo,task,return\nmpo,dmc:T1,3\n")
    with pytest.raises(ValueError, match="not a results CSV"):
        agg.load_runs([str(tmp_path / "bad.csv")])
    (tmp_path / "nan.csv").write_text("algo,task,seed,env_steps,wall_s,return\nmpo,dmc:T1,0,x,1,2\n")
    with pytest.raises(ValueError, match=r"nan.csv:2: env_steps"):
        agg.load_runs([str(tmp_path / "nan.csv")])
