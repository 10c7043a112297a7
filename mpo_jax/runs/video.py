"""Videos of a policy's evaluation episodes: ``mpo-jax eval RUN --video`` and
``train --video-every-env-steps N``.

The frames come from the evaluation the run already does (``trainer.evaluate``, the
deterministic policy): the evaluation env is wrapped in a :class:`RecordingEnv`, which
sends the task states of its first envs to the host at every step (an ordered
``jax.debug.callback``), so every algorithm gets videos without code of its own. The host
then draws them:

* ``builtin:`` tasks: a flat 2-D drawing in numpy (pendulum, point mass, cart-pole, catch);
* ``brax:`` and ``dmc:`` tasks: MuJoCo's own renderer on the task's ``MjModel``, headless:
  ``MUJOCO_GL=egl`` with an accelerator, ``osmesa`` (Debian: ``libosmesa6``) without one,
  unless ``MUJOCO_GL`` is set already; that must happen before ``mujoco`` is imported.

Videos play at the task's own rate (its control step), at most 30 frames per second:
faster tasks keep every k-th frame. A thin bar along the bottom edge shows how far into its
episode a frame is. GIF is always available (Pillow); MP4 needs
``imageio-ffmpeg`` (``pip install 'mpo_jax[video]'``).
"""

from __future__ import annotations

import copy
import dataclasses
import io
import math
import os
import sys
from pathlib import Path
from typing import Any, Callable, Sequence

import jax
import numpy as np

from mpo_jax.runs.errors import RunWriteError, UsageError
from mpo_jax.envs.wrappers import VecEnv

__all__ = ["FORMATS", "FrameRenderer", "RecordingEnv", "VideoSettings", "choose_gl_backend", "encode_gif",
           "make_renderer", "record", "video_format", "write_video"]

FORMATS = (".gif", ".mp4")
MAX_FPS = 30.0
DEFAULT_SIZE = (256, 256)


@dataclasses.dataclass(frozen=True)
class VideoSettings:
    """What to record.

    Attributes:
      every_env_steps: during training, a video at the first chunk end past every multiple
        (None: no videos during training).
      episodes: evaluation episodes per video (the first envs of the evaluation batch),
        one after another.
      width, height: frame size in pixels (even, 16 to 2048).
    """

    every_env_steps: int | None = None
    episodes: int = 1
    width: int = DEFAULT_SIZE[0]
    height: int = DEFAULT_SIZE[1]

    def __post_init__(self):
        if self.every_env_steps is not None and not (isinstance(self.every_env_steps, int) and self.every_env_steps >= 1):
            raise UsageError(f"--video-every-env-steps {self.every_env_steps} is invalid; allowed: an integer >= 1")
        if not (isinstance(self.episodes, int) and self.episodes >= 1):
            raise UsageError(f"--video-episodes {self.episodes} is invalid; allowed: an integer >= 1")
        for name in ("width", "height"):
            value = getattr(self, name)
            if not (isinstance(value, int) and 16 <= value <= 2048 and value % 2 == 0):
                raise UsageError(f"--video-size: {name} {value} is invalid; allowed: an even number of pixels "
                                 "from 16 to 2048 (e.g. 320x240)")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Any) -> "VideoSettings | None":
        if not isinstance(d, dict):
            return None
        known = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: v for k, v in d.items() if k in known})


def video_format(path: Path) -> str:
    """``".gif"`` or ``".mp4"``; anything else, or MP4 without imageio-ffmpeg, is refused."""
    suffix = Path(path).suffix.lower()
    if suffix not in FORMATS:
        raise UsageError(f"--video {path}: unknown video format {suffix or '(no suffix)'!r}; allowed: "
                         f"{', '.join(FORMATS)}")
    if suffix == ".mp4":
        try:
            import imageio_ffmpeg  # noqa: F401  (only whether it is installed)
        except ImportError:
            raise UsageError(f"--video {path}: MP4 needs imageio-ffmpeg: pip install 'mpo_jax[video]' (or give a "
                             ".gif path)") from None
    return suffix


# --- headless OpenGL for MuJoCo ------------------------------------------------------------


def choose_gl_backend() -> str:
    """Sets ``MUJOCO_GL`` (if unset) to ``egl`` with an accelerator, else ``osmesa``, and
    returns it. Only effective before ``mujoco`` is first imported."""
    if not os.environ.get("MUJOCO_GL"):
        os.environ["MUJOCO_GL"] = "egl" if jax.default_backend() != "cpu" else "osmesa"
    return os.environ["MUJOCO_GL"]


