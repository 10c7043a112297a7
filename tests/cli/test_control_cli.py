"""``mpo-jax control``: run directory, cost curves, and bad input."""

import json
import math

import pytest

from mpo_jax.cli.main import main


def _records(run):
    return [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]


def test_ilqr_swings_the_pendulum_up_and_writes_a_run_dir(tmp_path, capsys):
    run = tmp_path / "ilqr"
    assert main(["control", "--method", "ilqr", "--env", "builtin:pendulum", "--iterations", "80",
                 "--out", str(run)]) == 0
    for name in ("config.json", "metrics.jsonl", "summary.json", "cost_curve.png"):
        assert (run / name).exists(), name
    records = _records(run)
    costs = [r["control/cost"] for r in records]
    assert records[0]["iteration"] == 0 and costs[-1] < 0.5 * costs[0]
    assert all(b <= a + 1e-6 for a, b in zip(costs, costs[1:]))  # iLQR only accepts improving steps
    summary = json.loads((run / "summary.json").read_text())
    assert math.cos(summary["final_state"][0]) > 0.95  # upright (theta = 0 mod 2 pi)
    capsys.readouterr()
    for argv in (["eval", str(run)], ["train", "--resume", str(run)]):  # no checkpoint: said plainly
        assert main(argv) == 2
        assert "is a run of mpo-jax control (trajectory optimisation)" in capsys.readouterr().err


@pytest.mark.simulator
def test_ilqr_through_mjx_dynamics(tmp_path):
    run = tmp_path / "mjx"
    assert main(["control", "--method", "ilqr", "--env", "mjx:pendulum", "--horizon", "60", "--iterations", "50",
                 "--out", str(run)]) == 0
    records = _records(run)
    costs = [r["control/cost"] for r in records]
    assert costs[-1] < 0.3 * costs[0]
    summary = json.loads((run / "summary.json").read_text())
    assert math.cos(summary["final_state"][0]) > 0.99 and len(summary["final_state"]) == 2
    config = json.loads((run / "config.json").read_text())["control_config"]
    assert config["env"] == "mjx:pendulum" and config["horizon"] == 60


def test_gps_trains_one_policy_from_several_conditions(tmp_path):
    run = tmp_path / "gps"
    assert main(["control", "--method", "gps", "--env", "builtin:point_mass", "--horizon", "30", "--iterations", "8",
                 "--conditions", "3", "--samples", "4", "--out", str(run)]) == 0
    records = _records(run)
    assert records[-1]["env_steps"] == 8 * 3 * 4 * 30  # iterations x conditions x rollouts x horizon
    assert records[-1]["control/cost"] < 0.7 * records[0]["control/cost"]  # the global policy's cost
    assert all(r["control/success"] == 1.0 and "control/local_cost" in r for r in records)
    summary = json.loads((run / "summary.json").read_text())
    assert len(summary["conditions"]) == 3 and len(summary["policy_cost_per_condition"]) == 3
    # The summary's per-condition costs are the last record's, averaged.
    assert math.isclose(sum(summary["policy_cost_per_condition"]) / 3, records[-1]["control/cost"], rel_tol=1e-5)
    assert json.loads((run / "config.json").read_text())["control_config"]["method"] == "gps"


@pytest.mark.parametrize("method", ["dagger", "plato"])
def test_imitation_of_ilqr_experts_through_the_cli(method, tmp_path):
    run = tmp_path / method
    assert main(["control", "--method", method, "--env", "builtin:point_mass", "--horizon", "20", "--iterations", "3",
                 "--conditions", "2", "--samples", "2", "--out", str(run)]) == 0
    records = _records(run)
    assert [r["control/dataset_size"] for r in records] == [80, 160, 240]  # aggregated: 2 x 2 x 20 rows a time
    assert records[-1]["env_steps"] == 3 * 2 * 2 * 20
    assert records[0]["control/beta"] == 1.0 and records[1]["control/beta"] == (0.5 if method == "dagger" else 0.0)
    summary = json.loads((run / "summary.json").read_text())
    assert len(summary["expert_cost_per_condition"]) == 2
    assert math.isclose(sum(summary["expert_cost_per_condition"]) / 2, records[-1]["control/expert_cost"],
                        rel_tol=1e-5)
    # The learner ends within 10% of the experts here (point mass, 3 iterations).
    assert records[-1]["control/cost"] < 1.1 * records[-1]["control/expert_cost"]


