"""Pure loss functions: arrays in, ``(loss, extras)`` (or target arrays) out.

Submodules:
  :mod:`~mpo_jax.losses.mpo`          MPO E-steps (non-parametric: temperature; parametric) and M-step losses.
  :mod:`~mpo_jax.losses.vmpo`         V-MPO: top-k E-step, temperature, KL constraints, value loss.
  :mod:`~mpo_jax.losses.constraints`  KL bounds as Lagrangians: :class:`LagrangePenalty`, the
                                      decoupled Gaussian trust region both MPO and V-MPO use.
  :mod:`~mpo_jax.losses.kl`           closed-form KL divergences.
  :mod:`~mpo_jax.losses.returns`      return and advantage estimators: Retrace(lambda), n-step,
                                      GAE(lambda), V-MPO's advantages.
  :mod:`~mpo_jax.losses.trpo`         TRPO's surrogate and mean KL (its natural-gradient optimiser
                                      is :mod:`mpo_jax.agents.trpo.natural_gradient`).
  :mod:`~mpo_jax.losses.categorical`  categorical (distributional) critics.

The MPO, constraint, KL and return functions are re-exported here, so
``losses.temperature_loss`` and ``losses.mpo.temperature_loss`` are the same
object; V-MPO's and TRPO's share names with MPO's (``temperature_loss``), so they
are reached through their modules: ``losses.vmpo.temperature_loss``.

Every KL-constrained loss takes its bounds as
:class:`~mpo_jax.losses.constraints.LagrangePenalty` values, after the online and
the target policy, and reports each bound as a
:class:`~mpo_jax.losses.constraints.ConstraintExtras` (two of them, in a
:class:`~mpo_jax.losses.constraints.DecoupledExtras`, for the decoupled Gaussian
trust region).
"""

from mpo_jax.losses import categorical, constraints, kl, mpo, returns, trpo, vmpo
from mpo_jax.losses.constraints import (
    ConstraintExtras,
    DecoupledExtras,
    LagrangePenalty,
    decoupled_gaussian_kl_constraint,
    kl_constraint,
)
from mpo_jax.losses.kl import categorical_kl, gaussian_kl
from mpo_jax.losses.mpo import (
    GaussianMStepExtras,
    MStepExtras,
    TemperatureExtras,
    action_penalty,
    decoupled_gaussian_m_step,
    decoupled_reparameterized_actions,
    gaussian_m_step,
    parametric_e_step,
    temperature_loss,
)
from mpo_jax.losses.returns import (
    advantages, gae_advantages, n_step_targets, n_step_windows, retrace_targets, standardize,
)

__all__ = [
    "categorical",
    "constraints",
    "kl",
    "mpo",
    "returns",
    "trpo",
    "vmpo",
    "ConstraintExtras",
    "DecoupledExtras",
    "LagrangePenalty",
    "decoupled_gaussian_kl_constraint",
    "kl_constraint",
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
    "advantages",
    "gae_advantages",
    "n_step_targets",
    "n_step_windows",
    "retrace_targets",
    "standardize",
]