# --- drawing the builtin tasks -------------------------------------------------------------

_WHITE, _INK, _GREY = (255, 255, 255), (40, 40, 48), (190, 190, 198)
_RED, _BLUE, _GREEN, _ORANGE = (214, 60, 52), (44, 110, 200), (46, 160, 80), (240, 150, 30)


class _Canvas:
    """An RGB image with shapes drawn in world coordinates (y up), aspect kept."""

    def __init__(self, width: int, height: int, box: tuple[float, float, float, float]):
        self.img = np.full((height, width, 3), _WHITE, np.uint8)
        x0, x1, y0, y1 = box
        self.scale = min(width / (x1 - x0), height / (y1 - y0))
        self.cx, self.cy = (x0 + x1) / 2, (y0 + y1) / 2
        self.w, self.h = width, height
        ys, xs = np.mgrid[0:height, 0:width].astype(np.float32) + 0.5
        self.xs, self.ys = xs, ys

    def px(self, x: float, y: float) -> tuple[float, float]:
        return self.w / 2 + (x - self.cx) * self.scale, self.h / 2 - (y - self.cy) * self.scale

    def _paint(self, mask: np.ndarray, color) -> None:
        self.img[mask] = color

    def circle(self, x: float, y: float, r: float, color) -> None:
        px, py = self.px(x, y)
        self._paint((self.xs - px) ** 2 + (self.ys - py) ** 2 <= (r * self.scale) ** 2, color)

    def segment(self, x0: float, y0: float, x1: float, y1: float, width: float, color) -> None:
        ax, ay = self.px(x0, y0)
        bx, by = self.px(x1, y1)
        dx, dy = bx - ax, by - ay
        t = np.clip(((self.xs - ax) * dx + (self.ys - ay) * dy) / max(dx * dx + dy * dy, 1e-9), 0.0, 1.0)
        dist2 = (self.xs - ax - t * dx) ** 2 + (self.ys - ay - t * dy) ** 2
        self._paint(dist2 <= (width * self.scale / 2) ** 2, color)

    def rect(self, x0: float, y0: float, x1: float, y1: float, color) -> None:
        ax, ay = self.px(x0, y1)
        bx, by = self.px(x1, y0)
        self._paint((self.xs >= ax) & (self.xs <= bx) & (self.ys >= ay) & (self.ys <= by), color)


def _draw_pendulum(task: Any, s: Any, w: int, h: int) -> np.ndarray:
    length = float(task.length)
    c = _Canvas(w, h, (-1.25 * length, 1.25 * length, -1.25 * length, 1.25 * length))
    theta = float(s.theta)  # 0 = upright
    tip = (length * math.sin(theta), length * math.cos(theta))
    c.circle(0.0, 0.0, 1.02 * length, _GREY)
    c.circle(0.0, 0.0, 1.0 * length - 0.02 * length, _WHITE)
    c.segment(0.0, 0.0, *tip, 0.06 * length, _INK)
    c.circle(*tip, 0.12 * length, _RED)
    c.circle(0.0, 0.0, 0.05 * length, _INK)
    return c.img


def _draw_point_mass(task: Any, s: Any, w: int, h: int) -> np.ndarray:
    b = float(task.bound)
    c = _Canvas(w, h, (-1.1 * b, 1.1 * b, -1.1 * b, 1.1 * b))
    for x0, y0, x1, y1 in ((-b, -b, b, -b), (b, -b, b, b), (b, b, -b, b), (-b, b, -b, -b)):
        c.segment(x0, y0, x1, y1, 0.02 * b, _GREY)
    c.segment(-0.06 * b, 0, 0.06 * b, 0, 0.02 * b, _GREEN)
    c.segment(0, -0.06 * b, 0, 0.06 * b, 0.02 * b, _GREEN)
    pos = np.asarray(s.pos, np.float64).reshape(-1)
    c.circle(float(np.clip(pos[0], -1.1 * b, 1.1 * b)), float(np.clip(pos[1], -1.1 * b, 1.1 * b)), 0.07 * b, _BLUE)
    return c.img


def _draw_cartpole(task: Any, s: Any, w: int, h: int) -> np.ndarray:
    track, pole = float(task.track_limit), 2.0 * float(task.pole_half_length)
    c = _Canvas(w, h, (-track - 0.4, track + 0.4, -1.2 * pole, 1.2 * pole))
    c.segment(-track - 0.3, 0.0, track + 0.3, 0.0, 0.04, _GREY)
    for x in (-track - 0.3, track + 0.3):
        c.segment(x, -0.2, x, 0.2, 0.08, _INK)
    x, theta = float(s.x), float(s.theta)  # theta 0 = upright, > 0 leans towards +x
    c.rect(x - 0.3, -0.15, x + 0.3, 0.15, _BLUE)
    c.segment(x, 0.0, x + pole * math.sin(theta), pole * math.cos(theta), 0.1, _ORANGE)
    c.circle(x, 0.0, 0.07, _INK)
    return c.img


