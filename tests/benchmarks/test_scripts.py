"""The benchmark scripts: their functions against hand-computed answers, bad input, and a tiny
CPU run of each on a builtin task with the Brax peers skipped."""

import json
import math
import os
import signal

import numpy as np
import pytest

from benchmarks import common, learn, scaling, sps

TINY_MPO = ["--preset", "cpu", "--set", "iterations_per_chunk=2", "--set", "policy_hidden_sizes=16",
            "--set", "critic_hidden_sizes=16"]


def test_steady_rate_excludes_the_first_epoch():
    progress = [{"step": 0, "wall": 5.0, "sps": None},  # initial eval
                {"step": 100, "wall": 60.0, "sps": 2.0},  # compiling epoch
                {"step": 200, "wall": 61.0, "sps": 150.0},
                {"step": 300, "wall": 62.0, "sps": 110.0},
                {"step": 400, "wall": 64.0, "sps": 100.0}]
    r = common.steady_rate(progress)
    assert r["train_sps"] == 110.0  # no training/walltime: median of Brax's 150, 110, 100
    assert r["wall_sps"] == pytest.approx(300 / 4.0)
    assert r["first_epoch_wall_s"] == 60.0 and r["timed_epochs"] == 3
    assert math.isnan(common.steady_rate(progress[:2])["train_sps"])


def test_steady_rate_counts_every_epoch_between_two_callbacks():
    """Brax PPO with num_resets_per_eval=4 runs 4 epochs between callbacks but divides the
    steps of all 4 by the time of one: the rate comes from training/walltime instead."""
    progress = [{"step": 0, "wall": 5.0, "sps": None, "train_wall": None},
                {"step": 400, "wall": 60.0, "sps": 8.0, "train_wall": 50.0},  # compiles
                {"step": 800, "wall": 66.0, "sps": 400.0, "train_wall": 54.0},  # 4 epochs of 1 s
                {"step": 1200, "wall": 72.0, "sps": 400.0, "train_wall": 59.0}]  # 4 epochs, 5 s
    r = common.steady_rate(progress)
    assert r["train_sps"] == pytest.approx(np.median([400 / 4.0, 400 / 5.0]))
    assert r["reported_sps"] == 400.0 and r["timed_epochs"] == 2


def test_write_json_is_atomic(tmp_path, monkeypatch):
    out = tmp_path / "r.json"
    common.write_json(str(out), [{"a": 1}])

    def torn_write(self, text, *a, **kw):  # a kill after part of the text is on disk
        with open(self, "w") as f:
            f.write(text[:7])
        raise KeyboardInterrupt

    monkeypatch.setattr("pathlib.Path.write_text", torn_write)
    with pytest.raises(KeyboardInterrupt):
        common.write_json(str(out), [{"a": 1}, {"b": 2}])
    assert json.loads(out.read_text()) == [{"a": 1}]
    assert [p.name for p in tmp_path.iterdir()] == ["r.json"]


def test_sigterm_is_deferred_to_a_safe_point_and_a_second_one_stops_at_once():
    import os
    import signal

    common.stop_on_sigterm()
    try:
        common.check_sigterm()  # nothing came: no-op
        os.kill(os.getpid(), signal.SIGTERM)  # the handler only records it ...
        with pytest.raises(common.Terminated):
            common.check_sigterm()  # ... and the next safe point raises
        with pytest.raises(common.Terminated):
            os.kill(os.getpid(), signal.SIGTERM)  # a second one raises where it lands
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
    common.check_sigterm()  # the handler is gone: a stale flag no longer raises


def test_run_ours_returns_what_it_has_on_sigterm_and_reports_progress():
    import os
    import signal

    updates = []

    def on_update(update):
        # SIGTERM once the curve has a point, whatever the machine's speed (a fixed delay raced the
        # compilation on a loaded machine), as `timeout` would send it in the middle of a run.
        updates.append(update)
        if update["curve"] and len(updates) == 1 + next(i for i, u in enumerate(updates) if u["curve"]):
            os.kill(os.getpid(), signal.SIGTERM)

    common.stop_on_sigterm()
    try:
        r = common.run_ours("trpo", "builtin:pendulum", 8, 10**9, overrides={
            "policy_hidden_sizes": (8,), "value_hidden_sizes": (8,), "unroll_length": 8,
            "iterations_per_chunk": 1}, eval_every=64, eval_num_envs=2, on_update=on_update)
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
    assert r["terminated"] and r["stopped_early"] and r["curve"]
    assert updates and updates[-1]["curve"] == r["curve"][:len(updates[-1]["curve"])]


