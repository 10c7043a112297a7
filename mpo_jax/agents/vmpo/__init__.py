"""V-MPO (Song et al. 2019): on-policy MAP policy optimisation, discrete and continuous."""

from mpo_jax.agents.base import Algorithm
from mpo_jax.agents.vmpo.config import PRESETS, VMAPPABLE_FIELDS, VMPOConfig, default_run_overrides
from mpo_jax.agents.vmpo.train import TrainState, make_trainer

Config = VMPOConfig

ALGORITHM = Algorithm(
    name="vmpo",
    config_cls=VMPOConfig,
    make_trainer=make_trainer,
    presets=PRESETS,
    default_run_overrides=default_run_overrides(),
    vmappable_fields=VMAPPABLE_FIELDS,
    multi_task=True,  # make_trainer takes mpo_jax.envs.MultiTaskVecEnv (task strings joined by ",")
    validate_for_env=VMPOConfig.validate_for_env,
    updates_per_iteration=lambda config: int(config.num_epochs * config.num_minibatches),
)

__all__ = ["ALGORITHM", "PRESETS", "Config", "VMPOConfig", "TrainState", "default_run_overrides", "make_trainer"]
