"""Natural policy gradient (Kakade 2001): TRPO's step scaled to the trust region, no line search.

The same trainer as :mod:`mpo_jax.agents.trpo`, with ``line_search=False`` as the
default: every iteration takes the full step ``beta x`` of eq. (T5) in
:mod:`mpo_jax.agents.trpo.natural_gradient`.
"""

import dataclasses

from mpo_jax.agents.trpo import ALGORITHM as TRPO_ALGORITHM
from mpo_jax.agents.trpo import PRESETS, TrainState, TRPOConfig, default_run_overrides, make_trainer
from mpo_jax.configs import require


@dataclasses.dataclass(frozen=True)
class NPGConfig(TRPOConfig):
    line_search: bool = False

    def check_new_run(self) -> None:
        """Refuses ``line_search=True`` for a new run: that is TRPO under NPG's name. Not in
        ``__post_init__``, so an NPG run saved with it (accepted before) still resumes."""
        require(self, not self.line_search, "line_search", "False (npg is TRPO without the line search; "
                "--algo trpo has it)")


Config = NPGConfig

# TRPO's description under NPG's name and config, with NPG's new-run check.
ALGORITHM = dataclasses.replace(TRPO_ALGORITHM, name="npg", config_cls=NPGConfig,
                                check_new_run=NPGConfig.check_new_run)

__all__ = ["ALGORITHM", "PRESETS", "Config", "NPGConfig", "TrainState", "default_run_overrides", "make_trainer"]