def test_run_ours_ends_a_diverged_run_with_a_nan_evaluation():
    # reward_scale 1e38 turns pendulum rewards into -inf: the first chunk's losses are NaN.
    r = common.run_ours("trpo", "builtin:pendulum", 8, 10**6, overrides={
        "policy_hidden_sizes": (8,), "value_hidden_sizes": (8,), "unroll_length": 8, "iterations_per_chunk": 1,
        "reward_scale": 1e38}, eval_every=64, eval_num_envs=2)
    assert r["diverged"].startswith("non-finite metric ") and "at env step 64" in r["diverged"]
    assert r["curve"][-1][0] == 64 and math.isnan(r["curve"][-1][1])
    assert np.isfinite(r["curve"][0][1])  # the evaluation before training


TINY_TRPO = {"policy_hidden_sizes": (8,), "value_hidden_sizes": (8,), "unroll_length": 8, "iterations_per_chunk": 2}


def test_run_ours_is_the_mpo_jax_train_run_of_its_config_and_seed(tmp_path):
    """The benchmark's run and the CLI's are one loop: the same evaluations, return for return."""
    from mpo_jax.cli.main import main
    from mpo_jax.runs.metrics import eval_points, read_metrics

    r = common.run_ours("trpo", "builtin:pendulum", 8, 640, seed=3, overrides=TINY_TRPO, eval_every=256,
                        eval_num_envs=2, run_dir=str(tmp_path / "ours"))
    out = tmp_path / "cli"
    assert main(["train", "--algo", "trpo", "--env", "builtin:pendulum", "--steps", "640", "--num-envs", "8",
                 "--seed", "3", "--preset", "none", "--out", str(out), "--no-progress", "--set",
                 "policy_hidden_sizes=8", "value_hidden_sizes=8", "unroll_length=8", "iterations_per_chunk=2",
                 "eval_num_envs=2", "eval_every_env_steps=256", "eval_at_start=true", "devices=1"]) == 0
    cli = [(s, v) for s, v, _ in eval_points(read_metrics(out / "metrics.jsonl"))]
    assert [s for s, _ in cli] == [0, 256, 512, 640]
    assert [(s, v) for s, v, _ in r["curve"]] == cli
    assert json.loads((tmp_path / "ours" / "summary.json").read_text())["status"] == "completed"
    assert not r["stopped_early"] and r["diverged"] is None and np.isfinite(r["train_sps"])
    assert r["config"]["unroll_length"] == 8 and "trpo/kl" in r["last_metrics"]


def test_run_ours_stops_at_the_wall_limit_after_a_last_evaluation():
    # Any limit has passed once two chunks have run (compilation counts); the next regular
    # evaluation would be at 10**5 env steps.
    r = common.run_ours("trpo", "builtin:pendulum", 8, 10**6, overrides=TINY_TRPO, eval_every=10**5,
                        eval_num_envs=2, max_wall_s=1e-3)
    chunk = 2 * 8 * 8  # iterations x unroll x envs
    assert r["stopped_early"] and not r["terminated"] and r["diverged"] is None
    assert [s for s, _, _ in r["curve"]] == [0, 2 * chunk]  # the eval at the start and the one at the stop
    assert all(np.isfinite(v) for _, v, _ in r["curve"]) and r["train_sps"] > 0
    assert r["first_chunk_s"] > 0 and r["init_s"] > 0 and r["wall_s"] >= r["curve"][-1][2]


def test_split_sets_routes_keys_to_the_algorithms_that_have_them():
    out = common.split_sets(["critic_hidden_sizes=8", "unroll_length=4", "vmpo:num_epochs=1"], ["mpo", "vmpo"])
    assert out == {"mpo": ["critic_hidden_sizes=8", "unroll_length=4"],
                   "vmpo": ["unroll_length=4", "num_epochs=1"]}
    with pytest.raises(ValueError, match="config key of none of mpo"):
        common.split_sets(["no_such_key=1"], ["mpo"])
    with pytest.raises(ValueError, match="not one of --algos"):
        common.split_sets(["trpo:cg_iters=3"], ["mpo"])
    with pytest.raises(ValueError, match="unknown preset 'gpu2' for mpo"):
        common.make_config("mpo", [], "gpu2")


