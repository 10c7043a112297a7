"""Experiment trackers a run logs to (``--logger``): ``metrics.jsonl`` (always), TensorBoard
(``tb/``) and Weights & Biases.

``metrics.jsonl`` is the run's record: ``--resume``, ``learning_curve.png``, sweeps and
``mpo-jax report`` read it, so it is always written. TensorBoard and W&B mirror every log
point under the same metric names, with ``env_steps`` as the x axis, plus the run's config
and its videos. W&B is the optional extra ``pip install 'mpo_jax[wandb]'``; it honours its
own environment variables (``WANDB_PROJECT``, ``WANDB_ENTITY``, ``WANDB_MODE=offline``,
``WANDB_API_KEY``). A resumed run continues the same W&B run (its id is kept in
``config.json``).
"""

from __future__ import annotations

import os
import secrets
from pathlib import Path
from typing import Any, Mapping, Sequence

from mpo_jax.runs.errors import UsageError

__all__ = ["DEFAULT_LOGGERS", "LOGGERS", "WandbRun", "check_loggers", "new_wandb_id", "parse_loggers"]

LOGGERS = ("jsonl", "tensorboard", "wandb")
DEFAULT_LOGGERS = ("jsonl", "tensorboard")
DEFAULT_WANDB_PROJECT = "mpo_jax"


def parse_loggers(text: str | Sequence[str]) -> tuple[str, ...]:
    """``"tensorboard,wandb"`` -> ``("jsonl", "tensorboard", "wandb")``: the names given, in
    order and once each, with ``jsonl`` first (always written).

    Raises:
      UsageError: an empty list or an unknown name.
    """
    given = text if isinstance(text, str) else ",".join(text)
    names = [n.strip().lower() for n in given.split(",")]
    if not given.strip() or any(not n for n in names):
        raise UsageError(f"--logger {given!r}: expected a comma-separated list; allowed: {', '.join(LOGGERS)}")
    unknown = [n for n in names if n not in LOGGERS]
    if unknown:
        raise UsageError(f"--logger {given}: unknown logger {unknown[0]!r}; allowed: a comma-separated list of "
                         f"{', '.join(LOGGERS)}")
    return tuple(dict.fromkeys(["jsonl", *names]))


def check_loggers(loggers: Sequence[str]) -> None:
    """Refuses, before anything compiles, a logger whose package is missing."""
    if "wandb" in loggers:
        try:
            import wandb  # noqa: F401
        except ImportError:
            raise UsageError("--logger wandb needs the wandb package: pip install 'mpo_jax[wandb]' (or leave wandb "
                             "out of --logger)") from None


def new_wandb_id() -> str:
    """A W&B run id (8 characters of [0-9a-f]), chosen when the run is created."""
    return secrets.token_hex(4)


class WandbStartError(Exception):
    """``wandb.init`` failed (no credentials, no network, a bad project name)."""


class WandbRun:
    """One run's mirror on Weights & Biases.

    Args:
      run_dir: the run directory; W&B keeps its files in ``run_dir/wandb/``.
      run_id: the W&B run id (kept in ``config.json``, so a resume continues the same run).
      name: display name (the run directory's name).
      project: W&B project (default ``$WANDB_PROJECT``, else ``mpo_jax``).
      config: the run's config (``{"algo", "run", "algo_config"}``).
      resumed: whether the run continues from a checkpoint.

    Raises:
      WandbStartError: with W&B's reason.
    """

    def __init__(self, run_dir: Path, run_id: str, name: str, project: str | None, config: Mapping[str, Any],
                 resumed: bool):
        import wandb

        self.project = project or os.environ.get("WANDB_PROJECT") or DEFAULT_WANDB_PROJECT
        try:
            self._run = wandb.init(
                project=self.project, name=name, id=run_id, dir=str(run_dir), config=dict(config),
                resume="allow", job_type="train", tags=[str(config.get("algo", "")), str(config.get("run", {}).get("env", ""))],
                settings=wandb.Settings(silent=True, console="off"),
                reinit="create_new",
            )
        except Exception as e:  # wandb raises its own error types (UsageError, CommError, ...)
            raise WandbStartError(" ".join(str(e).split()) or type(e).__name__) from None
        self._wandb = wandb
        self._run.define_metric("env_steps")
        self._run.define_metric("*", step_metric="env_steps")
        self.resumed = resumed

    @property
    def where(self) -> str:
        """The run's page, or its offline directory (with how to upload it)."""
        if not getattr(self._run, "offline", False) and getattr(self._run, "url", None):
            return f"W&B run {self._run.url}"
        where = Path(self._run.dir).parent
        return f"W&B run {self._run.id} offline in {where} (upload: wandb sync {where})"

    def log(self, env_steps: int, values: Mapping[str, Any]) -> None:
        self._run.log({**values, "env_steps": int(env_steps)})

    def log_video(self, env_steps: int, tag: str, path: Path) -> None:
        """Uploads a GIF or MP4 file (its own frame rate) as ``tag``."""
        fmt = Path(path).suffix.lstrip(".").lower()
        self._run.log({tag: self._wandb.Video(str(path), format=fmt), "env_steps": int(env_steps)})

    def summarize(self, values: Mapping[str, Any]) -> None:
        self._run.summary.update(dict(values))

    def finish(self, failed: bool = False) -> None:
        self._run.finish(exit_code=1 if failed else 0)
