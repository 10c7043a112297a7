"""Videos: ``mpo-jax eval RUN --video`` and ``train --video-every-env-steps``. Each file must
decode, hold the expected number of frames of the requested size, and show motion."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from mpo_jax.cli.main import main

EPISODE = 10  # the fake algorithm's episode_length; builtin:pendulum steps at 20 Hz: one frame per step


def _import_logfiles():
    spec = importlib.util.spec_from_file_location("mpo_jax_test_logfiles", Path(__file__).with_name("logfiles.py"))
    module = sys.modules.setdefault(spec.name, importlib.util.module_from_spec(spec))
    if not hasattr(module, "wandb_run"):
        spec.loader.exec_module(module)
    return module


logfiles = _import_logfiles()


def gif_frames(data: bytes | Path) -> list[np.ndarray]:
    import io

    from PIL import Image, ImageSequence

    image = Image.open(io.BytesIO(data) if isinstance(data, bytes) else data)
    return [np.asarray(frame.convert("RGB")) for frame in ImageSequence.Iterator(image)]


def assert_motion(frames: list[np.ndarray]) -> None:
    """The scene (above the time bar along the bottom edge) changes during the video."""
    h = frames[0].shape[0]
    scene = [f[: h - max(2, h // 64) - 1].astype(np.int32) for f in frames]
    changed = [np.abs(scene[i] - scene[0]).max() > 0 for i in range(1, len(scene))]
    assert sum(changed) >= len(scene) // 2, f"the scene changes in only {sum(changed)} of {len(scene) - 1} frames"


@pytest.fixture(scope="module")
def run(tmp_path_factory, fake_algorithm):
    out = tmp_path_factory.mktemp("video") / "pendulum"
    assert main(["train", "--algo", "fake", "--env", "builtin:pendulum", "--steps", "48", "--out", str(out),
                 "--no-progress", "--set", "log_every_env_steps=48", "eval_every_env_steps=48",
                 "eval_num_envs=2"]) == 0
    return out


def test_eval_video_gif_shows_the_evaluated_episodes(run, capsys):
    assert main(["eval", str(run), "--video", "--video-episodes", "2", "--video-size", "96x64", "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    path = Path(result["video"]["path"])
    assert path == run / "videos" / "eval-48.gif"
    frames = gif_frames(path)
    assert len(frames) == result["video"]["frames"] == 2 * EPISODE
    assert frames[0].shape == (64, 96, 3) and result["video"]["size"] == [96, 64]
    assert result["video"]["fps"] == 20.0
    assert_motion(frames)
    # The two recorded episodes are the evaluation's two (eval_num_envs=2).
    assert sorted(result["video"]["returns"]) == pytest.approx([result["eval/return_min"], result["eval/return_max"]],
                                                               rel=1e-5)
    # Nothing is overwritten: the next default name gets a suffix.
    assert main(["eval", str(run), "--video", "--video-size", "32x32"]) == 0
    assert "eval-48-2.gif: 10 frames of 32x32 at 20 fps" in capsys.readouterr().out
    assert len(gif_frames(run / "videos" / "eval-48.gif")) == 2 * EPISODE


def test_eval_video_mp4(run, tmp_path, capsys):
    imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg", reason="MP4 needs imageio-ffmpeg (the test extra has it)")
    path = tmp_path / "clip.mp4"
    assert main(["eval", str(run), "--video", str(path), "--video-size", "64x48"]) == 0
    capsys.readouterr()
    reader = imageio_ffmpeg.read_frames(str(path))
    meta = next(reader)
    frames = [np.frombuffer(f, np.uint8).reshape(48, 64, 3) for f in reader]
    assert meta["size"] == (64, 48) and meta["fps"] == 20.0 and len(frames) == EPISODE
    assert_motion(frames)


def test_bad_video_requests_are_refused_before_compiling(run, tmp_path, capsys, trace_count):
    existing = tmp_path / "taken.gif"
    existing.write_bytes(b"mine")
    n = trace_count["n"]
    cases = [
        (["eval", str(run), "--video", str(tmp_path / "v.avi")], "unknown video format '.avi'; allowed: .gif, .mp4"),
        (["eval", str(run), "--video", str(existing)], "exists; choose another path (nothing is overwritten)"),
        (["eval", str(run), "--video", "--video-episodes", "3"],
         "--video-episodes 3 is more than the run's 2 evaluation envs"),
        (["eval", str(run), "--video", "--video-size", "15x16"], "width 15 is invalid; allowed: an even number"),
        (["eval", str(run), "--video-size", "64x64"], "--video-episodes and --video-size go with --video"),
        (["train", "--algo", "fake", "--out", str(tmp_path / "t"), "--video-size", "64x64"],
         "--video-size without --video-every-env-steps"),
    ]
    for argv, message in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, err
    assert main(["eval", str(run), "--video-size", "big"]) == 2  # argparse: WIDTHxHEIGHT
    assert "allowed: WIDTHxHEIGHT in pixels" in capsys.readouterr().err
    assert trace_count["n"] == n
    assert existing.read_bytes() == b"mine" and not (tmp_path / "t").exists()
    if (run / "videos").exists():
        assert not [p.name for p in (run / "videos").iterdir() if p.name.startswith(".")]  # no temporary files


def test_training_videos_go_to_the_run_dir_tensorboard_and_wandb(tmp_path, capsys, monkeypatch):
    pytest.importorskip("wandb", reason="wandb is in the test extra: pip install -e '.[test]'")
    for name, value in (("WANDB_MODE", "offline"), ("WANDB_SILENT", "true"),
                        ("WANDB_CONFIG_DIR", str(tmp_path / "wbc")), ("WANDB_CACHE_DIR", str(tmp_path / "wbc"))):
        monkeypatch.setenv(name, value)
    out = tmp_path / "run"
    assert main(["train", "--algo", "fake", "--env", "builtin:pendulum", "--steps", "48", "--out", str(out),
                 "--no-progress", "--logger", "tensorboard,wandb", "--video-every-env-steps", "24", "--video-size",
                 "96x64", "--set", "log_every_env_steps=24", "eval_every_env_steps=48"]) == 0
    printed = capsys.readouterr().out
    assert f"video {out}/videos/train-24.gif ({EPISODE} frames" in printed
    for step in (24, 48):
        frames = gif_frames(out / "videos" / f"train-{step}.gif")
        assert len(frames) == EPISODE and frames[0].shape == (64, 96, 3)
        assert_motion(frames)
    assert json.loads((out / "config.json").read_text())["video"] == {
        "every_env_steps": 24, "episodes": 1, "width": 96, "height": 64}
    tb = logfiles.tensorboard_values(out / "tb")["video/eval"]
    assert [step for step, _ in tb] == [24, 48]
    for step, (height, width, gif) in tb:
        assert (height, width) == (64, 96) and gif == (out / "videos" / f"train-{step}.gif").read_bytes()
    wb = logfiles.wandb_run(out)
    uploads = [h for h in wb["history"] if "video/eval/path" in h]
    assert [h["env_steps"] for h in uploads] == [24, 48] and all(h["video/eval/_type"] == "video-file" for h in uploads)
    media = [p for p in out.glob("wandb/offline-run-*/files/" + uploads[0]["video/eval/path"])]
    assert media and len(gif_frames(media[0])) == EPISODE
    # A resume keeps recording at the run's interval; --video-every-env-steps 0 would turn it off.
    assert main(["train", "--resume", str(out), "--steps", "72", "--no-progress"]) == 0
    assert (out / "videos" / "train-72.gif").exists()
    from mpo_jax.runs.prepare import resolve_video_settings

    saved = json.loads((out / "config.json").read_text())["video"]
    assert resolve_video_settings(saved, {"every_env_steps": 0}) is None
    assert resolve_video_settings(saved, {"width": 32}).to_dict() == {**saved, "width": 32}
    import wandb

    wandb.teardown()


_MUJOCO_SCRIPT = textwrap.dedent('''
    import json, sys
    from types import SimpleNamespace
    from typing import NamedTuple

    import jax, jax.numpy as jnp, numpy as np
    from mpo_jax.runs import video
    from mpo_jax.runs.errors import UsageError

    video.choose_gl_backend()  # as mpo-jax does, before anything imports mujoco
    import mujoco
    from mpo_jax.envs.wrappers import VecEnv

    # A cart-pole on a floor, no camera of its own (the renderer follows the cart), behind the
    # attributes of a brax: task (task.env.sys.mj_model, task.env.dt, state.pipeline_state.qpos).
    model = mujoco.MjModel.from_xml_string("""
        <mujoco><worldbody><light pos="0 0 4"/><geom type="plane" size="4 4 .1" rgba=".8 .8 .8 1"/>
          <body name="cart" pos="0 0 .5"><joint name="slide" type="slide" axis="1 0 0"/>
            <geom type="box" size=".3 .15 .1" rgba=".2 .4 .8 1"/>
            <body name="pole"><joint name="hinge" type="hinge" axis="0 1 0"/>
              <geom type="capsule" fromto="0 0 0 0 0 1" size=".05" rgba=".9 .5 .1 1"/></body></body>
        </worldbody></mujoco>""")

    class Task:
        name, obs_size, action_size, discrete, num_actions = "brax:stub", 4, 1, False, None
        action_low, action_high, default_episode_length = np.array([-1.0]), np.array([1.0]), 10
        env = SimpleNamespace(sys=SimpleNamespace(mj_model=model), dt=0.04, backend="mjx")

    class Pipeline(NamedTuple):
        qpos: jax.Array

    class State(NamedTuple):
        pipeline_state: Pipeline

    env = VecEnv(Task(), 2)
    try:
        renderer = video.make_renderer(env, 96, 64)
    except UsageError as e:
        print(json.dumps({"skip": str(e)}))
        sys.exit(0)
    extracted = jax.eval_shape(renderer.extract, State(Pipeline(jnp.zeros((2, model.nq)))))
    frames = []
    for k in range(8):  # the pole tipping over while the cart moves
        frames.append(video._time_bar(renderer.render(np.array([0.1 * k, 0.15 * k])), (k + 1) / 8))
    renderer.close()
    video.write_video(video.Path(sys.argv[1]), frames, renderer.fps)
    print(json.dumps({"extracted": list(extracted.shape), "fps": renderer.fps, "gl": video.os.environ["MUJOCO_GL"]}))
''')


def test_mujoco_tasks_render_headless(tmp_path):
    """brax:/dmc: frames come from MuJoCo's renderer; on a CPU machine through OSMesa. Runs in a
    fresh process: MUJOCO_GL is read when mujoco is first imported. The task is a small MuJoCo
    model behind a brax: task's attributes (importing brax itself takes seconds)."""
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    env["JAX_PLATFORMS"] = "cpu"
    path = tmp_path / "cartpole.gif"
    proc = subprocess.run([sys.executable, "-c", _MUJOCO_SCRIPT, str(path)], env=env, capture_output=True,
                          text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    if "skip" in result:
        import ctypes.util

        # Only a machine without the OSMesa library may skip (Debian: apt-get install libosmesa6).
        assert ctypes.util.find_library("OSMesa") is None, f"OSMesa is installed, yet: {result['skip']}"
        pytest.skip(f"no headless OpenGL for MuJoCo here: {result['skip']}")
    assert result["gl"] == "osmesa"  # chosen for a CPU backend
    assert result["extracted"] == [2, 2] and result["fps"] == 25.0
    frames = gif_frames(path)
    assert len(frames) == 8 and frames[0].shape == (64, 96, 3)
    assert_motion(frames)
    assert len(np.unique(frames[0].reshape(-1, 3), axis=0)) > 8  # shaded 3-D, not a flat drawing


def test_a_recording_env_records_the_first_copy_of_an_evaluation_that_runs_two():
    """Evaluations that step a second copy of each episode in the same loop (V-MPO's sampled
    actions, MPO's greedy critic) record the first copy's episodes, the mean action's."""
    import jax
    import jax.numpy as jnp

    from mpo_jax.envs import evaluate_episodes, make_env
    from mpo_jax.runs.video import FrameRenderer, RecordingEnv

    env = make_env("builtin:pendulum", 3, episode_length=EPISODE)
    renderer = FrameRenderer(lambda ts: ts, lambda s: np.zeros((4, 4, 3), np.uint8), None)
    recording = RecordingEnv(env, renderer, count=2)
    steady = lambda obs: jnp.clip(obs[:, :1], -1.0, 1.0)
    act = lambda obs, key: jnp.concatenate(
        [steady(obs[:3]), jax.random.uniform(key, (3, 1), minval=-1.0, maxval=1.0)], axis=0)
    out = jax.jit(lambda key: evaluate_episodes(recording, act, key, copies=2))(jax.random.PRNGKey(2))
    jax.effects_barrier()
    episodes = recording.sink.episodes(recording.count)
    assert [len(states) for states, _ in episodes] == [EPISODE, EPISODE]
    np.testing.assert_allclose([ret for _, ret in episodes], np.asarray(out["returns"][0, :2]), rtol=1e-5)
    alone = evaluate_episodes(env, lambda obs, key: steady(obs), jax.random.PRNGKey(2))
    np.testing.assert_allclose(np.asarray(out["returns"][0]), np.asarray(alone["returns"]), rtol=1e-6)
    assert recording.sink.passes == 1