def test_peer_params_and_matched_setup():
    params, source = common.peer_params("sac", "dmc:CheetahRun")
    assert params["num_envs"] == 128 and "num_resets_per_eval" not in params and "CheetahRun" in source
    params, source = common.peer_params("ppo", "brax:ant")
    assert params["episode_length"] == 1000 and "no tuned config for brax:ant" in source
    with pytest.raises(ValueError, match="dmc:<Name> or brax:<name>"):
        common.peer_params("ppo", "builtin:pendulum")
    assert common.matched_setup("mpo", "dmc:CheetahRun", []) == (128, [])
    assert common.matched_setup("vmpo", "dmc:CheetahRun", []) == (2048, ["unroll_length=30"])
    assert common.matched_setup("vmpo", "dmc:CheetahRun", ["unroll_length=8"], 64) == (64, ["unroll_length=8"])
    assert common.matched_setup("vmpo", "builtin:pendulum", []) == (2048, [])


def test_ppo_epoch_overrides_keep_brax_ppo_within_budget():
    per_step = 1024 * 30 * 32  # batch_size x unroll_length x num_minibatches of the DMC config
    # Brax PPO trains 8 epochs x R resets x ceil(N / (8 per_step R)) training steps.
    # 20M: R=1 -> 8 x 3 = 24 steps (23.6M), R=2 -> 8 x 2 x 2 = 32 (31.5M), R=3 -> 24 again, R>=4 -> 8R.
    over = common.ppo_epoch_overrides("dmc:CheetahRun", 20_000_000, 9)
    assert over == {"num_evals": 9, "num_resets_per_eval": 3}
    # 100M: R=1 -> 104 steps, R=2 -> 112, R=7 -> 112 (within 10% of 104), the tuned R=10 -> 160.
    assert common.ppo_epoch_overrides("dmc:CheetahRun", 100_000_000, 9) == {"num_evals": 9, "num_resets_per_eval": 7}
    assert 8 * 7 * 2 * per_step <= 1.1 * 8 * 13 * per_step < 8 * 10 * 2 * per_step
    # 8 x 10 x 5 training steps exactly: the tuned R=10 trains no more than any other R.
    assert common.ppo_epoch_overrides("dmc:CheetahRun", 8 * 10 * 5 * per_step, 9) == {"num_evals": 9}
    assert common.ppo_epoch_overrides("dmc:CheetahRun", 1000, 3)["num_resets_per_eval"] == 1
    small = common.ppo_epoch_overrides("dmc:CheetahRun", 8 * 4 * 2 * 10 * 8, 9,
                                       {"batch_size": 4, "num_minibatches": 2, "unroll_length": 10})
    assert small["num_resets_per_eval"] == 8 and small["batch_size"] == 4


def test_sps_ratios_and_table():
    rows = [{"kind": "ceiling", "task": "t", "num_envs": 8, "num_envs_requested": 8, "raw_sps": 1000.0,
             "raw_compile_s": 1.0},
            {"kind": "ours", "task": "t", "num_envs": 8, "num_envs_requested": 8, "algo": "mpo",
             "train_sps": 250.0, "compile_s": 2.0},
            {"kind": "peer", "task": "t", "num_envs": 128, "num_envs_requested": 8, "algo": "brax_sac",
             "train_sps": 500.0, "first_epoch_wall_s": 9.0},
            {"kind": "ceiling", "task": "t", "num_envs": 16, "num_envs_requested": 16, "raw_sps": 10.0,
             "raw_compile_s": 1.0}]
    sps.update_ratios(rows)
    assert rows[1]["ratio_to_ceiling"] == 0.25 and rows[1]["ratio_to_brax_sac"] == 0.5
    assert "ratio_to_brax_ppo" not in rows[1]
    table = sps.format_table(rows)
    assert "0.250" in table and "0.500" in table


