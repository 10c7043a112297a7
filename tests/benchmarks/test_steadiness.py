"""benchmarks.steadiness: drops below half the run's best so far, counted by hand on small curves."""

import pytest

from benchmarks import steadiness as st


def test_drops_and_worst_drawdown_of_a_hand_counted_curve():
    # best so far: 100, 200, 200, 200, 200 -> 90 and 50 are below half of 200; 150 is not.
    curve = [(0, 100.0), (1, 200.0), (2, 90.0), (3, 150.0), (4, 50.0), (5, 210.0)]
    drops, worst = st.run_drops(curve, min_best=150.0)
    assert drops == 2
    assert worst == pytest.approx(1 - 50 / 200)
    # Before the best reaches the threshold nothing counts; the order of the rows does not matter.
    assert st.run_drops(curve, min_best=250.0) == (0, 0.0)
    assert st.run_drops(list(reversed(curve)), min_best=150.0) == (drops, worst)
    # frac = 0.8: 90, 150 (< 160) and 50 are drops.
    assert st.run_drops(curve, min_best=150.0, frac=0.8)[0] == 3
    with pytest.raises(ValueError, match="frac"):
        st.run_drops(curve, min_best=0.0, frac=1.5)


def test_each_file_is_one_row_and_the_default_threshold_is_half_the_tasks_best(tmp_path, capsys):
    header = "algo,task,seed,env_steps,wall_s,return,card,commit\n"
    steady = tmp_path / "steady.csv"
    steady.write_text(header + "".join(f"vmpo,t,0,{i},{i},{r},CPU,x\n" for i, r in enumerate([10, 50, 60, 70])))
    shaky = tmp_path / "shaky.csv"
    shaky.write_text(header + "".join(f"vmpo,t,{s},{i},{i},{r},CPU,x\n" for s in (0, 1)
                                      for i, r in enumerate([10, 100, 20, 100])))
    assert st.main([str(steady), f"{shaky}=other"]) == 0
    out = capsys.readouterr().out
    rows = {line.split()[0]: line.split() for line in out.splitlines()[1:3]}
    # Threshold 50 (half of 100): the steady file never passes it with a drop; each shaky seed drops once.
    assert rows["steady"][2:5] == ["1", "0", "0"]
    assert rows["other"][2:5] == ["2", "2", "2"]
    assert "t 50" in out
    assert st.main([str(tmp_path / "missing.csv")]) == 2
    assert "steadiness:" in capsys.readouterr().err
