"""Pure loss functions: arrays in, ``(loss, extras)`` (or target arrays) out.

Submodules:
  :mod:`~mpo_jax.losses.mpo`      MPO E-steps (non-parametric: temperature; parametric) and M-step losses.
  :mod:`~mpo_jax.losses.kl`       closed-form KL divergences.
  :mod:`~mpo_jax.losses.retrace`  Retrace(lambda) and n-step critic targets.
  :mod:`~mpo_jax.losses.vmpo`     V-MPO: top-k E-step, temperature, KL constraints, value loss.
  :mod:`~mpo_jax.losses.trpo`     TRPO / natural gradient: surrogate, Fisher-vector
                                  products, conjugate gradient, line search, GAE.

The MPO, KL and Retrace functions are re-exported here, so
``losses.temperature_loss`` and ``losses.mpo.temperature_loss`` are the same
object; V-MPO's and TRPO's share names with MPO's (``temperature_loss``), so they
are reached through their modules: ``losses.vmpo.temperature_loss``.
"""

from mpo_jax.losses import kl, mpo, retrace, vmpo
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
from mpo_jax.losses.retrace import n_step_targets, retrace_targets

__all__ = [
    "kl",
    "mpo",
    "retrace",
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
    "n_step_targets",
    "retrace_targets",
]