def test_sps_peer_budget_and_set_parsing():
    assert sps.parse_peer_steps("ppo=10,sac=20", ["ppo", "sac"]) == {"ppo": 10, "sac": 20}
    assert sps.parse_peer_steps("7", ["sac"]) == {"sac": 7}
    assert common.parse_peer_sets(["ppo:batch_size=8", "ppo:x=abc"], ["ppo"]) == {"ppo": {"batch_size": 8, "x": "abc"}}
    with pytest.raises(ValueError, match="not one of --peers"):
        common.parse_peer_sets(["sac:batch_size=8"], ["ppo"])


def test_scaling_hidden_specs():
    config = common.make_config("mpo", ["policy_hidden_sizes=8,8", "critic_hidden_sizes=8,8,8"])
    assert scaling.hidden_overrides(config, "32") == ["policy_hidden_sizes=32,32", "critic_hidden_sizes=32,32,32"]
    assert scaling.hidden_overrides(config, "64x16") == ["policy_hidden_sizes=64,16", "critic_hidden_sizes=64,16"]
    assert scaling.parse_hidden("64, 32x8") == ["64", "32x8"]
    with pytest.raises(ValueError, match="positive integers"):
        scaling.parse_hidden("64,3x")
    assert scaling.memory_mib({"peak_bytes_in_use": 2**21}) == (2.0, "device peak")
    assert scaling.memory_mib({"peak_bytes_in_use": 2**21, "in_process": True}) == (2.0, "cumulative peak")
    pm = {"argument_size_in_bytes": 2**20, "output_size_in_bytes": 2**20, "alias_size_in_bytes": 2**20,
          "temp_size_in_bytes": 2**20}
    assert scaling.memory_mib({"peak_bytes_in_use": None, "program_memory": pm}) == (2.0, "XLA estimate")


def test_learn_per_algo_budgets():
    names = ["mpo", "brax_sac"]
    assert learn.parse_per_algo("", names, "steps", {"mpo": 5}) == {"mpo": 5, "brax_sac": None}
    assert learn.parse_per_algo("100", names, "steps") == {"mpo": 100, "brax_sac": 100}
    assert learn.parse_per_algo("100,brax_sac=7", names, "steps") == {"mpo": 100, "brax_sac": 7}
    with pytest.raises(ValueError, match="not one of mpo, brax_sac"):
        learn.parse_per_algo("vmpo=3", names, "steps")
    with pytest.raises(ValueError, match="positive integer"):
        learn.parse_per_algo("mpo=0", names, "steps")


@pytest.mark.parametrize("argv", [
    ["--algos", "mpo", "--set", "no_such_key=1"],
    ["--peers", "td3"],
    ["--peers", "sac", "--envs", "builtin:pendulum"],
    ["--num-envs", "0"],
    ["--algos", "none", "--envs", "dmc:CheetahRun", "--num-envs", "1000", "--peers", "ppo"],
    ["--algos", "none", "--envs", "dmc:CheetahRun", "--peers", "sac", "--peer-steps", "sac=100"],
])
def test_sps_rejects_bad_input_before_compiling(argv, capsys):
    with pytest.raises(SystemExit) as e:
        sps.main(argv + ["--out", "/dev/null"])
    assert e.value.code == 2
    assert "error:" in capsys.readouterr().err


def test_learn_rejects_a_task_without_score_range(capsys, tmp_path):
    with pytest.raises(SystemExit) as e:
        learn.main(["run", "--peers", "none", "--envs", "builtin:pendulum", "--out", str(tmp_path / "x.json")])
    assert e.value.code == 2 and "--score-range builtin:pendulum=MIN:MAX" in capsys.readouterr().err
    assert not (tmp_path / "x.json").exists()


def test_sps_smoke(tmp_path):
    out = tmp_path / "sps.json"
    rows = sps.main(["--algos", "mpo", "--envs", "builtin:pendulum", "--num-envs", "8", "--chunks", "1",
                     "--ceiling-steps", "10", "--peers", "none", "--out", str(out)] + TINY_MPO)
    saved = json.loads(out.read_text())
    assert [r["kind"] for r in saved] == ["ceiling", "ours"]
    ceiling, ours = saved
    assert ceiling["raw_sps"] > 0 and ours["train_sps"] > 0 and ours["compile_s"] > 0
    assert ours["ratio_to_ceiling"] == pytest.approx(ours["train_sps"] / ceiling["raw_sps"])
    assert ours["config"]["policy_hidden_sizes"] == [16] and ours["config"]["iterations_per_chunk"] == 2
    # 2 iterations x unroll 4 x 8 envs per chunk
    assert ours["env_steps_per_chunk"] == 2 * 4 * 8 and rows[-1]["algo"] == "mpo"


