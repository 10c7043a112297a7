"""MPO (Abdolmaleki et al. 2018): Retrace critic, non-parametric E-step, decoupled M-step."""

from mpo_jax.agents.base import Algorithm
from mpo_jax.agents.mpo.config import (PRESETS, VMAPPABLE_FIELDS, MPOConfig, advice, default_run_overrides,
                                     prefill_note)
from mpo_jax.agents.mpo.train import TrainState, make_trainer

Config = MPOConfig

ALGORITHM = Algorithm(
    name="mpo",
    config_cls=MPOConfig,
    make_trainer=make_trainer,
    presets=PRESETS,
    default_run_overrides=default_run_overrides(),
    vmappable_fields=VMAPPABLE_FIELDS,
    off_policy=True,
    prefill_note=prefill_note,
    validate_for_env=MPOConfig.validate_for_env,
    updates_per_iteration=lambda config: int(config.sgd_steps_per_iteration),
    advice=advice,
)

__all__ = ["ALGORITHM", "PRESETS", "Config", "MPOConfig", "TrainState", "default_run_overrides", "make_trainer"]