def test_dagger_with_the_mpc_expert_through_the_cli(tmp_path):
    run = tmp_path / "mpc"
    assert main(["control", "--method", "dagger", "--expert", "mpc", "--plan-horizon", "10", "--policy-start",
                 "--env", "builtin:point_mass", "--horizon", "20", "--iterations", "3", "--conditions", "2",
                 "--samples", "2", "--out", str(run)]) == 0
    records = _records(run)
    assert [r["control/dataset_size"] for r in records] == [80, 160, 240]
    config = json.loads((run / "config.json").read_text())["control_config"]
    assert (config["expert"], config["plan_horizon"], config["policy_start"]) == ("mpc", 10, True)
    summary = json.loads((run / "summary.json").read_text())
    assert summary["expert_labels"] == 240
    assert len(summary["fresh_starts"]) == len(summary["policy_cost_per_fresh_start"]) == 8
    assert len(summary["expert_cost_per_fresh_start"]) == 8
    # The expert's cost is its own closed loop's (MPC from each condition), as in the records.
    assert math.isclose(sum(summary["expert_cost_per_condition"]) / 2, records[-1]["control/expert_cost"],
                        rel_tol=1e-5)
    assert records[-1]["control/cost"] < 1.1 * records[-1]["control/expert_cost"]


def test_dagger_keeps_the_iteration_with_the_lowest_worst_ratio(tmp_path):
    run = tmp_path / "best"
    assert main(["control", "--method", "dagger", "--expert", "mpc", "--plan-horizon", "10", "--policy-start",
                 "--compare-plans", "--keep", "best", "--env", "builtin:point_mass", "--horizon", "20",
                 "--iterations", "3", "--conditions", "2", "--samples", "2", "--out", str(run)]) == 0
    ratios = [r["control/worst_ratio"] for r in _records(run)]
    summary = json.loads((run / "summary.json").read_text())
    assert summary["kept_iteration"] == 1 + ratios.index(min(ratios))
    assert summary["kept_worst_ratio"] == min(ratios)
    assert len(summary["validation_starts"]) == 8
    # The summary's costs are the kept policy's: its conditions' ratio is within the kept worst one.
    per_condition = [p / e for p, e in zip(summary["policy_cost_per_condition"], summary["expert_cost_per_condition"])]
    assert max(per_condition) <= summary["kept_worst_ratio"] * (1 + 1e-5)
    # And the validation starts are neither the conditions nor the fresh starts.
    assert not set(map(tuple, summary["validation_starts"])) & set(map(tuple, summary["fresh_starts"]))


def test_lqr_flm_lowers_the_sample_cost(tmp_path):
    run = tmp_path / "flm"
    assert main(["control", "--method", "lqr-flm", "--env", "builtin:point_mass", "--horizon", "30",
                 "--iterations", "6", "--out", str(run)]) == 0
    records = _records(run)
    assert records[-1]["control/cost"] < 0.6 * records[0]["control/cost"]
    assert records[-1]["env_steps"] == 6 * 8 * 30  # iterations x rollouts x horizon


@pytest.mark.parametrize("method, min_return", [("mpc", 60.0), ("mppi", 35.0)])
def test_receding_horizon_control_swings_the_pendulum_up_and_prints_steps_per_second(method, min_return, tmp_path,
                                                                                       capsys):
    # 120 control steps (6 s) from hanging down: measured returns 66.7 (mpc) and 46.3 (mppi);
    # hanging still earns 0 per step.
    run = tmp_path / method
    assert main(["control", "--method", method, "--env", "builtin:pendulum", "--horizon", "40",
                 "--iterations", "120", "--out", str(run)]) == 0
    out = capsys.readouterr().out
    assert "done: 120 control steps x 1 start(s) at " in out and " steps/s (" in out and "task return " in out
    records = _records(run)
    assert [r["iteration"] for r in records] == list(range(1, 121)) and records[-1]["env_steps"] == 120
    assert records[-1]["control/cost"] < 0.25 * records[0]["control/cost"]  # a step's cost: near upright vs hanging
    summary = json.loads((run / "summary.json").read_text())
    assert summary["status"] == "done" and summary["control_steps"] == 120 and summary["starts"] == 1
    assert summary["steps_per_s"] > 0 and summary["horizon"] == 40
    assert summary["task_return"] > min_return
    assert math.isclose(summary["task_return"], sum(r["control/reward"] for r in records), rel_tol=1e-4)
    assert math.cos(summary["final_states"][0][0]) > 0.9
    config = json.loads((run / "config.json").read_text())["control_config"]
    assert config["method"] == method and config["conditions"] == 1