def test_scaling_points_cover_both_sweeps_in_order():
    args = scaling.argparse.Namespace(num_envs=[8, 16], hidden=["4", "8x2"], hidden_num_envs=32, chunks=1,
                                      preset=None, seed=0)
    sets = {"mpo": ["num_samples=4"], "vmpo": []}
    points = scaling.build_points(args, ["mpo", "vmpo"], ["builtin:pendulum"], sets)
    assert [(p["algo"], p["sweep"], p["num_envs"], p["hidden"]) for p in points] == [
        ("mpo", "num_envs", 8, "default"), ("mpo", "num_envs", 16, "default"),
        ("mpo", "hidden", 32, "4"), ("mpo", "hidden", 32, "8x2"),
        ("vmpo", "num_envs", 8, "default"), ("vmpo", "num_envs", 16, "default"),
        ("vmpo", "hidden", 32, "4"), ("vmpo", "hidden", 32, "8x2")]
    assert points[2]["sets"] == ["num_samples=4", "policy_hidden_sizes=4,4,4", "critic_hidden_sizes=4,4,4"]
    assert points[7]["sets"] == ["policy_hidden_sizes=8,2", "value_hidden_sizes=8,2"]


def test_scaling_smoke_in_a_subprocess(tmp_path):
    out = tmp_path / "scaling.json"
    scaling.main(["--algos", "mpo", "--envs", "builtin:pendulum", "--num-envs", "", "--hidden", "8x4",
                  "--hidden-num-envs", "8", "--chunks", "1", "--out", str(out)] + TINY_MPO)
    rows = json.loads(out.read_text())
    assert [(r["sweep"], r["hidden"]) for r in rows] == [("hidden", "8x4")]
    row = rows[0]
    assert "error" not in row and row["train_sps"] > 0, row
    assert row["config"]["critic_hidden_sizes"] == [8, 4] and row["config"]["policy_hidden_sizes"] == [8, 4]
    assert row["peak_bytes_in_use"] is None  # the CPU backend keeps no allocator statistics
    assert row["program_memory"]["argument_size_in_bytes"] > 0
    assert os.path.getsize(tmp_path / "scaling.png") > 0


def test_learn_smoke_and_aggregate_with_an_earlier_file(tmp_path, capsys):
    out = tmp_path / "learn.json"
    learn.main(["run", "--algos", "mpo", "--peers", "none", "--envs", "builtin:pendulum", "--seeds", "3",
                "--steps", "200", "--num-envs", "8", "--evals", "1", "--eval-num-envs", "2",
                "--set", "min_replay_size=64", "--score-range", "builtin:pendulum=0:200", "--reps", "50",
                "--out", str(out)] + TINY_MPO)
    runs = json.loads(out.read_text())
    assert len(runs) == 1 and runs[0]["seed"] == 3 and runs[0]["num_envs"] == 8
    steps = [s for s, _, _ in runs[0]["curve"]]
    assert steps[-1] >= 200 and steps == sorted(steps)
    own = json.loads((tmp_path / "learn_aggregate.json").read_text())
    final = runs[0]["curve"][-1][1] / 200
    assert own["algos"]["mpo"]["final"]["iqm"] == pytest.approx(final)
    # --resume skips the finished run without training again ...
    again = ["run", "--algos", "mpo", "--peers", "none", "--envs", "builtin:pendulum", "--seeds", "3",
             "--steps", "200", "--num-envs", "8", "--set", "min_replay_size=64", "--score-range",
             "builtin:pendulum=0:200", "--reps", "50", "--resume", "--out", str(out)]
    learn.main(again + TINY_MPO)
    assert json.loads(out.read_text()) == runs
    # ... unless this command asks for another config for it: a skip would mix two configs.
    with pytest.raises(SystemExit):
        learn.main(again + TINY_MPO + ["--set", "num_samples=3"])
    err = capsys.readouterr().err
    assert "holds runs trained with another config" in err and "mpo builtin:pendulum seed=3: num_samples:" in err, err
    # A key missing from an older record compares at its default.
    del runs[0]["config"]["dual_parametrization"]
    out.write_text(json.dumps(runs))
    learn.main(again + TINY_MPO)
    assert json.loads(out.read_text()) == runs
    # Combine with a run recorded by learn_vs_sac in another device call.
    agg_out = tmp_path / "agg.json"
    result = learn.main(["aggregate", str(out), "benchmarks/learn_cheetah_mpo.json", "--reps", "50",
                         "--score-range", "builtin:pendulum=0:200", "--out", str(agg_out)])
    e = result["algos"]["mpo"]
    assert e["runs_per_task"] == {"builtin:pendulum": 1, "dmc:CheetahRun": 1}
    cheetah_final = json.load(open("benchmarks/learn_cheetah_mpo.json"))[0]["curve"][-1][1] / 1000
    assert e["final"]["iqm"] == pytest.approx(np.mean([final, cheetah_final]))  # n = 2: plain mean
    assert os.path.getsize(tmp_path / "agg_curves.png") > 0 and os.path.getsize(tmp_path / "agg_iqm.png") > 0


