"""TRPO (Schulman et al. 2015): KL-constrained natural-gradient steps with a line search."""

from mpo_jax.agents.base import Algorithm
from mpo_jax.agents.trpo.config import PRESETS, VMAPPABLE_FIELDS, TRPOConfig, default_run_overrides
from mpo_jax.agents.trpo.train import TrainState, make_trainer

Config = TRPOConfig

ALGORITHM = Algorithm(
    name="trpo",
    config_cls=TRPOConfig,
    make_trainer=make_trainer,
    presets=PRESETS,
    default_run_overrides=default_run_overrides(),
    vmappable_fields=VMAPPABLE_FIELDS,
    validate_for_env=TRPOConfig.validate_for_env,
)

__all__ = ["ALGORITHM", "PRESETS", "VMAPPABLE_FIELDS", "Config", "TRPOConfig", "TrainState", "default_run_overrides",
           "make_trainer"]