def _draw_catch(task: Any, s: Any, w: int, h: int) -> np.ndarray:
    rows, cols = int(task.rows), int(task.columns)
    c = _Canvas(w, h, (0.0, float(cols), 0.0, float(rows)))
    for col in range(cols + 1):
        c.segment(col, 0, col, rows, 0.06, _GREY)
    bx, by, paddle = int(s.ball_x), int(s.ball_y), int(s.paddle_x)  # row 0 = top
    c.circle(bx + 0.5, rows - by - 0.5, 0.35, _RED)
    c.rect(paddle + 0.05, 0.1, paddle + 0.95, 0.4, _BLUE)
    return c.img


def _builtin_drawer(task: Any) -> Callable[[Any, Any, int, int], np.ndarray] | None:
    from mpo_jax.envs import builtin

    for cls, draw in ((builtin.Pendulum, _draw_pendulum), (builtin.PointMass, _draw_point_mass),
                      (builtin.CartpoleSwingup, _draw_cartpole), (builtin.CartpoleBalance, _draw_cartpole),
                      (builtin.Catch, _draw_catch)):
        if isinstance(task, cls):
            return draw
    return None


# --- renderers -----------------------------------------------------------------------------


class FrameRenderer:
    """Turns one env's task state into an RGB frame.

    Attributes:
      extract: ``batched task_state -> pytree`` (jittable): what the host needs per env.
      fps, stride: playback rate, and every how many steps a frame is kept.
    """

    def __init__(self, extract: Callable[[Any], Any], draw: Callable[[Any], np.ndarray], control_dt: float | None,
                 close: Callable[[], None] = lambda: None):
        self.extract = extract
        self._draw = draw
        self._close = close
        if control_dt and control_dt > 0:
            native = 1.0 / control_dt
            self.stride = max(1, math.ceil(native / MAX_FPS - 1e-9))
            self.fps = native / self.stride
        else:
            self.stride, self.fps = 1, 4.0

    def render(self, frame: Any) -> np.ndarray:
        return self._draw(frame)

    def close(self) -> None:
        self._close()


def _mujoco_renderer(mj_model: Any, qpos_of: Callable[[Any], Any], width: int, height: int, task: str,
                     control_dt: float | None) -> FrameRenderer:
    backend = choose_gl_backend()
    import mujoco

    model = mj_model
    # The offscreen buffer must hold the frame (models default to 640 x 480).
    model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), width)
    model.vis.global_.offheight = max(int(model.vis.global_.offheight), height)
    try:
        renderer = mujoco.Renderer(model, height=height, width=width)
    except Exception as e:
        loaded = _gl_at_import()
        if loaded is not None and loaded != backend.lower():
            hint = (f"mujoco was imported with MUJOCO_GL={loaded or '(unset)'}: set MUJOCO_GL=egl (GPU) or "
                    "MUJOCO_GL=osmesa (CPU) in the environment before starting")
        elif backend == "osmesa":
            hint = "install Debian's libosmesa6 (apt-get install libosmesa6)"
        elif backend == "egl":
            hint = "install libegl1 and the GPU driver's EGL library, or set MUJOCO_GL=osmesa"
        else:
            hint = "set MUJOCO_GL=egl (GPU) or MUJOCO_GL=osmesa (CPU)"
        raise UsageError(f"--video: MuJoCo cannot render {task} here (MUJOCO_GL={backend}: "
                         f"{type(e).__name__}: {' '.join(str(e).split())}); {hint}") from None
    data = mujoco.MjData(model)
    camera: Any = 0 if model.ncam > 0 else None
    if camera is None:  # no camera in the model: follow the first body from a side view
        camera = mujoco.MjvCamera()
        camera.type = mujoco.mjtCamera.mjCAMERA_TRACKING if model.nbody > 1 else mujoco.mjtCamera.mjCAMERA_FREE
        camera.trackbodyid = 1 if model.nbody > 1 else -1
        camera.distance = 2.0 * float(model.stat.extent)
        camera.elevation, camera.azimuth = -15.0, 90.0
        camera.lookat[:] = model.stat.center

    def draw(qpos: Any) -> np.ndarray:
        data.qpos[:] = np.asarray(qpos, np.float64).reshape(-1)[: model.nq]
        mujoco.mj_forward(model, data)
        renderer.update_scene(data, camera=camera)
        return np.array(renderer.render(), dtype=np.uint8, copy=True)

    return FrameRenderer(lambda ts: qpos_of(ts), draw, control_dt, close=renderer.close)