def test_learn_vs_ppo_runs_several_algorithms_and_stops_at_the_wall_limit(tmp_path):
    from benchmarks import learn_vs_ppo

    out = tmp_path / "ppo.json"
    tiny = ["--set", "vmpo:policy_hidden_sizes=(16,)", "--set", "vmpo:value_hidden_sizes=(16,)",
            "--set", "vmpo:num_epochs=1", "--set", "vmpo:num_minibatches=2", "--set", "vmpo:iterations_per_chunk=2",
            "--set", "trpo:policy_hidden_sizes=(16,)", "--set", "trpo:value_hidden_sizes=(16,)",
            "--set", "trpo:iterations_per_chunk=2", "--set", "unroll_length=4"]
    # max_wall_s=0: each run stops as soon as it has one timed chunk after the compiled one,
    # and evaluates once more.
    learn_vs_ppo.main(["--algo", "vmpo,trpo", "--envs", "builtin:pendulum", "--num-envs", "8", "--steps", "10000",
                       "--skip-peer", "--ceiling", "--max-wall-s", "0", "--out", str(out)] + tiny)
    saved = json.loads(out.read_text())
    assert [r["algo"] for r in saved] == ["ceiling", "vmpo", "trpo"]
    assert saved[0]["num_envs"] == 8 and saved[0]["raw_sps"] > 0
    for r in saved[1:]:
        assert r["stopped_early"] is True
        chunk = 2 * 4 * 8  # iterations x unroll x envs
        assert [s for s, _, _ in r["curve"]] == [0, 2 * chunk]  # the eval at 0 and the one at the stop
        assert r["train_sps"] > 0
        assert r["config"]["unroll_length"] == 4 and r["config"]["policy_hidden_sizes"] == [16]


def test_learn_vs_ppo_and_sac_reject_bad_runs_before_any_work(tmp_path, capsys):
    from benchmarks import learn_vs_ppo, learn_vs_sac

    with pytest.raises(SystemExit, match="off-policy"):
        learn_vs_ppo.main(["--algo", "vmpo,mpo", "--envs", "builtin:pendulum", "--out", str(tmp_path / "a.json")])
    for script, argv, message in (
        (learn_vs_ppo.main, ["--algo", "vmpo", "--set", "no_such_key=1"], "none of vmpo"),
        (learn_vs_ppo.main, ["--algo", "vmpo", "--steps", "0"], "--steps 0: must be >= 1"),
        # The peer cannot run on a builtin task: said at once, not after ours has trained.
        (learn_vs_ppo.main, ["--algo", "trpo", "--envs", "builtin:pendulum"], "Brax peers run on dmc:"),
        (learn_vs_ppo.main, ["--algo", "vmpo", "--envs", "dmc:CartpoleSwingup", "--set", "num_minibatches=7"],
         "do not split into num_minibatches=7"),
        # --num-envs applies to the peer too: PPO's batch must split over it.
        (learn_vs_ppo.main, ["--algo", "vmpo", "--envs", "dmc:CartpoleSwingup", "--num-envs", "1000",
                             "--set", "unroll_length=8", "--set", "num_minibatches=8"],
         "Brax PPO on dmc:CartpoleSwingup: batch_size x num_minibatches = 32768 is not a multiple of num_envs=1000"),
        (learn_vs_sac.main, ["--algo", "nope"], "unknown algorithm 'nope'"),
        (learn_vs_sac.main, ["--set", "no_such_key=1"], "unknown mpo config key 'no_such_key'"),
        (learn_vs_sac.main, ["--num-envs", "0"], "--num-envs 0: must be >= 1"),
        (learn_vs_sac.main, ["--envs", "builtin:pendulum"], "Brax peers run on dmc:"),
    ):
        with pytest.raises(SystemExit) as e:
            script([*argv, "--out", str(tmp_path / "b.json")])
        assert e.value.code == 2 and message in capsys.readouterr().err, argv
    assert not any(tmp_path.iterdir())


