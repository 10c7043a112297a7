"""Pure loss functions: arrays in, ``(loss, extras)`` (or target arrays) out.

Submodules:
  :mod:`~mpo_jax.losses.mpo`      MPO E-steps (non-parametric: temperature; parametric) and M-step losses.
  :mod:`~mpo_jax.losses.kl`       closed-form KL divergences.
  :mod:`~mpo_jax.losses.returns`  return and advantage estimators: Retrace(lambda), n-step,
                                  GAE(lambda), V-MPO's advantages.
  :mod:`~mpo_jax.losses.vmpo`     V-MPO: top-k E-step, temperature, KL constraints, value loss.
  :mod:`~mpo_jax.losses.trpo`     TRPO's surrogate and mean KL (its natural-gradient optimiser
                                  is :mod:`mpo_jax.agents.trpo.natural_gradient`).

The MPO, KL and return functions are re-exported here, so
``losses.temperature_loss`` and ``losses.mpo.temperature_loss`` are the same
object; V-MPO's and TRPO's share names with MPO's (``temperature_loss``), so they
are reached through their modules: ``losses.vmpo.temperature_loss``.
"""

from mpo_jax.losses import kl, mpo, returns, vmpo
from mpo_jax.losses import trpo
from mpo_jax.losses.kl import categorical_kl, gaussian_kl
from mpo_jax.losses.mpo import (
    GaussianMStepExtras,
    MStepExtras,
    TemperatureExtras,
    decoupled_gaussian_m_step,
    decoupled_reparameterized_actions,
    action_penalty,
    gaussian_m_step,
    parametric_e_step,
    temperature_loss,
)
from mpo_jax.losses.returns import gae_advantages, n_step_targets, retrace_targets

__all__ = [
    "kl",
    "mpo",
    "returns",
    "trpo",
    "vmpo",
    "categorical_kl",
    "gaussian_kl",
    "GaussianMStepExtras",
    "MStepExtras",
    "TemperatureExtras",
    "action_penalty",
    "decoupled_gaussian_m_step",
    "decoupled_reparameterized_actions",
    "gaussian_m_step",
    "parametric_e_step",
    "temperature_loss",
    "gae_advantages",
    "n_step_targets",
    "retrace_targets",
]
