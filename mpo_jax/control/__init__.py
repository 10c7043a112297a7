"""Trajectory optimisation with local linear-Gaussian models (pure, jittable).

Modules:
  ``lqr``              time-varying LQR backward pass with a regularised Cholesky.
  ``ilqr``             iterative LQR for any differentiable dynamics and cost.
  ``linear_gaussian``  linear-Gaussian controllers, sampled rollouts, fitting of
                       time-varying linear-Gaussian dynamics (least squares and a
                       normal-inverse-Wishart prior from a Gaussian mixture).
  ``kl_lqr``           KL-constrained trajectory update (LQR on ``c / eta - log p_bar``).
  ``lqr_flm``          sample -> fit local models -> KL-constrained update iterations.
  ``gps``              guided policy search (mirror descent): a neural policy trained
                       by supervised learning from LQR-FLM-style local controllers
                       that are KL-bounded to it.
  ``dagger``           DAgger and PLATO: a neural policy imitating iLQR experts on
                       an aggregated dataset of the states its rollouts visit.
  ``tasks``            differentiable task definitions built on ``envs.builtin``.
  ``mjx_tasks``        problems whose dynamics is a MuJoCo MJX step (small MJCF
                       pendulum and cart-pole; ``mujoco`` is imported on use).
  ``mpc``              receding-horizon control: warm-started iLQR (``make_ilqr_mpc``) and
                       MPPI (``make_mppi``), and the closed loop that runs either.
  ``dynamics_model``   a global neural dynamics model (an ensemble of MLPs) fitted on
                       all transitions, usable as a problem's differentiable dynamics.
  ``model_based_mpc``  iLQR-MPC planning on that model against the plant, the visited
                       transitions aggregated and the model refitted each round.
  ``model_based_rl``   model-based RL on an env task of ``mpo_jax.envs``: an ensemble
                       model of observations and rewards, MPPI on it, data aggregation.
"""

import importlib as _importlib

_SUBMODULES = ("lqr", "ilqr", "linear_gaussian", "kl_lqr", "lqr_flm", "gps", "dagger", "tasks", "mjx_tasks", "mpc",
               "dynamics_model", "model_based_mpc", "model_based_rl")
__all__ = list(_SUBMODULES)


def __getattr__(name: str):
    """``mpo_jax.control.lqr`` etc. without importing each submodule first (imported on first use)."""
    if name in _SUBMODULES:
        return _importlib.import_module(f"{__name__}.{name}")
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