def test_results_files_are_never_silently_replaced(tmp_path, capsys):
    from benchmarks import control, learn_vs_ppo, learn_vs_sac

    kept = tmp_path / "kept.json"
    kept.write_text('{"mine": 1}')
    blocker = tmp_path / "afile"
    blocker.write_text("")
    cheap = ["--envs", "builtin:pendulum"]
    for script, argv in ((sps.main, ["--algos", "mpo", *cheap]), (learn_vs_sac.main, cheap),
                         (learn_vs_ppo.main, ["--algo", "vmpo", *cheap]), (control.main, []),
                         (scaling.main, ["--algos", "mpo", *cheap]), (learn.main, ["run", "--algos", "mpo", *cheap])):
        with pytest.raises(SystemExit) as e:
            script([*argv, "--out", str(kept)])
        assert e.value.code == 2
        assert f"--out {kept} exists; pass --overwrite" in capsys.readouterr().err
        # A folder that cannot be made is found before any work, not after it.
        with pytest.raises(SystemExit) as e:
            script([*argv, "--out", str(blocker / "x.json")])
        assert e.value.code == 2 and "cannot write there" in capsys.readouterr().err
    assert kept.read_text() == '{"mine": 1}'
    # learn run may add to its file; aggregate must not write over its input.
    with pytest.raises(SystemExit):
        learn.main(["run", "--algos", "mpo", *cheap, "--out", str(kept)])
    assert "or --resume to add to it" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        learn.main(["aggregate", str(kept), "--out", str(kept)])
    assert e.value.code == 2 and "is also an input" in capsys.readouterr().err
    assert kept.read_text() == '{"mine": 1}'


@pytest.mark.parametrize("script, argv, message", [
    ("sps", ["--algos", "mpo", "--envs", "builtin:nope"], "unknown builtin task 'nope'"),
    ("sps", ["--algos", "mpo", "--envs", "builtin:pendulum", "--ceiling-steps", "0"], "--ceiling-steps"),
    ("scaling", ["--algos", "mpo", "--envs", "builtin:nope"], "unknown builtin task 'nope'"),
    ("scaling", ["--algos", "mpo", "--envs", "builtin:pendulum", "--point-timeout", "-1"], "--point-timeout -1.0"),
])
def test_sps_and_scaling_check_tasks_and_limits_first(script, argv, message, tmp_path, capsys):
    main = {"sps": sps.main, "scaling": scaling.main}[script]
    with pytest.raises(SystemExit) as e:
        main([*argv, "--out", str(tmp_path / "o.json")])
    assert e.value.code == 2 and message in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_learn_records_a_run_cut_short_by_sigterm_and_starts_no_other(tmp_path, monkeypatch):
    """``timeout`` ends ``learn run``: the run in progress is written with what it reached
    (terminated) and the next seed never starts; ``--resume`` trains the cut run again."""
    calls = []

    def fake_run_ours(algo, task, num_envs, steps, seed=0, on_update=None, **kw):
        calls.append(seed)
        run = {"algo": algo, "task": task, "seed": seed, "num_envs": num_envs,
               "curve": [[0, 1.0, 0.5], [100, 50.0, 1.0]]}
        on_update(run)  # after an evaluation: the JSON holds it as partial
        assert json.loads(out.read_text())[-1]["partial"] is True
        return {**run, "terminated": True} if len(calls) == 1 else run

    monkeypatch.setattr(common, "run_ours", fake_run_ours)
    out = tmp_path / "learn.json"
    argv = ["run", "--algos", "mpo", "--peers", "none", "--envs", "builtin:pendulum", "--seeds", "0,1",
            "--steps", "200", "--num-envs", "8", "--evals", "1", "--score-range", "builtin:pendulum=0:200",
            "--reps", "10", "--out", str(out)]
    try:
        learn.main(argv)
        runs = json.loads(out.read_text())
        assert calls == [0] and [(r["seed"], r.get("terminated")) for r in runs] == [(0, True)]
        learn.main(argv + ["--resume"])
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
    assert calls == [0, 0, 1]
    assert [(r["seed"], r.get("terminated")) for r in json.loads(out.read_text())] == [(0, None), (1, None)]