def _gl_at_import() -> str | None:
    """The ``MUJOCO_GL`` mujoco's renderer was bound to when mujoco was imported (None: unknown)."""
    module = sys.modules.get("mujoco.rendering.classic.gl_context")
    value = getattr(module, "_MUJOCO_GL", None)
    return value if isinstance(value, str) else None


def make_renderer(env: VecEnv, width: int, height: int) -> FrameRenderer:
    """The renderer of ``env``'s task.

    Raises:
      UsageError: a task without a renderer (a multi-task env, an unknown kind), or MuJoCo
        unable to render here (no headless OpenGL).
    """
    task = getattr(env, "task", None)
    name = getattr(getattr(env, "spec", None), "name", "?")
    if not isinstance(env, VecEnv) or task is None:
        raise UsageError(f"--video: {name} is a multi-task env; videos render runs of one task")
    repeat = int(getattr(env, "action_repeat", 1))
    draw = _builtin_drawer(task)
    if draw is not None:
        dt = getattr(task, "dt", None)
        return FrameRenderer(lambda ts: ts, lambda s: draw(task, s, width, height),
                             float(dt) * repeat if dt else None)
    inner = getattr(task, "env", None)
    if name.startswith("brax:") and inner is not None:
        mj_model = getattr(getattr(inner, "sys", None), "mj_model", None)
        if mj_model is None:
            raise UsageError(f"--video: {name} has no MuJoCo model to render (brax backend "
                             f"{getattr(inner, 'backend', '?')!r})")

        def qpos(ts: Any) -> Any:
            ps = ts.pipeline_state
            return ps.qpos if hasattr(ps, "qpos") else ps.q

        return _mujoco_renderer(mj_model, qpos, width, height, name, float(inner.dt) * repeat)
    if name.startswith("dmc:") and inner is not None:
        return _mujoco_renderer(inner.mj_model, lambda ts: ts.data.qpos, width, height, name,
                                float(inner.dt) * repeat)
    raise UsageError(f"--video: no renderer for {name}; videos render builtin:, brax: and dmc: tasks")


# --- recording through the evaluation --------------------------------------------------------


class _Sink:
    """Host side of a :class:`RecordingEnv`: the frames and done flags of the first
    evaluation pass (the steps between the first reset and the next, should an evaluation
    reset the env more than once). An evaluation that steps several copies of each episode
    side by side (:meth:`RecordingEnv.tiled`) is one pass; its first copy is recorded."""

    def __init__(self):
        self.clear()

    def clear(self) -> None:
        self.passes = 0
        self.frames: list[Any] = []
        self.dones: list[np.ndarray] = []
        self.rewards: list[np.ndarray] = []

    def reset(self) -> None:
        self.passes += 1

    def step(self, frame: Any, done: Any, reward: Any) -> None:
        if self.passes == 1:
            self.frames.append(jax.tree.map(np.asarray, frame))
            self.dones.append(np.asarray(done))
            self.rewards.append(np.asarray(reward))

    def episodes(self, count: int) -> list[tuple[list[Any], float]]:
        """Per recorded env: ``(its states up to its first done, its return)``."""
        out = []
        dones = np.stack(self.dones) if self.dones else np.zeros((0, count))
        rewards = np.stack(self.rewards) if self.rewards else np.zeros((0, count))
        for i in range(count):
            ends = np.flatnonzero(dones[:, i] > 0.5)
            length = int(ends[0]) + 1 if ends.size else len(self.frames)
            states = [jax.tree.map(lambda x: x[i], f) for f in self.frames[:length]]
            out.append((states, float(rewards[:length, i].sum())))
        return out


