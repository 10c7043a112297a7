"""TRPO / natural policy gradient configuration: every key, its default, and its source.

"paper" = Schulman et al. 2015, "Trust Region Policy Optimization" (KL step size
delta = 0.01, discount 0.99 in its experiment tables). "baselines" = OpenAI
baselines' ``trpo_mpi`` MuJoCo run script (``max_kl=0.01, cg_iters=10,
cg_damping=0.1, gamma=0.99, lam=0.98, vf_iters=5, vf_stepsize=1e-3``; CG
residual tolerance 1e-10; standardised advantages; value function fitted by Adam
over minibatch epochs). "rllab" = rllab's ``ConjugateGradientOptimizer``
(backtrack ratio 0.8; accept when the constraint holds and the loss decreased).
"modular_rl" = Schulman's modular_rl (10 backtracking steps in its line search).
GAE lambda 0.95 (baselines uses 0.98 for TRPO, 0.95 for PPO; the GAE paper,
Schulman et al. 2016, reports 0.92-0.99 as good; a comparison of the two:
``docs/notes/2026-12-22-trpo-value-fit.md``).
"""

from __future__ import annotations

import dataclasses
from typing import Any

from mpo_jax.configs import check_minibatch_split, require


@dataclasses.dataclass(frozen=True)
class TRPOConfig:
    # Networks (static).
    policy_hidden_sizes: tuple[int, ...] = (64, 64)  # paper / baselines: small MLPs (two hidden layers)
    value_hidden_sizes: tuple[int, ...] = (64, 64)  # value MLP widths
    activation: str = "tanh"  # hidden activation (baselines' MLP policies use tanh): elu, relu, swish, tanh or gelu
    init_std: float = 0.5  # Gaussian policies: std at initialisation (normalised action units)
    min_std: float = 1e-3  # floor on the Gaussian policy's std

    # Batch shape (static).
    unroll_length: int = 64  # steps per env per iteration; batch = num_envs x unroll_length
    iterations_per_chunk: int = 5  # iterations (rollout + update) compiled into one train_chunk call
    cg_iters: int = 10  # conjugate-gradient iterations for the natural-gradient direction (baselines)
    line_search: bool = True  # False: natural policy gradient (the (T5) step, always taken)
    line_search_tries: int = 10  # modular_rl: 10 backtracking steps
    value_epochs: int = 5  # baselines trpo_mpi: vf_iters=5 (passes over the batch)
    # Minibatches per pass of the value fit, which takes value_epochs x value_minibatches Adam steps per
    # iteration (20 here; baselines trpo_mpi takes 80; a comparison: docs/notes/2026-12-22-trpo-value-fit.md).
    value_minibatches: int = 4

    # Trust region and CG (floats).
    max_kl: float = 0.01  # delta; paper, baselines, rllab
    cg_damping: float = 0.1  # baselines
    cg_residual_tol: float = 1e-10  # baselines / modular_rl ``cg(..., residual_tol=1e-10)``
    backtrack_ratio: float = 0.8  # rllab ConjugateGradientOptimizer

    # Returns and value function.
    discount: float = 0.99  # paper, baselines
    gae_lambda: float = 0.95  # GAE(lambda) advantages
    reward_scale: float = 1.0  # rewards are multiplied by this before the advantages
    value_learning_rate: float = 1e-3  # baselines trpo_mpi: vf_stepsize=1e-3 (Adam)
    value_grad_norm_clip: float = 40.0  # global gradient-norm clip of the value update
    standardize_advantages: bool = True  # advantages to zero mean and unit std per batch (baselines trpo_mpi)

    def __post_init__(self):
        def need(cond: bool, field: str, allowed: str):
            require(self, cond, field, allowed)

        for f in ("policy_hidden_sizes", "value_hidden_sizes"):
            sizes = getattr(self, f)
            need(len(sizes) >= 1 and all(int(s) >= 1 for s in sizes), f, "a non-empty tuple of positive ints")
        need(self.activation in ("elu", "relu", "swish", "tanh", "gelu"), "activation", "elu, relu, swish, tanh, gelu")
        need(self.init_std > 0, "init_std", "> 0")
        need(0 <= self.min_std < self.init_std, "min_std", "0 <= min_std < init_std")
        for f in ("unroll_length", "iterations_per_chunk", "cg_iters", "line_search_tries", "value_epochs",
                  "value_minibatches"):
            need(int(getattr(self, f)) >= 1, f, ">= 1")
        need(0.0 < self.backtrack_ratio < 1.0, "backtrack_ratio", "(0, 1)")
        need(0.0 <= self.discount <= 1.0, "discount", "[0, 1]")
        need(0.0 <= self.gae_lambda <= 1.0, "gae_lambda", "[0, 1]")
        need(self.cg_damping >= 0, "cg_damping", ">= 0")
        need(self.cg_residual_tol >= 0, "cg_residual_tol", ">= 0")
        for f in ("max_kl", "reward_scale", "value_learning_rate", "value_grad_norm_clip"):
            need(getattr(self, f) > 0, f, "> 0")

    def validate_for_env(self, num_envs: int) -> None:
        check_minibatch_split(num_envs, self.unroll_length, self.value_minibatches, "value_minibatches")


# Fields make_trainer only feeds into arithmetic, so a sweep may vmap runs that differ in them
# (tests/sweep/test_vmappable.py traces them all at once).
VMAPPABLE_FIELDS: frozenset[str] = frozenset({
    "max_kl", "cg_damping", "cg_residual_tol", "backtrack_ratio", "discount", "gae_lambda", "reward_scale",
    "value_learning_rate", "value_grad_norm_clip",
})


def default_run_overrides() -> dict[str, Any]:
    return {
        "env": "brax:inverted_pendulum",
        "num_envs": 64,
        "total_env_steps": 500_000,
        "eval_num_envs": 8,
        "log_every_env_steps": 20_000,
        "eval_every_env_steps": 40_000,
        "checkpoint_every_env_steps": 100_000,
    }


PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "cpu": {
        "run": {},
        "algo": {
            "policy_hidden_sizes": (32, 32),
            "value_hidden_sizes": (64, 64),
            "unroll_length": 32,
        },
    },
    "gpu": {"run": {"num_envs": 2048}, "algo": {"unroll_length": 16}},
}