def test_model_based_mpc_through_the_cli(tmp_path, capsys):
    # Plumbing only (the swing-up is tests/control/test_model_based_mpc.py): 2 rounds on the
    # pendulum from 3 random rollouts and 1 start a round (300 and 420 rows: one padded size).
    run = tmp_path / "mbmpc"
    assert main(["control", "--method", "mbmpc", "--env", "builtin:pendulum", "--horizon", "10",
                 "--iterations", "2", "--samples", "3", "--conditions", "1", "--out", str(run)]) == 0
    assert "done: cost " in capsys.readouterr().out
    records = _records(run)
    assert [r["iteration"] for r in records] == [1, 2]
    # Fitted on 3 x 100 random transitions, then those and the first round's 120.
    assert [r["control/dataset_size"] for r in records] == [300, 420]
    assert [r["env_steps"] for r in records] == [420, 540]
    assert all(r["control/model_error"] >= 0 for r in records)
    summary = json.loads((run / "summary.json").read_text())
    assert summary["status"] == "done" and summary["rounds"] == 2 and len(summary["cost_per_start"]) == 1
    assert math.isclose(summary["final_cost"], summary["cost_per_start"][0], rel_tol=1e-5)
    config = json.loads((run / "config.json").read_text())["control_config"]
    assert config["method"] == "mbmpc" and config["num_samples"] == 3 and config["conditions"] == 1


def test_model_based_rl_through_the_cli(tmp_path, capsys):
    run = tmp_path / "mbrl"
    assert main(["control", "--method", "mbrl", "--env", "builtin:pendulum", "--iterations", "2", "--conditions", "2",
                 "--action-repeat", "4", "--plan-horizon", "5", "--samples", "8", "--out", str(run)]) == 0
    records = _records(run)
    # 2 episodes of the pendulum's 200 env steps a round; 50 planning steps of 4 env steps each.
    assert [r["env_steps"] for r in records] == [400, 800]
    assert [r["control/dataset_size"] for r in records] == [100, 200]
    for r in records:
        assert r["control/cost"] == -r["eval/return_mean"]
        assert r["eval/return_min"] <= r["eval/return_mean"] <= r["eval/return_max"]
    assert "control/model_loss" not in records[0] and math.isfinite(records[1]["control/model_loss"])
    summary = json.loads((run / "summary.json").read_text())
    assert summary["status"] == "done" and summary["env_steps"] == 800
    assert len(summary["returns_last_round"]) == 2
    assert "policy_returns_last" not in summary


def test_model_based_rl_distills_its_planner_through_the_cli(tmp_path):
    run = tmp_path / "mbrl_distill"
    assert main(["control", "--method", "mbrl", "--env", "builtin:pendulum", "--iterations", "2", "--conditions", "2",
                 "--action-repeat", "4", "--plan-horizon", "5", "--samples", "8", "--distill", "2",
                 "--out", str(run)]) == 0
    records = _records(run)
    assert [r["iteration"] for r in records] == [1, 2, 3, 4]
    # Each distillation iteration runs 2 policy episodes of 200 env steps after the rounds' 800.
    assert [r["env_steps"] for r in records] == [400, 800, 1200, 1600]
    rounds, distilled = records[:2], records[2:]
    assert all("eval/policy_return_mean" not in r for r in rounds)
    # The first fit's labels: the planned round's 2 episodes x 50 planning steps; the next adds the
    # policy's own 100 visited states, labelled by the planner.
    assert [r["control/distill_labels"] for r in distilled] == [100, 200]
    for r in distilled:
        assert r["control/cost"] == -r["eval/policy_return_mean"]
        assert r["eval/policy_return_min"] <= r["eval/policy_return_mean"] <= r["eval/policy_return_max"]
        assert math.isfinite(r["control/distill_fit_loss"]) and r["control/distill_label_error"] >= 0
    summary = json.loads((run / "summary.json").read_text())
    assert summary["distill_iterations"] == 2 and len(summary["policy_returns_last"]) == 2
    assert summary["final_cost"] == distilled[-1]["control/cost"]


