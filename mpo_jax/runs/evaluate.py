"""Evaluating a run's checkpoint: ``mpo-jax eval``.

``evaluate_run`` restores a run's latest (or a chosen) checkpoint and evaluates the
deterministic policy on a key stream of its own, apart from the evaluations during
training; ``format_eval`` / ``format_eval_json`` show the result.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Any, Mapping

import jax

from mpo_jax.runs import prepare
from mpo_jax.runs.errors import UsageError, one_line
from mpo_jax.runs.loop import aot_compile, eval_key
from mpo_jax.runs.metrics import float_dict
from mpo_jax.runs.prepare import check_trained_config, skipped_note

__all__ = ["CLI_EVAL_COUNTER", "evaluate_run", "format_eval", "format_eval_json"]

# Counter value of the key stream of ``mpo-jax eval`` (evaluations during training count up from 0).
CLI_EVAL_COUNTER = 2**31 - 1


def evaluate_run(run_dir: str | Path, num_envs: int | None = None, step: int | None = None,
                 video: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Evaluates the deterministic policy of a run's latest (or ``step``) checkpoint.

    Args:
      run_dir: a run directory.
      num_envs: parallel eval envs (one episode each); default the run's ``eval_num_envs``.
      step: checkpoint env step; default the latest.
      video: ``{"path", "episodes", "width", "height"}`` (None values: defaults; path
        default ``RUN/videos/eval-<env_steps>.gif``) to also write a video of the first
        ``episodes`` of these evaluation episodes.

    Returns:
      ``{"checkpoint": path, "env_steps": step, "eval/return_mean": ..., ...}``; with
      ``skipped_checkpoints`` and a one-line ``note`` when newer checkpoints failed their
      checksums and were passed over.

    Raises:
      UsageError: not a run, missing or corrupt checkpoint (``step``, or all of them),
        bad ``num_envs``.
    """
    paths, run, algorithm, algo_config, _ = prepare.load_run(run_dir)
    # A config.json edited since training would evaluate another policy or task.
    recorded = run  # before --episodes-envs changes eval_num_envs below

    def check(host: Mapping[str, Any], where: Path) -> None:
        check_trained_config(host, recorded, algo_config, paths, where)

    if num_envs is not None:
        try:
            run = dataclasses.replace(run, eval_num_envs=num_envs)
        except ValueError as e:
            raise UsageError(f"--episodes-envs: {one_line(e)}") from None
    run = dataclasses.replace(run, devices=1)  # evaluation is one program on one device
    recorder, video_path = None, None
    if video is not None:
        from mpo_jax.runs.video import VideoSettings, video_format

        video_path = Path(video["path"]) if video.get("path") else None
        if video_path is not None:
            video_format(video_path)
            if video_path.exists():
                raise UsageError(f"--video {video_path} exists; choose another path (nothing is overwritten)")
        settings = VideoSettings(**{k: video[k] for k in ("episodes", "width", "height") if video.get(k) is not None})
        recorder = prepare.video_recorder(algorithm, algo_config, run, settings)
        trainer = recorder.trainer  # the same evaluation, its first episodes recorded
    else:
        trainer = prepare.build_trainer(algorithm, algo_config, run)
    step, state, _, where, skipped = prepare.restore_latest(paths, trainer, run, read_only=True, step=step,
                                                     check_host=check)
    key = eval_key(run.seed, CLI_EVAL_COUNTER)
    compile_s = aot_compile(trainer.evaluate, state, key)
    t0 = time.perf_counter()
    if recorder is None:
        metrics = float_dict(jax.device_get(trainer.evaluate(state, key)))
    else:
        metrics, frames, returns = recorder.record(state, key)
    metrics["eval/wall_s"] = time.perf_counter() - t0
    if compile_s is not None:
        metrics["eval/compile_s"] = compile_s
    result = {"checkpoint": str(where), "env_steps": step, "num_envs": run.eval_num_envs, **metrics}
    if recorder is not None:
        from mpo_jax.runs.video import free_path, write_video

        try:  # a failed write is a RunWriteError: the CLI reports it, exit 74
            path = video_path or free_path(paths.videos / f"eval-{step}.gif")
            write_video(path, frames, recorder.renderer.fps)
        finally:
            recorder.close()
        result["video"] = {"path": str(path), "frames": len(frames), "fps": round(recorder.renderer.fps, 3),
                           "size": [int(frames[0].shape[1]), int(frames[0].shape[0])], "returns": returns}
    if skipped:
        result["skipped_checkpoints"] = [{"checkpoint": str(w), "reason": reason} for w, reason in skipped]
        result["note"] = skipped_note(skipped, where)
    return result


def format_eval(result: Mapping[str, Any]) -> str:
    """Human-readable lines of :func:`evaluate_run`'s result."""
    lines = [f"checkpoint {result['checkpoint']} (env step {result['env_steps']}), {result['num_envs']} eval envs"]
    for key, value in result.items():
        if key.startswith("eval/"):
            lines.append(f"  {key:<24} {value:.4f}" if isinstance(value, float) else f"  {key:<24} {value}")
    if "video" in result:
        v = result["video"]
        lines.append(f"video {v['path']}: {v['frames']} frames of {v['size'][0]}x{v['size'][1]} at {v['fps']:g} fps, "
                     f"episode return{'s' * (len(v['returns']) != 1)} " + ", ".join(f"{r:.2f}" for r in v["returns"]))
    return "\n".join(lines)


def format_eval_json(result: Mapping[str, Any]) -> str:
    """One line of strict JSON; a NaN or inf metric is written as ``null``."""
    clean = {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in result.items()}
    return json.dumps(clean, allow_nan=False)
