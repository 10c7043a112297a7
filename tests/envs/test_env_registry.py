"""make_env validation: every bad input is a ValueError naming the value and what
is allowed, raised in Python before any tracing."""

import subprocess
import sys

import pytest

from mpo_jax.envs import VecEnv, make_env, print_env_list
from mpo_jax.envs import registry


def test_builtin_tasks_build():
    for name in ["pendulum", "point_mass", "cartpole_swingup"]:
        env = make_env(f"builtin:{name}", 3)
        assert isinstance(env, VecEnv) and env.num_envs == 3 and env.spec.name == f"builtin:{name}"


@pytest.mark.parametrize(
    "task, pattern",
    [
        ("pendulum", r"'<prefix>:<name>'.*builtin:pendulum"),
        ("gym:pendulum", r"unknown task prefix 'gym'.*\['builtin', 'brax', 'dmc'\]"),
        ("bultin:pendulum", r"did you mean 'builtin:pendulum'"),
        ("builtin:pendulm", r"unknown builtin task 'pendulm'\. Did you mean builtin:pendulum, builtin:pendulum_no_velocity\?"
                            r".*Available builtin tasks: cartpole, cartpole_no_velocity, cartpole_swingup, catch, "
                            r"pendulum, pendulum_no_velocity, point_mass"),
        ("builtin:Point_Mass", r"Did you mean builtin:point_mass"),
        ("builtin:", r"unknown builtin task ''"),
    ],
)
def test_unknown_tasks(task, pattern):
    with pytest.raises(ValueError, match=pattern):
        make_env(task, 4)


@pytest.mark.parametrize(
    "kwargs, pattern",
    [
        (dict(num_envs=0), r"num_envs must be an integer >= 1, got 0"),
        (dict(num_envs=2.0), r"num_envs must be an integer >= 1, got 2\.0"),
        (dict(num_envs=4, action_repeat=0), r"action_repeat must be an integer >= 1, got 0"),
        (dict(num_envs=4, episode_length=0), r"episode_length must be an integer >= 1 or None, got 0"),
        (dict(num_envs=4, impl="cuda"), r"impl must be one of \['jax', 'warp'\], got 'cuda'"),
        (dict(num_envs=4, reset_mode="sometimes"), r"reset_mode must be one of \['fresh', 'cached'\]"),
        (dict(num_envs=4, max_torq=3.0), r"does not accept \['max_torq'\].*'max_torque'"),
        (dict(num_envs=4, max_torque=-1.0), r"max_torque must be > 0"),
    ],
)
def test_bad_arguments(kwargs, pattern):
    with pytest.raises(ValueError, match=pattern):
        make_env("builtin:pendulum", **kwargs)


def test_warp_without_a_gpu_fails_at_construction(monkeypatch):
    import jax

    from mpo_jax.envs import playground_adapter

    # This machine (and CI) has no GPU: the real check refuses with the reason.
    if jax.default_backend() != "gpu":
        with pytest.raises(ValueError, match=r"dmc:CartpoleBalance: impl='warp' needs an NVIDIA GPU.*backend here "
                                             r"is 'cpu'.*allowed here: impl=jax"):
            make_env("dmc:CartpoleBalance", 2, impl="warp")
    # Each missing piece is named on its own.
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    import importlib.util

    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "warp" else object())
    with pytest.raises(ValueError, match=r"impl='warp' needs an NVIDIA GPU and warp-lang, but the warp-lang "
                                         r"package is not installed;"):
        playground_adapter.check_warp_usable("dmc:X")


def test_bad_numbers_fail_before_task_lookup():
    # The count is checked before the (possibly slow) name lookup.
    with pytest.raises(ValueError, match="num_envs"):
        make_env("brax:not_a_task", 0)


def test_builtin_path_does_not_import_simulators():
    code = (
        "import sys; from mpo_jax.envs import make_env; make_env('builtin:pendulum', 2); "
        "bad = [m for m in ('brax', 'mujoco_playground', 'mujoco') if m in sys.modules]; "
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_print_env_list(monkeypatch, capsys):
    monkeypatch.setattr(
        registry, "list_envs", lambda: {"builtin": ["pendulum"], "brax": ["ant"], "dmc": []}
    )
    print_env_list()
    out = capsys.readouterr().out
    assert "builtin:pendulum" in out and "brax:ant" in out and "(package not importable)" in out