def test_mbrl_writes_a_csv_row_per_round_and_seed(tmp_path, capsys):
    import csv

    from benchmarks import mbrl
    from benchmarks.results_csv import COLUMNS

    out = tmp_path / "rows.csv"
    assert mbrl.main(["--env", "builtin:pendulum", "--seeds", "0,1", "--rounds", "2", "--num-envs", "2",
                      "--action-repeat", "4", "--horizon", "5", "--samples", "8", "--iterations", "1",
                      "--ensemble", "2", "--hidden", "16", "--epochs", "1", "--min-sgd-steps", "10",
                      "--distill", "1", "--distill-cold-labels", "0,1", "--card", "CPU", "--commit", "abc1234",
                      "--out", str(out)]) == 0
    with open(out) as f:
        rows = list(csv.DictReader(f))
    assert tuple(rows[0]) == COLUMNS
    # 2 episodes of 200 env steps a round, then per variant (shadow, cold labels) one distillation iteration of
    # 2 policy episodes
    shadow, cold = "mbrl_policy_e0_w0", "mbrl_policy_e0_w0_cold"
    assert [(r["algo"], r["seed"], r["env_steps"]) for r in rows] == [
        ("mbrl", "0", "400"), ("mbrl", "0", "800"), (shadow, "0", "1200"), (cold, "0", "1200"),
        ("mbrl", "1", "400"), ("mbrl", "1", "800"), (shadow, "1", "1200"), (cold, "1", "1200")]
    assert {r["card"] for r in rows} == {"CPU"}
    assert all(0.0 <= float(r["return"]) <= 200.0 for r in rows)  # the pendulum's reward is in [0, 1]
    assert "seed 1 round 1: 800 env steps" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="mbrl: --seeds takes comma-separated integers"):
        mbrl.main(["--seeds", "a"])
    with pytest.raises(SystemExit, match="random_rounds=3 exceeds rounds=2"):
        mbrl.main(["--rounds", "2", "--random-rounds", "3"])


def test_mbrl_labels_measures_label_noise_and_a_fit_curve(tmp_path):
    from benchmarks import mbrl_labels

    out = tmp_path / "labels.json"
    assert mbrl_labels.main(["--env", "builtin:pendulum", "--rounds", "3", "--num-envs", "2", "--horizon", "5",
                             "--samples", "8", "--min-sgd-steps", "10", "--states", "6", "--keys", "3",
                             "--sizes", "20", "--policy-states", "--out", str(out)]) == 0
    r = json.loads(out.read_text())
    assert len(r["round_returns"]) == 3
    noise = r["noise"]
    assert noise["states"] == 6 and noise["keys"] == 3
    # The variance at a fixed state is a part of the variance over states and keys together.
    assert 0.0 <= noise["label_var_at_a_state"] <= noise["label_var_over_states"] + 1e-9
    # Planned rounds 2 and 3 of 2 episodes x 50 planning steps: round 2's 100 rows fitted, round 3's held out.
    fit = r["fit"]
    assert fit["heldout_rows"] == 100 and [c["rows"] for c in fit["curve"]] == [20, 100]
    assert all(c["fit_mse"] >= 0 and c["heldout_mse"] >= 0 for c in fit["curve"])
    shadow = r["policy_states"]["noise"]  # the same measures at the states a distilled policy visits
    assert shadow["states"] == 6 and 0.0 <= shadow["label_var_at_a_state"] <= shadow["label_var_over_states"] + 1e-9
    assert shadow["warm_label_gap_to_cold_mean"] >= 0.0