class RecordingEnv(VecEnv):
    """``env`` (an evaluation :class:`VecEnv`) that also sends ``renderer.extract`` of its
    first ``count`` envs' task states to the host at every step (before the step), and a
    mark at every reset; otherwise the same env (same spec, same dynamics, same results)."""

    def __init__(self, env: VecEnv, renderer: FrameRenderer, count: int):
        self.__dict__.update(env.__dict__)  # a VecEnv holds only its static configuration
        self._inner = env
        self._extract = renderer.extract
        self.count = min(int(count), env.num_envs)
        self.sink = _Sink()

    def tiled(self, copies: int) -> "RecordingEnv":
        """The wider env records the same rows: the first ``count`` envs of the first copy."""
        wide = copy.copy(self)
        wide._inner = self._inner.tiled(copies)
        wide.num_envs = wide._inner.num_envs
        return wide

    def reset(self, *args: Any, **kwargs: Any):
        state = self._inner.reset(*args, **kwargs)
        jax.debug.callback(self.sink.reset, ordered=True)
        return state

    def step(self, state: Any, action: jax.Array):
        head = jax.tree.map(lambda x: x[: self.count], state.task_state)
        frame = self._extract(head)
        new_state, transition = self._inner.step(state, action)
        jax.debug.callback(self.sink.step, frame, transition.done[: self.count],
                           transition.reward[: self.count], ordered=True)
        return new_state, transition


def record(evaluate: Callable[[Any, jax.Array], Any], state: Any, key: jax.Array, env: RecordingEnv,
           renderer: FrameRenderer) -> tuple[Any, list[np.ndarray], list[float]]:
    """Runs ``evaluate(state, key)`` on a trainer built with ``env`` as its evaluation env.

    Returns:
      ``(its metrics, frames: the recorded episodes one after another (every
      ``renderer.stride``-th step), each recorded episode's return)``.
    """
    env.sink.clear()
    metrics = jax.device_get(evaluate(state, key))
    jax.effects_barrier()
    frames, returns = [], []
    for states, ret in env.sink.episodes(env.count):
        kept = states[:: renderer.stride]
        for t, s in enumerate(kept):
            frames.append(_time_bar(renderer.render(s), (t + 1) / len(kept)))
        returns.append(ret)
    env.sink.clear()
    return metrics, frames, returns


def _time_bar(frame: np.ndarray, done: float) -> np.ndarray:
    """A thin bar along the bottom edge: how far into its episode the frame is."""
    frame = np.array(frame, np.uint8, copy=True)
    h, w = frame.shape[:2]
    bar = max(2, h // 64)
    frame[h - bar:, :] = _GREY
    frame[h - bar:, : max(1, int(round(done * w)))] = _INK
    return frame


# --- encoding -----------------------------------------------------------------------------


def encode_gif(frames: Sequence[np.ndarray], fps: float) -> bytes:
    """An animated, looping GIF (one palette per frame)."""
    from PIL import Image

    if not frames:
        raise ValueError("a video needs at least one frame")
    images = [Image.fromarray(np.asarray(f, np.uint8)) for f in frames]
    # GIF delays are centiseconds; browsers slow anything under 2 cs down to 10 cs.
    duration = max(20, int(round(100.0 / fps)) * 10)
    buf = io.BytesIO()
    images[0].save(buf, format="GIF", save_all=True, append_images=images[1:], duration=duration, loop=0,
                   optimize=False, disposal=1)
    return buf.getvalue()


def _encode_mp4(path: Path, frames: Sequence[np.ndarray], fps: float) -> None:
    import imageio_ffmpeg

    h, w = frames[0].shape[:2]
    writer = imageio_ffmpeg.write_frames(str(path), (w, h), fps=fps, codec="libx264", pix_fmt_out="yuv420p",
                                         macro_block_size=2, output_params=["-movflags", "+faststart"],
                                         ffmpeg_log_level="error")
    writer.send(None)
    try:
        for f in frames:
            writer.send(np.ascontiguousarray(f, np.uint8))
    finally:
        writer.close()


def write_video(path: Path, frames: Sequence[np.ndarray], fps: float) -> bytes | None:
    """Writes ``frames`` to ``path`` (``.gif`` or ``.mp4``) atomically; returns the GIF bytes
    (for TensorBoard) when it is a GIF.

    Raises:
      RunWriteError: the file cannot be written.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.suffix.lower() == ".mp4":
            _encode_mp4(tmp, frames, fps)
            gif = None
        else:
            gif = encode_gif(frames, fps)
            tmp.write_bytes(gif)
        os.replace(tmp, path)
    except BaseException as e:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        if isinstance(e, OSError):
            raise RunWriteError(path, e) from None
        raise
    return gif


def free_path(path: Path) -> Path:
    """``path``, or ``<stem>-2<suffix>``, ``-3``, ... when it exists (nothing is overwritten)."""
    candidate, n = Path(path), 2
    while candidate.exists():
        candidate, n = path.with_name(f"{path.stem}-{n}{path.suffix}"), n + 1
    return candidate