def test_receding_horizon_options_are_checked_before_compiling():
    from mpo_jax.cli.control import ControlRunConfig
    from mpo_jax.runs.errors import UsageError

    with pytest.raises(UsageError, match=r"^MPPIConfig.num_samples=1 is invalid; allowed: an integer >= 2$"):
        ControlRunConfig(method="mppi", num_samples=1)
    assert ControlRunConfig(method="mppi").num_samples == 128  # MPPIConfig's default
    assert ControlRunConfig(method="mpc").conditions == 1 and ControlRunConfig(method="gps").conditions == 4
    assert ControlRunConfig(method="mbmpc").num_samples == 16 and ControlRunConfig(method="mbmpc").conditions == 4
    from mpo_jax.cli.control import model_based_config

    mb = model_based_config(ControlRunConfig(method="mbmpc", iterations=3, horizon=40, condition_spread=0.2))
    assert (mb.rounds, mb.random_rollouts, mb.starts, mb.initial_state_std, mb.mpc.horizon) == (3, 16, 4, 0.2, 40)
    assert mb.model.angle_dims == (0,)  # the pendulum's angle as (sin, cos)


@pytest.mark.parametrize("argv, message", [
    (["control", "--method", "ddp"], "unknown method 'ddp'; allowed: ilqr, lqr-flm, gps, dagger, plato, mpc, mppi"),
    (["control", "--env", "dmc:CheetahRun"], "control task 'dmc:CheetahRun' is not available"),
    (["control", "--env", "mjx:humanoid"], "allowed: builtin:pendulum, builtin:cartpole_swingup, "
                                           "builtin:point_mass, mjx:pendulum, mjx:cartpole_swingup"),
    (["control", "--iterations", "0"], "iterations=0 is invalid"),
    (["control", "--method", "mpc", "--horizon", "0"], "horizon=0 is invalid; allowed: >= 1"),
    (["control", "--method", "mppi", "--epsilon", "0.5"],
     "--epsilon (lqr-flm/gps only): not an option of --method mppi"),
    (["control", "--method", "lqr-flm", "--epsilon", "inf"], "epsilon=inf is invalid; allowed: finite and > 0"),
    (["control", "--seed", "1e30"], "allowed: 0 to 4294967295"),
    (["control", "--method", "lqr-flm", "--horizon", "1", "--samples", "2"],
     "samples x horizon = 2 x 1 transitions are fewer than the 4 mixture components"),
    (["control", "--samples", "4", "--fixed-epsilon"],
     "--samples (lqr-flm/gps/dagger/plato/mppi/mbmpc/mbrl only), --fixed-epsilon (lqr-flm only): not an option of "
     "--method ilqr"),
    (["control", "--method", "lqr-flm", "--conditions", "3"],
     "--conditions (gps/dagger/plato/mpc/mppi/mbmpc/mbrl only): not an option of --method lqr-flm"),
    (["control", "--method", "dagger", "--epsilon", "0.5"],
     "--epsilon (lqr-flm/gps only): not an option of --method dagger"),
    (["control", "--method", "plato", "--expert", "mpc"], "--expert (dagger only): not an option of --method plato"),
    (["control", "--method", "mpc", "--plan-horizon", "10"],
     "--plan-horizon (dagger/mbrl only): not an option of --method mpc"),
    (["control", "--method", "gps", "--angle-inputs"], "--angle-inputs (dagger/plato only): not an option of"),
    (["control", "--method", "dagger", "--beta-decay", "2"], "beta_decay must be in [0, 1]"),
    (["control", "--method", "dagger", "--expert", "mpc", "--compare-plans"],
     "--compare-plans needs --expert mpc and --policy-start"),
    (["control", "--method", "mpc", "--keep", "best"], "--keep (dagger/plato only): not an option of --method mpc"),
    (["control", "--method", "gps", "--fixed-epsilon"],
     "--fixed-epsilon (lqr-flm only): not an option of --method gps"),
    (["control", "--method", "gps", "--conditions", "0"], "conditions=0 is invalid; allowed: >= 1"),
    (["control", "--method", "gps", "--samples", "1"], "num_samples must be >= 2 for gps"),
    (["control", "--method", "mbmpc", "--epsilon", "0.5"],
     "--epsilon (lqr-flm/gps only): not an option of --method mbmpc"),
    (["control", "--method", "mbmpc", "--fixed-epsilon"],
     "--fixed-epsilon (lqr-flm only): not an option of --method mbmpc"),
    (["control", "--method", "dagger", "--expert", "mpc", "--observe", "velocities"],
     "observe='velocities' is invalid; allowed: state, positions"),
    (["control", "--method", "dagger", "--expert", "mpc", "--stack", "0"], "stack=0 is invalid; allowed: an integer >= 1"),
    (["control", "--method", "dagger", "--expert", "mpc", "--obs-noise", "-0.1"],
     "obs_noise=-0.1 is invalid; allowed: finite and >= 0"),
    (["control", "--method", "dagger", "--expert", "mpc", "--obs-noise", "nan"],
     "obs_noise=nan is invalid; allowed: finite and >= 0"),
    (["control", "--method", "dagger", "--observe", "positions"],
     "--observe, --stack and --obs-noise are for --method dagger --expert mpc only"),
    (["control", "--method", "plato", "--stack", "2"], "--stack (dagger only): not an option of --method plato"),
    (["control", "--method", "dagger", "--expert", "mpc", "--observe", "positions", "--frame-rates"],
     "--frame-rates needs --stack 2 or more"),
    (["control", "--method", "mppi", "--plan-restarts", "2"],
     "--plan-restarts (dagger/mpc only): not an option of --method mppi"),
    (["control", "--method", "mpc", "--plan-restarts", "-1"], "plan_restarts=-1 is invalid; allowed: an integer >= 0"),
    (["control", "--method", "dagger", "--plan-restarts", "1"],
     "--plan-restarts is for --method mpc and --method dagger --expert mpc only"),
    (["control", "--method", "mbrl", "--horizon", "30"],
     "--horizon (ilqr/lqr-flm/gps/dagger/plato/mpc/mppi/mbmpc only): not an option of --method mbrl"),
    (["control", "--method", "ilqr", "--action-repeat", "2"], "--action-repeat (mbrl only): not an option of"),
    (["control", "--method", "ilqr", "--distill", "2"], "--distill (mbrl only): not an option of --method ilqr"),
    (["control", "--method", "mbrl", "--iterations", "1", "--distill", "2"],
     "--distill needs a round that plans: --iterations 1 rounds are all random-action rounds"),
    (["control", "--method", "mbrl", "--env", "builtin:catch"],
     "model-based RL plans continuous actions; builtin:catch is discrete"),
    (["control", "--method", "mbrl", "--env", "dmc:NoSuchTask"], "unknown dmc task 'NoSuchTask'"),
    (["control", "--method", "mbrl", "--samples", "1"], "MPPIConfig"),
    (["control", "--method", "ilqr", "--env", "dmc:CartpoleSwingup"],
     "control task 'dmc:CartpoleSwingup' is not available"),
])
def test_bad_control_input_exits_2(argv, message, capsys, tmp_path):
    out = tmp_path / "run"
    assert main([*argv, "--out", str(out)]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


def test_an_out_path_that_cannot_be_made_exits_2(tmp_path, capsys):
    (tmp_path / "afile").write_text("")
    assert main(["control", "--out", str(tmp_path / "afile" / "sub")]) == 2
    assert "cannot create it" in capsys.readouterr().err


def test_a_non_finite_cost_or_a_crash_is_reported_and_recorded(tmp_path, capsys, monkeypatch):
    from mpo_jax.cli import control

    def records(config):
        yield {"env_steps": 1, "iteration": 1, "control/cost": 3.0}
        yield {"env_steps": 2, "iteration": 2, "control/cost": math.inf}

    monkeypatch.setattr(control, "_ilqr_records", records)
    run = tmp_path / "inf"
    assert main(["control", "--out", str(run)]) == 3
    assert "Inf detected in metric 'control/cost' at iteration 2" in capsys.readouterr().err
    summary = json.loads((run / "summary.json").read_text())
    assert summary["status"] == "nan" and summary["final_cost"] == 3.0

    def crashing(config):
        yield {"env_steps": 1, "iteration": 1, "control/cost": 3.0}
        raise RuntimeError("solver blew up")

    monkeypatch.setattr(control, "_ilqr_records", crashing)
    run = tmp_path / "crash"
    with pytest.raises(RuntimeError, match="solver blew up"):  # a bug shows its traceback
        main(["control", "--out", str(run)])
    capsys.readouterr()
    summary = json.loads((run / "summary.json").read_text())
    assert summary == {"status": "error", "message": "RuntimeError: solver blew up"}
    assert main(["control", "--out", str(run)]) == 2
    assert "already holds a control run; choose another --out" in capsys.readouterr().err


def test_control_refuses_an_existing_run(tmp_path, capsys):
    run = tmp_path / "taken"
    run.mkdir()
    (run / "config.json").write_text("{}")
    assert main(["control", "--out", str(run)]) == 2
    assert "already holds a run" in capsys.readouterr().err


def test_control_refusal_of_a_training_run_gives_no_resume_hint(tmp_path, capsys):
    run = tmp_path / "trained"
    (run / "checkpoints" / "100").mkdir(parents=True)
    (run / "config.json").write_text('{"algo": "mpo"}')
    assert main(["control", "--out", str(run)]) == 2
    err = capsys.readouterr().err
    assert "already holds a training run; choose another --out" in err and "--resume" not in err  # control has none


@pytest.mark.parametrize("method,expected", [("lqr-flm", 8), ("gps", 5), ("dagger", 4), ("plato", 4)])
def test_samples_default_is_the_methods_library_default(method, expected):
    # Without --samples the CLI runs what LQRFLMConfig / GPSConfig / DAggerConfig default to
    # (it used to run 8 for every method); --samples still overrides it.
    from mpo_jax.cli.control import ControlRunConfig

    assert ControlRunConfig(method=method).num_samples == expected
    assert ControlRunConfig(method=method, num_samples=3).num_samples == 3


def test_receding_horizon_batch_and_sample_flags_reach_the_planner(tmp_path):
    out = tmp_path / "mppi"
    assert main(["control", "--method", "mppi", "--env", "builtin:pendulum", "--horizon", "10", "--iterations", "3",
                 "--samples", "8", "--conditions", "2", "--out", str(out)]) == 0
    config = json.loads((out / "config.json").read_text())
    flat = json.dumps(config)
    assert '"num_samples": 8' in flat and '"conditions": 2' in flat, flat


def test_dagger_observation_and_restart_flags_reach_the_learner_and_the_expert():
    from mpo_jax.cli.control import ControlRunConfig, dagger_config, planner_config

    run = dagger_config(ControlRunConfig(method="dagger", env="builtin:cartpole_swingup", expert="mpc",
                                         observe="positions", stack=2, obs_noise=0.05, plan_restarts=3))
    assert (run.observed_dims, run.stack, run.obs_noise, run.mpc.restarts) == ((0, 1), 2, 0.05, 3)
    assert run.frame_interval is None
    assert dagger_config(ControlRunConfig(method="dagger", expert="mpc", observe="positions", stack=3,
                                          frame_rates=True)).frame_interval == 0.05
    assert dagger_config(ControlRunConfig(method="dagger", env="builtin:pendulum", expert="mpc",
                                          observe="positions")).observed_dims == (0,)
    assert dagger_config(ControlRunConfig(method="dagger", expert="mpc")).observed_dims is None
    assert planner_config(ControlRunConfig(method="mpc", plan_restarts=2)).restarts == 2


def test_dagger_with_stacked_positions_through_the_cli(tmp_path):
    run = tmp_path / "observed"
    assert main(["control", "--method", "dagger", "--expert", "mpc", "--plan-horizon", "10", "--env",
                 "builtin:pendulum", "--horizon", "15", "--iterations", "2", "--conditions", "2", "--samples", "1",
                 "--sgd-steps", "5", "--angle-inputs", "--observe", "positions", "--stack", "2", "--obs-noise",
                 "0.01", "--keep", "best", "--out", str(run)]) == 0
    summary = json.loads((run / "summary.json").read_text())
    assert len(summary["policy_cost_per_fresh_start"]) == 8
    assert all(math.isfinite(c) for c in summary["policy_cost_per_fresh_start"] + summary["policy_cost_per_condition"])
