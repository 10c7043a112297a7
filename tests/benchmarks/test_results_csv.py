"""results_csv: one row per evaluation from run dirs, sweep dirs and benchmark JSON, split by variant."""

import json

from benchmarks import results_csv


def _run_dir(path, seed, evals, algo="mpo", env="dmc:CheetahRun"):
    path.mkdir(parents=True)
    (path / "config.json").write_text(json.dumps({"algo": algo, "run": {"env": env, "seed": seed}}))
    lines = []
    for steps, ret, wall in evals:
        lines.append(json.dumps({"env_steps": steps, "train/wall_s": wall, "loss/critic": 1.0}))  # a log row
        lines.append(json.dumps({"env_steps": steps, "train/wall_s": wall, "eval/return_mean": ret}))
    lines.append(lines[-1])  # a resumed run logs its last evaluation again
    (path / "metrics.jsonl").write_text("\n".join(lines) + '\n{"env_steps": 9')  # and a torn last line


def test_sweep_and_peer_rows_with_one_file_per_variant(tmp_path):
    sweep = tmp_path / "sweep"
    _run_dir(sweep / "runs" / "dmc_CheetahRun__epsilon_mean=0.05__s0", 0, [(100, 10.0, 5.0), (200, 20.0, 6.5)])
    _run_dir(sweep / "runs" / "dmc_CheetahRun__epsilon_mean=0.05__s1", 1, [(100, 11.0, 5.0)])
    _run_dir(sweep / "runs" / "dmc_CheetahRun__s0", 0, [(100, 7.0, 5.0)])
    peers = tmp_path / "sac.json"
    peers.write_text(json.dumps([{"algo": "brax_sac", "task": "dmc:CheetahRun", "seed": 2,
                                  "curve": [[0, 0.5, 60.0], [500, 574.47, 122.3]]}]))
    out = tmp_path / "res" / "cheetah_{variant}.csv"
    assert results_csv.main([str(sweep), str(peers), "--card", "H200", "--commit", "abc", "--out", str(out)]) == 0
    files = sorted(p.name for p in (tmp_path / "res").iterdir())
    assert files == ["cheetah_base.csv", "cheetah_epsilon_mean-0.05.csv"]
    rows = results_csv.read_rows(tmp_path / "res" / "cheetah_epsilon_mean-0.05.csv")
    assert [(r["seed"], r["env_steps"], r["return"], r["wall_s"]) for r in rows] == [
        (0, 100, 10.0, 5.0), (0, 200, 20.0, 6.5), (1, 100, 11.0, 5.0)]
    assert all(r["algo"] == "mpo" and r["task"] == "dmc:CheetahRun" and r["card"] == "H200"
               and r["commit"] == "abc" for r in rows)
    base = results_csv.read_rows(tmp_path / "res" / "cheetah_base.csv")
    assert [(r["algo"], r["seed"], r["return"]) for r in base] == [("mpo", 0, 7.0), ("sac", 2, 0.5), ("sac", 2, 574.47)]
    header = (tmp_path / "res" / "cheetah_base.csv").read_text().splitlines()[0]
    assert header == "algo,task,seed,env_steps,wall_s,return,card,commit"


def test_not_a_run_is_a_one_line_error(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert results_csv.main([str(tmp_path / "empty"), "--card", "x", "--commit", "y", "--out",
                             str(tmp_path / "o.csv")]) == 2
    assert "neither a run directory" in capsys.readouterr().err


def test_metric_picks_another_evaluation_of_the_run_dirs(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"algo": "vmpo", "run": {"env": "builtin:pendulum", "seed": 3}}))
    (run / "metrics.jsonl").write_text("\n".join(json.dumps(r) for r in [
        {"env_steps": 100, "train/wall_s": 1.0, "eval/return_mean": 30.0, "eval/sampled_return_mean": 140.0},
        {"env_steps": 200, "train/wall_s": 2.0, "eval/return_mean": 160.0},  # no sampled evaluation here
    ]) + "\n")
    out = tmp_path / "sampled.csv"
    assert results_csv.main([str(run), "--metric", "eval/sampled_return_mean", "--card", "CPU", "--commit", "c",
                             "--out", str(out)]) == 0
    assert [(r["env_steps"], r["return"]) for r in results_csv.read_rows(out)] == [(100, 140.0)]
    assert results_csv.main([str(run), "--card", "CPU", "--commit", "c", "--out", str(out)]) == 0
    assert [(r["env_steps"], r["return"]) for r in results_csv.read_rows(out)] == [(100, 30.0), (200, 160.0)]
    peers = tmp_path / "ppo.json"
    peers.write_text(json.dumps([{"algo": "brax_ppo", "task": "dmc:CheetahRun", "curve": [[0, 1.0, 1.0]]}]))
    assert results_csv.main([str(peers), "--metric", "eval/sampled_return_mean", "--card", "x", "--commit", "y",
                             "--out", str(out)]) == 2
    assert "run directories only" in capsys.readouterr().err
